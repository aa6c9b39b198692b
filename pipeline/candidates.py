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

Each candidate is placed so that its contacts' centroid sits at one of the hand's
placements (:func:`placements`): the points where a contact set is tried, derived from the
hand's working point (:func:`jaxgrasp.kinematics.working_point`, the pads' centroid at the
nominal grasp posture) and the finger bases. A candidate takes the first placement at which
every finger reaches it (and, with a collision check, clears the part and the floor); a set
no placement reaches is dropped before the LP batch. One working point is not enough: the
nominal posture (Example 3's grasp of a 120 mm wide part) has the contacts 24 mm off the
mid-plane between the opposed fingers, so a thin part (an 8 mm plate pinched across its
faces) or a set far from that depth is out of reach of one side's fingers there. The
reachable sets are then evaluated exactly (IK of every branch, polyhedra, LP) in one batch by
:func:`jaxgrasp.synthesis.evaluate`.

With a collision check (issue 18) the candidates are screened before the LP batch, and drawn
until the batch is filled: most drawn sets are not reachable by every finger at all, and of
the reachable ones on a part near its floor or with a flange most collide, so a fixed draw
would leave the LP batch (and the synthesis's choice of start) nearly empty. The screen is
the exact IK (every branch) and, for the sets every finger reaches, their collision-free
branches (:func:`jaxgrasp.collision.free_branches`: the floor first, which needs no distance
lookup, then the part, then the palm and bases, a set dropped at the first test it fails).
The LP batch takes those branches as its collision mask instead of checking them again, and
gets as many reachable, collision-free sets as a draw without the check has reachable ones.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from jaxgrasp import _batch, synthesis
from jaxgrasp import collision as CL
from jaxgrasp._jax import NO_YNN
from jaxgrasp.kinematics import finger_ik_hand, working_point
from jaxgrasp.polyhedron import DEFAULT_MODE

#: Σ_h seen from a world frame with +Z up: the fingers point down (+Y_h = -Z_w), X_h = X_w.
R_WH = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
R_HW = R_WH.T

PUSH = np.array([[0, 0, 1.0], [0, 0, -1.0], [0, 0, -1.0], [0, 0, 1.0]])  #: push direction of finger i in Σ_h
#: Depths of the placements along Y_h (the fingers' direction) from the working point's: on the
#: mid-plane, then deeper and shallower by 30 mm (about the tips' spread of a draw's sets,
#: ``ptp(Y) < 30 mm``), so that low and high contact sets have a placement their fingers reach.
PLACEMENT_DEPTHS_M = (0.0, 0.03, -0.03)
#: With a collision check: at most this many draws of ``n`` candidates to fill the LP batch.
MAX_DRAWS = 8
#: ... and none after this many draws when none has passed the screen yet (a pose the hand
#: cannot take without a collision, such as a thin plate lying on its floor).
GIVE_UP_DRAWS = 3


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
        X = P[idx, 0]
        ok = (np.abs(X[:, 0] - X[:, 1]) < 0.03) & (np.abs(X[:, 3] - X[:, 2]) < 0.03)
        dx = 0.5 * (X[:, 0] + X[:, 1]) - 0.5 * (X[:, 3] + X[:, 2])
        ok &= (dx > 0.03) & (dx < 0.16)
        idx = idx[ok]  # the spread along Y_h for the survivors only, written out (a reduction
        Y = P[idx, 1]  # over an axis of 4 costs more than the four columns' max and min)
        top = np.maximum(np.maximum(Y[:, 0], Y[:, 1]), np.maximum(Y[:, 2], Y[:, 3]))
        low = np.minimum(np.minimum(Y[:, 0], Y[:, 1]), np.minimum(Y[:, 2], Y[:, 3]))
        out.append(idx[top - low < 0.03])
    cand = np.unique(np.concatenate(out), axis=0)
    return cand[:n]


def placements(hand) -> np.ndarray:
    """The points (P, 3) in Σ_h where a candidate's contact centroid is put, in the order they
    are tried: the working point (:func:`jaxgrasp.kinematics.working_point`) moved along Z_h
    onto the mid-plane between the opposed finger pairs (midway between the bases of fingers 0
    and 1, where both sides' fingers are equally extended), at the depths
    :data:`PLACEMENT_DEPTHS_M`; then the working point itself."""
    wp = np.asarray(working_point(hand), float)
    base = np.asarray(hand.p_h_i0, float)
    mid = np.array([wp[0], wp[1], 0.5 * (base[0, 2] + base[1, 2])])
    return np.stack([mid + np.array([0.0, d, 0.0]) for d in PLACEMENT_DEPTHS_M] + [wp])


def _place(hand, obj, R, cand, centre=None):
    """Contacts (C, 4, 3), inward normals (C, 4, 3) and p_m (C, 3) in Σ_h, their centroid at
    ``centre`` ((3,) or (C, 3); default the working point)."""
    centre = working_point(hand) if centre is None else np.asarray(centre, float)
    ch_rel = np.einsum("ij,ckj->cki", R, obj.points[cand])  # contact offsets from p_m in Σ_h
    p_m = centre - ch_rel.mean(axis=1)
    return p_m[:, None, :] + ch_rel, np.einsum("ij,ckj->cki", R, obj.normals[cand]), p_m


@functools.partial(jax.jit, compiler_options=NO_YNN)
def _ik_fingers(hand, ch, nh):
    """Every finger's IK branches at q_s = 0: q (C, 4, B, 5), valid (C, 4, B)."""
    sols = [finger_ik_hand(hand, i, ch[:, i], nh[:, i]) for i in range(4)]
    return jnp.stack([s.q for s in sols], axis=1), jnp.stack([s.valid for s in sols], axis=1)


def screen(hand, ch, nh, R, p_m, collision) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """(reachable (C,), clear (C,), free (C, 4, B) or None): every finger has a valid IK branch
    at q_s = 0; and one that clears the part and its floor by the margin, the palm and bases
    too (:func:`jaxgrasp.collision.free_branches`: the same mask as the LP batch's
    :func:`jaxgrasp.collision.narrow_valid` for the clear sets, whose ``free`` is passed on to
    it). Clearances are computed for the reachable sets only; without a collision check
    (``collision`` None) clear is reachable and free is None."""
    if len(ch) == 0:
        return np.zeros(0, bool), np.zeros(0, bool), None
    # Bucketed: each draw has its own number of new candidates, and unbucketed IK compiled a
    # program (and its eager glue) per draw size. 256 or 1024: a call's cost below 256 is
    # mostly its dispatch, and a size is a program.
    q, valid = _batch.sliced(functools.partial(_ik_fingers, hand), [ch, nh], 256, 1024)
    reach = valid.any(axis=2).all(axis=1)
    if collision is None:
        return reach, reach.copy(), None
    free = CL.free_branches(hand, q, R, p_m, collision, valid)
    return reach, free.any(axis=2).all(axis=1), free


def place_candidates(hand, obj, R, cand, collision=None, P=None):
    """The placement of each contact set cand (C, 4): (index into ``P`` (C,), default
    :func:`placements`, of the first one at which the set passes :func:`screen`, -1 where none
    does; reachable (C,): some placement reaches it, collision or not; free (C, 4, B) or None
    (without a collision check): the screen's collision-free branches at that placement).
    Each placement screens only the sets the ones before it left."""
    where = np.full(len(cand), -1)
    reach_any = np.zeros(len(cand), bool)
    free = None
    left = np.arange(len(cand))
    for k, centre in enumerate(placements(hand) if P is None else P):
        if not len(left):
            break
        ch, nh, p_m = _place(hand, obj, R, cand[left], centre)
        reach, ok, fr = screen(hand, ch, nh, R, p_m, collision)
        if fr is not None:
            if free is None:
                free = np.zeros((len(cand),) + fr.shape[1:], bool)
            free[left[ok]] = fr[ok]
        reach_any[left] |= reach
        where[left[ok]] = k
        left = left[~ok]
    return where, reach_any, free


def _screened_candidates(hand, obj, R, n: int, seed: int, collision, stats):
    """Contact sets (C, 4) that every finger reaches (and, with a collision check, without a
    collision) at one of the hand's placements, their centroids (C, 3) in Σ_h and, with the
    check, their collision-free branches (C, 4, B) (else None).

    Without a collision check: one draw of ``n``. With one: draws of ``n`` (seeds seed,
    seed + 1, …, each without the sets of the draws before it) until there are as many as the
    first draw has reachable sets (the LP batch a draw without the check would have), at most
    :data:`MAX_DRAWS` draws (:data:`GIVE_UP_DRAWS` while none passes). Returns (sets,
    centroids, free, candidates drawn).

    After the first draw, the draws the first one's pass rate says are still needed are
    screened as one batch (a set's placement does not depend on the others of its batch): one
    IK and clearance call per placement for all of them instead of one per draw, each padded
    to a bucket. The result is the one-draw-after-another result, draw by draw; a draw
    screened past the one that fills the batch is not used (nor counted as drawn)."""
    P = placements(hand)
    max_draws = MAX_DRAWS if collision is not None else 1
    keep, where_kept, free_kept, target, drawn, got, d = [], [], [], None, 0, 0, 0
    seen = np.zeros(0, np.int64)  # the drawn sets' keys
    done = False
    while not done and d < max_draws:
        if target is None:
            k = 1
        else:  # the draws still needed at the pass rate so far, at least one
            rate = got / max(drawn, 1)
            k = max_draws - d if rate == 0 else int(np.ceil((target - got) / (rate * n) - 1e-9))
            if got == 0:
                k = min(k, max(1, GIVE_UP_DRAWS - d))
            k = int(np.clip(k, 1, max_draws - d))
        draws = []
        for j in range(k):
            cand = sample_candidates(obj.points, obj.normals, R, n, seed + d + j)
            key = np.ravel_multi_index(cand.T, (len(obj.points),) * 4)  # a set's one integer
            new = ~np.isin(key, seen)
            cand = cand[new]
            if not len(cand):
                break
            seen = np.concatenate([seen, key[new]])
            draws.append(cand)
        if not draws:
            break
        batch = np.concatenate(draws)
        where_b, reach_b, free_b = place_candidates(hand, obj, R, batch, collision, P)  # P: the hand's FK once per call
        lo = 0
        for cand in draws:  # the draws in order, as if screened one after another
            sl = slice(lo, lo + len(cand))
            lo += len(cand)
            where, reach = where_b[sl], reach_b[sl]
            drawn += len(cand)
            d += 1
            if target is None:
                target = max(1, int(reach.sum()))
            keep.append(cand[where >= 0])
            where_kept.append(where[where >= 0])
            if free_b is not None:
                free_kept.append(free_b[sl][where >= 0])
            got += len(keep[-1])
            if got >= target or (got == 0 and d >= GIVE_UP_DRAWS):
                done = True
                break
        if len(draws) < k:  # a draw came out empty: no set is left to draw
            break
    if stats is not None and collision is not None:
        stats["drawn"] = stats.get("drawn", 0) + drawn
    if not keep:
        return np.zeros((0, 4), int), np.zeros((0, 3)), None, drawn
    t = target or 0
    out, where = np.concatenate(keep)[:t], np.concatenate(where_kept)[:t]
    free = np.concatenate(free_kept)[:t] if free_kept else None
    return out, P[where], free, drawn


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

    Each candidate is placed at the first of the hand's :func:`placements` where every finger
    reaches it; the sets no placement reaches are dropped (one draw of ``n``).
    collision : a :class:`jaxgrasp.collision.Collision`: the placement must also be
    collision-free (:func:`screen`), and candidates are drawn until the LP batch is filled
    (see the module docstring); a branch that collides is invalid in the LP batch too.
    n_evaluated counts the candidates drawn, "evaluated" holds the screened ones.
    stats : if given, the counts "sampled" (candidates in the LP batch), "feasible" (V* > -inf)
    and, with a collision check, "drawn" are added to it."""
    R = np.asarray(R_hm)
    cand, centre, free, n_drawn = _screened_candidates(hand, obj, R, n, seed, collision, stats)
    if len(cand) == 0:
        return [], n_drawn, {"contacts_part_m": np.zeros((0, 4, 3)), "margin_N": np.zeros(0)}
    ch, nh, p_m = _place(hand, obj, R, cand, centre)
    mg = obj.mass_kg * synthesis.G_MS2 * synthesis.GRAVITY_H
    # free: the screen's clearances at the same placements, not computed again
    ev = synthesis.evaluate(hand, ch, nh, np.zeros((len(cand), 2)), p_m, mg, obj.mu, K=K, mode=mode,
                            collision=collision, R_hm=R, free=free)  # fmt: skip
    if stats is not None:
        stats["sampled"] = stats.get("sampled", 0) + len(cand)
        stats["feasible"] = stats.get("feasible", 0) + int(np.isfinite(ev.margin).sum())
    order = np.argsort(-ev.margin)
    starts = [(cand[k], p_m[k], float(ev.margin[k])) for k in order[:keep] if np.isfinite(ev.margin[k])]
    return starts, n_drawn, {"contacts_part_m": obj.points[cand], "margin_N": np.asarray(ev.margin, float)}
