"""Localization of a part in a scene cloud: global registration of the part model with FPFH
features and RANSAC, refined by point-to-plane ICP (open3d).

Used by ``POST /v1/plan`` when the request carries a stereo capture: the capture pipeline
gives the part's cleaned cloud in the world (arm base) frame, and this module finds the pose
of the stored part model (its points and normals in Σ_m) in it.

The scene is registered *onto* the model (the scene is partial: only the visible side), so
the ICP fitness is the share of scene points that the model explains; the result is inverted
to give T_world_from_part. open3d is imported lazily (it is slow to import).
"""

from __future__ import annotations

import numpy as np


def _cloud(o3d, points, normals=None):
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, dtype=float)))
    if normals is not None:
        pc.normals = o3d.utility.Vector3dVector(np.asarray(normals, dtype=float))
    return pc


def _outward(points: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """normals (n, 3), flipped as a whole when most point towards the centroid: the store keeps
    inward normals, a capture gives outward ones, and FPFH needs one convention."""
    d = np.einsum("ij,ij->i", points - points.mean(axis=0), normals)
    return -normals if np.mean(d < 0) > 0.5 else normals


def _check(name, a, n_min=10):
    a = np.asarray(a, dtype=float)
    if a.ndim != 2 or a.shape[1] != 3 or len(a) < n_min or not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: expected a finite (n, 3) array with n >= {n_min}, got shape {a.shape}")
    return a


def localize(model_points, model_normals, scene_points, scene_normals=None, voxel_m: float | None = None,
             seed: int = 0, ransac_iters: int = 200_000, tries: int = 4,
             accept_fitness: float = 0.95) -> tuple[np.ndarray, float, float]:  # fmt: skip
    """Pose of the part model in the scene.

    model_points, model_normals : (M, 3) float, Σ_m [m], unit normals oriented consistently
        (inward or outward: the convention is detected and made outward)
    scene_points : (S, 3) float, world [m]; scene_normals : (S, 3) consistently oriented, or
        None (then estimated and turned away from the scene's centroid)
    voxel_m : the registration's voxel size (default: the model's bounding diagonal / 30)
    tries : RANSAC restarts (seeds seed, seed + 1, …) until the fitness reaches accept_fitness;
    the best fit is kept.
    Returns (T_world_from_part (4, 4), fitness in [0, 1], inlier_rmse [m]) of the final
    point-to-plane ICP, whose correspondence distance is max(2 mm, voxel / 2).

    Problem: find T minimizing Σ ((T⁻¹ s_j − m_k(j)) · n_k(j))² over scene points s_j and their
    closest model points m_k, starting from the RANSAC pose of FPFH feature matches.
    """
    import open3d as o3d

    reg = o3d.pipelines.registration
    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    mp = _check("model_points", model_points)
    mn = _check("model_normals", model_normals)
    sp = _check("scene_points", scene_points)
    if len(mn) != len(mp):
        raise ValueError(f"model_normals: {len(mn)} normals for {len(mp)} points")
    if scene_normals is not None and len(np.asarray(scene_normals)) != len(sp):
        raise ValueError(f"scene_normals: {len(scene_normals)} normals for {len(sp)} points")
    diag = float(np.linalg.norm(mp.max(0) - mp.min(0)))
    v = float(voxel_m) if voxel_m else diag / 30.0
    model = _cloud(o3d, mp, _outward(mp, mn))
    if scene_normals is None:  # estimated, then each turned away from the scene's centroid
        scene = _cloud(o3d, sp)
        scene.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2 * v, max_nn=30))
        scene.orient_normals_towards_camera_location(sp.mean(axis=0))
        scene.normals = o3d.utility.Vector3dVector(-np.asarray(scene.normals))
    else:
        scene = _cloud(o3d, sp, _outward(sp, _check("scene_normals", scene_normals)))
    md, sd = model.voxel_down_sample(v), scene.voxel_down_sample(v)
    md.normalize_normals()
    sd.normalize_normals()
    feat = o3d.geometry.KDTreeSearchParamHybrid(radius=5 * v, max_nn=100)
    mf = reg.compute_fpfh_feature(md, feat)
    sf = reg.compute_fpfh_feature(sd, feat)
    dist = 1.5 * v
    fine = max(2e-3, v / 2)
    best = None
    for k in range(max(1, int(tries))):  # RANSAC can settle on a flipped pose: retry, keep the best fit
        o3d.utility.random.seed(int(seed) + k)
        ransac = reg.registration_ransac_based_on_feature_matching(
            sd, md, sf, mf, False, dist, reg.TransformationEstimationPointToPoint(False), 3,
            [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9), reg.CorrespondenceCheckerBasedOnDistance(dist)],
            reg.RANSACConvergenceCriteria(ransac_iters, 0.9999),
        )  # fmt: skip
        # coarse then fine point-to-plane ICP (the model's normals are the target's)
        T = reg.registration_icp(sd, md, 1.5 * v, ransac.transformation, reg.TransformationEstimationPointToPlane(),
                                 reg.ICPConvergenceCriteria(max_iteration=50)).transformation  # fmt: skip
        res = reg.registration_icp(scene, model, fine, T, reg.TransformationEstimationPointToPlane(),
                                   reg.ICPConvergenceCriteria(relative_fitness=1e-9, relative_rmse=1e-9, max_iteration=100))  # fmt: skip
        if best is None or (res.fitness, -res.inlier_rmse) > (best.fitness, -best.inlier_rmse):
            best = res
        if best.fitness >= accept_fitness:
            break
    res = best
    T_part_from_world = np.asarray(res.transformation, dtype=float)
    return np.linalg.inv(T_part_from_world), float(res.fitness), float(res.inlier_rmse)


# ---------------------------------------------------------------------- pick time
#
# A part in a bucket rests in one of its stored stable poses: only its yaw and its place on the
# floor are unknown. The prior path searches those hypotheses (per pose: the model turned into
# the pose, dropped onto the captured floor, a yaw grid, its x-y from the cloud's centroid and a
# few translation updates), scores them on a subsample of the scene, and refines the best few
# with point-to-plane ICP. The general 6-DoF path (FPFH + RANSAC) stays for a part that does not
# rest on the floor in a stored pose. Everything that depends only on the part version (its
# dense cloud, KD-tree, downsampled cloud and FPFH features, per-pose resting clouds) is built
# once per version (:class:`ModelCache`).

#: Yaw grid of the prior search [rad], scene points scored per hypothesis, hypotheses refined.
PRIOR_YAWS = np.radians(np.arange(0.0, 360.0, 10.0))
PRIOR_SCORE_POINTS = 400
PRIOR_REFINE = 3
#: A prior fit at least this good is kept without trying the general path.
PRIOR_ACCEPT = 0.9
#: Voxel of the scene for the fine ICP [m] (the part's cloud comes at 1.5 mm: thousands of points either way).
FINE_VOXEL_M = 0.0025
#: Dense samples of a mesh part's surface for the fine ICP (the stored 4000 are ~4 mm apart on a 150 mm part).
DENSE_POINTS = 20000


def _rz(t: float) -> np.ndarray:
    c, s = np.cos(t), np.sin(t)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _rotation_to_z(n: np.ndarray) -> np.ndarray:
    from pipeline.capture import _rotation_to_z as r

    return r(np.asarray(n, float) / np.linalg.norm(n))


class PartModel:
    """One part version's registration model (Σ_m, m): built once, used by every request.

    points, normals (M, 3): dense surface samples, outward normals; tree: their KD-tree;
    voxel: the registration voxel (bounding diagonal / 30); poses: [(R_wm (3, 3), lowest
    height of the resting part below its centre of mass)] of the stored stable poses."""

    def __init__(self, geometry: dict, poses: list[dict]):
        import open3d as o3d
        from scipy.spatial import cKDTree

        pts = _check("model_points", geometry["points"])
        nrm = _check("model_normals", geometry["normals"])
        if geometry.get("kind") == "mesh" and len(geometry.get("faces", ())):
            import trimesh

            m = trimesh.Trimesh(
                np.asarray(geometry["vertices"], float), np.asarray(geometry["faces"], int), process=False
            )
            P, f = trimesh.sample.sample_surface(m, DENSE_POINTS, seed=0)
            pts, nrm = np.asarray(P, float), np.asarray(m.face_normals[f], float)
        self.points, self.normals = pts, _outward(pts, nrm)
        self.support = np.asarray(geometry.get("vertices", pts), float)  # what touches the floor
        if not len(self.support):
            self.support = pts
        self.tree = cKDTree(self.points)
        self.centroid = self.points.mean(axis=0)
        self.diag = float(np.linalg.norm(pts.max(0) - pts.min(0)))
        self.voxel = self.diag / 30.0
        self.cloud = _cloud(o3d, self.points, self.normals)
        self.down = self.cloud.voxel_down_sample(self.voxel)
        self.down.normalize_normals()
        self.coarse = np.asarray(self.down.points)  # the hypotheses are scored against these
        self.coarse_tree = cKDTree(self.coarse)
        self.poses = [(np.asarray(p["rotation"], float), float((self.support @ np.asarray(p["rotation"], float).T)[:, 2].min()))
                      for p in poses]  # fmt: skip
        self._fpfh = None

    def fpfh(self):
        if self._fpfh is None:
            import open3d as o3d

            self._fpfh = o3d.pipelines.registration.compute_fpfh_feature(
                self.down, o3d.geometry.KDTreeSearchParamHybrid(radius=5 * self.voxel, max_nn=100)
            )
        return self._fpfh


class ModelCache:
    """PartModels by part version id (a version's geometry never changes), the last ``size`` kept."""

    def __init__(self, size: int = 16):
        import threading

        self.size, self.models, self.lock = size, {}, threading.Lock()

    def get(self, version):
        with self.lock:
            return self.models.get(version)

    def put(self, version, geometry: dict, poses: list[dict]) -> PartModel:
        m = PartModel(geometry, poses)
        with self.lock:
            self.models[version] = m
            while len(self.models) > self.size:
                self.models.pop(next(iter(self.models)))
        return m


def _coarse_icp(o3d, scene_down, model: PartModel, T0):
    """Point-to-plane ICP of the downsampled scene onto the downsampled model (voxel scale)."""
    reg = o3d.pipelines.registration
    return reg.registration_icp(scene_down, model.down, 1.5 * model.voxel, T0, reg.TransformationEstimationPointToPlane(),
                                reg.ICPConvergenceCriteria(max_iteration=30))  # fmt: skip


def _fine_icp(o3d, scene, model: PartModel, T0):
    """Point-to-plane ICP of the scene onto the dense model, max(2 mm, voxel / 2) apart: the result."""
    reg = o3d.pipelines.registration
    return reg.registration_icp(scene, model.cloud, max(2e-3, model.voxel / 2), T0, reg.TransformationEstimationPointToPlane(),
                                reg.ICPConvergenceCriteria(relative_fitness=1e-7, relative_rmse=1e-7, max_iteration=50))  # fmt: skip


def _icp(o3d, scene_down, scene, model: PartModel, T0):
    """Coarse (voxel) then fine point-to-plane ICP of the scene onto the model: the result."""
    return _fine_icp(o3d, scene, model, _coarse_icp(o3d, scene_down, model, T0).transformation)


def prior_hypotheses(model: PartModel, scene_points, floor) -> list[tuple]:
    """Scored resting hypotheses, best first: [(score, pose index, T_world_from_part (4, 4))].

    floor : (4,) the captured floor n·x + d = 0 (n up). Per stored pose k and yaw θ the model
    rests on the floor: x = R_f·(R_z(θ)·R_k·x_m + t), R_f taking +Z to n, t_z putting the
    lowest point on the floor, t_xy from the centroids, refined by three mean-residual steps.
    The score is the share of ``PRIOR_SCORE_POINTS`` scene points within 1.5 voxels."""
    n, d = np.asarray(floor[:3], float), float(floor[3])
    Rf = _rotation_to_z(n)  # world → floor-aligned frame (+Z up, floor at z = -d)
    S = np.asarray(scene_points, float) @ Rf.T
    rng = np.random.default_rng(0)
    sub = S[rng.choice(len(S), min(PRIOR_SCORE_POINTS, len(S)), replace=False)]
    c_s = sub.mean(axis=0)
    tol = 1.5 * model.voxel
    reach = 0.25 * model.diag  # the centroid guess of a partial view is off by less
    Y = len(PRIOR_YAWS)
    Rz = np.stack([_rz(th) for th in PRIOR_YAWS])
    out = []
    for k, (R_k, zmin) in enumerate(model.poses):  # all yaws of a pose in one query
        R = Rz @ R_k  # (Y, 3, 3)
        t = np.zeros((Y, 3))
        t[:, :2] = c_s[:2] - (R @ model.centroid)[:, :2]  # the whole model's centroid: a first guess
        t[:, 2] = -d - zmin
        for it in range(4):  # x-y only: the floor fixes the height; the last pass scores
            Q = (sub[None] - t[:, None]) @ R  # (Y, n, 3) in Σ_m
            # bounded search: far points (a wrong hypothesis) would make each query slow; on
            # every core (the query is most of the prior's time)
            dist, j = model.coarse_tree.query(
                Q.reshape(-1, 3), distance_upper_bound=reach if it < 3 else tol, workers=-1
            )
            dist, j = dist.reshape(Y, -1), j.reshape(Y, -1)
            if it == 3:
                break
            near = np.isfinite(dist)
            jm = np.where(near, j, 0)
            r = model.coarse[jm] @ R.transpose(0, 2, 1) + t[:, None] - sub[None]  # model − scene, floor frame
            cnt = np.maximum(near.sum(axis=1), 1)
            t[:, :2] -= (r[:, :, :2] * near[:, :, None]).sum(axis=1) / cnt[:, None]
        score = np.isfinite(dist).mean(axis=1)
        for y in range(Y):
            T = np.eye(4)
            T[:3, :3], T[:3, 3] = Rf.T @ R[y], Rf.T @ t[y]
            out.append((float(score[y]), k, T))
    out.sort(key=lambda h: -h[0])
    return out


def localize_part(model: PartModel, scene_points, scene_normals, floor=None, accept: float = PRIOR_ACCEPT,
                  seed: int = 0) -> dict:  # fmt: skip
    """The part's pose in a captured scene, the physics prior first.

    scene_points, scene_normals (S, 3) world [m], outward normals; floor (4,) or None (then only
    the general path). Returns {"T" world from Σ_m (4, 4), "fitness", "inlier_rmse_m",
    "method": "stable-pose prior" | "6-DoF (FPFH + RANSAC)", "hypotheses": how many the prior
    scored}; the fitness is the share of scene points the model explains (final fine ICP)."""
    import open3d as o3d

    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    sp = _check("scene_points", scene_points)
    sn = None if scene_normals is None else _check("scene_normals", scene_normals)
    has_n = sn is not None and bool(np.all(np.linalg.norm(sn, axis=1) > 0.5))
    scene = _cloud(o3d, sp, _outward(sp, sn) if has_n else None)  # point-to-plane ICP needs only the model's
    sd = scene.voxel_down_sample(model.voxel)
    fine = scene.voxel_down_sample(FINE_VOXEL_M) if len(sp) > 5000 else scene
    if has_n:
        sd.normalize_normals()
    best, method, hyps = None, None, 0
    if floor is not None:
        hs = prior_hypotheses(model, sp, floor)
        hyps = len(hs)
        picked = []
        for h in hs:  # the best few that differ (a symmetric part's twins score the same)
            if len(picked) >= PRIOR_REFINE:
                break
            if all(np.linalg.norm(h[2][:3, 3] - q[2][:3, 3]) > model.voxel or
                   np.linalg.norm(h[2][:3, :3] - q[2][:3, :3]) > 0.3 for q in picked):  # fmt: skip
                picked.append(h)
        coarse = [_coarse_icp(o3d, sd, model, np.linalg.inv(T)) for _, _, T in picked]
        if coarse:  # the fine ICP for the best coarse fit only
            c = max(coarse, key=lambda r: (r.fitness, -r.inlier_rmse))
            best, method = _fine_icp(o3d, fine, model, c.transformation), "stable-pose prior"
    if best is None or best.fitness < accept:  # not resting in a stored pose (or no floor): 6-DoF
        reg = o3d.pipelines.registration
        v = model.voxel
        if not has_n:  # FPFH needs the scene's normals: estimated, turned away from its centroid
            sd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2 * v, max_nn=30))
            sd.orient_normals_towards_camera_location(sp.mean(axis=0))
            sd.normals = o3d.utility.Vector3dVector(-np.asarray(sd.normals))
        sf = reg.compute_fpfh_feature(sd, o3d.geometry.KDTreeSearchParamHybrid(radius=5 * v, max_nn=100))
        dist = 1.5 * v
        for k in range(4):
            o3d.utility.random.seed(int(seed) + k)
            ransac = reg.registration_ransac_based_on_feature_matching(
                sd, model.down, sf, model.fpfh(), False, dist, reg.TransformationEstimationPointToPoint(False), 3,
                [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9), reg.CorrespondenceCheckerBasedOnDistance(dist)],
                reg.RANSACConvergenceCriteria(200_000, 0.9999),
            )  # fmt: skip
            res = _icp(o3d, sd, fine, model, ransac.transformation)
            if best is None or (res.fitness, -res.inlier_rmse) > (best.fitness, -best.inlier_rmse):
                best, method = res, "6-DoF (FPFH + RANSAC)"
            if best.fitness >= 0.95:
                break
    T = np.linalg.inv(np.asarray(best.transformation, dtype=float))
    return {"T": T, "fitness": float(best.fitness), "inlier_rmse_m": float(best.inlier_rmse), "method": method,
            "hypotheses": hyps, "coverage": coverage(model, T, sp)}  # fmt: skip


def coverage(model: PartModel, T, scene_points, up=(0.0, 0.0, 1.0), dist_m: float = 0.003) -> float:
    """Share of the placed model's upward faces (outward normal within 60° of ``up``) with a
    scene point within ``dist_m``: cameras above the bucket always see those, so a fit of the
    model onto something much smaller (a bolt, a corner of another part) leaves most of them
    unseen, however well the few scene points it explains fit (the ICP fitness counts only
    those). 1.0 when the placed model has no upward face."""
    from scipy.spatial import cKDTree

    R, p = np.asarray(T, float)[:3, :3], np.asarray(T, float)[:3, 3]
    top = (model.normals @ R.T) @ np.asarray(up, float) > 0.5
    if not top.any():
        return 1.0
    X = model.points[top][:: max(1, int(top.sum()) // 2000)] @ R.T + p
    d, _ = cKDTree(np.asarray(scene_points, float)).query(X, distance_upper_bound=dist_m)
    return float(np.mean(np.isfinite(d)))
