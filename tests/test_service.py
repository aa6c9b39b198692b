"""service.app in process (Starlette's TestClient): the REST contract checked independently.

- Grasp lists: the same records as the store, paged (pages concatenate to the whole list),
  ETag/304, Cache-Control, a new ETag when the set changes; every record parses as the
  published Grasp model.
- The grasp list's fast route (service.app.FastGraspsRoute) against the FastAPI route behind
  it: the same status, body and headers for valid and invalid queries (listed bounds and
  malformed forms, and hypothesis-built ones); it serves the plain valid ones; the OpenAPI
  schema is unchanged.
- Plans: hand_pose ∘ object_in_hand = object_pose (1e-9) and the contacts lie on the box's
  surface placed at the observed pose (trimesh proximity, <= 1 mm), for random poses of both
  stable poses with a random yaw and a small tilt; the refusals name their field.
- Localization (FPFH + RANSAC + ICP) of a scene sampled from an asymmetric mesh's visible side
  at a random pose with 0.5 mm noise: <= 3 mm and 2°.
- Security: 401 / 403, 413 for large bodies; the OpenAPI schema, fuzzed by schemathesis.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import schemathesis
import trimesh
from fastapi.testclient import TestClient
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as hst
from schemathesis.specs.openapi.checks import positive_data_acceptance
from scipy.spatial.transform import Rotation

from db.store import Store
from service import models as M
from service.app import FastGraspsRoute, create_app, fast_grasps_args
from tests.reference import robust_order_key
from tests.service_data import EMPTY, PART, box_mesh_m, db_copy, service_db

TOKEN = "test-token-0123456789"


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return service_db(tmp_path_factory)


@pytest.fixture(scope="module")
def client(data):
    with TestClient(create_app(data["db"], token=TOKEN)) as c:
        yield c


def _store_records(db, **kw):
    with Store(db, readonly=True) as st:
        return st.grasps(PART, **kw), st.stable_poses(PART)


# ---------------------------------------------------------------------- reads


def test_health_ready_parts(client, data):
    assert client.get("/healthz").json() == {"status": "ok"}
    r = client.get("/readyz").json()
    assert r["status"] == "ready" and r["parts"] == 2
    parts = {p["id"]: p for p in client.get("/v1/parts").json()}
    assert set(parts) == {PART, EMPTY} and parts[EMPTY]["grasps"] == 0
    with Store(data["db"], readonly=True) as st:
        ref = st.part(PART)
        poses = st.stable_poses(PART)
    one = client.get(f"/v1/parts/{PART}").json()
    assert one["grasps"] == ref["grasps"] > 0 and one["stable_poses"] == ref["stable_poses"] == 2
    np.testing.assert_allclose([p["rotation"] for p in one["poses"]], [p["rotation"] for p in poses])
    r = client.get("/v1/parts/no-such-part")
    assert r.status_code == 404 and r.json()["field"] == "part_id" and "no-such-part" in r.json()["detail"]


def test_grasp_pages_match_the_store(client, data):
    ref, _ = _store_records(data["db"])
    r = client.get(f"/v1/parts/{PART}/grasps", params={"limit": 500})
    assert r.status_code == 200 and int(r.headers["x-total-count"]) == len(ref) and "link" not in r.headers
    full = r.json()
    assert full == ref  # same records, same order (pose, then rank)
    for g in full:
        M.Grasp.model_validate(g)  # conforms to the published model
    pages, offset = [], 0
    while True:
        p = client.get(f"/v1/parts/{PART}/grasps", params={"limit": 2, "offset": offset})
        assert p.status_code == 200 and len(p.json()) <= 2
        pages += p.json()
        if "link" not in p.headers:
            break
        assert f"offset={offset + 2}" in p.headers["link"] and 'rel="next"' in p.headers["link"]
        offset += 2
    assert pages == full
    for k in (0, 1):
        gk = client.get(f"/v1/parts/{PART}/grasps", params={"stable_pose": k, "limit": 500}).json()
        assert gk == [g for g in ref if g["stable_pose"] == k]
        assert [g["rank"] for g in gk] == list(range(1, len(gk) + 1))
        keys = [robust_order_key(g) for g in gk]
        assert keys == sorted(keys)  # the robust order (docs/contracts.md)
    assert client.get(f"/v1/parts/{PART}/grasps", params={"stable_pose": 7}).json() == []
    one = client.get(f"/v1/grasps/{full[0]['grasp_id']}")
    assert one.status_code == 200 and one.json() == full[0]
    assert client.get("/v1/grasps/999999").status_code == 404


def test_etag_and_304(client, data, tmp_path):
    r = client.get(f"/v1/parts/{PART}/grasps", params={"limit": 3})
    etag = r.headers["etag"]
    assert r.headers["cache-control"] == "no-cache" and etag.startswith('"')
    r2 = client.get(f"/v1/parts/{PART}/grasps", params={"limit": 3}, headers={"If-None-Match": etag})
    assert r2.status_code == 304 and r2.content == b"" and r2.headers["etag"] == etag
    assert (
        client.get(
            f"/v1/parts/{PART}/grasps", params={"limit": 3}, headers={"If-None-Match": f'"x", W/{etag}'}
        ).status_code
        == 304
    )
    assert (
        client.get(f"/v1/parts/{PART}/grasps", params={"limit": 4}, headers={"If-None-Match": etag}).status_code == 200
    )
    # a new grasp set gets a new ETag
    db = db_copy(data["db"], tmp_path / "g.db")
    with TestClient(create_app(db)) as c:
        before = c.get(f"/v1/parts/{PART}/grasps", params={"limit": 3})
        assert before.headers["etag"] == etag
        recs, poses = _store_records(db)
        with Store(db) as st:
            st.replace_part(PART, "other-hash", "paper-nakashima", {}, poses, [dict(g, quality=dict(g["quality"], xi_N=1.0 + k))
                                                                             for k, g in enumerate(recs)])  # fmt: skip
        after = c.get(f"/v1/parts/{PART}/grasps", params={"limit": 3}, headers={"If-None-Match": etag})
        assert (
            after.status_code == 200
            and after.headers["etag"] != etag
            and after.json()[0]["inputs_hash"] == "other-hash"
        )


def test_no_grasps_yet_is_409(client):
    for r in (client.get(f"/v1/parts/{EMPTY}/grasps"),
              client.post("/v1/plan", json={"part_id": EMPTY, "object_pose": {"position_m": [0, 0, 0], "rotation": np.eye(3).tolist()}})):  # fmt: skip
        assert r.status_code == 409 and r.json()["field"] == "part_id" and EMPTY in r.json()["detail"]


def _without_fast_route(app):
    app.router.routes[:] = [r for r in app.router.routes if not isinstance(r, FastGraspsRoute)]
    return app


# query strings of the grasp list: the plain valid ones the fast route takes, the bounds on
# both sides, and forms only FastAPI's route may take (or refuse)
_QUERIES = ["", "limit=10", "limit=1", "limit=500", "limit=501", "limit=0", "offset=0", "offset=1000000000",
            "offset=1000000001", "stable_pose=0", "stable_pose=1", "stable_pose=7", "stable_pose=1000000",
            "stable_pose=1000001", "limit=2&offset=3&stable_pose=1", "offset=3&limit=2", "limit=-1", "limit=",
            "limit", "limit=abc", "limit=007", "limit=+5", "limit=%35", "limit=5.0", "limit=1e2", "limit=%205",
            "limit=3&limit=4", "stable_pose=", "stable_pose=null", "other=1", "limit=3&other=x", "limit=3&",
            "&limit=3", "limit=99999999999", "limit=0&offset=-1&stable_pose=x", "limit=\u0665"]  # fmt: skip
_PARTS = [PART, EMPTY, "no-such-part", "p" * 200, "p" * 201, "caf%C3%A9"]


def test_fast_grasp_route_agrees_with_the_fastapi_route(data):
    """The grasp list's fast route (service.app.FastGraspsRoute) and the FastAPI route it
    stands in front of give the same status, body and headers, for valid and invalid queries
    alike; the fast route serves the plain valid ones (and only those, validation being the
    FastAPI route's); and the published schema is the FastAPI route's, unchanged."""
    fast_app, slow_app = create_app(data["db"]), _without_fast_route(create_app(data["db"]))
    assert isinstance(fast_app.router.routes[0], FastGraspsRoute)
    assert fast_app.openapi() == slow_app.openapi()
    route, served_fast, calls = fast_app.router.routes[0], 0, []
    respond = route.respond
    route.respond = lambda *a: (calls.append(a), respond(*a))[1]
    with TestClient(fast_app) as fast, TestClient(slow_app) as slow:
        etag = slow.get(f"/v1/parts/{PART}/grasps?limit=3").headers["etag"]
        for part in _PARTS:
            for q in _QUERIES:
                for hdr in ({}, {"If-None-Match": etag}):
                    url = f"/v1/parts/{part}/grasps?{q}"
                    a, b = fast.get(url, headers=hdr), slow.get(url, headers=hdr)
                    assert (a.status_code, a.content) == (b.status_code, b.content), url
                    for h in ("etag", "cache-control", "x-total-count", "link", "content-type", "content-length"):
                        assert a.headers.get(h) == b.headers.get(h), (url, h)
                    assert a.status_code < 500 and (a.status_code != 422 or a.json()["field"] in a.json()["detail"])
                args = fast_grasps_args(part, q.encode())
                if args is not None:  # what the fast route takes, FastAPI's route takes with the same values
                    served_fast += 1
                    assert b.status_code != 422, url
        # a plain valid request is served by the fast route, an invalid one by FastAPI's
        assert fast_grasps_args(PART, b"limit=2&offset=3&stable_pose=1") == (PART, 1, 2, 3)
        assert fast_grasps_args(PART, b"") == (PART, None, 20, 0)
        assert fast_grasps_args(PART, b"limit=501") is None and fast_grasps_args(PART, b"limit=%35") is None
        assert served_fast >= 40 and len(calls) == 2 * served_fast
        assert (
            fast.head(f"/v1/parts/{PART}/grasps").status_code
            == slow.head(f"/v1/parts/{PART}/grasps").status_code
            == 405
        )


@pytest.fixture(scope="module")
def agree_clients(data):
    with TestClient(create_app(data["db"])) as a, TestClient(_without_fast_route(create_app(data["db"]))) as b:
        yield a, b


@settings(max_examples=300, deadline=None, suppress_health_check=list(HealthCheck), database=None)
@given(pairs=hst.lists(hst.tuples(hst.sampled_from(["limit", "offset", "stable_pose", "x", "limit", "Limit"]),
                                  hst.one_of(hst.integers(-3, 10**10).map(str), hst.sampled_from(["", "0", "500", "501", "1e1", " 1", "01"]),
                                             hst.text(max_size=3))), max_size=4))  # fmt: skip
def test_fast_grasp_route_agrees_fuzzed(agree_clients, pairs):
    from urllib.parse import quote

    q = "&".join(f"{k}={quote(v, safe='')}" for k, v in pairs)
    a, b = agree_clients
    ra, rb = a.get(f"/v1/parts/{PART}/grasps?{q}"), b.get(f"/v1/parts/{PART}/grasps?{q}")
    assert (
        ra.status_code,
        ra.content,
        ra.headers.get("etag"),
        ra.headers.get("link"),
        ra.headers.get("x-total-count"),
    ) == (
        rb.status_code,
        rb.content,
        rb.headers.get("etag"),
        rb.headers.get("link"),
        rb.headers.get("x-total-count"),
    ), q


# ---------------------------------------------------------------------- plans


def _yaw(a):
    return Rotation.from_euler("z", a).as_matrix()


def _T(p, R):
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, p
    return T


def test_plans_eq51_and_contacts_on_the_surface(client, data):
    rng = np.random.default_rng(51)
    recs, poses = _store_records(data["db"])
    mesh = box_mesh_m()
    n = 0
    with_grasps = {g["stable_pose"] for g in recs}  # a pose whose synthesis found nothing is a 409 (tested below)
    for k, sp in enumerate(poses):
        if k not in with_grasps:
            continue
        for _ in range(4):
            R_wm = np.asarray(sp["rotation"])
            tilt_axis = np.array([*rng.normal(size=2), 0.0])
            tilt = np.radians(rng.uniform(0, 10))
            R_tilt = Rotation.from_rotvec(tilt * tilt_axis / np.linalg.norm(tilt_axis)).as_matrix()
            R_am = R_tilt @ _yaw(rng.uniform(-np.pi, np.pi)) @ R_wm
            p_am = rng.uniform([0.3, -0.4, 0.0], [0.8, 0.4, 0.3])
            r = client.post(
                "/v1/plan",
                json={"part_id": PART, "object_pose": {"position_m": p_am.tolist(), "rotation": R_am.tolist()}},
            )
            assert r.status_code == 200, r.text
            plan = r.json()
            M.Plan.model_validate(plan)
            g = plan["grasp"]
            assert plan["stable_pose"] == k == g["stable_pose"] and g["rank"] == 1
            assert plan["tilt_deg"] == pytest.approx(np.degrees(tilt), abs=1e-6)
            T_ah = _T(plan["hand_pose"]["position_m"], plan["hand_pose"]["rotation"])
            T_hm = _T(g["object_in_hand"]["position_m"], g["object_in_hand"]["rotation"])
            np.testing.assert_allclose(T_ah @ T_hm, _T(p_am, R_am), atol=1e-9, rtol=0)
            np.testing.assert_allclose(T_ah[:3, :3].T @ T_ah[:3, :3], np.eye(3), atol=1e-9)
            # contacts: on the box surface placed at the observed pose (independent: trimesh)
            X = np.asarray(plan["contacts_arm_m"])
            placed = mesh.copy()
            placed.apply_transform(_T(p_am, R_am))
            _, dist, _ = trimesh.proximity.closest_point(placed, X)
            assert np.all(dist <= 1e-3), dist
            # and the same points reached through the hand: T_ah · (R_hm x_m + p_hm)
            Xm = np.array([f["contact_part_m"] for f in g["fingers"]])
            Xh = Xm @ np.asarray(g["object_in_hand"]["rotation"]).T + g["object_in_hand"]["position_m"]
            np.testing.assert_allclose(Xh @ T_ah[:3, :3].T + T_ah[:3, 3], X, atol=1e-9)
            assert plan["joint_targets"] == [f["joints"] for f in g["fingers"]]
            assert plan["force_refs_N"] == [f["force_hand_N"] for f in g["fingers"]]
            # the planned grasp is the best stored one of that pose
            best = client.get(f"/v1/parts/{PART}/grasps", params={"stable_pose": k, "limit": 1}).json()[0]
            assert best["grasp_id"] == g["grasp_id"]
            n += 1
    assert n == 4 * len(with_grasps) and n >= 4


def test_plan_requested_pose_and_refusals(client, data):
    _, poses = _store_records(data["db"])
    R0 = np.asarray(poses[0]["rotation"])

    def plan(**body):
        return client.post("/v1/plan", json={"part_id": PART, **body})

    pose = {"position_m": [0.5, 0.0, 0.1], "rotation": R0.tolist()}
    assert plan(object_pose=pose, stable_pose=0).json()["stable_pose"] == 0
    cases = [
        (plan(object_pose=pose, stable_pose=5), 422, "stable_pose"),
        # 30° tilt: no stable pose is within the 15° tolerance
        (
            plan(
                object_pose=dict(pose, rotation=(Rotation.from_euler("x", 30, degrees=True).as_matrix() @ R0).tolist())
            ),
            422,
            "object_pose.rotation",
        ),
        (plan(object_pose=dict(pose, rotation=(R0 * 1.01).tolist())), 422, "object_pose.rotation"),  # not orthonormal
        (plan(object_pose=dict(pose, rotation=(-R0).tolist())), 422, "object_pose.rotation"),  # det -1
        (plan(object_pose=dict(pose, rotation=[[1, 0, 0], [0, 1, 0]])), 422, "object_pose.rotation"),
        (plan(object_pose=dict(pose, position_m=[0, 0])), 422, "object_pose.position_m"),
        (plan(), 422, "object_pose"),
        (plan(object_pose=pose, capture={"folder": "x"}), 422, "object_pose"),
        (plan(capture={"folder": "x"}), 422, "capture"),  # this server has no capture root
        (client.post("/v1/plan", json={"part_id": "nope", "object_pose": pose}), 404, "part_id"),
        (client.post("/v1/plan", content=b"{not json", headers={"content-type": "application/json"}), 422, "body"),
    ]
    for r, status, field in cases:
        assert r.status_code == status, r.text
        body = r.json()
        assert (
            body["field"] is not None and body["field"].startswith(field) and body["detail"].startswith(body["field"])
        ), body
        assert "Traceback" not in r.text


def test_capture_paths_are_confined(data, tmp_path):
    root = tmp_path / "captures"
    (root / "cap-1").mkdir(parents=True)
    (tmp_path / "outside").mkdir()
    with TestClient(create_app(data["db"], capture_root=root)) as c:
        for folder in ("../outside", "/etc", "cap-1/../../outside", "missing"):
            r = c.post("/v1/plan", json={"part_id": PART, "capture": {"folder": folder}})
            assert r.status_code == 422 and r.json()["field"] == "capture.folder", (folder, r.text)


def test_localize_asymmetric_part():
    from service.localize import localize

    rng = np.random.default_rng(7)
    mesh = trimesh.convex.convex_hull(rng.uniform(-0.06, 0.06, (14, 3)) * [1.0, 0.7, 1.4])
    mesh.apply_translation(-mesh.center_mass)
    mp, fi = trimesh.sample.sample_surface_even(mesh, 4000, seed=1)
    mn = -mesh.face_normals[fi]  # inward, as the store keeps them
    for trial in range(3):
        R = Rotation.random(random_state=100 + trial).as_matrix()
        p = rng.uniform(-0.3, 0.3, 3) + [0.6, 0.0, 0.2]
        sp, sfi = trimesh.sample.sample_surface(mesh, 6000, seed=10 + trial)
        sw, nw = sp @ R.T + p, mesh.face_normals[sfi] @ R.T
        cam = p + [0.0, -0.2, 0.8]
        vis = np.einsum("ij,ij->i", nw, cam - sw) > 0  # the side the camera sees
        scene = sw[vis] + rng.normal(0.0, 0.5e-3, (int(vis.sum()), 3))
        # trial 0 with the scene's outward normals (as capture_cloud gives them), the others estimated
        T, fit, rmse = localize(mp, mn, scene, nw[vis] if trial == 0 else None)
        ang = np.degrees(Rotation.from_matrix(T[:3, :3] @ R.T).magnitude())
        err = np.linalg.norm(T[:3, 3] - p)
        print(f"localize trial {trial}: {err * 1e3:.3f} mm, {ang:.3f} deg, fitness {fit:.3f}, rmse {rmse * 1e3:.2f} mm")
        assert err <= 3e-3 and ang <= 2.0 and fit > 0.9, (trial, err, ang, fit)
    # a scene that is not the part: poor fitness
    other = trimesh.creation.icosphere(radius=0.2).sample(3000)
    _, fit, _ = localize(mp, mn, other + rng.normal(0, 0.5e-3, other.shape))
    assert fit < 0.8


@pytest.mark.skipif(
    not __import__("importlib").util.find_spec("pipeline.capture"), reason="pipeline.capture (stereo) not merged yet"
)
def test_plan_from_rendered_capture(data, tmp_path):
    from pipeline.stereo_render import render_capture

    _, poses = _store_records(data["db"])
    R = _yaw(0.7) @ np.asarray(poses[0]["rotation"])
    mesh = box_mesh_m()
    p = np.array([0.55, -0.1, -np.min(mesh.vertices @ R.T, axis=0)[2]])  # resting on the floor z = 0
    render_capture(mesh, _T(p, R), tmp_path / "caps" / "c1")
    with TestClient(create_app(data["db"], capture_root=tmp_path / "caps")) as c:
        r = c.post("/v1/plan", json={"part_id": PART, "capture": {"folder": "c1"}})
    assert r.status_code == 200, r.text
    plan = r.json()
    T = _T(plan["object_pose"]["position_m"], plan["object_pose"]["rotation"])
    # a box is symmetric: compare with the nearest of its symmetric poses
    syms = [np.diag(d) for d in ([1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1])]
    ang = min(Rotation.from_matrix(T[:3, :3] @ S @ R.T).magnitude() for S in syms)
    err = np.linalg.norm(T[:3, 3] - p)
    print(
        f"rendered capture: localization error {err * 1e3:.2f} mm, {np.degrees(ang):.2f} deg, fitness {plan['localization']['fitness']:.3f}"
    )
    assert err <= 3e-3 and np.degrees(ang) <= 2.0


# ---------------------------------------------------------------------- security and limits


def test_runs_need_the_token(data, tmp_path):
    db = db_copy(data["db"], tmp_path / "g.db")
    with TestClient(create_app(db, token=TOKEN)) as c:
        body = {"catalog": str(data["catalog"])}
        r = c.post("/v1/runs", json=body)
        assert r.status_code == 401 and r.headers["www-authenticate"] == "Bearer"
        assert c.post("/v1/runs", json=body, headers={"Authorization": "Bearer wrong"}).status_code == 403
        r = c.post(
            "/v1/runs", json={"catalog": str(tmp_path / "missing.yaml")}, headers={"Authorization": f"Bearer {TOKEN}"}
        )
        assert r.status_code == 422 and r.json()["field"] == "catalog"
    with TestClient(create_app(db)) as c:  # no token configured: mutations disabled
        assert c.post("/v1/runs", json=body, headers={"Authorization": f"Bearer {TOKEN}"}).status_code == 403


def test_body_limit(client):
    big = json.dumps(
        {"part_id": PART, "object_pose": {"position_m": [0, 0, 0], "rotation": np.eye(3).tolist()}, "pad": "x" * 70_000}
    )
    r = client.post("/v1/plan", content=big, headers={"content-type": "application/json"})
    assert r.status_code == 413 and r.json()["field"] == "body"

    def chunks():  # streamed, no Content-Length
        for _ in range(40):
            yield b" " * 4096

    assert client.post("/v1/plan", content=chunks(), headers={"content-type": "application/json"}).status_code == 413


def test_openapi_published(client):
    s = client.get("/openapi.json").json()
    ops = {(m, p) for p, v in s["paths"].items() for m in v}
    assert {("get", "/v1/parts/{part_id}/grasps"), ("post", "/v1/plan"), ("post", "/v1/runs"), ("get", "/v1/runs/{run_id}"),
            ("get", "/v1/grasps/{grasp_id}"), ("get", "/healthz"), ("get", "/readyz")} <= ops  # fmt: skip
    assert s["paths"]["/v1/runs"]["post"]["security"] == [{"HTTPBearer": []}]
    assert "304" in s["paths"]["/v1/parts/{part_id}/grasps"]["get"]["responses"]


# ---------------------------------------------------------------------- schema fuzzing


FUZZ_EXAMPLES = 25


def test_fuzz_schema(data, tmp_path):
    """schemathesis against the app's own OpenAPI schema, FUZZ_EXAMPLES cases per operation:
    no 5xx, and every response conforms to the schema (status code, headers, content type,
    body). (A manual loop over the operations: schemathesis' pytest plugin does not run under
    pytest 9.)"""
    db = db_copy(data["db"], tmp_path / "g.db")
    schema = schemathesis.openapi.from_asgi("/openapi.json", create_app(db, token=TOKEN))
    recs, poses = _store_records(db)
    grasp_ids, R0 = [g["grasp_id"] for g in recs], poses[0]["rotation"]
    ran = {}
    for result in schema.get_all_operations():
        op = result.ok()
        seen = []

        # POST /v1/plan and /v1/runs check what a JSON schema cannot say (a rotation is
        # orthonormal, the part rests in a stored stable pose, the catalog file exists): a
        # schema-valid body may get 422 there, so the "positive data accepted" check is off
        excluded = [positive_data_acceptance] if op.method.upper() == "POST" else []

        @given(
            case=op.as_strategy(),
            known=hst.sampled_from([None, PART, PART, EMPTY]),
            gid=hst.sampled_from([None, *grasp_ids]),
            valid_pose=hst.booleans(),
        )
        @settings(max_examples=FUZZ_EXAMPLES, deadline=None, suppress_health_check=list(HealthCheck), database=None)
        def check(case, known, gid, valid_pose):
            # steer part of the cases to ids that exist, so that 200s, 304s and 409s are fuzzed too
            if known and "part_id" in (case.path_parameters or {}):
                case.path_parameters["part_id"] = known
            if known and isinstance(case.body, dict) and isinstance(case.body.get("part_id"), str):
                case.body["part_id"] = known
            if gid and "grasp_id" in (case.path_parameters or {}):
                case.path_parameters["grasp_id"] = gid
            if valid_pose and isinstance(case.body, dict) and isinstance(case.body.get("object_pose"), dict):
                case.body["object_pose"]["rotation"] = R0
            r = case.call_and_validate(excluded_checks=excluded)
            assert r.status_code < 500, r.text
            seen.append(r.status_code)

        check()
        ran[f"{op.method.upper()} {op.path}"] = sorted(set(seen))
    print("fuzzed (statuses seen):", ran)
    assert len(ran) == 12 and all(ran.values())  # 9, and the runs list and its two cancels


# ---------------------------------------------------------------------- the store helpers the service uses


def test_snapshot_and_grasp_page(data, tmp_path):
    db = db_copy(data["db"], tmp_path / "g.db")
    recs, poses = _store_records(db)
    with Store(db, readonly=True) as rd, Store(db) as wr:
        assert rd.grasp_page("nope") is None
        for k in (None, 0, 1):
            for limit, offset in ((2, 0), (2, 1), (500, 0), (3, 100)):
                p = rd.grasp_page(PART, k, limit, offset, raw=True)
                want = [g for g in recs if k is None or g["stable_pose"] == k]
                assert p["total"] == len(want) and p["grasps_all"] == len(recs) and p["status"] == "ok"
                assert [json.loads(r) for r in p["records"]] == want[offset : offset + limit]
                assert rd.grasp_page(PART, k, limit, offset)["records"] == want[offset : offset + limit]
        with rd.snapshot():
            before = rd.grasps(PART)
            wr.replace_part(PART, "new-set", "paper-nakashima", {}, poses, recs[:2])  # commits meanwhile
            assert rd.grasps(PART) == before and rd.part(PART)["grasps"] == len(recs)  # still the old snapshot
        after = rd.grasps(PART)
        assert len(after) == 2 and {g["inputs_hash"] for g in after} == {"new-set"}
