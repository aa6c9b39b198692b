"""A synthetic stereo rig: renders a mesh resting on a bucket floor, lit by a projected
random-dot pattern, into a capture folder (docs/contracts.md, "Stereo capture folder": left/right PNG, calibration,
camera pose), with known ground truth. The demo's scanned part and the capture tests use it.

The model, per view:

* two pinhole cameras with OpenCV lens distortion (``K1, D1, K2, D2``) and a slightly toed-in
  right camera (``x_right = R x_left + T``); every pixel of the *distorted* image is a ray,
  found by undistorting its coordinates, so the images are what a real unrectified rig sees;
* Open3D ray casting (:class:`open3d.t.geometry.RaycastingScene`) against the part, a small
  distractor (a bolt-like cylinder, which the pipeline's clustering must reject) and the
  bucket floor ``z = 0`` of the world frame (+Z up);
* a dot projector between the cameras: a random binary dot pattern, each dot about 2.5 camera pixels wide,
  cast into the scene; a surface point is lit when the projector sees it (shadow ray), with
  Lambert falloff, plus ambient light and the surface's own albedo texture;
* 8-bit images with Gaussian sensor noise.

Ground truth is the mesh placed by ``part_in_world``; :func:`default_views` puts the cameras
about 0.35 m from the part, looking down at it from several azimuths.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import yaml


@dataclasses.dataclass(frozen=True)
class Rig:
    """A stereo rig's calibration (OpenCV conventions, SI)."""

    image_size: tuple = (1024, 768)  #: (w, h) [px]
    f_px: float = 1000.0
    baseline_m: float = 0.06
    toe_in_rad: float = 0.008  #: right camera's rotation about its y axis
    D1: tuple = (-0.06, 0.03, 0.0005, -0.0003, 0.0)
    D2: tuple = (-0.05, 0.02, -0.0004, 0.0002, 0.0)

    def K(self, k: int) -> np.ndarray:
        w, h = self.image_size
        # the two cameras differ slightly, as two real ones do
        f = self.f_px * (1.0 if k == 1 else 1.004)
        return np.array(
            [[f, 0.0, w / 2 - 0.5 + (3 if k == 2 else 0)], [0.0, f, h / 2 - 0.5 - (2 if k == 2 else 0)], [0, 0, 1.0]]
        )

    @property
    def R(self) -> np.ndarray:
        c, s = np.cos(self.toe_in_rad), np.sin(self.toe_in_rad)
        return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])

    @property
    def T(self) -> np.ndarray:
        return np.array([-self.baseline_m, 0.0, 0.0])

    def calibration(self) -> dict:
        return {"image_size": list(self.image_size), "K1": self.K(1).tolist(), "D1": list(self.D1), "K2": self.K(2).tolist(),
                "D2": list(self.D2), "R": self.R.tolist(), "T": self.T.tolist()}  # fmt: skip


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """World from camera (4, 4) for an OpenCV camera (x right, y down, z forward) at ``eye``
    looking at ``target``."""
    eye, target, up = (np.asarray(v, float) for v in (eye, target, up))
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, y, z], axis=1)
    T[:3, 3] = eye
    return T


def default_views(
    target, n: int = 3, distance_m: float = 0.35, elevation_rad: float = 0.95, azimuth0_rad: float = 0.3
) -> list:
    """n camera poses (world from left camera) around ``target`` at ``distance_m``."""
    out = []
    for k in range(n):
        a = azimuth0_rad + 2 * np.pi * k / n
        d = np.array([np.cos(a) * np.cos(elevation_rad), np.sin(a) * np.cos(elevation_rad), np.sin(elevation_rad)])
        out.append(look_at(np.asarray(target, float) + distance_m * d, target))
    return out


def _dot_pattern(rng, size: int = 520, density: float = 0.3) -> np.ndarray:
    """Random dots, each about 2.5 camera pixels wide at the working distance, peak 1."""
    import cv2

    p = (rng.random((size, size)) < density).astype(np.float32)
    p = cv2.GaussianBlur(p, (0, 0), 0.6)
    return p / p.max()


def _camera_rays(K, D, size) -> np.ndarray:
    """Unit ray directions (h·w, 3) in the camera frame for every pixel of a distorted image
    (the same for every view of the rig, so computed once per camera)."""
    import cv2

    w, h = size
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    pix = np.stack([u.ravel(), v.ravel()], axis=1)[:, None, :]
    xy = cv2.undistortPoints(pix, K, np.asarray(D, float),
                             criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-12))[:, 0, :]  # fmt: skip
    d = np.c_[xy, np.ones(len(xy))]
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return d


def _scene(meshes):
    import open3d as o3d

    sc = o3d.t.geometry.RaycastingScene()
    for V, F in meshes:
        m = o3d.t.geometry.TriangleMesh()
        m.vertex.positions = o3d.core.Tensor(np.asarray(V, np.float32))
        m.triangle.indices = o3d.core.Tensor(np.asarray(F, np.int32))
        sc.add_triangles(m)
    return sc


def _cast(sc, origin, dirs):
    import open3d as o3d

    rays = np.c_[np.broadcast_to(origin, dirs.shape), dirs].astype(np.float32)
    r = sc.cast_rays(o3d.core.Tensor(rays))
    return (
        r["t_hit"].numpy().astype(np.float64),
        r["primitive_normals"].numpy().astype(np.float64),
        r["geometry_ids"].numpy(),
    )


def _albedo(X: np.ndarray, gid: np.ndarray) -> np.ndarray:
    # a faint procedural texture so that surfaces are not uniform even where the dots are sparse
    t = 0.5 + 0.25 * np.sin(X[:, 0] * 611.0 + 1.3 * np.sin(X[:, 1] * 347.0)) * np.cos(X[:, 2] * 523.0 + X[:, 1] * 97.0)
    return np.where(gid == 2, 0.55, 0.85) * (0.75 + 0.25 * t)  # floor darker than the parts


def render_capture(mesh, part_in_world, out_folder, views=None, rig: Rig | None = None, seed: int = 0,
                   distractor: bool = True, noise_grey: float = 1.5) -> Path:  # fmt: skip
    """Render ``mesh`` (a trimesh in its own frame Σ_m, metres) placed by ``part_in_world``
    (4, 4; world from Σ_m, the part resting on z = 0) into a capture folder.

    views : list of (4, 4) world-from-left-camera poses (default: :func:`default_views`, 3 views);
            one view is written at the folder's top level, several as ``view-NN/``.
    Returns the folder. Also writes ``ground_truth.yaml`` (part_in_world) for the tests.
    """
    import cv2

    rig = rig or Rig()
    T_wm = np.asarray(part_in_world, float)
    V = np.asarray(mesh.vertices) @ T_wm[:3, :3].T + T_wm[:3, 3]
    F = np.asarray(mesh.faces)
    centre = V.mean(axis=0)
    views = default_views(centre) if views is None else list(views)
    rng = np.random.default_rng(seed)
    parts = [(V, F)]
    if distractor:  # a bolt lying on the floor beside the part
        import trimesh

        bolt = trimesh.creation.cylinder(radius=0.008, height=0.06, sections=24)
        bolt.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))
        ext = np.ptp(V[:, :2], axis=0).max() / 2
        bolt.apply_translation([centre[0] + ext + 0.05, centre[1] - 0.02, 0.008])
        parts.append((bolt.vertices, bolt.faces))
    L = 1.0  # the bucket floor
    parts.append(
        (
            np.array([[-L, -L, 0], [L, -L, 0], [L, L, 0], [-L, L, 0]]) + [centre[0], centre[1], 0],
            np.array([[0, 1, 2], [0, 2, 3]]),
        )
    )
    sc = _scene(parts)
    pattern = _dot_pattern(rng)
    cam_rays = {1: _camera_rays(rig.K(1), rig.D1, rig.image_size), 2: _camera_rays(rig.K(2), rig.D2, rig.image_size)}
    w, h = rig.image_size
    out = Path(out_folder)
    out.mkdir(parents=True, exist_ok=True)
    for k, T_wc in enumerate(views):
        vdir = out if len(views) == 1 else out / f"view-{k:02d}"
        vdir.mkdir(parents=True, exist_ok=True)
        # projector between the cameras, looking along the left camera's axis
        T_wp = T_wc.copy()
        T_wp[:3, 3] = T_wc[:3, 3] + T_wc[:3, :3] @ np.array([rig.baseline_m / 2, -0.02, 0.0])
        f_p = pattern.shape[0] / (2 * np.tan(np.deg2rad(32)))
        imgs = []
        T_cr = np.eye(4)  # left camera from right camera
        T_cr[:3, :3] = rig.R.T
        T_cr[:3, 3] = -rig.R.T @ rig.T
        for cam, T in ((1, T_wc), (2, T_wc @ T_cr)):
            dirs, o = cam_rays[cam] @ T[:3, :3].T, T[:3, 3].copy()
            t, nrm, gid = _cast(sc, o, dirs)
            hit = np.isfinite(t)
            X = o + dirs * np.where(hit, t, 0.0)[:, None]
            # the projector: where its ray meets X, and whether X is the first thing it hits
            P = (X - T_wp[:3, 3]) @ T_wp[:3, :3]
            z = np.maximum(P[:, 2], 1e-9)
            up = f_p * P[:, 0] / z + pattern.shape[1] / 2
            vp = f_p * P[:, 1] / z + pattern.shape[0] / 2
            dp = X - T_wp[:3, 3]
            dist = np.linalg.norm(dp, axis=1)
            dpn = dp / np.maximum(dist, 1e-12)[:, None]
            tp, _, _ = _cast(sc, T_wp[:3, 3], dpn)
            lit = hit & (np.abs(tp - dist) < 1e-3) & (P[:, 2] > 0)
            dots = cv2.remap(pattern, up.reshape(h, w).astype(np.float32), vp.reshape(h, w).astype(np.float32),
                             cv2.INTER_LINEAR, borderValue=0.0).ravel()  # fmt: skip
            lam = np.abs(np.einsum("ij,ij->i", nrm, dpn))
            I = np.where(hit, _albedo(X, gid) * (0.18 + 0.8 * lit * lam * dots), 0.02)
            I = I * 230 + rng.normal(0, noise_grey, I.shape)
            imgs.append(np.clip(np.round(I), 0, 255).astype(np.uint8).reshape(h, w))
        cv2.imwrite(str(vdir / "left.png"), imgs[0])
        cv2.imwrite(str(vdir / "right.png"), imgs[1])
        (vdir / "calibration.yaml").write_text(yaml.safe_dump(rig.calibration(), sort_keys=False))
        (vdir / "camera_pose.yaml").write_text(
            yaml.safe_dump({"camera_pose": np.asarray(T_wc).tolist()}, sort_keys=False)
        )
    (out / "ground_truth.yaml").write_text(yaml.safe_dump({"part_in_world": T_wm.tolist()}, sort_keys=False))
    return out
