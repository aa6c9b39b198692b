"""Stereo capture sources: a capture folder (docs/contracts.md, "Stereo capture folder") → the part's cleaned point cloud in the
world frame, its estimated centre of mass and ``part_in_world``.

Per view (OpenCV):

1. the calibration and images are validated (every problem names the file and the field);
2. rectification from the calibration (``stereoRectify``, ``initUndistortRectifyMap``);
3. semi-global matching (``StereoSGBM``, 3-way) over the disparity range of the working
   depths, then reprojection (``reprojectImageTo3D``) and the view's camera pose into the
   world;
4. normals per view (Open3D), turned towards that view's camera, so that they point *out of*
   the part.

Then the fused cloud (Open3D): voxel downsampling (normals averaged), statistical outlier
removal, the bucket floor found by RANSAC as the largest plane and removed with everything
below a margin above it, DBSCAN to keep the part's cluster (the largest) and drop distractors.

The part's frame Σ_m has the world's axes (docs/contracts.md, Frames) and its origin at the *estimated* centre
of mass: a camera never sees the face the part rests on, so the solid is estimated as the
convex hull of the cloud and its shadow on the floor (each point dropped onto the floor
plane), and its centroid taken (uniform density). The part rests on the floor: its stable
pose is the rotation that takes the floor's normal to +Z.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from jaxgrasp._validate import as_float_array, load_yaml_mapping


class CaptureError(ValueError):
    """A capture that cannot be used (the message names the part, the file and the field)."""


@dataclasses.dataclass(frozen=True)
class CaptureOptions:
    depth_range_m: tuple = (0.2, 0.7)  #: working depths searched by the matcher (the rig is ~0.35 m from the bucket)
    block_size: int = 5  #: SGBM block [px]
    view_voxel_m: float = 0.001
    voxel_m: float = 0.0015  #: fused cloud voxel
    normal_radius_m: float = 0.005
    outlier_neighbours: int = 20
    outlier_std: float = 2.0
    floor_threshold_m: float = 0.002  #: RANSAC inlier distance of the floor plane
    floor_margin_m: float = 0.003  #: points closer than this to the floor are dropped
    cluster_eps_m: float = 0.005
    cluster_min_points: int = 10
    min_part_points: int = 500
    #: narrow each view's disparity search to the depths a low-resolution pass finds (disparity_range)
    auto_disparity: bool = False
    #: match the rectified images at this scale (0.5: a quarter of the pixels; the pick-time service's choice)
    match_scale: float = 1.0
    #: per-view normals (the batch's contact normals need them; a pick-time registration does not)
    view_normals: bool = True
    #: find the floor on a subsample of the raw views and drop it before the voxel grid and the
    #: outlier removal (the floor is most of the points: the pick-time service's choice)
    floor_first: bool = False
    scene_voxel_m: float = 0.003  #: floor_first: voxel of the scene cloud kept for the hand's check
    #: views matched at the same time (OpenCV releases the GIL); 1: one after another
    workers: int = 3


@dataclasses.dataclass(frozen=True)
class View:
    left: np.ndarray  #: (h, w) uint8 grey
    right: np.ndarray
    K1: np.ndarray
    D1: np.ndarray
    K2: np.ndarray
    D2: np.ndarray
    R: np.ndarray  #: (3, 3) right camera from left
    T: np.ndarray  #: (3,) [m]
    camera_pose: np.ndarray  #: (4, 4) world from left camera [m]
    name: str  #: the view's folder, for messages


@dataclasses.dataclass(frozen=True)
class CaptureCloud:
    """A captured part (SI). Normals point out of the part."""

    points_world: np.ndarray  #: (P, 3) [m]
    normals_world: np.ndarray  #: (P, 3) outward unit normals
    floor: np.ndarray  #: (4,) plane n·x + d = 0 in the world, n up (towards the cameras)
    com_world: np.ndarray  #: (3,) estimated centre of mass [m]
    part_in_world: np.ndarray  #: (4, 4) world from Σ_m (axes of the world, origin at the COM)
    R_rest: np.ndarray  #: (3, 3) the resting pose: takes the floor normal to +Z
    stats: dict  #: points per stage, views
    scene_world: np.ndarray | None = None  #: (S, 3) the whole cleaned cloud: floor, part, distractors [m]

    @property
    def points_part(self) -> np.ndarray:
        """(P, 3) the cloud in Σ_m [m]."""
        return self.points_world - self.com_world


# ---------------------------------------------------------------------- loading


def _matrix(where: str, field: str, v, shape) -> np.ndarray:
    """A finite array of ``shape``; shape None: an OpenCV distortion vector (4, 5, 8, 12 or 14)."""
    try:
        a = as_float_array(f"{where}: {field}", v, shape, batch=False)
    except ValueError as exc:
        raise CaptureError(str(exc)) from None
    if shape is None:
        a = a.ravel()
        if a.size not in (4, 5, 8, 12, 14):
            raise CaptureError(f"{where}: {field}: expected 4, 5, 8, 12 or 14 distortion coefficients, got {a.size}")
    return a


def _image(path: Path, label: str) -> np.ndarray:
    import cv2

    if not path.is_file():
        raise CaptureError(f"{label}: {path}: missing")
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise CaptureError(f"{label}: {path}: not a readable image")
    if img.dtype != np.uint8:
        raise CaptureError(f"{label}: {path}: expected an 8-bit image, got {img.dtype}")
    if img.ndim == 3:
        img = cv2.cvtColor(img[..., :3], cv2.COLOR_BGR2GRAY)
    return img


CALIB_KEYS = {"image_size", "K1", "D1", "K2", "D2", "R", "T"}


def _view(vdir: Path, label: str, scale: float, need_pose: bool) -> View:
    cal_path = vdir / "calibration.yaml"
    cal = load_yaml_mapping(cal_path, error=CaptureError, label=label)
    where = f"{label}: {cal_path}"
    missing = sorted(CALIB_KEYS - set(cal))
    if missing:
        raise CaptureError(f"{where}: missing field(s) {', '.join(missing)}")
    unknown = sorted(set(cal) - CALIB_KEYS)
    if unknown:
        raise CaptureError(f"{where}: unknown field(s) {', '.join(unknown)}")
    size = cal["image_size"]
    if not (isinstance(size, list) and len(size) == 2 and all(isinstance(x, int) and x > 0 for x in size)):
        raise CaptureError(f"{where}: image_size: expected [w, h] positive integers, got {size!r}")
    K1, K2 = (_matrix(where, k, cal[k], (3, 3)) for k in ("K1", "K2"))
    D1, D2 = (_matrix(where, k, cal[k], None) for k in ("D1", "D2"))
    R = _matrix(where, "R", cal["R"], (3, 3))
    if np.abs(R @ R.T - np.eye(3)).max() > 1e-6 or np.linalg.det(R) < 0:
        raise CaptureError(f"{where}: R: not a rotation matrix")
    T = _matrix(where, "T", cal["T"], (3,)) * scale
    if np.linalg.norm(T) <= 0:
        raise CaptureError(f"{where}: T: the baseline is zero")
    pose_path = vdir / "camera_pose.yaml"
    if pose_path.is_file():
        pose = load_yaml_mapping(pose_path, error=CaptureError, label=label)
        if "camera_pose" not in pose:
            raise CaptureError(f"{label}: {pose_path}: camera_pose: missing")
        Tw = _matrix(f"{label}: {pose_path}", "camera_pose", pose["camera_pose"], (4, 4)).copy()
        if np.abs(Tw[:3, :3] @ Tw[:3, :3].T - np.eye(3)).max() > 1e-6 or np.abs(Tw[3] - [0, 0, 0, 1]).max() > 1e-9:
            raise CaptureError(f"{label}: {pose_path}: camera_pose: not a rigid transform")
        Tw[:3, 3] *= scale
    elif need_pose:
        raise CaptureError(f"{label}: {pose_path}: missing (required when a capture has several views)")
    else:
        Tw = np.eye(4)
    left, right = _image(vdir / "left.png", label), _image(vdir / "right.png", label)
    w, h = size
    for name, img in (("left.png", left), ("right.png", right)):
        if img.shape != (h, w):
            raise CaptureError(f"{label}: {vdir / name}: image is {img.shape[1]}x{img.shape[0]}, "
                               f"calibration.yaml image_size is {w}x{h}")  # fmt: skip
    return View(left, right, K1, D1, K2, D2, R, T, Tw, str(vdir))


def load_views(folder, unit: str = "m", label: str | None = None) -> list[View]:
    """The views of a capture folder: one at the top level, or several in ``view-NN/``."""
    folder = Path(folder)
    label = label or folder.name
    if not folder.is_dir():
        raise CaptureError(f"{label}: {folder}: capture folder not found")
    scale = {"m": 1.0, "mm": 1e-3}[unit]
    subs = sorted(p for p in folder.iterdir() if p.is_dir() and p.name.startswith("view-"))
    if len(subs) > 1:  # decoded at the same time (OpenCV's PNG decoder releases the GIL); errors in view order
        from concurrent.futures import ThreadPoolExecutor

        with ThreadPoolExecutor(min(len(subs), 3)) as ex:
            return list(ex.map(lambda p: _view(p, label, scale, need_pose=True), subs))
    if subs:
        return [_view(subs[0], label, scale, need_pose=False)]
    if not any((folder / f).exists() for f in ("left.png", "right.png", "calibration.yaml")):
        raise CaptureError(
            f"{label}: {folder}: no view (expected left.png, right.png, calibration.yaml or view-NN/ folders)"
        )
    return [_view(folder, label, scale, need_pose=False)]


# ---------------------------------------------------------------------- stereo


_MAPS: dict = {}  # rectification maps by calibration (a rig's calibration rarely changes)


def _rectification(v: View):
    """(R1, P1, Q, maps of the left and right images) of a view's calibration, computed once."""
    import cv2

    h, w = v.left.shape
    key = (w, h) + tuple(np.concatenate([a.ravel() for a in (v.K1, v.D1, v.K2, v.D2, v.R, v.T)]).tolist())
    if key not in _MAPS:
        R1, R2, P1, P2, Q, _, _ = cv2.stereoRectify(
            v.K1, v.D1, v.K2, v.D2, (w, h), v.R, v.T.reshape(3, 1), alpha=0, flags=cv2.CALIB_ZERO_DISPARITY
        )
        m1 = cv2.initUndistortRectifyMap(v.K1, v.D1, R1, P1, (w, h), cv2.CV_32FC1)
        m2 = cv2.initUndistortRectifyMap(v.K2, v.D2, R2, P2, (w, h), cv2.CV_32FC1)
        if len(_MAPS) > 32:
            _MAPS.clear()
        _MAPS[key] = (R1, P1, Q, m1, m2)
    return _MAPS[key]


def _sgbm(L, Rt, d_min: int, n_disp: int, bs: int):
    import cv2

    sgbm = cv2.StereoSGBM_create(minDisparity=d_min, numDisparities=n_disp, blockSize=bs, P1=8 * bs * bs, P2=32 * bs * bs,
                                 disp12MaxDiff=1, uniquenessRatio=10, speckleWindowSize=100, speckleRange=2,
                                 mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY)  # fmt: skip
    return sgbm.compute(L, Rt).astype(np.float32) / 16.0


def disparity_range(L, Rt, d_min: int, n_disp: int, bs: int, scale: int = 4) -> tuple[int, int]:
    """The disparities the scene occupies, from a matching pass at 1/scale resolution over the
    whole working range: (minDisparity, numDisparities) for the full-resolution pass, with a
    margin of 2·scale px, inside the working range. The full pass then searches only the
    depths where something is (a bucket's floor and the parts in it: ~1/3 of the range)."""
    import cv2

    h, w = L.shape
    small = [cv2.resize(x, (w // scale, h // scale), interpolation=cv2.INTER_AREA) for x in (L, Rt)]
    lo = d_min // scale
    n = int(np.ceil((n_disp / scale + 1) / 16.0)) * 16
    d = _sgbm(*small, lo, n, max(3, bs // 2 * 2 - 1))
    d = d[d > lo] * scale
    if len(d) < 100:  # nothing matched at low resolution: search it all
        return d_min, n_disp
    a, b = np.quantile(d, [0.002, 0.998])
    a = max(d_min, int(np.floor(a)) - 2 * scale)
    b = min(d_min + n_disp, int(np.ceil(b)) + 2 * scale)
    return a, max(16, int(np.ceil((b - a) / 16.0)) * 16)


def view_points(v: View, opt: CaptureOptions = CaptureOptions()) -> np.ndarray:
    """(N, 3) points of one view in the world [m]: rectify, match, reproject."""
    import cv2

    R1, P1, Q, m1, m2 = _rectification(v)
    L = cv2.remap(v.left, *m1, cv2.INTER_LINEAR)
    Rt = cv2.remap(v.right, *m2, cv2.INTER_LINEAR)
    s = float(opt.match_scale)
    if s != 1.0:  # the same rays at fewer pixels: Q's pixel terms scale with the image
        h, w = L.shape
        size = (max(16, round(w * s)), max(16, round(h * s)))
        L, Rt = (cv2.resize(x, size, interpolation=cv2.INTER_AREA) for x in (L, Rt))
        Q = Q.copy()
        Q[:, 3] *= s
        Q[:2, 3] += 0.5 * (1.0 - s)  # pixel centres: u_full = (u_small + 0.5) / s - 0.5
        P1 = P1 * s
    fB = P1[0, 0] * np.linalg.norm(v.T)
    z0, z1 = opt.depth_range_m
    d_min = int(np.floor(fB / z1))
    n_disp = int(np.ceil((fB / z0 - d_min) / 16.0)) * 16
    if opt.auto_disparity:
        d_min, n_disp = disparity_range(L, Rt, d_min, n_disp, opt.block_size)
    disp = _sgbm(L, Rt, d_min, n_disp, opt.block_size)
    ok = disp > d_min
    X = cv2.reprojectImageTo3D(disp, Q)[ok].astype(np.float64)  # rectified left camera frame
    X = X[np.isfinite(X).all(axis=1) & (X[:, 2] > z0) & (X[:, 2] < z1)]
    X = X @ R1  # R1 maps the left camera to the rectified one: x_cam = R1ᵀ x_rect
    return X @ v.camera_pose[:3, :3].T + v.camera_pose[:3, 3]


def _rotation_to_z(n: np.ndarray) -> np.ndarray:
    """The smallest rotation taking unit n to +Z."""
    z = np.array([0.0, 0.0, 1.0])
    c = float(n @ z)
    axis = np.cross(n, z)
    s = np.linalg.norm(axis)
    if s < 1e-12:
        return np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    k = axis / s
    Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + s * Kx + (1 - c) * Kx @ Kx


def process_views(views: list[View], label: str, opt: CaptureOptions = CaptureOptions()) -> CaptureCloud:
    """Fuse the views and isolate the part (see the module docstring)."""
    import time

    import open3d as o3d

    stats = {"views": len(views)}
    sec = stats["seconds"] = {}
    t = time.perf_counter()

    def one(v):
        X = view_points(v, opt)
        if opt.floor_first:
            return X
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(X)).voxel_down_sample(opt.view_voxel_m)
        if opt.view_normals:
            pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=opt.normal_radius_m, max_nn=30))
            pc.orient_normals_towards_camera_location(v.camera_pose[:3, 3])
        return pc

    if opt.workers > 1 and len(views) > 1:
        from concurrent.futures import ThreadPoolExecutor

        with ThreadPoolExecutor(min(opt.workers, len(views))) as ex:
            clouds = list(ex.map(one, views))
    else:
        clouds = [one(v) for v in views]
    cams = [v.camera_pose[:3, 3] for v in views]
    if opt.floor_first:
        sec["stereo_s"] = time.perf_counter() - t
        return _floor_first(clouds, cams, label, opt, stats, t)
    fused = o3d.geometry.PointCloud()
    for pc in clouds:
        fused += pc
    sec["stereo_s"] = time.perf_counter() - t
    t = time.perf_counter()
    stats["points_stereo"] = len(fused.points)
    if len(fused.points) < opt.min_part_points:
        raise CaptureError(
            f"{label}: stereo matching found only {len(fused.points)} points (check the images and calibration)"
        )
    pc = fused.voxel_down_sample(opt.voxel_m)
    pc, _ = pc.remove_statistical_outlier(opt.outlier_neighbours, opt.outlier_std)
    stats["points_fused"] = len(pc.points)
    o3d.utility.random.seed(0)  # RANSAC: the same capture gives the same cloud (and inputs hash → grasps)
    plane, inl = pc.segment_plane(opt.floor_threshold_m, 3, 2000)
    plane = np.asarray(plane, float)
    n = plane[:3] / np.linalg.norm(plane[:3])
    d = plane[3] / np.linalg.norm(plane[:3])
    if np.mean(np.asarray(cams) @ n + d) < 0:  # the normal points up, towards the cameras
        n, d = -n, -d
    sec["fuse_s"] = time.perf_counter() - t
    t = time.perf_counter()
    P = np.asarray(pc.points)
    scene = P.copy()  # what a hand reaching for the part can hit (the pick-time check)
    keep = np.flatnonzero(P @ n + d > opt.floor_margin_m)
    stats["points_floor"] = len(inl)
    return _part_cluster(pc.select_by_index(keep), n, d, scene, label, opt, stats, t)


def _floor_first(views_X: list, cams, label: str, opt: CaptureOptions, stats: dict, t: float) -> CaptureCloud:
    """process_views with the floor found first (CaptureOptions.floor_first): a RANSAC plane on
    a subsample of the raw points, the points above it gridded and cleaned, the scene gridded
    coarser for the hand's check."""
    import time

    import open3d as o3d

    sec = stats["seconds"]
    t = time.perf_counter()
    X = np.concatenate(views_X) if views_X else np.zeros((0, 3))
    stats["points_stereo"] = len(X)
    if len(X) < opt.min_part_points:
        raise CaptureError(f"{label}: stereo matching found only {len(X)} points (check the images and calibration)")
    rng = np.random.default_rng(0)  # the same capture gives the same cloud
    sub = X[rng.choice(len(X), min(len(X), 40_000), replace=False)]
    o3d.utility.random.seed(0)
    plane, inl = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(sub)).segment_plane(opt.floor_threshold_m, 3, 1000)
    plane = np.asarray(plane, float)
    n = plane[:3] / np.linalg.norm(plane[:3])
    d = plane[3] / np.linalg.norm(plane[:3])
    if np.mean(np.asarray(cams) @ n + d) < 0:  # the normal points up, towards the cameras
        n, d = -n, -d
    stats["points_floor"] = int(round(len(inl) * len(X) / len(sub)))
    scene = np.asarray(
        o3d.geometry.PointCloud(o3d.utility.Vector3dVector(X)).voxel_down_sample(opt.scene_voxel_m).points
    )
    above = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(X[X @ n + d > opt.floor_margin_m]))
    pc = above.voxel_down_sample(opt.voxel_m)
    if len(pc.points) > opt.outlier_neighbours:
        pc, _ = pc.remove_statistical_outlier(opt.outlier_neighbours, opt.outlier_std)
    stats["points_fused"] = len(pc.points)
    sec["fuse_s"] = time.perf_counter() - t
    t = time.perf_counter()
    return _part_cluster(pc, n, d, scene, label, opt, stats, t)


def _part_cluster(pc, n, d, scene, label: str, opt: CaptureOptions, stats: dict, t: float) -> CaptureCloud:
    """The largest cluster of the points above the floor (pc: an Open3D cloud) as the part."""
    import time

    sec = stats["seconds"]
    if len(pc.points) < opt.min_part_points:
        raise CaptureError(f"{label}: only {len(pc.points)} points above the bucket floor: no part found")
    lab = np.asarray(pc.cluster_dbscan(opt.cluster_eps_m, opt.cluster_min_points))
    if lab.max() < 0:
        raise CaptureError(f"{label}: no cluster of points above the floor (DBSCAN eps {opt.cluster_eps_m} m)")
    sizes = np.bincount(lab[lab >= 0])
    part = pc.select_by_index(np.flatnonzero(lab == np.argmax(sizes)))
    stats["clusters"] = len(sizes)
    stats["points_part"] = len(part.points)
    if len(part.points) < opt.min_part_points:
        raise CaptureError(f"{label}: the part's cluster has only {len(part.points)} points")
    P = np.asarray(part.points).copy()
    if part.has_normals():
        N = np.asarray(part.normals).copy()
        N /= np.linalg.norm(N, axis=1, keepdims=True)
    else:  # view_normals off: none (zeros)
        N = np.zeros_like(P)
    sec["segment_s"] = time.perf_counter() - t
    t = time.perf_counter()
    com = _hull_com(P, n, d)
    sec["com_s"] = time.perf_counter() - t
    R_rest = _rotation_to_z(n)
    T = np.eye(4)
    T[:3, 3] = com
    return CaptureCloud(P, N, np.r_[n, d], com, T, R_rest, stats, scene)


def _hull_com(P: np.ndarray, n: np.ndarray, d: float) -> np.ndarray:
    """Centroid of the convex hull of the points and their projections onto the floor."""
    import trimesh

    shadow = P - (P @ n + d)[:, None] * n
    hull = trimesh.convex.convex_hull(np.vstack([P, shadow]))
    return np.asarray(hull.center_mass, float)


def load_capture(
    folder, unit: str = "m", label: str | None = None, opt: CaptureOptions = CaptureOptions()
) -> CaptureCloud:
    """A capture folder → the part's :class:`CaptureCloud`. Raises :class:`CaptureError`."""
    label = label or Path(folder).name
    return process_views(load_views(folder, unit, label), label, opt)


def capture_scene(folder, unit: str = "m", label: str | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The part's cloud and the whole scene in the world: (points (P, 3) [m], outward normals
    (P, 3), scene (S, 3) [m]: the cleaned cloud before the floor and distractors are removed)."""
    c = load_capture(folder, unit, label)
    return c.points_world, c.normals_world, c.scene_world


def capture_cloud(folder, unit: str = "m", label: str | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The part's cloud in the world: (points (P, 3) [m], outward normals (P, 3))."""
    c = load_capture(folder, unit, label)
    return c.points_world, c.normals_world
