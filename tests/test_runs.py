"""Runs you can manage (issue 15): list, cancel, the token, and catalogs confined to --catalog-root.

In process (Starlette's TestClient); POST /v1/runs starts a real ``graspdb precompute``
subprocess. Cancelling it while it works on its part ends the process (and its process group)
and marks the run cancelled; the part in flight is not stored, not even in part (the store's
integrity check, no version of it). 401 without a token, 403 with a wrong one, 404/409 for a
run that is unknown or not running, 422 for a catalog outside the root.
"""

from __future__ import annotations

import os
import time

import pytest
import trimesh
from fastapi.testclient import TestClient

from db.store import Store
from service.app import create_app

TOKEN = "runs-test-token-7"
AUTH = {"Authorization": f"Bearer {TOKEN}"}


@pytest.fixture()
def setup(tmp_path):
    root = tmp_path / "catalogs"
    root.mkdir()
    trimesh.creation.box((100.0, 60.0, 150.0)).export(root / "box.stl")
    # options the other tests do not use: the run compiles, so it is surely in flight when cancelled
    (root / "cat.yaml").write_text(
        "parts:\n  - {id: slow-part, mesh: box.stl, unit: mm, mass_kg: 0.5, friction: 1.0}\n"
    )
    (tmp_path / "outside.yaml").write_text((root / "cat.yaml").read_text().replace("box.stl", "catalogs/box.stl"))
    db = tmp_path / "g.db"
    Store(db).close()
    return root, db, tmp_path


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def test_list_cancel_and_the_token(setup):
    root, db, tmp = setup
    app = create_app(db, token=TOKEN, catalog_root=root)
    with TestClient(app) as c:
        assert c.get("/v1/runs").json() == [] and c.get("/v1/runs").headers["x-total-count"] == "0"
        body = {
            "catalog": "cat.yaml",
            "max_poses": 3,
            "candidates": 777,
            "min_pose_probability": 0.05,
            "rank": "nominal",
        }  # relative to the root
        assert c.post("/v1/runs", json=body).status_code == 401
        assert c.post("/v1/runs", json=body, headers={"Authorization": "Bearer wrong"}).status_code == 403
        r = c.post("/v1/runs", json=body, headers=AUTH)
        assert r.status_code == 202, r.text
        run = r.json()
        assert run["status"] == "running" and run["catalog"] == str((root / "cat.yaml").resolve())
        proc = app.state.runs[run["id"]]
        args = list(proc.args)  # the request's options reach the batch's command line
        for flag, value in [("--max-poses", "3"), ("--candidates", "777"), ("--min-pose-probability", "0.05"),
                            ("--rank", "nominal")]:  # fmt: skip
            assert args[args.index(flag) + 1] == value
        log = db.with_name(f"{db.name}.run-{run['id']}.log")
        t0 = time.monotonic()
        while "-> slow-part" not in (log.read_text() if log.exists() else ""):  # the part is in flight
            assert proc.poll() is None, log.read_text()
            assert time.monotonic() - t0 < 300
            time.sleep(0.2)
        listed = c.get("/v1/runs").json()
        assert [x["id"] for x in listed] == [run["id"]] and listed[0]["status"] == "running"
        for bad in ({}, {"Authorization": "Bearer wrong"}):  # cancelling needs the token too
            assert c.post(f"/v1/runs/{run['id']}/cancel", headers=bad).status_code in (401, 403)
            assert c.delete(f"/v1/runs/{run['id']}", headers=bad).status_code in (401, 403)
        assert c.post(f"/v1/runs/{run['id']}/cancel", headers={"Authorization": "Bearer wrong"}).status_code == 403
        assert proc.poll() is None  # still running after the refused cancels
        r = c.post(f"/v1/runs/{run['id']}/cancel", headers=AUTH)
        assert r.status_code == 200, r.text
        assert r.json()["status"] == "cancelled" and r.json()["finished_at"]
        assert proc.poll() is not None and not _alive(proc.pid)
        assert c.get(f"/v1/runs/{run['id']}").json()["status"] == "cancelled"
        r = c.delete(f"/v1/runs/{run['id']}", headers=AUTH)  # not running any more
        assert r.status_code == 409 and r.json()["field"] == "run_id"
        assert c.post("/v1/runs/424242/cancel", headers=AUTH).status_code == 404
        # a second run, cancelled with DELETE
        r2 = c.post("/v1/runs", json=body, headers=AUTH).json()
        assert c.delete(f"/v1/runs/{r2['id']}", headers=AUTH).json()["status"] == "cancelled"
        assert not _alive(app.state.runs[r2["id"]].pid)
        listed = c.get("/v1/runs", params={"limit": 1})
        assert [x["id"] for x in listed.json()] == [r2["id"]] and listed.headers["x-total-count"] == "2"
    time.sleep(0.5)  # the reaper threads have recorded the ends
    with Store(db) as st:
        assert st.integrity_check() == "ok"
        assert st.part("slow-part") is None or st.part("slow-part")["grasps"] == 0
        assert st.con.execute("SELECT COUNT(*) FROM part_versions").fetchone()[0] == 0
        assert [st.run(i)["status"] for i in (run["id"], r2["id"])] == ["cancelled", "cancelled"]


def test_catalog_outside_the_root_is_422(setup):
    root, db, tmp = setup
    with TestClient(create_app(db, token=TOKEN, catalog_root=root)) as c:
        for cat in (str(tmp / "outside.yaml"), "../outside.yaml", "/etc/passwd"):
            r = c.post("/v1/runs", json={"catalog": cat}, headers=AUTH)
            assert r.status_code == 422 and r.json()["field"] == "catalog", (cat, r.text)
            assert "outside the server's --catalog-root" in r.json()["detail"]
        (root / "link.yaml").symlink_to(tmp / "outside.yaml")  # a link out of the root is outside too
        assert c.post("/v1/runs", json={"catalog": "link.yaml"}, headers=AUTH).status_code == 422
        assert c.post("/v1/runs", json={"catalog": "nope.yaml"}, headers=AUTH).status_code == 422
        for field, value in [("min_pose_probability", 1.5), ("rank", "best")]:
            r = c.post("/v1/runs", json={"catalog": "cat.yaml", field: value}, headers=AUTH)
            assert r.status_code == 422 and field in r.text, r.text
        assert c.get("/v1/runs").json() == []  # nothing was started


def test_precompute_refuses_an_address_without_ray(setup, capsys):
    from graspdb.cli import main

    root, db, _ = setup
    assert main(["precompute", str(root / "cat.yaml"), "--db", str(db), "--address", "10.0.0.1:6379"]) == 2
    assert capsys.readouterr().err.strip() == "graspdb: error: --address: only with --executor ray"
    with Store(db) as st:
        assert st.runs() == ([], 0)  # refused before a run was recorded


def test_runs_endpoints_are_published(setup):
    _, db, _ = setup
    with TestClient(create_app(db, token=TOKEN)) as c:
        paths = c.get("/openapi.json").json()["paths"]
    assert {"get", "post"} <= set(paths["/v1/runs"]) and {"get", "delete"} <= set(paths["/v1/runs/{run_id}"])
    for op in (paths["/v1/runs/{run_id}/cancel"]["post"], paths["/v1/runs/{run_id}"]["delete"]):
        assert op["security"] == [{"HTTPBearer": []}] and {"403", "404", "409"} <= set(op["responses"])
    assert "cancelled" in str(c.app.openapi()["components"]["schemas"]["Run"]["properties"]["status"])
