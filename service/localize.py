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
