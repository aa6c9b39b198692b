"""Batched primal simplex for the inequality-form LP  max w[-1]  s.t.  M w <= c  (w ∈ R^7).

This is the fast path of :mod:`jaxgrasp.lp`. The LP has only 7 variables and ~60 rows, so a
vertex method is far cheaper per step than an interior-point iteration: a pivot costs one
product M·d (7×m) and a rank-one update of the 7×7 basis inverse, against the IPM's normal
matrix (7×7×m) and several products.

* Phase 0 starts from a feasible point with seven *virtual* rows e_j·w = w0_j (basis inverse
  = I) and pivots each of them out, moving so that the objective never decreases, until the
  basis is made of real rows (a vertex).
* Phase 1 is Dantzig's rule: the basic row with the most negative multiplier leaves, the
  first row hit along the edge enters.
* The right-hand side is perturbed by ~1e-11 relative (random, fixed seed) so that
  degenerate vertices, common in max–min problems, do not make the method cycle; the final
  vertex is recomputed from the unperturbed data and certified by the caller (KKT check).

Written for one LP and vmapped; a grasp whose loop has finished is frozen. Grasps that do
not finish within the pivot budget are handed back uncertified (the caller falls back to
the IPM for them).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxgrasp import _jax  # noqa: F401  (float64)
from jaxgrasp import _linalg

N_VAR = 7


class _SState(NamedTuple):
    w: jnp.ndarray  # (7,) current vertex
    s: jnp.ndarray  # (m,) slacks c - M w (perturbed c)
    Binv: jnp.ndarray  # (7, 7) inverse of the basis matrix (rows = basic constraints)
    basis: jnp.ndarray  # (7,) int32 row index per basis position, -1 = virtual row
    in_basis: jnp.ndarray  # (m,) bool
    done: jnp.ndarray  # () bool: optimal vertex reached
    failed: jnp.ndarray  # () bool: unbounded edge or numerical trouble
    pivots: jnp.ndarray  # () int32


def init(M, c, mask, w0) -> _SState:
    """M (m, 7), c (m,), mask (m,) bool, w0 (7,) a feasible point (M w0 <= c on masked rows)."""
    m = M.shape[0]
    s = jnp.where(mask, c - M @ w0, jnp.inf)
    return _SState(
        w0,
        s,
        jnp.eye(N_VAR, dtype=M.dtype),
        jnp.full((N_VAR,), -1, jnp.int32),
        jnp.zeros((m,), bool),
        jnp.asarray(False),
        jnp.asarray(False),
        jnp.asarray(0, jnp.int32),
    )


def pivot(M, mask, st: _SState, tol: float = 1e-12) -> _SState:
    """One simplex pivot (or a no-op for a finished LP)."""
    z = st.Binv[N_VAR - 1, :]  # multipliers of the basic rows: z_B = B^{-T} e_t
    virtual = st.basis < 0
    any_virtual = jnp.any(virtual)
    # Leaving position, by steepest edge: the edge d_p = ∓B^{-1} e_p whose objective rate
    # |z_p| / ||d_p|| is largest (cheap here: 7 column norms), first among the virtual rows
    # while there are any, then among the real rows with z_p < 0.
    dnorm = jnp.sqrt(jnp.sum(st.Binv * st.Binv, axis=0)) + 1e-300
    rate = jnp.abs(z) / dnorm
    p_virtual = jnp.argmax(jnp.where(virtual, rate, -1.0))
    p_real = jnp.argmax(jnp.where(~virtual & (z < -tol), rate, -1.0))
    optimal = ~any_virtual & (z[p_real] >= -tol)
    p = jnp.where(any_virtual, p_virtual, p_real)
    # Edge direction d with B d = sign·e_p: relaxing (−) a real row; a virtual row is free,
    # so we go whichever way does not decrease the objective (Δt = sign·z_p).
    sign = jnp.where(any_virtual & (z[p] > 0), 1.0, -1.0)
    d = sign * st.Binv[:, p]
    Md = M @ d
    blocking = mask & ~st.in_basis & (Md > 1e-14 * (1.0 + jnp.max(jnp.abs(Md))))
    ratio = jnp.where(blocking, jnp.maximum(st.s, 0.0) / jnp.where(blocking, Md, 1.0), jnp.inf)
    q = jnp.argmin(ratio)
    alpha = ratio[q]
    unbounded = ~jnp.isfinite(alpha)
    # Sherman–Morrison: replace basis row p by a = M[q].
    a = M[q]
    u = a @ st.Binv  # (7,)
    piv = u[p]
    ok_piv = jnp.abs(piv) > 1e-12
    Binv_new = st.Binv - jnp.outer(st.Binv[:, p], u - jnp.zeros_like(u).at[p].set(1.0)) / jnp.where(ok_piv, piv, 1.0)
    old_row = st.basis[p]
    in_basis = st.in_basis.at[q].set(True)
    in_basis = jnp.where(old_row >= 0, in_basis.at[jnp.maximum(old_row, 0)].set(False), in_basis)
    new = _SState(
        st.w + alpha * d,
        st.s - alpha * Md,
        Binv_new,
        st.basis.at[p].set(q.astype(jnp.int32)),
        in_basis,
        st.done,
        st.failed,
        st.pivots + 1,
    )
    stop = st.done | st.failed
    fail = ~optimal & (unbounded | ~ok_piv)
    out = jax.tree_util.tree_map(lambda x, y: jnp.where(stop | optimal | fail, x, y), st, new)
    return out._replace(done=st.done | optimal, failed=st.failed | fail)


class SimplexResult(NamedTuple):
    w: jnp.ndarray  # (B, 7) vertex recomputed from the unperturbed c
    z: jnp.ndarray  # (B, m) multipliers (zero off the basis)
    certified: jnp.ndarray  # (B,) KKT: primal feasible and z >= 0
    pivots: jnp.ndarray  # (B,)


#: LPs per chunk: a chunk's data (~4.5 kB per LP) stays in the L2 cache through its pivots,
#: and a slow LP holds up only its own chunk. Measured 1.75× faster than one loop over the
#: whole batch on the 2-core development machine.
CHUNK = 128


def solve(M, c, mask, w0, cnorm, max_pivots: int) -> SimplexResult:
    """Batched over chunks of :data:`CHUNK` (B must be a multiple of it, or smaller)."""
    B = M.shape[0]
    ch = min(CHUNK, B)
    if B % ch:
        raise ValueError(f"batch {B} is not a multiple of the simplex chunk {ch}")
    split = lambda x: x.reshape((B // ch, ch) + x.shape[1:])
    out = jax.lax.map(lambda a: _solve_chunk(*a, max_pivots), tuple(split(x) for x in (M, c, mask, w0, cnorm)))
    return jax.tree_util.tree_map(lambda x: x.reshape((B,) + x.shape[2:]), out)


def _solve_chunk(M, c, mask, w0, cnorm, max_pivots: int, key_seed: int = 0) -> SimplexResult:
    """Batched: M (B, m, 7), c (B, m), mask (B, m), w0 (B, 7) feasible starts.

    cnorm (B,) is the size of the data (1 + max |c| over the real rows, excluding any box
    row on the objective): the perturbation and the feasibility tolerance are relative to it.
    """
    B, m, n = M.shape
    # Deterministic tiny perturbation against cycling at degenerate vertices.
    eps = jax.random.uniform(jax.random.PRNGKey(key_seed), (m,), M.dtype, 1e-11, 2e-11)
    c_pert = c + eps[None, :] * cnorm[:, None]
    st = jax.vmap(init)(M, c_pert, mask, w0)
    step = jax.vmap(pivot)

    def cond(carry):
        st_, k = carry
        return (k < max_pivots) & ~jnp.all(st_.done | st_.failed)

    def body(carry):
        st_, k = carry
        return step(M, mask, st_), k + 1

    st, _ = jax.lax.while_loop(cond, body, (st, jnp.asarray(0, jnp.int32)))

    def final(M_, c_, mask_, sc, st_):
        rows = jnp.maximum(st_.basis, 0)
        MB = M_[rows]
        X = _linalg.lu_solve(MB, c_[rows][:, None])
        w = X[:, 0]
        zB = _linalg.solve(MB.T, jnp.zeros((n,), M_.dtype).at[-1].set(1.0))
        viol = jnp.max(jnp.where(mask_, M_ @ w - c_, -jnp.inf))
        ok = (
            st_.done
            & ~st_.failed
            & jnp.all(st_.basis >= 0)
            & jnp.all(jnp.isfinite(w))
            & (viol <= 1e-9 * sc)
            & (jnp.min(zB) >= -1e-9)
        )
        z = jnp.zeros((m,), M_.dtype).at[rows].set(jnp.where(ok, zB, 0.0))
        return w, z, ok

    w, z, ok = jax.vmap(final)(M, c, mask, cnorm, st)
    return SimplexResult(w, z, ok, st.pivots)
