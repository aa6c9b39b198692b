"""From a grasp configuration to the force problem: IK of every finger, the Jacobians mapped to
Σ_h, and the constraint polyhedra — the glue between :mod:`kinematics` and :mod:`lp`.

Problem: a grasp configuration (the four contacts and inward normals in Σ_h, the prismatic
joints q_s = (q11, q21) and the friction μ) does not fix the arm posture: each finger has up
to four IK branches (Theorem 2), and the margin V* depends on which branch every finger takes.

* :func:`finger_constraints` returns all branches with their validity, Jacobians and polyhedra;
* :func:`branch_combinations` enumerates the combinations of valid branches of a batch of
  configurations (the one enumerator of the code base: examples and synthesis use it);
* :func:`branch_problems` stacks one configuration's combinations as one batch of LPs;
* :func:`best_combination` picks each configuration's combination with the largest V*,
  so the best arm posture of the fingers is chosen by the same batched solve.
"""

from __future__ import annotations

import functools
import itertools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxgrasp import _jax  # noqa: F401  (float64)
from jaxgrasp._validate import check_K
from jaxgrasp.equilibrium import equilibrium_np
from jaxgrasp.hand import Hand
from jaxgrasp.kinematics import _finger, _ik, _ik_branch, _jacobian
from jaxgrasp.polyhedron import DEFAULT_MODE, ONE_FINGER, check_mode

N_BRANCHES = 4


class FingerConstraints(NamedTuple):
    """Per finger (axis 0, 4 fingers) and IK branch (axis 1, 4 branches)."""

    q: jnp.ndarray  #: (4, 4, 5) joints (q1..q5) [m, rad]
    valid: jnp.ndarray  #: (4, 4) bool: the branch reaches the contact within all limits
    JT: jnp.ndarray  #: (4, 4, 4, 3) τ = JT f_h: joints 2..5 from the force in Σ_h
    A: jnp.ndarray  #: (4, 4, R, 3) polyhedron rows in Σ_h
    b: jnp.ndarray  #: (4, 4, R)


def _one_finger(hand: Hand, i: int, p_h, n_h, q1, mu, K: int, mode: str):
    F = _finger(hand, i)
    R, o = hand.R_h_i0[i], hand.p_h_i0[i]
    p = (p_h - o) @ R
    n = n_h @ R
    sol = _ik(F, p, n, q1)
    J = _jacobian(F, sol.q)  # (4, 3, 5) in Σ_i0
    JT = jnp.swapaxes(J[:, :, 1:], -1, -2) @ R.T  # (4, 4, 3): τ from f in Σ_h
    build = ONE_FINGER[mode]
    A, b = jax.vmap(lambda jt: build(n_h, mu, jt, F.tau_max, K))(JT)
    return sol.q, sol.valid, JT, A, b


def finger_constraints(
    hand: Hand, contacts_h, normals_h, q_s, mu, K: int = 8, mode: str = DEFAULT_MODE
) -> FingerConstraints:
    """IK branches and constraint polyhedra of the four fingers for one grasp configuration.

    contacts_h : (4, 3) contact points in Σ_h [m];  normals_h : (4, 3) inward normals in Σ_h
    q_s : (2,) prismatic joints (q11, q21) [m];  mu : () friction;  K : cone edges (static)
    mode : "hull" (eq. 28, the cone capped by the hull faces of Theorem 3's edge maxima:
           2K-2 rows), "printed" (eq. 28 as printed: a cap plane through every triple of
           tips, K + C(K,3) rows) or "exact" (|JT f| <= τ_max: K + 8 rows); static.
    Traceable (use inside jit/vmap); finger index and K are static.
    """
    mode = check_mode(mode)
    K = check_K(K)
    parts = []
    for i in range(4):
        q1 = q_s[i] if i < 2 else jnp.zeros((), contacts_h.dtype)
        parts.append(_one_finger(hand, i, contacts_h[i], normals_h[i], q1, mu, K, mode))
    return FingerConstraints(*(jnp.stack(x) for x in zip(*parts)))


def branch_constraints(hand: Hand, contacts_h, normals_h, q_s, mu, branches, K: int, mode: str) -> FingerConstraints:
    """:func:`finger_constraints` of one configuration at one given IK branch per finger
    (branches (4,) int, traced): the IK, the Jacobian and the polyhedron of that branch only
    (the polyhedra are most of the cost). The branch axis has length 1. For the callers that
    keep a configuration's branches: the robust metric's samples and the envelope gradient."""
    parts = []
    for i in range(4):
        F = _finger(hand, i)
        R, o = hand.R_h_i0[i], hand.p_h_i0[i]
        q1 = q_s[i] if i < 2 else jnp.zeros((), contacts_h.dtype)
        q, valid = _ik_branch(F, (contacts_h[i] - o) @ R, normals_h[i] @ R, q1, branches[i])
        JT = _jacobian(F, q)[:, 1:].T @ R.T  # (4, 3): τ from f in Σ_h
        A, b = ONE_FINGER[mode](normals_h[i], mu, JT, F.tau_max, K)
        parts.append((q[None], valid[None], JT[None], A[None], b[None]))
    return FingerConstraints(*(jnp.stack(x) for x in zip(*parts)))


@functools.cache
def _all_combos(B: int) -> np.ndarray:
    """Every tuple of branch indices, one per finger, in lexicographic order: (B**4, 4)."""
    return np.array(list(itertools.product(range(B), repeat=4)), int).reshape(-1, 4)


def branch_combinations(valid: np.ndarray, max_combos: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The combinations of valid IK branches, one per finger, of N configurations.

    valid : (N, 4, B) bool (configuration, finger, branch); B is 4 for the full IK, fewer
    where a caller keeps only some branches (the robust evaluation keeps the nominal one).
    Returns owners (L,) int, the configuration of each combination, and combos (L, 4) int,
    configuration by configuration, each in lexicographic order of the branch indices; at
    most ``max_combos`` per configuration (the first ones in that order). A configuration in
    which some finger has no valid branch has none."""
    valid = np.asarray(valid, bool)
    combos = _all_combos(valid.shape[2])
    ok = valid[:, np.arange(4), combos].all(axis=-1)  # (N, B**4)
    if max_combos is not None and (ok.sum(axis=1) > max_combos).any():
        ok &= np.cumsum(ok, axis=1) <= max_combos
    owners, j = np.nonzero(ok)  # row-major: by configuration, then lexicographic
    return owners, combos[j]


def best_combination(V: np.ndarray, owners: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per configuration, the combination with the largest margin (the first one on ties).

    V (L,) margins of the combinations (-inf where the LP is not certified), owners (L,) from
    :func:`branch_combinations`. Returns (configurations (M,), rows (M,) into V) for the M
    configurations that own at least one combination."""
    V, owners = np.asarray(V), np.asarray(owners)
    if len(owners) == 0:
        return np.zeros(0, int), np.zeros(0, int)
    order = np.lexsort((-V, owners))  # per owner, best V first; stable: the first on ties
    first = order[np.r_[True, owners[order][1:] != owners[order][:-1]]]
    return owners[first], first


def branch_problems(fc: FingerConstraints, combos: np.ndarray, contacts_h, p_m, mg):
    """The force LPs (A_e, b_e, A_f, b_f) of one configuration's branch combinations.

    fc : :class:`FingerConstraints` of one configuration; combos (C, 4) branch indices;
    contacts_h (4, 3), p_m (3,), mg (3,) in Σ_h. Returns A_e (C, 6, 12), b_e (C, 6),
    A_f (C, 4, R, 3), b_f (C, 4, R)."""
    combos = np.asarray(combos)
    fingers = np.arange(4)[None, :]
    A_f = np.asarray(fc.A)[fingers, combos]  # (C, 4, R, 3)
    b_f = np.asarray(fc.b)[fingers, combos]
    A_e, b_e = equilibrium_np(np.asarray(contacts_h), np.asarray(p_m), np.asarray(mg))
    C = len(combos)
    return (np.broadcast_to(np.asarray(A_e), (C, 6, 12)), np.broadcast_to(np.asarray(b_e), (C, 6)), A_f, b_f)
