"""Contact candidates: four-finger contact sets drawn from a part's surface points, for one
orientation, evaluated as one engine batch; the synthesis starts from the best.

Problem: the synthesis optimizes locally, so it needs starts where the hand can already hold
the part; drawing contact sets at random and placing them anywhere would waste the batch on
sets no finger reaches.

Pre-filters (cheap, numpy) before the engine sees a candidate:

* opposition: fingers 0 and 3 push along +Z_h and fingers 1 and 2 along -Z_h (the inferred
  layout of ``jaxgrasp/data/paper_hand.yaml``), so their contacts' inward normals must be
  within 60° of those directions;
* geometry of the hand: fingers 0/1 sit at +X_h of fingers 3/2 (L2 = 48..158 mm between the
  pairs), each pair's two contacts at about the same X_h and Y_h.

Each candidate is placed so that its contacts' centroid sits at the hand's working point
(:func:`jaxgrasp.kinematics.working_point`: the pads' centroid at the hand's nominal grasp
posture, a pose it is known to reach), then evaluated exactly (IK of every branch,
polyhedra, LP) in one batch by :func:`jaxgrasp.synthesis.evaluate`.
"""

from __future__ import annotations

import numpy as np

from jaxgrasp import synthesis
from jaxgrasp.kinematics import working_point
from jaxgrasp.polyhedron import DEFAULT_MODE

#: Σ_h seen from a world frame with +Z up: the fingers point down (+Y_h = -Z_w), X_h = X_w.
R_WH = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
R_HW = R_WH.T

PUSH = np.array([[0, 0, 1.0], [0, 0, -1.0], [0, 0, -1.0], [0, 0, 1.0]])  #: push direction of finger i in Σ_h


def sample_candidates(points_m, normals_m, R_hm, n: int = 4000, seed: int = 0, cos_max: float = 0.5):
    """Up to n contact index sets (C, 4) passing the pre-filters for orientation R_hm."""
    rng = np.random.default_rng(seed)
    P = np.asarray(points_m) @ np.asarray(R_hm).T
    N = np.asarray(normals_m) @ np.asarray(R_hm).T
    pool = [np.flatnonzero(N @ PUSH[i] >= cos_max) for i in range(4)]
    if any(len(p) == 0 for p in pool):
        return np.zeros((0, 4), int)
    out = []
    tries = 0
    while sum(len(o) for o in out) < n and tries < 20:
        tries += 1
        m = 4 * n
        idx = np.stack([rng.choice(pool[i], m) for i in range(4)], axis=1)
        X, Y = P[idx, 0], P[idx, 1]
        ok = (np.abs(X[:, 0] - X[:, 1]) < 0.03) & (np.abs(X[:, 3] - X[:, 2]) < 0.03)
        dx = 0.5 * (X[:, 0] + X[:, 1]) - 0.5 * (X[:, 3] + X[:, 2])
        ok &= (dx > 0.03) & (dx < 0.16)
        ok &= np.ptp(Y, axis=1) < 0.03
        out.append(idx[ok])
    cand = np.unique(np.concatenate(out), axis=0)
    return cand[:n]


def best_candidates(
    hand,
    obj: synthesis.ObjectModel,
    R_hm,
    n: int = 4000,
    keep: int = 3,
    seed: int = 0,
    K: int = 8,
    mode: str = DEFAULT_MODE,
    collision=None,
    stats: dict | None = None,
):
    """Evaluate sampled candidates in one batch; returns (starts, n_evaluated, evaluated) where
    starts is a list of (contact idx (4,), p_m (3,), V*) for the ``keep`` best with V* > -inf,
    and evaluated is {"contacts_part_m" (C,4,3) in Σ_m, "margin_N" (C,)} for every candidate.

    collision : a :class:`jaxgrasp.collision.Collision`: a candidate whose hand would collide
    with the part or its floor is dropped before the LP batch (its margin is -inf).
    stats : if given, the counts "sampled" and "feasible" (V* > -inf) are added to it."""
    cand = sample_candidates(obj.points, obj.normals, R_hm, n, seed)
    if len(cand) == 0:
        return [], 0, {"contacts_part_m": np.zeros((0, 4, 3)), "margin_N": np.zeros(0)}
    R = np.asarray(R_hm)
    target = working_point(hand)
    ch_rel = np.einsum("ij,ckj->cki", R, obj.points[cand])  # contact offsets from p_m in Σ_h
    p_m = target - ch_rel.mean(axis=1)
    ch = p_m[:, None, :] + ch_rel
    nh = np.einsum("ij,ckj->cki", R, obj.normals[cand])
    mg = obj.mass_kg * synthesis.G_MS2 * synthesis.GRAVITY_H
    ev = synthesis.evaluate(
        hand, ch, nh, np.zeros((len(cand), 2)), p_m, mg, obj.mu, K=K, mode=mode, collision=collision, R_hm=R
    )
    if stats is not None:
        stats["sampled"] = stats.get("sampled", 0) + len(cand)
        stats["feasible"] = stats.get("feasible", 0) + int(np.isfinite(ev.margin).sum())
    order = np.argsort(-ev.margin)
    starts = [(cand[k], p_m[k], float(ev.margin[k])) for k in order[:keep] if np.isfinite(ev.margin[k])]
    return starts, len(cand), {"contacts_part_m": obj.points[cand], "margin_N": np.asarray(ev.margin, float)}
