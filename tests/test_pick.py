"""Pick time (issue 16): every way a part lands is covered, the plan from a capture.

* stable-pose classes: symmetric twins merged (checked against the mesh's own vertex set), mirror
  images kept apart, the threshold and the cap; the covered probability in the store and the API;
* a part seen resting on a merged twin plans against the stored pose with the contacts on the
  same surface;
* the demo's scene: the housing box rendered by the project's stereo rig resting on a face that
  a two-pose batch did not store plans against the mesh part.
"""

from __future__ import annotations

import io

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

HOUSING_MM = (150.0, 70.0, 110.0)  # the demo's housing box (pipeline.samples)


def _part(tmp_path, name, mesh_mm):
    from pipeline.mesh import load_mesh_part

    mesh_mm.export(tmp_path / f"{name}.stl")
    return load_mesh_part(name, tmp_path / f"{name}.stl", 1e-3, 1.0, None, 500)


def _is_symmetry(S, V, tol=1e-6):
    d, _ = cKDTree(V).query(V @ np.asarray(S).T)
    return d.max() <= tol


def test_box_poses_merge_into_three_classes_that_cover_every_landing(tmp_path):
    import trimesh.poses

    from pipeline.mesh import stable_pose_classes

    part = _part(tmp_path, "housing-box", trimesh.creation.box(HOUSING_MM))
    _, prob = trimesh.poses.compute_stable_poses(part.mesh, center_mass=np.zeros(3))
    cls = stable_pose_classes(part, 0.01, 8)
    assert len(prob) == 6 and len(cls) == 3
    assert sum(c["probability"] for c in cls) == pytest.approx(float(np.sum(prob)), abs=1e-9)
    V = np.asarray(part.mesh.vertices)
    ups = set()
    for c in cls:
        R = np.asarray(c["rotation"])
        (S,) = c["symmetries"]  # each face's opposite face
        assert _is_symmetry(S, V) and np.linalg.det(S) == pytest.approx(1.0)
        u = R.T @ [0, 0, 1]
        # the twin's up is the opposite face's normal, and S takes it to this pose's up
        assert np.allclose(S @ -u, u, atol=1e-9)
        ups.add(tuple(np.round(np.abs(u), 6)))
    assert len(ups) == 3  # three different faces down
    # the cap keeps the likeliest classes; the threshold drops the unlikely ones
    assert [c["probability"] for c in stable_pose_classes(part, 0.01, 2)] == [c["probability"] for c in cls[:2]]
    assert len(stable_pose_classes(part, cls[1]["probability"] + 1e-6, 8)) == 1


def _classes_one_by_one(part, min_probability, max_poses):
    """stable_pose_classes as first written: every pose against every class, in order, by
    pose_symmetry alone with every yaw checked point by point (the reference for the height
    prefilter and for the yaw screen)."""
    import trimesh.poses

    from pipeline.mesh import pose_symmetry

    T, prob = trimesh.poses.compute_stable_poses(part.mesh, center_mass=np.zeros(3))
    V = np.asarray(part.mesh.vertices, float)
    tol = 1e-4 * max(float(np.linalg.norm(V.max(0) - V.min(0))), 1e-9)
    classes, rest = [], []
    for k in np.argsort(-np.asarray(prob), kind="stable"):
        R = np.asarray(T[k])[:3, :3].copy()
        for c in classes + rest:
            S = pose_symmetry(V, c["rotation"], R, tol, screen=False)
            if S is not None:
                c["symmetries"].append(S)
                c["probability"] += float(prob[k])
                break
        else:
            c = {"rotation": R, "probability": float(prob[k]), "symmetries": []}
            (classes if len(classes) < max_poses else rest).append(c)
    classes.sort(key=lambda c: -c["probability"])
    return [c for c in classes if c["probability"] >= min_probability]


@pytest.mark.parametrize(
    "name, max_poses", [("flanged-sleeve", 16), ("housing-box", 2), ("l-bracket", 3), ("cylinder", 4)]
)
def test_pose_classes_equal_the_one_by_one_merge(tmp_path, name, max_poses):
    from pipeline.mesh import stable_pose_classes
    from pipeline.samples import sample_meshes

    mesh = trimesh.creation.cylinder(30.0, 40.0, sections=24) if name == "cylinder" else sample_meshes()[name]
    part = _part(tmp_path, name, mesh)
    got, ref = stable_pose_classes(part, 0.0, max_poses), _classes_one_by_one(part, 0.0, max_poses)
    assert len(got) == len(ref) > 0
    for g, r in zip(got, ref):
        assert g["probability"] == r["probability"]
        np.testing.assert_array_equal(g["rotation"], r["rotation"])
        assert len(g["symmetries"]) == len(r["symmetries"])
        for a, b in zip(g["symmetries"], r["symmetries"]):
            np.testing.assert_array_equal(a, b)


def test_mirror_images_are_not_merged_and_a_revolved_part_is(tmp_path):
    from pipeline.mesh import stable_pose_classes
    from pipeline.samples import sample_meshes

    meshes = sample_meshes()
    bracket = _part(tmp_path, "l-bracket", meshes["l-bracket"])
    cls = stable_pose_classes(bracket, 0.01, 16)
    # an L lying on either cap face is its mirror image seen from above: no rotation maps them
    assert len(cls) == 5 and all(not c["symmetries"] for c in cls)
    sleeve = _part(tmp_path, "flanged-sleeve", meshes["flanged-sleeve"])
    cls = stable_pose_classes(sleeve, 0.01, 16)
    assert len(cls) == 3 and sum(c["probability"] for c in cls) == pytest.approx(1.0, abs=1e-6)
    V = np.asarray(sleeve.mesh.vertices)
    side = max(cls, key=lambda c: len(c["symmetries"]))
    assert len(side["symmetries"]) == 63  # lying on any of its 64 facets
    assert all(_is_symmetry(S, V, 1e-6) for S in side["symmetries"][::9])


def test_match_maps_a_twin_onto_the_stored_pose():
    from service.plan import match_stable_pose, plan_grasp

    Rx = np.diag([1.0, -1.0, -1.0])  # 180° about x: a box's top face down
    poses = [{"stable_pose": 0, "rotation": np.eye(3).tolist(), "probability": 0.3, "symmetries": [Rx.tolist()]}]
    yaw = 0.7
    Rz = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1.0]])
    R_obs = Rz @ Rx  # resting on the twin face
    k, tilt, R = match_stable_pose(R_obs, poses)
    assert k == 0 and tilt == pytest.approx(0.0, abs=1e-6)
    assert np.allclose(R, R_obs @ Rx.T) and np.allclose(R.T @ [0, 0, 1], [0, 0, 1])
    # a grasp's contacts on the box land on the same points of the real (symmetric) box
    box = trimesh.creation.box((0.1, 0.06, 0.15))
    X = box.sample(4, seed=1) if hasattr(box, "sample") else box.vertices[:4]
    g = {"object_in_hand": {"rotation": np.eye(3).tolist(), "position_m": [0, 0, 0.1]},
         "fingers": [{"contact_part_m": x.tolist(), "joints": [0] * 5, "force_hand_N": [0] * 3} for x in X]}  # fmt: skip
    out = plan_grasp(g, [0.2, 0.1, 0.03], R)
    placed = (np.asarray(box.vertices) @ R_obs.T) + [0.2, 0.1, 0.03]  # the real box
    surf = trimesh.Trimesh(placed, box.faces)
    d = np.abs(trimesh.proximity.signed_distance(surf, np.asarray(out["contacts_arm_m"])))
    assert d.max() < 1e-9
    # without a twin the up direction 180° off is refused, naming the field
    from service.plan import PlanError

    with pytest.raises(PlanError, match="object_pose.rotation"):
        match_stable_pose(R_obs, [dict(poses[0], symmetries=[])])


# ---------------------------------------------------------------------- the pick database


@pytest.fixture(scope="module")
def pick_db(tmp_path_factory):
    """The demo's housing box as a mesh part with every stable pose (3 classes), its capture
    (the demo's scene: resting on a 150 x 70 face, the least likely class) and the server."""
    from pipeline.precompute import PrecomputeOptions, precompute
    from pipeline.samples import SCAN_POSE
    from pipeline.stereo_render import render_capture

    d = tmp_path_factory.mktemp("pick")
    trimesh.creation.box(HOUSING_MM).export(d / "housing-box.stl")
    (d / "catalog.yaml").write_text(
        "hand: paper\nparts:\n  - {id: housing-box, mesh: housing-box.stl, unit: mm, mass_kg: 0.9, friction: 1.2}\n"
    )
    summary = precompute(d / "catalog.yaml", d / "g.db", PrecomputeOptions(max_poses=8, yaws=(0.0,), n_candidates=400),
                         out=io.StringIO())  # fmt: skip
    assert summary["failed"] == 0
    box = trimesh.creation.box(tuple(x * 1e-3 for x in HOUSING_MM))
    render_capture(box, SCAN_POSE, d / "captures" / "housing-box-scan")
    return {"dir": d, "db": d / "g.db", "mesh_m": box, "pose": SCAN_POSE}


@pytest.fixture(scope="module")
def client(pick_db):
    from fastapi.testclient import TestClient

    from service.app import create_app

    with TestClient(create_app(pick_db["db"], capture_root=pick_db["dir"] / "captures")) as c:
        yield c


def test_parts_report_the_covered_probability(pick_db, client):
    from db.store import Store

    with Store(pick_db["db"], readonly=True) as st:
        (p,) = st.parts()
        poses = st.stable_poses("housing-box")
    assert p["stable_poses"] == 3 and p["covered_probability"] == pytest.approx(1.0, abs=1e-6)
    assert all(len(s["symmetries"]) == 1 for s in poses)
    r = client.get("/v1/parts/housing-box").json()
    assert r["covered_probability"] == pytest.approx(sum(s["probability"] for s in r["poses"]))
    assert len(r["poses"][0]["symmetries"]) == 1


def _contact_error(plan, mesh_m, pose):
    """Largest distance [m] of the planned contacts to the true surface at the true pose."""
    X = np.asarray(plan["contacts_arm_m"])
    Xm = (X - pose[:3, 3]) @ pose[:3, :3]
    return float(np.abs(trimesh.proximity.signed_distance(mesh_m, Xm)).max())


def _compose_error(plan):
    R_ah, p_ah = np.asarray(plan["hand_pose"]["rotation"]), np.asarray(plan["hand_pose"]["position_m"])
    oih = plan["grasp"]["object_in_hand"]
    R = R_ah @ np.asarray(oih["rotation"])
    p = R_ah @ np.asarray(oih["position_m"]) + p_ah
    op = plan["object_pose"]
    return max(np.abs(R - np.asarray(op["rotation"])).max(), np.abs(p - np.asarray(op["position_m"])).max())


def test_the_demo_capture_plans_against_the_mesh_part(pick_db, client):
    r = client.post("/v1/plan", json={"part_id": "housing-box", "capture": {"folder": "housing-box-scan"}})
    assert r.status_code == 200, r.text
    plan = r.json()
    # it rests on a 150 x 70 face: the class whose up is ±z of the box
    poses = client.get("/v1/parts/housing-box").json()["poses"]
    up = np.asarray(next(s for s in poses if s["stable_pose"] == plan["stable_pose"])["rotation"]).T @ [0, 0, 1]
    assert abs(up[2]) == pytest.approx(1.0, abs=1e-6)
    assert _contact_error(plan, pick_db["mesh_m"], pick_db["pose"]) <= 3e-3
    assert _compose_error(plan) <= 1e-9


def test_readyz_waits_for_the_warm_up_and_the_first_plan_is_not_slower(pick_db):
    import time

    from fastapi.testclient import TestClient

    from service.app import create_app

    app = create_app(pick_db["db"], capture_root=pick_db["dir"] / "captures", warm=True)
    with TestClient(app) as c:
        codes = []
        t0 = time.perf_counter()
        while True:
            r = c.get("/readyz")
            codes.append(r.status_code)
            if r.status_code == 200 or time.perf_counter() - t0 > 600:
                break
            assert r.status_code == 503 and r.json()["detail"].startswith("readyz: warming up")
            time.sleep(0.05)
        assert codes[-1] == 200 and app.state.ready["error"] is None
        poses = c.get("/v1/parts/housing-box").json()["poses"]
        body = {
            "part_id": "housing-box",
            "object_pose": {"position_m": [0.3, 0.1, 0.05], "rotation": poses[1]["rotation"]},
        }
        times = []
        for _ in range(15):
            t = time.perf_counter()
            assert c.post("/v1/plan", json=body).status_code == 200
            times.append(time.perf_counter() - t)
    # no compilation in the first request: it takes what the others take (noise allowed)
    assert times[0] <= max(3 * float(np.median(times[1:])), float(np.median(times[1:])) + 0.05), times


def _tilted(R, deg, axis=(1.0, 0.0, 0.0)):
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec(np.radians(deg) * np.asarray(axis)).as_matrix() @ np.asarray(R)


def test_the_plan_is_rechecked_at_the_observed_gravity(pick_db, client):
    import jaxgrasp as jg
    from db.store import Store
    from jaxgrasp.synthesis import G_MS2, evaluate
    from service.plan import recheck

    with Store(pick_db["db"], readonly=True) as st:
        pose = st.stable_poses("housing-box")[0]
        top = st.grasps("housing-box", stable_pose=0, limit=4)
    R0 = np.asarray(pose["rotation"])
    hand = jg.paper_hand()
    level = recheck(hand, top, R0, 0.9, 1.2)
    # level: the stored gravity, so the stored V* and ξ come back
    for g, c in zip(top, level):
        assert c["margin_N"] == pytest.approx(g["quality"]["margin_N"], rel=1e-6, abs=1e-9)
        assert c["xi_N"] == pytest.approx(g["quality"]["xi_N"], rel=1e-6, abs=1e-9)
        R_hm = np.asarray(g["object_in_hand"]["rotation"])
        w = R_hm @ R0.T @ [0.0, 0.0, -0.9 * G_MS2]  # the weight in Σ_h, by hand
        assert np.allclose(w, g["gravity_hand_N"], atol=1e-9)
    # tilted 8°: gravity turns in Σ_h; the engine's own evaluate() at that gravity agrees
    R8 = _tilted(R0, 8.0)
    cache: dict = {}
    tilt = recheck(hand, top, R8, 0.9, 1.2, branches=cache)
    g = top[0]
    R_hm = np.asarray(g["object_in_hand"]["rotation"])
    p_m = np.asarray(g["object_in_hand"]["position_m"])
    X = np.array([f["contact_part_m"] for f in g["fingers"]]) @ R_hm.T + p_m
    N = np.array([f["normal_part"] for f in g["fingers"]]) @ R_hm.T
    mg = R_hm @ R8.T @ [0.0, 0.0, -0.9 * G_MS2]
    qs = np.asarray(g["prismatic_m"])[None]
    ev = evaluate(hand, X[None], N[None], qs, p_m[None], mg, 1.2, branches=cache[g["grasp_id"]][None])
    assert abs(tilt[0]["margin_N"] - level[0]["margin_N"]) > 1e-6  # it did change
    assert tilt[0]["margin_N"] == pytest.approx(float(ev.margin[0]), rel=1e-6, abs=1e-9)
    # the joint targets stay those of the stored grasp (the branches of its joints)
    assert np.allclose(ev.joints[0], [f["joints"] for f in g["fingers"]], atol=1e-6)
    # the service reports both, and the response says which grasp it took
    body = {"part_id": "housing-box", "object_pose": {"position_m": [0.3, 0.1, 0.05], "rotation": R8.tolist()}}
    r = client.post("/v1/plan", json=body).json()
    q = r["quality_at_pose"]
    assert q["tilt_deg"] == pytest.approx(8.0, abs=1e-6) and q["margin_N"] > 0
    assert r["grasp"]["quality"]["margin_N"] > 0 and "recheck_s" in r["timings_s"]


def test_none_holding_at_the_observed_pose_is_a_422_naming_why(pick_db, tmp_path):
    """The stored grasps hold this box in any tilt (force closure), so the case is made with a
    part a hundred times heavier than the one they were computed for: the re-evaluation at the
    observed gravity finds that none holds."""
    import sqlite3

    from fastapi.testclient import TestClient

    from service.app import create_app
    from tests.service_data import db_copy

    db = db_copy(pick_db["db"], tmp_path / "heavy.db")
    con = sqlite3.connect(db)
    with con:
        con.execute("UPDATE parts SET mass_kg = mass_kg * 100")
    con.close()
    with TestClient(create_app(db)) as c:
        grasps = c.get("/v1/parts/housing-box/grasps", params={"limit": 500}).json()
        poses = {p["stable_pose"]: p for p in c.get("/v1/parts/housing-box").json()["poses"]}
        k = grasps[0]["stable_pose"]
        R = _tilted(poses[k]["rotation"], 5.0)
        r = c.post("/v1/plan", json={"part_id": "housing-box",
                                     "object_pose": {"position_m": [0.3, 0.1, 0.05], "rotation": R.tolist()}})  # fmt: skip
    assert r.status_code == 422, r.text
    bad = r.json()
    assert bad["field"] == "object_pose" and "holds at the observed pose" in bad["detail"]
    n = sum(g["stable_pose"] == k for g in grasps)
    assert len(bad["rechecked"]) == min(n, 8) and all(not x["holds"] for x in bad["rechecked"])


def test_capture_plan_uses_the_prior_and_reports_its_stages(pick_db, client):
    r = client.post("/v1/plan", json={"part_id": "housing-box", "capture": {"folder": "housing-box-scan"}}).json()
    assert r["localization"]["method"] == "stable-pose prior" and r["localization"]["hypotheses"] >= 36
    assert r["localization"]["fitness"] >= 0.9
    for k in ("capture_s", "localize_s", "recheck_s", "scene_check_s", "total_s"):
        assert r["timings_s"][k] >= 0
    assert r["quality_at_pose"]["margin_N"] > 0


def test_the_general_path_without_a_floor(pick_db):
    """No floor: the 6-DoF registration, on the model's own visible side turned and moved."""
    from scipy.spatial.transform import Rotation

    from db.store import Store
    from service.localize import ModelCache, localize_part

    with Store(pick_db["db"], readonly=True) as st:
        geo, poses = st.geometry("housing-box"), st.stable_poses("housing-box")
    m = ModelCache().put(1, geo, poses)
    R = Rotation.from_rotvec([0.4, -0.9, 0.3]).as_matrix()
    p = np.array([0.2, -0.1, 0.3])
    vis = (m.normals @ R.T)[:, 2] > 0.1
    res = localize_part(m, m.points[vis] @ R.T + p, m.normals[vis] @ R.T, None)
    assert res["method"].startswith("6-DoF") and res["fitness"] > 0.9
    X = m.points[::50]
    placed = X @ res["T"][:3, :3].T + res["T"][:3, 3]
    # symmetry-proof: the placed model's points lie on the true placed surface
    from scipy.spatial import cKDTree

    d, _ = cKDTree(m.points @ R.T + p).query(placed)
    assert np.quantile(d, 0.95) < 2e-3


@pytest.mark.parametrize("case", ["empty bucket", "another part", "too dark"])
def test_bad_captures_are_422_with_the_fitness(pick_db, client, case):
    import cv2

    from pipeline.samples import sample_meshes
    from pipeline.stereo_render import render_capture

    d = pick_db["dir"] / "captures" / case.replace(" ", "-")
    if case == "empty bucket":  # a part hidden under the floor: the bucket and the bolt only
        box = trimesh.creation.box((0.02, 0.02, 0.02))
        T = np.eye(4)
        T[:3, 3] = [0.0, 0.0, -0.05]
        render_capture(box, T, d)
    elif case == "another part":
        sleeve = sample_meshes()["flanged-sleeve"]
        sleeve.apply_scale(1e-3)
        sleeve.apply_translation(-sleeve.center_mass)
        T = np.eye(4)
        T[:3, 3] = [0.0, 0.0, -sleeve.vertices[:, 2].min()]
        render_capture(sleeve, T, d)
    else:
        render_capture(pick_db["mesh_m"], pick_db["pose"], d)
        for f in d.rglob("*.png"):
            img = cv2.imread(str(f), cv2.IMREAD_UNCHANGED)
            cv2.imwrite(str(f), (img // 255).astype(np.uint8))  # a light that failed: nothing to match
    r = client.post("/v1/plan", json={"part_id": "housing-box", "capture": {"folder": d.name}})
    assert r.status_code == 422, r.text
    body = r.json()
    assert body["field"].startswith("capture") and "fitness" in body and 0 <= body["fitness"] <= 1
    assert body["fitness"] < 0.8 or body["coverage"] < 0.5  # the model fitted onto something else: refused
