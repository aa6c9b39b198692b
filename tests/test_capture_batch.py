"""The batch on a stereo capture: a rendered box (two views) through pipeline.precompute.

Checked against the renderer's truth, independently of the pipeline: the stored contacts,
mapped to the world by the stored ``part_in_world``, lie on the true mesh (95th percentile
within 3 mm, Open3D distance queries); the stored forces balance the stored gravity and sit
in the friction cone. A capture with a missing image is reported by name, the rest kept.
"""

from __future__ import annotations

import io

import numpy as np
import pytest
import trimesh
from test_capture import BOX, _pose, surface_distance

from db.store import Store
from pipeline.precompute import PrecomputeOptions, precompute
from pipeline.stereo_render import default_views, render_capture

OPT = PrecomputeOptions(max_poses=1, yaws=(0.0,), n_candidates=800)
T_WM = _pose(yaw=0.1)  # about square to the hand: both faces the fingers need are in view


@pytest.fixture(scope="module")
def batch(tmp_path_factory):
    d = tmp_path_factory.mktemp("capbatch")
    mesh = trimesh.creation.box(BOX)
    views = default_views(T_WM[:3, 3], n=2, azimuth0_rad=np.pi / 2 + 0.3)
    render_capture(mesh, T_WM, d / "box-scan", views=views)
    render_capture(mesh, T_WM, d / "bad-scan", views=views[:1] * 2, distractor=False)
    (d / "bad-scan" / "view-01" / "right.png").unlink()
    (d / "catalog.yaml").write_text(
        "parts:\n"
        "  - {id: bad-scan, capture: bad-scan, mass_kg: 0.9, friction: 1.0}\n"
        "  - {id: box-scan, capture: box-scan, mass_kg: 0.9, friction: 1.0}\n"
    )
    out = io.StringIO()
    summary = precompute(d / "catalog.yaml", d / "g.db", OPT, out=out)
    return d, mesh, summary, out.getvalue()


def test_bad_capture_reported_rest_kept(batch):
    d, _, summary, log = batch
    assert summary["failed"] == 1
    (line,) = [ln for ln in log.splitlines() if "FAILED" in ln]
    assert "bad-scan" in line and "view-01/right.png: missing" in line and "Traceback" not in log
    with Store(d / "g.db") as st:
        assert [p["id"] for p in st.parts()] == ["box-scan"]


def test_capture_grasps_lie_on_the_true_surface(batch):
    d, mesh, _, _ = batch
    with Store(d / "g.db") as st:
        p = st.part("box-scan")
        gs = st.grasps("box-scan")
        geo = st.geometry("box-scan")
        (pose,) = st.stable_poses("box-scan")
    assert p["source"] == "capture" and p["stable_poses"] == 1 and gs and geo["kind"] == "cloud"
    T = np.asarray(p["part_in_world"])
    np.testing.assert_allclose(T[:3, :3], np.eye(3))
    assert np.linalg.norm(T[:3, 3] - T_WM[:3, 3]) < 0.005  # the estimated centre of mass
    np.testing.assert_allclose(pose["rotation"], np.eye(3), atol=0.01)  # resting as captured
    c = np.array([[f["contact_part_m"] for f in g["fingers"]] for g in gs]).reshape(-1, 3)
    dist = surface_distance(mesh, T_WM, c @ T[:3, :3].T + T[:3, 3])
    assert np.percentile(dist, 95) <= 0.003, np.percentile(dist, [50, 95, 100])
    for g in gs:
        R, pm = np.array(g["object_in_hand"]["rotation"]), np.array(g["object_in_hand"]["position_m"])
        f = np.array([x["force_hand_N"] for x in g["fingers"]])
        ch = pm + np.array([x["contact_part_m"] for x in g["fingers"]]) @ R.T
        nh = np.array([x["normal_part"] for x in g["fingers"]]) @ R.T
        mg = np.array(g["gravity_hand_N"])
        s = 1.0 + np.abs(f).max()
        assert np.abs(f.sum(axis=0) + mg).max() <= 1e-6 * s
        assert np.abs(np.cross(ch - pm, f).sum(axis=0)).max() <= 1e-6 * s
        fn = np.einsum("ij,ij->i", f, nh)
        assert np.all(np.linalg.norm(f - fn[:, None] * nh, axis=1) <= 1.0 * fn + 1e-9)
