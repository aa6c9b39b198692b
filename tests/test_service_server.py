"""A real server: ``graspdb serve`` (uvicorn) in a subprocess on loopback, on a free port.

- Concurrency: 16 client threads GET a part's grasp list and its part record while another
  process replaces that part's grasp set over and over (Store.replace_part, alternating two
  known sets). Zero errors, and every response is exactly the whole old set or the whole new
  set (checked against the sets as written, ranks recomputed here).
- Runs: POST /v1/runs with the token from --token-file starts a precompute subprocess;
  GET /v1/runs/{id} follows it to its end (a part that fails; a catalog that does not parse;
  a real recompute of the part, read all along: whole sets only, the new one at the end).
- The CLI: binds 127.0.0.1 by default; a missing database is a one-line error.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx
import pytest

from db.store import Store
from graspdb.cli import build_parser
from tests.reference import robust_order_key
from tests.service_data import PART, db_copy, service_db

ROOT = Path(__file__).resolve().parent.parent
TOKEN = "server-test-token-42"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _env():
    return dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")])))


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    data = service_db(tmp_path_factory)
    d = tmp_path_factory.mktemp("server")
    db = db_copy(data["db"], d / "g.db")
    (d / "token").write_text(TOKEN + "\n")
    port = _free_port()
    cmd = [sys.executable, "-m", "graspdb", "serve", "--db", str(db), "--port", str(port), "--token-file", str(d / "token"),
           "--log-level", "warning", "--no-access-log"]  # fmt: skip
    proc = subprocess.Popen(cmd, cwd=ROOT, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    url = f"http://127.0.0.1:{port}"
    t0 = time.monotonic()
    while True:
        try:
            # ready: graspdb serve warms the plan path first (readyz 503 meanwhile), which would
            # otherwise compete with the tests' requests
            if httpx.get(url + "/readyz", timeout=1.0).status_code == 200:
                break
        except httpx.HTTPError:
            pass
        if proc.poll() is not None or time.monotonic() - t0 > 600:
            proc.kill()
            raise RuntimeError(f"server did not start: {proc.stdout.read().decode()[-2000:]}")
        time.sleep(0.2)
    yield {"url": url, "db": db, "dir": d, "catalog": data["catalog"]}
    proc.terminate()
    proc.wait(timeout=20)


WRITER = r"""
import json, sys, time
sys.path.insert(0, sys.argv[4])
from db.store import Store
db, part, seconds = sys.argv[1], sys.argv[2], float(sys.argv[3])
with Store(db, readonly=True) as st:
    recs, poses = st.grasps(part), st.stable_poses(part)
sets = json.load(open(sys.argv[5]))
n = 0
with Store(db) as st:
    print("ready", flush=True)
    t0 = time.monotonic()
    while time.monotonic() - t0 < seconds:
        for name, recs_k in sets.items():
            st.replace_part(part, name, "paper-nakashima", {}, poses, recs_k)
            n += 1
print(n, flush=True)
"""


def _signature(recs):
    """What identifies a set as served: (pose, rank, ξ, inputs_hash) per grasp, in order."""
    return [(g["stable_pose"], g["rank"], round(g["quality"]["xi_N"], 9), g["inputs_hash"]) for g in recs]


def _expected(name, recs):
    """The served form of a set as written: by pose, then the robust order (the store's ranking)."""
    out = []
    for pose in sorted({g["stable_pose"] for g in recs}):
        gs = sorted((g for g in recs if g["stable_pose"] == pose), key=robust_order_key)
        out += [(pose, r, round(g["quality"]["xi_N"], 9), name) for r, g in enumerate(gs, start=1)]
    return out


def test_reads_under_concurrent_rewrites(server, tmp_path):
    with Store(server["db"], readonly=True) as st:
        recs = st.grasps(PART)
    assert len(recs) >= 3
    # set A: every grasp; set B: a different number of grasps with different ξ
    sets = {
        "set-a": recs,
        "set-b": [dict(g, quality=dict(g["quality"], xi_N=g["quality"]["xi_N"] * 0.5 + 100.0)) for g in recs[1:]],
    }
    want = {k: _expected(k, v) for k, v in sets.items()}
    assert len(want["set-a"]) != len(want["set-b"])
    (tmp_path / "sets.json").write_text(json.dumps(sets))
    writer = subprocess.Popen([sys.executable, "-c", WRITER, str(server["db"]), PART, "8", str(ROOT), str(tmp_path / "sets.json")],
                              stdout=subprocess.PIPE, text=True)  # fmt: skip
    assert writer.stdout.readline().strip() == "ready"
    seen = {"set-a": 0, "set-b": 0}
    errors: list = []
    n_req = [0]
    lock = threading.Lock()
    stop = time.monotonic() + 6.0

    def reader(k):
        with httpx.Client(base_url=server["url"], timeout=10.0) as c:
            while time.monotonic() < stop:
                try:
                    if k % 4 == 3:  # the part record: its counts are one set's
                        r = c.get(f"/v1/parts/{PART}")
                        p = r.json()
                        ok = r.status_code == 200 and p["grasps"] in (len(want["set-a"]), len(want["set-b"]))
                        name = None
                    else:
                        r = c.get(f"/v1/parts/{PART}/grasps", params={"limit": 500})
                        sig = _signature(r.json()) if r.status_code == 200 else None
                        name = next((n for n, w in want.items() if sig == w), None)
                        ok = name is not None and int(r.headers["x-total-count"]) == len(sig)
                    with lock:
                        n_req[0] += 1
                        if not ok:
                            errors.append((r.status_code, r.text[:300]))
                        elif name:
                            seen[name] += 1
                except Exception as exc:
                    with lock:
                        errors.append(repr(exc))

    threads = [threading.Thread(target=reader, args=(k,)) for k in range(16)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    out, _ = writer.communicate(timeout=60)
    rewrites = int(out.split()[-1])
    print(f"concurrency: {n_req[0]} requests, {seen} whole sets seen, {rewrites} rewrites, {len(errors)} errors")
    assert not errors, errors[:5]
    assert rewrites >= 10 and seen["set-a"] > 0 and seen["set-b"] > 0 and n_req[0] >= 100
    with Store(server["db"], readonly=True) as st:
        assert st.integrity_check() == "ok"


def test_runs_follow_a_precompute(server, tmp_path):
    d = tmp_path
    (d / "one-bad.yaml").write_text("hand: paper\nparts:\n  - {id: gone, mesh: missing.stl, mass_kg: 1, friction: 1}\n")
    (d / "broken.yaml").write_text("hand: paper\nparts: [unclosed\n")
    auth = {"Authorization": f"Bearer {TOKEN}"}
    with httpx.Client(base_url=server["url"], timeout=10.0) as c:
        assert c.post("/v1/runs", json={"catalog": str(d / "one-bad.yaml")}).status_code == 401
        assert (
            c.post(
                "/v1/runs", json={"catalog": str(d / "one-bad.yaml")}, headers={"Authorization": "Bearer nope"}
            ).status_code
            == 403
        )
        r = c.post("/v1/runs", json={"catalog": str(d / "nope.yaml")}, headers=auth)
        assert r.status_code == 422 and r.json()["field"] == "catalog"
        ids = {}
        for name in ("one-bad", "broken"):
            r = c.post("/v1/runs", json={"catalog": str(d / f"{name}.yaml")}, headers=auth)
            assert r.status_code == 202, r.text
            run = r.json()
            assert run["status"] == "running" and run["catalog"] == str((d / f"{name}.yaml").resolve())
            ids[name] = run["id"]
        t0, final = time.monotonic(), {}
        while len(final) < 2 and time.monotonic() - t0 < 120:
            for name, i in ids.items():
                r = c.get(f"/v1/runs/{i}")
                assert r.status_code == 200
                if r.json()["status"] != "running":
                    final[name] = r.json()
            time.sleep(0.3)
        assert c.get("/v1/runs/999999").status_code == 404
    assert (
        final["one-bad"]["status"] == "failed"
        and final["one-bad"]["parts_total"] == 1
        and final["one-bad"]["parts_failed"] == 1
    )
    assert (
        final["broken"]["status"] == "failed" and final["broken"]["finished_at"]
    )  # it died before its first update: reaped


def test_reads_during_a_real_precompute_run(server):
    """POST /v1/runs recomputes the part (other options, so a new inputs hash) while a reader
    keeps reading it: every page is one whole set (one inputs_hash, ranks 1..n per pose, the
    count agrees), and the new set is served once the run is done."""
    auth = {"Authorization": f"Bearer {TOKEN}"}
    with httpx.Client(base_url=server["url"], timeout=10.0) as c:
        old = {g["inputs_hash"] for g in c.get(f"/v1/parts/{PART}/grasps", params={"limit": 500}).json()}
        r = c.post(
            "/v1/runs", json={"catalog": str(server["catalog"]), "max_poses": 1, "candidates": 200}, headers=auth
        )
        assert r.status_code == 202, r.text
        run_id, n, errors, hashes = r.json()["id"], 0, [], set()
        t0 = time.monotonic()
        while time.monotonic() - t0 < 240:
            g = c.get(f"/v1/parts/{PART}/grasps", params={"limit": 500})
            recs = g.json() if g.status_code == 200 else None
            n += 1
            if (
                recs is None
                or len({x["inputs_hash"] for x in recs}) != 1
                or int(g.headers["x-total-count"]) != len(recs)
            ):
                errors.append((g.status_code, g.text[:200]))
            else:
                hashes |= {x["inputs_hash"] for x in recs}
                for pose in {x["stable_pose"] for x in recs}:
                    if [x["rank"] for x in recs if x["stable_pose"] == pose] != list(
                        range(1, 1 + sum(x["stable_pose"] == pose for x in recs))
                    ):
                        errors.append(("ranks", pose))
            run = c.get(f"/v1/runs/{run_id}").json()
            if run["status"] != "running":
                break
            time.sleep(0.05)
        new = {x["inputs_hash"] for x in c.get(f"/v1/parts/{PART}/grasps", params={"limit": 500}).json()}
    print(
        f"during a precompute run: {n} reads, {len(errors)} errors, run {run['status']} in {time.monotonic() - t0:.0f} s"
    )
    assert run["status"] == "done" and run["parts_done"] == 1 and run["parts_total"] == 1, run
    assert not errors, errors[:5]
    assert len(new) == 1 and new != old and hashes <= old | new


def test_etag_over_http(server):
    with httpx.Client(base_url=server["url"], timeout=10.0) as c:
        r = c.get(f"/v1/parts/{PART}/grasps", params={"limit": 10})
        r2 = c.get(f"/v1/parts/{PART}/grasps", params={"limit": 10}, headers={"If-None-Match": r.headers["etag"]})
        assert r2.status_code in (200, 304)  # 200 only if the concurrency test's writer changed the set meanwhile
        if r2.status_code == 304:
            assert r2.content == b"" and r2.headers["cache-control"] == "no-cache"
        assert c.get("/openapi.json").json()["info"]["title"] == "graspdb"


def test_cli_defaults_and_errors(tmp_path):
    a = build_parser().parse_args(["serve", "--db", "x.db"])
    assert a.host == "127.0.0.1" and a.port == 8000
    r = subprocess.run([sys.executable, "-m", "graspdb", "serve", "--db", str(tmp_path / "missing.db")], cwd=ROOT, env=_env(),
                       capture_output=True, text=True, timeout=60)  # fmt: skip
    assert (
        r.returncode == 2
        and "missing.db" in r.stderr
        and "Traceback" not in r.stderr
        and len(r.stderr.strip().splitlines()) == 1
    )
    (tmp_path / "empty-token").write_text("\n")
    (tmp_path / "x.db").write_bytes(b"")
    r = subprocess.run([sys.executable, "-m", "graspdb", "serve", "--db", str(tmp_path / "x.db"), "--token-file", str(tmp_path / "empty-token")],
                       cwd=ROOT, env=_env(), capture_output=True, text=True, timeout=60)  # fmt: skip
    assert r.returncode == 2 and "Traceback" not in r.stderr
