"""pipeline.capture and pipeline.stereo_render: the stereo pipeline against the rendered truth.

A box part and a bolt-like distractor are rendered on a bucket floor with a projected dot
pattern (three views, ~0.35 m), then reconstructed. The checks are independent of the
pipeline: point-to-surface distances to the true mesh by Open3D's ray-casting distance
queries, the true pose from the renderer, normals against the true faces'.
"""

from __future__ import annotations

import shutil

import numpy as np
import pytest
import trimesh
import yaml

from pipeline.capture import CaptureError, load_capture, load_views
from pipeline.stereo_render import Rig, default_views, render_capture

BOX = (0.15, 0.07, 0.11)
YAW = 0.4


def _pose(yaw=YAW, xy=(0.02, -0.01)):
    T = np.eye(4)
    c, s = np.cos(yaw), np.sin(yaw)
    T[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    T[:3, 3] = [xy[0], xy[1], BOX[2] / 2]
    return T


def surface_distance(mesh, T_wm, points):
    """Unsigned distance (P,) of world points to the mesh placed by T_wm (Open3D)."""
    import open3d as o3d

    m = mesh.copy()
    m.apply_transform(T_wm)
    sc = o3d.t.geometry.RaycastingScene()
    sc.add_triangles(np.asarray(m.vertices, np.float32), np.asarray(m.faces, np.uint32))
    return sc.compute_distance(o3d.core.Tensor(np.asarray(points, np.float32))).numpy().astype(float)


@pytest.fixture(scope="module")
def box_capture(tmp_path_factory):
    d = tmp_path_factory.mktemp("cap") / "box"
    mesh = trimesh.creation.box(BOX)
    render_capture(mesh, _pose(), d)
    return d, mesh, load_capture(d)


def test_recovered_cloud_is_within_2mm_of_the_mesh(box_capture):
    _, mesh, cap = box_capture
    dist = surface_distance(mesh, _pose(), cap.points_world)
    assert len(dist) > 5000
    assert np.percentile(dist, 95) <= 0.002, np.percentile(dist, [50, 95, 99])
    assert cap.stats["views"] == 3 and cap.stats["clusters"] >= 1


def test_distractor_and_floor_are_removed(box_capture):
    _, mesh, cap = box_capture
    # every point belongs to the part: the bolt lies >= 50 mm away, the floor is z = 0
    assert np.percentile(surface_distance(mesh, _pose(), cap.points_world), 99.9) < 0.01
    assert cap.points_world[:, 2].min() > 0.002
    n, d = cap.floor[:3], cap.floor[3]
    assert np.degrees(np.arccos(n @ [0, 0, 1.0])) < 0.5 and abs(d) < 0.001
    np.testing.assert_allclose(cap.R_rest, np.eye(3), atol=0.01)


def test_normals_point_out_of_the_part(box_capture):
    cap = box_capture[2]
    T = _pose()
    local = (cap.points_world - T[:3, 3]) @ T[:3, :3]  # the box's own frame
    half = np.array(BOX) / 2
    k = np.argmax(np.abs(local) / half, axis=1)  # the face each point lies on
    n_true = np.zeros_like(local)
    n_true[np.arange(len(k)), k] = np.sign(local[np.arange(len(k)), k])
    n_true = n_true @ T[:3, :3].T
    cos = np.einsum("ij,ij->i", cap.normals_world, n_true)
    assert np.mean(cos > np.cos(np.radians(20))) > 0.9


def test_part_frame_at_the_estimated_centre_of_mass(box_capture):
    _, _, cap = box_capture
    # Σ_m has the world's axes and its origin at the estimated COM; the hull-and-shadow
    # estimate of a box seen from above is within a few mm of the true centre
    np.testing.assert_allclose(cap.part_in_world[:3, :3], np.eye(3))
    assert np.linalg.norm(cap.com_world - _pose()[:3, 3]) < 0.005
    np.testing.assert_allclose(cap.points_part + cap.com_world, cap.points_world)


def test_single_view_in_the_camera_frame(tmp_path):
    """One view, no camera_pose: the world is the left camera; the floor is then not +Z, and
    the resting pose turns its normal to +Z."""
    mesh = trimesh.creation.box(BOX)
    T_wc = default_views(_pose()[:3, 3], n=1)[0]
    render_capture(mesh, _pose(), tmp_path / "one", views=[T_wc], distractor=False)
    (tmp_path / "one" / "camera_pose.yaml").unlink()
    cap = load_capture(tmp_path / "one")
    T_cm = np.linalg.inv(T_wc) @ _pose()
    assert np.percentile(surface_distance(mesh, T_cm, cap.points_world), 95) <= 0.002
    up_cam = T_wc[:3, :3].T @ [0, 0, 1.0]
    assert np.degrees(np.arccos(np.clip(cap.floor[:3] @ up_cam, -1, 1))) < 0.5
    np.testing.assert_allclose(cap.R_rest @ cap.floor[:3], [0, 0, 1.0], atol=1e-9)


def test_rendered_calibration_is_consistent():
    # the renderer's right camera: x_right = R x_left + T with a 60 mm baseline
    r = Rig()
    cal = r.calibration()
    assert np.allclose(np.asarray(cal["R"]) @ np.asarray(cal["R"]).T, np.eye(3))
    assert np.linalg.norm(cal["T"]) == pytest.approx(0.06)


@pytest.fixture(scope="module")
def one_view(tmp_path_factory):
    d = tmp_path_factory.mktemp("bad") / "src"
    render_capture(trimesh.creation.box(BOX), _pose(), d, views=default_views(_pose()[:3, 3], n=2), distractor=False)
    return d


def _copy(src, tmp_path, name="cap"):
    dst = tmp_path / name
    shutil.copytree(src, dst)
    return dst


@pytest.mark.parametrize(
    "damage, match",
    [
        (lambda d: (d / "view-01" / "right.png").unlink(), r"box-x: .*view-01/right.png: missing"),
        (lambda d: (d / "view-00" / "left.png").write_bytes(b"not a png"), r"view-00/left.png: not a readable image"),
        (lambda d: __import__("cv2").imwrite(str(d / "view-00" / "right.png"), np.zeros((100, 120), np.uint8)),
         r"view-00/right.png: image is 120x100, calibration.yaml image_size is 1024x768"),
        (lambda d: (d / "view-01" / "camera_pose.yaml").unlink(), r"view-01/camera_pose.yaml: missing \(required when a capture has several views\)"),
        (lambda d: _edit(d / "view-00" / "calibration.yaml", lambda c: c.pop("K2")), r"calibration.yaml: missing field\(s\) K2"),
        (lambda d: _edit(d / "view-00" / "calibration.yaml", lambda c: c.update(R=[[1, 0], [0, 1]])), r"calibration.yaml: R: expected shape \(3, 3\)"),
        (lambda d: _edit(d / "view-00" / "calibration.yaml", lambda c: c.update(focal=3)), r"calibration.yaml: unknown field\(s\) focal"),
        (lambda d: (d / "view-00" / "calibration.yaml").write_text("K1: [1, 2\n"), r"calibration.yaml: invalid YAML at line 2"),
        (lambda d: [shutil.rmtree(p) for p in list(d.iterdir()) if p.is_dir()], r"no view \(expected left.png"),
    ],
)  # fmt: skip
def test_bad_captures_name_the_part_file_and_field(one_view, tmp_path, damage, match):
    d = _copy(one_view, tmp_path)
    damage(d)
    with pytest.raises(CaptureError, match=match):
        load_views(d, label="box-x")


def _edit(path, fn):
    c = yaml.safe_load(path.read_text())
    fn(c)
    path.write_text(yaml.safe_dump(c))


def test_unit_mm_scales_baseline_and_camera_pose(one_view, tmp_path):
    d = _copy(one_view, tmp_path)
    for v in ("view-00", "view-01"):
        _edit(d / v / "calibration.yaml", lambda c: c.update(T=[x * 1000 for x in c["T"]]))
        _edit(d / v / "camera_pose.yaml", lambda c: [row.__setitem__(3, row[3] * 1000) for row in c["camera_pose"][:3]])
    a, b = load_views(one_view), load_views(d, unit="mm")
    for va, vb in zip(a, b):
        np.testing.assert_allclose(vb.T, va.T, rtol=1e-12)
        np.testing.assert_allclose(vb.camera_pose, va.camera_pose, rtol=1e-12, atol=1e-15)
