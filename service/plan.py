"""Pick plans: a stored grasp placed at an observed object pose (paper eq. (51)).

Frames: Σ_a is the arm base (the paper's Σ_w), Σ_h the hand, Σ_m the part. The observed pose
``T_am`` maps Σ_m to Σ_a and the grasp's ``object_in_hand`` ``T_hm`` maps Σ_m to Σ_h. Eq. (51)
(with the paper's typo R_wm = R_mh R_hm read as R_wh R_hm):

    R_ah = R_am · R_hmᵀ,    p_ah = p_am − R_ah · p_hm,    so that T_ah ∘ T_hm = T_am.

The stable pose is matched by the up direction: the arm base's +Z is taken as up (the cell's
arm stands upright), so the observed part's up in Σ_m is ``R_amᵀ e_z``; stable pose k rests
with up ``R_wm,kᵀ e_z``. The closest one (or the requested one) is used when within
``tilt_tol_deg``; its rank-1 grasp is planned. With a capture, the planned hand is checked against the
captured scene (the bucket, other parts; the part's own points left out) and the next stored
grasp of the pose is taken while the hand would come closer than the margin (:func:`first_free`).
"""

from __future__ import annotations

import numpy as np

#: Rotation inputs must satisfy |RᵀR − I| <= ORTHO_TOL (entrywise) and det R > 0.
ORTHO_TOL = 1e-6
#: Default largest tilt between the observed up direction and the stable pose's [deg].
TILT_TOL_DEG = 15.0


class PlanError(ValueError):
    """A plan that cannot be made; ``status`` is the HTTP status, ``field`` the field at fault."""

    def __init__(self, status: int, message: str, field: str | None = None):
        super().__init__(message)
        self.status, self.field = status, field


def check_rotation(R, field: str) -> np.ndarray:
    """R : (3, 3) → the array, or PlanError(422) unless orthonormal with det +1."""
    R = np.asarray(R, dtype=float)
    if R.shape != (3, 3) or not np.all(np.isfinite(R)):
        raise PlanError(422, f"{field}: expected a finite 3x3 matrix", field)
    err = float(np.max(np.abs(R.T @ R - np.eye(3))))
    if err > ORTHO_TOL:
        raise PlanError(422, f"{field}: not orthonormal (max |RᵀR − I| = {err:.2e} > {ORTHO_TOL:g})", field)
    if np.linalg.det(R) <= 0:
        raise PlanError(422, f"{field}: det = {np.linalg.det(R):+.3f}, expected +1 (a proper rotation)", field)
    return R


def up_in_part(R_am: np.ndarray) -> np.ndarray:
    """The arm's +Z (up) expressed in Σ_m: (3,)."""
    return np.asarray(R_am, dtype=float).T @ np.array([0.0, 0.0, 1.0])


def match_stable_pose(
    R_am, poses: list[dict], requested: int | None = None, tol_deg: float = TILT_TOL_DEG
) -> tuple[int, float, np.ndarray]:
    """Choose a stable pose for an observed rotation R_am (3, 3): (pose index, tilt [deg], R_am').

    poses : Store.stable_poses() records. A pose's merged symmetric twins (its "symmetries" S)
    count as the pose: a part seen resting on a twin is the same part turned by S, so the
    returned R_am' = R_am·Sᵀ (R_am itself without a twin) places the part the same way with
    the stored pose's up. ``requested`` forces the pose (422 naming ``stable_pose`` if it does
    not exist). 422 naming ``object_pose.rotation`` when the chosen pose's up direction is
    more than tol_deg from the observed one."""
    if not poses:
        raise PlanError(409, "part has no stable poses stored yet (run a precompute)")
    R_am = np.asarray(R_am, dtype=float)
    u = up_in_part(R_am)
    idx = [int(p["stable_pose"]) for p in poses]
    best = []  # per pose: (tilt, S) of its closest member
    for p in poses:
        up = np.asarray(p["rotation"], dtype=float).T @ [0.0, 0.0, 1.0]
        Ss = [np.eye(3)] + [np.asarray(S, dtype=float) for S in p.get("symmetries") or []]
        tilts = [np.degrees(np.arccos(np.clip(float((S.T @ up) @ u), -1.0, 1.0))) for S in Ss]
        m = int(np.argmin(tilts))
        best.append((tilts[m], Ss[m]))
    if requested is not None:
        if requested not in idx:
            raise PlanError(422, f"stable_pose: {requested} is not one of the part's stable poses {idx}", "stable_pose")
        j = idx.index(requested)
    else:
        j = int(np.argmin([t for t, _ in best]))
    tilt, S = best[j]
    if tilt > tol_deg:
        raise PlanError(422, f"object_pose.rotation: the observed up direction is {tilt:.1f}° from stable pose {idx[j]} "
                             f"(tolerance {tol_deg:g}°); the part does not rest in a stored stable pose", "object_pose.rotation")  # fmt: skip
    return idx[j], float(tilt), R_am @ S.T


def plan_grasp(grasp: dict, p_am, R_am) -> dict:
    """Place a grasp record at the object pose (p_am (3,), R_am (3, 3)) by eq. (51).

    Returns {"hand_pose": {"position_m", "rotation"} (Σ_a from Σ_h), "contacts_arm_m" (4, 3),
    "joint_targets" (4, 5), "force_refs_N" (4, 3) in Σ_h} as lists."""
    p_am = np.asarray(p_am, dtype=float)
    R_am = np.asarray(R_am, dtype=float)
    R_hm = np.asarray(grasp["object_in_hand"]["rotation"], dtype=float)
    p_hm = np.asarray(grasp["object_in_hand"]["position_m"], dtype=float)
    R_ah = R_am @ R_hm.T
    p_ah = p_am - R_ah @ p_hm
    X_m = np.array([f["contact_part_m"] for f in grasp["fingers"]], dtype=float)
    return {
        "hand_pose": {"position_m": p_ah.tolist(), "rotation": R_ah.tolist()},
        "contacts_arm_m": (X_m @ R_am.T + p_am).tolist(),
        "joint_targets": [list(map(float, f["joints"])) for f in grasp["fingers"]],
        "force_refs_N": [list(map(float, f["force_hand_N"])) for f in grasp["fingers"]],
    }


#: Default smallest clearance of the planned hand to the captured scene [m].
SCENE_MARGIN_M = 0.003


#: Allowance on the margin for the captured floor plane [m]: the batch already keeps every
#: stored grasp ``margin`` above the resting pose's floor; at pick time the plane comes from
#: stereo and the part's height on it from the registration (each ~0.5 mm), and issue 18's
#: independent check allows 1 mm below a floor. The other scene points keep the full margin.
FLOOR_TOLERANCE_M = 0.001


def first_free(hand, grasps: list[dict], p_am, R_am, scene_points, part_points, margin: float = SCENE_MARGIN_M,
               floor=None, part_cloud=None):  # fmt: skip
    """The first grasp (in the given order: by rank) whose planned hand clears the scene.

    grasps : records of one stable pose; (p_am, R_am) the object pose; scene_points (S, 3) and
    part_points (M, 3) (the part model placed at the pose) in Σ_a; floor : optional (4,) plane
    n·x + d = 0 in Σ_a (the capture's RANSAC floor), checked as a plane with ``margin`` less
    FLOOR_TOLERANCE_M (its points are left out of the point check); part_cloud : optional
    (C, 3), the capture's cluster of the part (its smeared edges are left out,
    :func:`pipeline.clearance.scene_obstacles`). One check per grasp,
    :func:`pipeline.clearance.scene_clearance`, on one KD-tree of the scene. Returns (grasp or
    None, its plan or None, {"clearance_m", "floor_m", "margin_m", "points", "skipped":
    [{"grasp_id", "clearance_m", "floor_m"}]}); without a free grasp the first element is None
    and "clearance_m" is the best one seen."""
    from scipy.spatial import cKDTree

    from pipeline.clearance import scene_clearance, scene_obstacles

    S = np.asarray(scene_points, float).reshape(-1, 3)
    if len(grasps):  # the part's own points and the floor's, left out once for all grasps
        S = scene_obstacles(S, part_points, 0.004, floor, part_cloud=part_cloud)
    tree = cKDTree(S) if len(S) else None
    skipped, best = [], -np.inf
    for g in grasps:
        plan = plan_grasp(g, p_am, R_am)
        hp = plan["hand_pose"]
        chk = scene_clearance(hand, g, hp["rotation"], hp["position_m"], S, None, floor=floor, tree=tree)
        fl = chk["floor_m"]
        if chk["points_m"] >= margin and (fl is None or fl >= margin - FLOOR_TOLERANCE_M):
            return g, plan, {"clearance_m": chk["clearance_m"], "floor_m": fl, "margin_m": margin,
                             "points": chk["points"], "skipped": skipped}  # fmt: skip
        best = max(best, chk["clearance_m"])
        skipped.append({"grasp_id": int(g["grasp_id"]), "clearance_m": chk["clearance_m"], "floor_m": fl})
    return None, None, {"clearance_m": best, "floor_m": None, "margin_m": margin, "points": 0, "skipped": skipped}


#: How many of a pose's best stored grasps a plan re-evaluates at the observed pose (one batch).
RECHECK_TOP = 8


def recheck(hand, grasps: list[dict], R_am, mass_kg: float, mu: float, K: int = 8, mode: str | None = None,
            branches: dict | None = None) -> list[dict]:  # fmt: skip
    """The stored grasps (records of the matched pose, rank order) re-evaluated with the engine
    at the observed pose: a part tilted within the tolerance turns gravity in Σ_h.

    Gravity at the plan: the hand is placed by eq. (51), R_ah = R_am·R_hmᵀ, so the weight
    m·g·(0, 0, −1) of Σ_a reads R_hm·R_amᵀ·(0, 0, −m g) in Σ_h (the stored record's
    ``gravity_hand_N`` at zero tilt). Each grasp keeps the IK branches of its joint targets:
    found once, at the stored gravity, and kept in ``branches`` (a dict by grasp_id, the
    caller's cache: a grasp id is never reused for another grasp), so a request is one batch.
    Returns per grasp {"margin_N" (V*), "xi_N", "holds" (V* > 0)}; -inf where unreachable."""
    from jaxgrasp.robust import evaluate_rows, pose_of
    from jaxgrasp.synthesis import G_MS2

    if not grasps:
        return []
    ps = [pose_of(g) for g in grasps]
    c = np.stack([p.p_m + p.contacts_m @ p.R_hm.T for p in ps])
    n = np.stack([p.normals_m @ p.R_hm.T for p in ps])
    pm = np.stack([p.p_m for p in ps])
    qs = np.stack([p.q_s for p in ps])
    mus = np.full(len(ps), float(mu))
    keys = [g.get("grasp_id") for g in grasps]
    if branches is None or None in keys:  # no cache, or records that are not the store's
        branches, keys = {}, list(range(len(grasps)))
    new = [k for k, key in enumerate(keys) if key not in branches]
    if new:
        mg0 = np.stack([np.asarray(grasps[k]["gravity_hand_N"], float) for k in new])
        _, _, _, br = evaluate_rows(hand, c[new], n[new], qs[new], pm[new], mg0, mus[new], K, mode)
        for j, k in enumerate(new):
            branches[keys[k]] = np.asarray(br[j])
    br = np.stack([branches[key] for key in keys])
    w_m = np.array([0.0, 0.0, -float(mass_kg) * G_MS2]) @ np.asarray(R_am, float)  # R_amᵀ w: the weight in Σ_m
    mg_obs = np.stack([p.R_hm @ w_m for p in ps])
    _, m, xi, _ = evaluate_rows(hand, c, n, qs, pm, mg_obs, mus, K, mode, branches=br)
    return [{"margin_N": float(m[k]), "xi_N": float(xi[k]), "holds": bool(np.isfinite(m[k]) and m[k] > 0)}
            for k in range(len(ps))]  # fmt: skip
