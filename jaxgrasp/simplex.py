"""Batched primal simplex for the inequality-form LP  max w[-1]  s.t.  M w <= c  (w ∈ R^7).

The fast path of the engine's force LPs (:mod:`jaxgrasp._fallback` drives it, the IPM of
:mod:`jaxgrasp._ipm` takes what it leaves). The LP has only 7 variables and ~60 rows, so a
vertex method is far cheaper per step than an interior-point iteration: a pivot costs one
product M·d (7×m, through the factored :class:`Blocks`) and a rank-one update of the 7×7
basis inverse, against the IPM's normal matrix (7×7×m) and several products.

* Phase 0 starts from a feasible point with seven *virtual* rows e_j·w = w0_j (basis inverse
  = I) and pivots each of them out, moving so that the objective never decreases, until the
  basis is made of real rows (a vertex).
* Phase 1 picks the leaving row by steepest edge: among the basic rows with a negative
  multiplier, the one whose edge raises the objective fastest per unit length; the first
  row hit along the edge enters (ratio test). Phase 0 uses the same rate among the virtual
  rows.
* The right-hand side is perturbed by ~1e-11 relative (random, fixed seed) so that
  degenerate vertices, common in max–min problems, do not make the method cycle; the final
  vertex is recomputed from the unperturbed data and certified by the caller (KKT check).

Written for one LP and vmapped; a grasp whose loop has finished is frozen. Grasps that do
not finish within the pivot budget are handed back uncertified (the caller falls back to
the IPM for them). A pass stops at its pivot budget and hands back a :class:`Resume` per LP,
so the caller can continue just the unfinished LPs in a compacted batch.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxgrasp import _jax  # noqa: F401  (float64)

N_VAR = 7


class Blocks(NamedTuple):
    """The constraint matrix M (4R+1, 7) of the grasp LPs, kept in factored form.

    Row r = i·R + j is [Â_ij N_i, a_t,ij] (finger i's normalized polyhedron row times its
    null-space block); the last row is the cap t <= t_cap, i.e. e_7. Products go through
    the blocks: M d costs 4·3·6 + 4R·3 multiplies and reads 2.5 kB, against 7(4R+1) and
    4.5 kB for the dense M, and the simplex is bound by that memory traffic.
    """

    Ah: jnp.ndarray  # (4, R, 3)
    N4: jnp.ndarray  # (4, 3, 6)
    a_t: jnp.ndarray  # (4, R)


def _matvec(M, d):
    """M d (m,) for a dense M (m, 7) or :class:`Blocks`."""
    if not isinstance(M, Blocks):
        return M @ d
    # Sums over the short axes written out: XLA:CPU reduces a length-3/6 minor axis slowly.
    Nd = sum(M.N4[:, :, k] * d[k] for k in range(6))  # (4, 3)
    Md = sum(M.Ah[:, :, k] * Nd[:, None, k] for k in range(3)) + M.a_t * d[6]  # (4, R)
    return jnp.concatenate([Md.reshape(-1), d[6:7]])


def _rows(M, q):
    """M[q] (…, 7) for integer indices q (…)."""
    if not isinstance(M, Blocks):
        return M[q]
    R = M.Ah.shape[1]
    cap = q >= 4 * R
    qq = jnp.where(cap, 0, q)
    i, j = qq // R, qq % R
    a = jnp.sum(M.Ah[i, j][..., :, None] * M.N4[i], axis=-2)  # (…, 6)
    row = jnp.concatenate([a, M.a_t[i, j][..., None]], axis=-1)
    return jnp.where(cap[..., None], jnp.zeros_like(row).at[..., 6].set(1.0), row)


def _nrows(M) -> int:
    return M.Ah.shape[0] * M.Ah.shape[1] + 1 if isinstance(M, Blocks) else M.shape[0]


class _SState(NamedTuple):
    w: jnp.ndarray  # (7,) current vertex
    s: jnp.ndarray  # (m,) slacks c - M w (perturbed c)
    Binv: jnp.ndarray  # (7, 7) inverse of the basis matrix (rows = basic constraints)
    basis: jnp.ndarray  # (7,) int32 row index per basis position, -1 = virtual row
    in_basis: jnp.ndarray  # (m,) bool
    done: jnp.ndarray  # () bool: optimal vertex reached
    failed: jnp.ndarray  # () bool: unbounded edge or numerical trouble
    pivots: jnp.ndarray  # () int32


class Resume(NamedTuple):
    """Where a pass left an LP: enough to continue it in a later pass (batched: leading B)."""

    w: jnp.ndarray  # (7,) current point (feasible)
    Binv: jnp.ndarray  # (7, 7) basis inverse
    basis: jnp.ndarray  # (7,) int32 row per basis position, -1 = virtual
    pivots: jnp.ndarray  # () int32 pivots so far


def fresh(w0) -> Resume:
    """The start of phase 0 at the feasible points w0 (B, 7): all seven rows virtual.

    Outside a trace the fixed parts are host arrays: eager jnp ops would each compile a small
    program per batch size in every process (none of them reaches the persistent cache)."""
    B = w0.shape[0]
    xp = jnp if isinstance(w0, jax.core.Tracer) else np
    return Resume(
        w0,
        xp.broadcast_to(xp.eye(N_VAR, dtype=w0.dtype), (B, N_VAR, N_VAR)),
        xp.full((B, N_VAR), -1, xp.int32),
        xp.zeros((B,), xp.int32),
    )


def init(M, c, mask, r: Resume) -> _SState:
    """M (m, 7) or :class:`Blocks`, c (m,), mask (m,) bool; r a feasible point (M w <= c on
    masked rows) with its basis. The slacks are recomputed from the data, so a resumed LP
    does not carry the drift of the incremental updates."""
    m = _nrows(M)
    s = jnp.where(mask, c - _matvec(M, r.w), jnp.inf)
    in_basis = jnp.zeros((m,), bool).at[jnp.where(r.basis >= 0, r.basis, m)].set(True, mode="drop")
    return _SState(r.w, s, r.Binv, r.basis, in_basis, jnp.asarray(False), jnp.asarray(False), r.pivots)


def pivot(M, mask, st: _SState, tol: float = 1e-12) -> _SState:
    """One simplex pivot (or a no-op for a finished LP).

    Written with one-hot selections instead of dynamic gathers and scatters: under vmap
    those become generic batched gather/scatter kernels, which XLA:CPU runs several times
    slower than the equivalent elementwise selects on these 7- and m-vectors.
    """
    Binv = st.Binv
    n = N_VAR
    iota = jnp.arange(n)
    z = Binv[n - 1, :]  # multipliers of the basic rows: z_B = B^{-T} e_t
    virtual = st.basis < 0
    any_virtual = jnp.any(virtual)
    # Leaving position, by steepest edge: the edge d_p = ∓B^{-1} e_p whose objective rate
    # |z_p| / ||d_p|| is largest (cheap here: 7 column norms), first among the virtual rows
    # while there are any, then among the real rows with z_p < 0.
    sq = Binv * Binv
    dnorm = jnp.sqrt(sum(sq[k] for k in range(n))) + 1e-300
    rate = jnp.abs(z) / dnorm
    p_virtual = jnp.argmax(jnp.where(virtual, rate, -1.0))
    p_real = jnp.argmax(jnp.where(~virtual & (z < -tol), rate, -1.0))
    optimal = ~any_virtual & ~jnp.any(~virtual & (z < -tol))
    p = jnp.where(any_virtual, p_virtual, p_real)
    e_p = iota == p
    z_p = jnp.sum(jnp.where(e_p, z, 0.0))
    col_p = sum(jnp.where(e_p[j], Binv[:, j], 0.0) for j in range(n))  # Binv[:, p]
    # Edge direction d with B d = sign·e_p: relaxing (−) a real row; a virtual row is free,
    # so we go whichever way does not decrease the objective (Δt = sign·z_p).
    sign = jnp.where(any_virtual & (z_p > 0), 1.0, -1.0)
    d = sign * col_p
    Md = _matvec(M, d)
    blocking = mask & ~st.in_basis & (Md > 1e-14 * (1.0 + jnp.max(jnp.abs(Md))))
    ratio = jnp.where(blocking, jnp.maximum(st.s, 0.0) / jnp.where(blocking, Md, 1.0), jnp.inf)
    q = jnp.argmin(ratio)
    alpha = jnp.min(ratio)
    unbounded = ~jnp.isfinite(alpha)
    alpha = jnp.where(unbounded, 0.0, alpha)
    # Sherman–Morrison: replace basis row p by a = M[q].
    a = _rows(M, q)
    u = sum(a[k] * Binv[k] for k in range(n))  # a @ Binv, (7,)
    piv = jnp.sum(jnp.where(e_p, u, 0.0))
    ok_piv = jnp.abs(piv) > 1e-12
    Binv_new = Binv - col_p[:, None] * ((u - e_p.astype(u.dtype)) / jnp.where(ok_piv, piv, 1.0))[None, :]
    old_row = jnp.sum(jnp.where(e_p, st.basis, 0))
    rows_m = jnp.arange(st.s.shape[0])
    in_basis = (st.in_basis | (rows_m == q)) & ~((rows_m == old_row) & (old_row >= 0))
    new = _SState(
        st.w + alpha * d,
        st.s - alpha * Md,
        Binv_new,
        jnp.where(e_p, q.astype(jnp.int32), st.basis),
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
    active: jnp.ndarray  # (B,) bool: still pivoting when the budget ran out (resumable)
    resume: Resume  # (B, …) the state to continue from


#: LPs per chunk: a chunk's data (~4.5 kB per LP) stays in the L2 cache through its pivots,
#: and a slow LP holds up only its own chunk (bench/README.md, "The engine", has the figures).
CHUNK = 128


def solve(M, c, mask, start: Resume, cnorm, max_pivots: int, key_seed: int = 0) -> SimplexResult:
    """Batched: M (B, m, 7) or :class:`Blocks` (B, …), c (B, m), mask (B, m), start (B, …)
    feasible starts (:func:`fresh` or a previous pass's ``resume``); the budget
    ``max_pivots`` is per pass. B must be a multiple of :data:`CHUNK`, or smaller.

    cnorm (B,) is the size of the data (1 + max |c| over the real rows, excluding any box
    row on the objective): the perturbation and the feasibility tolerance are relative to it.

    Only the pivot loop runs chunk by chunk (its working set stays in L2); the set-up and
    the final certificate run over the whole batch, as fewer, larger XLA kernels.
    """
    B, m = c.shape
    ch = min(CHUNK, B)
    if B % ch:
        raise ValueError(f"batch {B} is not a multiple of the simplex chunk {ch}")
    # Deterministic tiny perturbation against cycling at degenerate vertices.
    eps = jax.random.uniform(jax.random.PRNGKey(key_seed), (m,), c.dtype, 1e-11, 2e-11)
    c_pert = c + eps[None, :] * cnorm[:, None]
    st = jax.vmap(init)(M, c_pert, mask, start)
    split = lambda x: x.reshape((B // ch, ch) + x.shape[1:])
    merge = lambda x: x.reshape((B,) + x.shape[2:])
    chunks = jax.tree_util.tree_map(split, (M, mask, st))
    st = jax.tree_util.tree_map(merge, jax.lax.map(lambda a: _chunk_loop_jit(*a, max_pivots), chunks))
    return _certify(M, c, mask, cnorm, st)


def row_buckets(R: int) -> tuple[int, ...]:
    """Rows per finger the pivot loop may run a chunk with (ascending, the last is R).

    A pivot's cost grows with the rows it scans, and padding rows (masked: a = 0, b = +inf) at the end
    of every finger can be cut off without changing a pivot. So a chunk whose LPs all end
    their fingers' real rows by R_k runs the loop on the first R_k rows. At most three
    shorter sizes (multiples of 4), so the compiled loop has at most four variants.
    """
    shorter = [r for r in (4, 8, 12, 16, 24, 32, 48, 64, 96, 128) if r < R]
    return tuple(shorter[-3:]) + (R,)


def _chunk_loop(M, mask, st: _SState, max_pivots: int) -> _SState:
    """:func:`_pivot_loop` for one chunk, on the fewest rows per finger that hold all of its
    LPs' real rows (see :func:`row_buckets`; dense M: all rows)."""
    if not isinstance(M, Blocks):
        return _pivot_loop(M, mask, st, max_pivots)
    C, F, R = M.a_t.shape
    sizes = row_buckets(R)
    if len(sizes) == 1:
        return _pivot_loop(M, mask, st, max_pivots)
    real = mask[:, : F * R].reshape(C, F, R)
    used = jnp.max(jnp.where(jnp.any(real, axis=(0, 1)), jnp.arange(1, R + 1), 0))  # rows in use
    k = jnp.sum(used > jnp.asarray(sizes[:-1]))  # the first size >= used
    branches = [functools.partial(_pivot_loop_rows, R_k=r, max_pivots=max_pivots) for r in sizes]
    return jax.lax.switch(k, branches, M, mask, st)


# Jitted inside the traced pass: a chunk has the same shapes whatever the batch size, so its
# pivot loops (four row-bucket variants) are traced once per process and reused by every
# batch size's pass, instead of once per pass program (tracing is paid in every process).
_chunk_loop_jit = jax.jit(_chunk_loop)


def _pivot_loop_rows(M, mask, st: _SState, R_k: int, max_pivots: int) -> _SState:
    """Run the chunk's pivots on the first R_k rows of every finger (rows R_k.. are masked
    for every LP in the chunk: they never block, never enter, and keep their slacks)."""
    C, F, R = M.a_t.shape
    if R_k == R:
        return _pivot_loop(M, mask, st, max_pivots)
    cap, cap_k = F * R, F * R_k

    def cut(x):  # (C, F·R + 1) -> (C, F·R_k + 1)
        return jnp.concatenate([x[:, :cap].reshape(C, F, R)[:, :, :R_k].reshape(C, cap_k), x[:, cap:]], axis=1)

    def paste(x_k, x):  # back into the full rows, the cut-off ones unchanged
        body = jnp.concatenate([x_k[:, :cap_k].reshape(C, F, R_k), x[:, :cap].reshape(C, F, R)[:, :, R_k:]], axis=2)
        return jnp.concatenate([body.reshape(C, cap), x_k[:, cap_k:]], axis=1)

    def reindex(q, n_from, r_from, n_to, r_to):  # row numbers (-1: virtual; n: the cap row)
        q_to = jnp.where(q == n_from, n_to, (q // r_from) * r_to + q % r_from)
        return jnp.where(q < 0, q, q_to).astype(q.dtype)

    Mk = Blocks(M.Ah[:, :, :R_k], M.N4, M.a_t[:, :, :R_k])
    st_k = st._replace(s=cut(st.s), in_basis=cut(st.in_basis), basis=reindex(st.basis, cap, R, cap_k, R_k))
    out = _pivot_loop(Mk, cut(mask), st_k, max_pivots)
    return out._replace(
        s=paste(out.s, st.s), in_basis=paste(out.in_basis, st.in_basis), basis=reindex(out.basis, cap_k, R_k, cap, R)
    )


def _pivot_loop(M, mask, st: _SState, max_pivots: int) -> _SState:
    """Pivot a chunk of LPs until all are done or the budget is spent."""
    step = jax.vmap(pivot)

    def cond(carry):
        st_, k = carry
        return (k < max_pivots) & ~jnp.all(st_.done | st_.failed)

    def body(carry):
        st_, k = carry
        return step(M, mask, st_), k + 1

    st, _ = jax.lax.while_loop(cond, body, (st, jnp.asarray(0, jnp.int32)))
    return st


def _certify(M, c, mask, cnorm, st: _SState) -> SimplexResult:
    n = N_VAR
    m = c.shape[1]

    def final(M_, c_, mask_, sc, st_):
        # The vertex and multipliers from the unperturbed data, through the pivots' basis
        # inverse plus one step of iterative refinement (cheaper than two fresh LU solves);
        # the certificate below checks the residuals, so drift in Binv cannot pass unseen.
        rows = jnp.maximum(st_.basis, 0)
        MB = _rows(M_, rows)
        cB = c_[rows]
        e = jnp.zeros((n,), c_.dtype).at[-1].set(1.0)
        Bi = st_.Binv
        w = Bi @ cB
        w = w + Bi @ (cB - MB @ w)
        zB = Bi.T @ e
        zB = zB + Bi.T @ (e - MB.T @ zB)
        res_p = jnp.max(jnp.abs(MB @ w - cB))
        res_d = jnp.max(jnp.abs(MB.T @ zB - e))
        viol = jnp.max(jnp.where(mask_, _matvec(M_, w) - c_, -jnp.inf))
        ok = (
            st_.done
            & ~st_.failed
            & jnp.all(st_.basis >= 0)
            & jnp.all(jnp.isfinite(w))
            & jnp.all(jnp.isfinite(zB))
            & (viol <= 1e-9 * sc)
            & (res_p <= 1e-10 * sc)
            & (res_d <= 1e-10 * (1.0 + jnp.max(jnp.abs(zB))))
            & (jnp.min(zB) >= -1e-9)
        )
        z = jnp.zeros((m,), c_.dtype).at[rows].set(jnp.where(ok, zB, 0.0))
        return w, z, ok

    w, z, ok = jax.vmap(final)(M, c, mask, cnorm, st)
    active = ~(st.done | st.failed)
    return SimplexResult(w, z, ok, st.pivots, active, Resume(st.w, st.Binv, st.basis, st.pivots))
