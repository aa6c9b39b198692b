"""The part's side of the collision check: its signed distance field, the floor of each stable
pose, the independent check of stored grasps, and the hand against a captured scene at pick time.

* :func:`part_scene`: a part's :class:`jaxgrasp.collision.PartScene`, built once per part
  version: for a mesh, the exact signed distance (Open3D's ray-casting scene, the same value
  as trimesh's ``signed_distance`` with the sign flipped; for a mesh of several bodies, their
  union's) sampled on a regular grid in Σ_m that extends ``pad`` past the part
  (:func:`grid_pad`), with its measured Lipschitz constant
  (:func:`jaxgrasp.collision.sdf_lipschitz`); for a point set with normals (a stereo capture,
  Example 3's free surface), the distance to the nearest sample, signed by that sample's
  normal. The values are float32.
* :func:`mesh_floor`, :func:`plane_floor`: the floor a stable pose rests on, as a plane in Σ_m
  (the lowest vertex along the pose's up direction; for a capture, the RANSAC floor).
* :func:`independent_check`: trimesh's signed distance of link centreline points (not the
  grid), the floor in the stable pose, and a dense capsule check: the benchmark's and the
  tests' reference.
* :func:`scene_clearance`: a planned hand (a grasp record placed at a pose in the arm frame)
  against a scene point cloud in the arm frame and, given one, the capture's floor plane;
  :func:`scene_obstacles`: the scene points it measures (the part's own points, its smeared
  stereo edges and the floor's points left out).
"""

from __future__ import annotations

import numpy as np

#: Grid step of a part's distance field [m] and how far it extends past the part by default [m]
#: (:func:`grid_pad` gives the least a hand and margin need; the batch builds its grids with it).
SDF_SPACING_M = 0.0025
SDF_PAD_M = 0.03
#: Default clearance margin of the hand to the part and the floor [m].
MARGIN_M = 0.003
#: The smallest flat length of a part's grid (2 MB of float32): a part of up to ~200 mm on
#: the batch's pad fits in it, so such parts share one program of every clearance kernel.
GRID_MIN_LENGTH = 1 << 19
#: Surface samples kept for the palm and base boxes (they are far from the part in practice).
BOX_POINTS = 1024


def _grid(lo: np.ndarray, hi: np.ndarray, spacing: float, pad: float):
    lo = lo - pad
    dims = np.ceil((hi + pad - lo) / spacing).astype(int) + 1
    axes = [lo[k] + spacing * np.arange(dims[k]) for k in range(3)]
    G = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    return lo, dims, G


def grid_pad(hand, margin: float, spacing: float = SDF_SPACING_M) -> float:
    """How far [m] a part's grid must extend past the part for the clearance decisions at
    ``margin`` to be those of a larger grid: the largest capsule radius plus the margin, plus
    two grid steps.

    Inside the grid :func:`jaxgrasp.collision.sdf_lookup` reads the same node values as on a
    larger grid. Beyond it, it reads the nearest edge node's value plus the distance to it, at
    least ``pad`` (the edge is that far from the part's bounding box); a larger grid reads
    there an interpolation of nodes at least ``pad`` minus a cell's diagonal (sqrt(3) steps,
    less than the two) from the part. Both clear every capsule by more than the margin, so every
    decision is the same. A smaller grid is a smaller table, and the lookups, gathers from it,
    run at the speed of the cache it fits in."""
    return float(np.max(np.asarray(hand.link_radius))) + float(margin) + 2.0 * float(spacing)


def mesh_sdf(vertices, faces, query) -> np.ndarray:
    """Exact signed distance (Q,) [m] of query points (Q, 3) to a closed mesh, positive outside.

    A mesh of several closed bodies (an assembly exported as one file, such as trimesh's
    ``box.STL``: touching and overlapping panels) is the union of its bodies: one ray parity
    over every face is wrong inside two bodies and where bodies share faces, and the field is
    then no longer a distance field (bench/README.md, "After batching the rasters"). There
    the sign is "inside some body" (each body's own parity, three rays), and the distance is
    to the nearest face of any body: exact outside the union, and inside it at most the depth
    (a face inside the union is nearer than its boundary), the safe side for a clearance."""
    import open3d as o3d
    import trimesh

    V, F = np.asarray(vertices, np.float32), np.asarray(faces, np.int64)
    Q = o3d.core.Tensor(np.asarray(query, np.float32))
    sc = o3d.t.geometry.RaycastingScene()
    sc.add_triangles(o3d.core.Tensor(V), o3d.core.Tensor(F.astype(np.uint32)))
    labels = trimesh.graph.connected_component_labels(
        trimesh.Trimesh(np.asarray(vertices, float), F, process=False).face_adjacency, node_count=len(F)
    )
    if labels.max(initial=0) == 0:  # one body: its parity is right
        return sc.compute_signed_distance(Q).numpy().astype(float)
    inside = np.zeros(len(Q), bool)
    for b in range(int(labels.max()) + 1):
        body = o3d.t.geometry.RaycastingScene()
        body.add_triangles(o3d.core.Tensor(V), o3d.core.Tensor(F[labels == b].astype(np.uint32)))
        inside |= body.compute_occupancy(Q, nsamples=3).numpy() > 0.5
    d = sc.compute_distance(Q).numpy().astype(float)
    return np.where(inside, -d, d)


def cloud_sdf(points, normals_in, query) -> np.ndarray:
    """Distance (Q,) of query points to the nearest of points (P, 3), negative behind its inward
    normal's surface (inside): the sign a free surface or a partial scan allows."""
    from scipy.spatial import cKDTree

    P, N = np.asarray(points, float), np.asarray(normals_in, float)
    d, j = cKDTree(P).query(np.asarray(query, float))
    side = np.einsum("ij,ij->i", np.asarray(query, float) - P[j], N[j])  # > 0: inside (along inward n)
    return np.where(side > 0, -d, d)


def part_scene(
    geometry: dict, floor=None, spacing: float = SDF_SPACING_M, pad: float = SDF_PAD_M, box_points: int = BOX_POINTS
):
    """A part's :class:`~jaxgrasp.collision.PartScene` from its stored geometry (Σ_m, m).

    geometry : {"kind": "mesh" | "cloud", "vertices", "faces", "points", "normals" (inward)}
    floor : (n (3,), h) the stable pose's floor in Σ_m (height = n·x - h), or None (no floor).
    pad : how far the grid extends past the part [m]: at least :func:`grid_pad` of the hand and
    margin it is checked with.
    The grid's flat length is bucketed (and ``points`` padded) so that parts share compiled
    kernels. Its values are stored as float32: a mesh's are Open3D's float32 distances, so
    nothing is rounded (a point set's nearest-sample distances are rounded to float32, a few
    nanometres), and the table the lookups gather from is half the size.
    """
    import jax

    from jaxgrasp.collision import NO_FLOOR_M, PartScene, sdf_lipschitz

    pts, nrm = np.asarray(geometry["points"], float), np.asarray(geometry["normals"], float)
    mesh = geometry["kind"] == "mesh" and len(geometry["faces"])
    V = np.asarray(geometry["vertices"], float) if mesh else pts
    lo, dims, G = _grid(V.min(axis=0), V.max(axis=0), spacing, pad)
    vals = (mesh_sdf(V, geometry["faces"], G) if mesh else cloud_sdf(pts, nrm, G)).astype(np.float32)
    lipschitz = sdf_lipschitz(vals.astype(float).reshape(dims), spacing)  # of the values looked up
    # A power of two: bucket_size's multiples of 2048 above 4096 gave every part a length of its
    # own, and each length is a program of every clearance kernel (issue 15). At least
    # GRID_MIN_LENGTH: the padding is never read (the lookups stay inside dims), and the
    # 120 mm parts' grids straddled 2^18 and 2^19 cells, two programs of every kernel.
    L = max(GRID_MIN_LENGTH, 1 << (len(vals) - 1).bit_length())
    vals = np.concatenate([vals, np.full(L - len(vals), pad, np.float32)])
    sub = pts if len(pts) <= box_points else pts[np.random.default_rng(0).choice(len(pts), box_points, replace=False)]
    sub = np.concatenate([sub, np.broadcast_to(sub[:1], (box_points - len(sub), 3))]) if len(sub) < box_points else sub
    n, h = (np.array([0.0, 0.0, 1.0]), -NO_FLOOR_M) if floor is None else (np.asarray(floor[0], float), float(floor[1]))
    radius = float(np.max(np.linalg.norm(V, axis=1)))
    # device_put of host arrays: jnp.asarray / jnp.float64 compile a small program per shape
    leaves = (vals, np.asarray(dims, np.int32), lo, np.float64(spacing), n, np.float64(h), sub, np.float64(radius),
              np.float64(lipschitz))  # fmt: skip
    return PartScene(*jax.device_put([np.asarray(x) for x in leaves]))


def with_floor(scene, floor):
    """The same part with another stable pose's floor (n (3,), h) or None."""
    import jax

    from jaxgrasp.collision import NO_FLOOR_M

    n, h = (np.array([0.0, 0.0, 1.0]), -NO_FLOOR_M) if floor is None else (np.asarray(floor[0], float), float(floor[1]))
    return scene._replace(floor_n=jax.device_put(np.asarray(n, float)), floor_h=jax.device_put(np.float64(h)))


def mesh_floor(R_wm, vertices) -> tuple[np.ndarray, float]:
    """The floor of a resting pose R_wm (world +Z up) in Σ_m: (up normal (3,), height h), the
    part's lowest vertex on it (height = n·x_m - h >= 0 on the part)."""
    n = np.asarray(R_wm, float).T @ np.array([0.0, 0.0, 1.0])
    return n, float(np.min(np.asarray(vertices, float) @ n))


def plane_floor(plane_world, com_world) -> tuple[np.ndarray, float]:
    """A capture's RANSAC floor n·x + d = 0 (world, n up) in its Σ_m (world axes, origin at the
    centre of mass com_world): (n, h) with height = n·x_m - h."""
    n = np.asarray(plane_world[:3], float)
    d = float(plane_world[3])
    return n, -(d + float(n @ np.asarray(com_world, float)))


# --------------------------------------------------------------------------- independent check


def record_pose(rec: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(joints (4, 5), R_hm (3, 3), p_m (3,)) of a grasp record."""
    j = np.array([f["joints"] for f in rec["fingers"]], float)
    return (
        j,
        np.asarray(rec["object_in_hand"]["rotation"], float),
        np.asarray(rec["object_in_hand"]["position_m"], float),
    )


def record_clearance(hand, records: list[dict], scene) -> np.ndarray:
    """The smallest clearance (N,) [m] of each grasp record's hand to the part and the floor of
    ``scene`` (:func:`jaxgrasp.collision.grasp_clearance` at the stored joints)."""
    from jaxgrasp.collision import grasp_clearance

    if not records:
        return np.zeros(0)
    J, R, p = zip(*(record_pose(r) for r in records))
    return grasp_clearance(hand, np.stack(J), np.stack(R), np.stack(p), scene)["min"]


def capsule_clearances(hand, rec: dict, geometry: dict, floor=None) -> np.ndarray:
    """Per finger and capsule (4, 4): the smallest clearance [m] to the part (outside the pad
    patch) and to the floor (n, h) in Σ_m, from the exact distance to the stored mesh (or the
    cloud's signed nearest-sample distance) at :data:`jaxgrasp.collision.SAMPLES` points."""
    from jaxgrasp.collision import SAMPLES, capsule_samples

    j, R, p = record_pose(rec)
    seg = np.concatenate([np.full(n, k) for k, n in enumerate(SAMPLES)])
    X, keep, rad = [], [], []
    for i in range(4):
        x, r_i, patch = capsule_samples(hand, i, j[i])
        X.append((x - p) @ R)
        keep.append(~patch)
        rad.append(r_i)
    X, keep = np.stack(X), np.stack(keep)  # (4, S, 3), (4, S)
    mesh = geometry["kind"] == "mesh" and len(geometry["faces"])
    flat = X.reshape(-1, 3)
    sd = (
        mesh_sdf(geometry["vertices"], geometry["faces"], flat)
        if mesh
        else cloud_sdf(geometry["points"], geometry["normals"], flat)
    )
    r = np.stack(rad)  # (4, S)
    c = np.where(keep, sd.reshape(4, -1) - r, np.inf)
    if floor is not None:
        c = np.minimum(c, X @ np.asarray(floor[0], float) - float(floor[1]) - r)
    out = np.full((4, 4), np.inf)
    for k in range(4):
        out[:, k] = c[:, seg == k].min(axis=1)
    return out


def _dense_capsule_points(links: np.ndarray, step: float = 0.001):
    """Points every ``step`` along the four capsule segments of links (6, 3): (S, 3), segment (S,)."""
    pts, seg = [], []
    for k in range(4):
        a, b = links[k + 1], links[k + 2]
        n = max(2, int(np.ceil(np.linalg.norm(b - a) / step)) + 1)
        t = np.linspace(0.0, 1.0, n)[:, None]
        pts.append(a + t * (b - a))
        seg.append(np.full(n, k))
    return np.concatenate(pts), np.concatenate(seg)


def independent_check(hand, records: list[dict], mesh, floors: dict, margin: float = MARGIN_M, pad_exclusion: float = 0.008,
                      tol: float = 0.001) -> list[dict]:  # fmt: skip
    """Each grasp record against the part mesh (trimesh, Σ_m) without the grid, the floor of its
    stable pose (floors {pose: (n, h)}), and the capsules (issue 18's acceptance).

    Per record: "inside_m" the deepest centreline point farther than ``pad_exclusion`` from
    the pad inside the part (trimesh signed distance, > 0 inside; of the deepest body where the
    mesh has several), "below_floor_m" the lowest
    link point under the floor (> 0 below), "capsule_m" the smallest capsule clearance (every
    1 mm, outside the pad patch), and "ok": inside <= tol, below <= tol, capsule >= margin - tol.
    """
    import trimesh

    from jaxgrasp.collision import finger_links

    # A mesh of several bodies is their union (as in mesh_sdf): trimesh's sign is one parity
    # over every face, wrong inside two bodies, so each body is measured alone and the deepest
    # counts (outside the union: the distance to the nearest body).
    bodies = mesh.split(only_watertight=False) if mesh.body_count > 1 else [mesh]
    out = []
    for rec in records:
        j, R, p = record_pose(rec)
        P_all, seg_all, rad, dpad = [], [], [], []
        for i in range(4):
            L = np.asarray(finger_links(hand, i, j[i]))
            P, seg = _dense_capsule_points(L)
            P_all.append(P)
            rad.append(np.asarray(hand.link_radius)[i][seg])
            dpad.append(np.linalg.norm(P - L[5], axis=1))
            seg_all.append(seg)
        P, r, dp = np.concatenate(P_all), np.concatenate(rad), np.concatenate(dpad)
        X = (P - p) @ R  # Σ_m
        sd_in = np.max([trimesh.proximity.signed_distance(b, X) for b in bodies], axis=0)  # > 0 inside
        far = dp > pad_exclusion
        patch = dp > np.repeat(np.asarray(hand.pad_patch), [len(s) for s in seg_all])
        inside = float(np.max(sd_in[far], initial=-np.inf))
        caps = float(np.min((-sd_in - r)[patch], initial=np.inf))
        fl = floors.get(int(rec.get("stable_pose", 0)))
        below = -np.inf if fl is None else float(np.max(fl[1] - X @ np.asarray(fl[0], float)))
        out.append({"inside_m": inside, "below_floor_m": below, "capsule_m": caps,
                    "ok": inside <= tol and below <= tol and caps >= margin - tol})  # fmt: skip
    return out


# --------------------------------------------------------------------------- pick time


def scene_clearance(hand, rec: dict, R_ah, p_ah, scene_points, part_points=None, exclude_m: float = 0.004,
                    floor=None, floor_band_m: float = 0.003, tree=None) -> dict:  # fmt: skip
    """The planned hand against a scene point cloud, both in the arm frame Σ_a.

    rec : a grasp record (its joints); (R_ah (3, 3), p_ah (3,)) the hand pose in Σ_a (eq. 51);
    scene_points (S, 3) [m], e.g. a capture's fused cloud (the bucket, other parts, the part);
    part_points (M, 3): the part placed in Σ_a: scene points within ``exclude_m`` of it are the
    part itself (its clearance is the stored one) and are left out.
    floor : optional (4,) plane n·x + d = 0 in Σ_a, n up (a capture's RANSAC floor): scene
    points less than ``floor_band_m`` above it (or below it) are the floor and are measured as
    the plane instead. Stereo puts the floor's points ~1 mm above and below the plane, so a
    point-wise check would refuse a hand that clears the real floor by the margin; the plane
    averages that noise out. tree : optional prebuilt cKDTree of the points left (the caller's,
    when it checks several grasps against one scene; then ``scene_points`` must be those points).
    Returns {"clearance_m": the smallest of: a capsule's (outside the pad patch) or box's
    distance to a scene point minus its radius, and with ``floor`` every capsule's (pad included)
    and box corner's height above the plane minus its radius (inf without either), "finger":
    the finger (-1: palm or base; None without points or floor), "points": the scene points
    used, "points_m": the clearance to the points alone (inf without any), "floor_m": to the
    floor plane alone (None without it)}.
    """
    from scipy.spatial import cKDTree

    from jaxgrasp.collision import capsule_samples

    S = np.asarray(scene_points, float).reshape(-1, 3)
    if tree is None:
        S = scene_obstacles(S, part_points, exclude_m, floor, floor_band_m)
    j, _, _ = record_pose(rec)
    R_ah, p_ah = np.asarray(R_ah, float), np.asarray(p_ah, float)
    best, who, floor_best, points_best = np.inf, None, np.inf, np.inf
    n_up, d_up = (None, None) if floor is None else (np.asarray(floor[:3], float), float(floor[3]))
    if len(S) and tree is None:
        tree = cKDTree(S)
    for i in range(4):
        x, r, patch = capsule_samples(hand, i, j[i])
        x_a = x @ R_ah.T + p_ah
        if len(S):
            d, _ = tree.query(x_a[~patch])
            c = float(np.min(d - r[~patch]))
            points_best = min(points_best, c)
            if c < best:
                best, who = c, i
        if n_up is not None:
            c = float(np.min(x_a @ n_up + d_up - r))
            floor_best = min(floor_best, c)
            if c < best:
                best, who = c, i
    # boxes: scene points in the palm or a base box (box SDF of the scene points), their
    # corners above the floor plane
    palm = np.asarray(hand.palm)
    boxes = [(palm[0], palm[1], np.eye(3), np.zeros(3))]
    # the hand's arrays on the host once: eager indexing of a device array compiles a program
    base_box, R_h_i0, p_h_i0 = np.asarray(hand.base_box), np.asarray(hand.R_h_i0), np.asarray(hand.p_h_i0)
    for i in range(4):
        c = base_box[i, 0] + np.array([0.0, 0.0, j[i, 0]])
        boxes.append((c, base_box[i, 1], R_h_i0[i], p_h_i0[i]))
    S_h = (S - p_ah) @ R_ah
    corners = np.array([[a, b, e] for a in (-1, 1) for b in (-1, 1) for e in (-1, 1)], float)
    for c, h, R, o in boxes:
        if len(S):
            dd = np.abs((S_h - o) @ R - c) - h
            sd = np.linalg.norm(np.maximum(dd, 0.0), axis=1) + np.minimum(dd.max(axis=1), 0.0)
            points_best = min(points_best, float(sd.min()))
            if sd.min() < best:
                best, who = float(sd.min()), -1
        if n_up is not None:  # box frame x = (x_h - o) R: a corner c + h·s is x_h = o + (c + h·s) Rᵀ
            x_a = (o + (c + corners * h) @ R.T) @ R_ah.T + p_ah
            cf = float(np.min(x_a @ n_up + d_up))
            floor_best = min(floor_best, cf)
            if cf < best:
                best, who = cf, -1
    return {"clearance_m": float(best), "finger": who, "points": int(len(S)), "points_m": float(points_best),
            "floor_m": None if n_up is None else float(floor_best)}  # fmt: skip


def scene_obstacles(scene_points, part_points=None, exclude_m: float = 0.004, floor=None,
                    floor_band_m: float = 0.003, part_cloud=None, smear_m: float = 0.015) -> np.ndarray:  # fmt: skip
    """The scene points that :func:`scene_clearance` measures as points: (S', 3), without those
    within ``exclude_m`` of the part (part_points (M, 3), the model placed at the found pose),
    with ``floor`` (4,) those less than ``floor_band_m`` above the plane (the floor, measured as
    the plane), and with ``part_cloud`` (C, 3) (the capture's own segmentation of the part, its
    cluster) the scene points on that cluster (within 2 mm of one of its points) that are
    within ``smear_m`` of the model: stereo smears a part's edges into points off its surface
    (1 % of a box's cluster lies 4-15 mm from the registered model), and those are the part,
    not an obstacle. A distractor stays an obstacle unless the capture merged it into the
    part's cluster within ``smear_m`` of the part."""
    from scipy.spatial import cKDTree

    S = np.asarray(scene_points, float).reshape(-1, 3)
    if floor is not None and len(S):
        S = S[S @ np.asarray(floor[:3], float) + float(floor[3]) >= floor_band_m]
    if part_points is not None and len(S):
        tree_m = cKDTree(np.asarray(part_points, float))
        d, _ = tree_m.query(S, distance_upper_bound=exclude_m)
        S = S[~np.isfinite(d)]
        if part_cloud is not None and len(part_cloud) and len(S):
            dc, _ = cKDTree(np.asarray(part_cloud, float).reshape(-1, 3)).query(S, distance_upper_bound=0.002)
            dm, _ = tree_m.query(S, distance_upper_bound=smear_m)
            S = S[~(np.isfinite(dc) & np.isfinite(dm))]
    return S
