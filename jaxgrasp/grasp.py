"""From a grasp configuration to the force problem: IK of every finger, the Jacobians mapped to
Σ_h, and the constraint polyhedra — the glue between :mod:`kinematics` and :mod:`lp`.

A grasp configuration is the four contacts and inward normals in Σ_h, the prismatic joints
q_s = (q11, q21) and the friction μ. Each finger has up to four IK branches (Theorem 2);
:func:`finger_constraints` returns all of them with their validity, and
:func:`branch_problems` enumerates the combinations of valid branches as one batch of LPs,
so that the best arm configuration of the fingers is chosen by the same batched solve.
"""

from __future__ import annotations

import itertools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxgrasp import _jax  # noqa: F401  (float64)
from jaxgrasp._validate import check_K
from jaxgrasp.equilibrium import equilibrium_np
from jaxgrasp.hand import Hand
from jaxgrasp.kinematics import _finger, _ik, _jacobian
from jaxgrasp.polyhedron import MODES, _exact_one, _paper_one, _triples_one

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
    build = {"paper": _paper_one, "triples": _triples_one, "exact": _exact_one}[mode]
    A, b = jax.vmap(lambda jt: build(n_h, mu, jt, F.tau_max, K))(JT)
    return sol.q, sol.valid, JT, A, b


def finger_constraints(
    hand: Hand, contacts_h, normals_h, q_s, mu, K: int = 8, mode: str = "paper"
) -> FingerConstraints:
    """IK branches and constraint polyhedra of the four fingers for one grasp configuration.

    contacts_h : (4, 3) contact points in Σ_h [m];  normals_h : (4, 3) inward normals in Σ_h
    q_s : (2,) prismatic joints (q11, q21) [m];  mu : () friction;  K : cone edges (static)
    mode : "paper" (eq. 28, the cone capped by the hull faces of Theorem 3's edge maxima:
           2K-2 rows), "triples" (eq. 28 as printed: a cap plane through every triple of
           tips, K + C(K,3) rows) or "exact" (|JT f| <= τ_max: K + 8 rows).
    Traceable (use inside jit/vmap); finger index and K are static.
    """
    if mode not in MODES:
        raise ValueError(f"mode: expected one of {', '.join(repr(m) for m in MODES)}, got {mode!r}")
    K = check_K(K)
    parts = []
    for i in range(4):
        q1 = q_s[i] if i < 2 else jnp.zeros((), contacts_h.dtype)
        parts.append(_one_finger(hand, i, contacts_h[i], normals_h[i], q1, mu, K, mode))
    return FingerConstraints(*(jnp.stack(x) for x in zip(*parts)))


def branch_combinations(valid: np.ndarray) -> np.ndarray:
    """All combinations of valid IK branches, one per finger: (C, 4) int, C <= 4**4.

    valid : (4, 4) bool. Empty (0, 4) when some finger has no valid branch."""
    choices = [np.flatnonzero(valid[i]) for i in range(4)]
    if any(len(c) == 0 for c in choices):
        return np.zeros((0, 4), int)
    return np.array(list(itertools.product(*choices)), int)


def branch_problems(fc: FingerConstraints, combos: np.ndarray, contacts_h, p_m, mg):
    """The force LPs (A_e, b_e, A_f, b_f) of each branch combination: (C, …) batches."""
    combos = np.asarray(combos)
    fingers = np.arange(4)[None, :]
    A_f = np.asarray(fc.A)[fingers, combos]  # (C, 4, R, 3)
    b_f = np.asarray(fc.b)[fingers, combos]
    A_e, b_e = equilibrium_np(np.asarray(contacts_h), np.asarray(p_m), np.asarray(mg))
    C = len(combos)
    return (np.broadcast_to(np.asarray(A_e), (C, 6, 12)), np.broadcast_to(np.asarray(b_e), (C, 6)), A_f, b_f)
