"""The max–min force problem, solved for many grasps at once.

For one grasp the problem is the LP

    V* = max_{f ∈ R^12, V}  V   s.t.  A_e f = b_e,                       (26)
                                   (b_il - a_il·f) / ||a_il|| >= V  ∀ i, l   (34)-(36)

i.e. the largest normalized distance of the finger forces from the planes of their
constraint polyhedra, with the forces in equilibrium. The engine solves it as follows:

1. Rows are normalized (so V is a distance in N) and padding rows (a = 0, b = +inf) masked.
2. The equalities are eliminated exactly: ``f = f0 + N y`` with ``N`` (12, 6) an orthonormal
   null-space basis of ``A_e`` and ``f0`` its least-norm solution (Householder QR of A_eᵀ),
   which leaves an inequality-form LP in w = (y, V) ∈ R^7:  max w_7  s.t.  M w <= c.
   Forces therefore satisfy the equilibrium to rounding error whatever the LP does.
3. A Mehrotra predictor–corrector interior-point method runs on the whole batch, written for
   one grasp and vmapped, with every small linear solve hand-unrolled (XLA then emits
   straight-line vector code instead of one LAPACK call per grasp). Converged grasps are
   frozen; the loop stops when every grasp has converged.
4. A crossover polishes the IPM point to the optimal vertex: the 7 rows with the largest
   duals are solved as equalities and the vertex is accepted only if it is primal and dual
   feasible (a KKT certificate), which makes V exact to rounding on non-degenerate problems.

``converged`` is true only with such a certificate or an IPM duality gap below 1e-9
relative; everything else reports ``converged = False`` (and status 2).

The naive reference is scipy's HiGHS on one grasp at a time (``tests/reference.py``).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxgrasp import (
    _jax,  # noqa: F401  (float64)
    _linalg,
    simplex,
)
from jaxgrasp import _validate as Val
from jaxgrasp.equilibrium import grasp_map, skew

OPTIMAL, UNBOUNDED, NOT_CONVERGED, DEGENERATE = 0, 1, 2, 3
#: Internal: a row with b = +inf but a != 0 (malformed padding). Never returned: solve_margin
#: raises ValueError when any grasp has it.
_BAD_PADDING = -1

MAX_ITERS = 40
#: IPM freezes a grasp at this relative duality gap / residual.
TOL = 1e-10
#: Box on the maximized variable (scaled units): reaching it means "unbounded".
V_CAP = 1e6


class MarginResult(NamedTuple):
    """Result of :func:`solve_margin`; all fields share the batch shape ``…``."""

    margin: jnp.ndarray  #: (…) V* [N]; negative when no admissible force exists, +inf if unbounded
    forces: jnp.ndarray  #: (…, 4, 3) optimal finger forces f_i in Σ_h [N]
    converged: jnp.ndarray  #: (…) bool: V* certified to ~1e-9 relative
    status: jnp.ndarray  #: (…) int32: 0 optimal, 1 unbounded, 2 not converged, 3 degenerate A_e
    duals: jnp.ndarray  #: (…, 4, R) multipliers of the normalized rows (sum to 1 at the optimum)
    iterations: jnp.ndarray  #: (…) int32 IPM iterations used


# ----------------------------------------------------------------------------------------
# Small dense linear algebra, unrolled (one grasp; vmap turns every scalar op into a vector op)


def _sum_minor(x: jnp.ndarray) -> jnp.ndarray:
    """Sum over a short last axis as explicit adds: XLA:CPU reduces a minor axis of length
    3..12 of a batched array several times slower than it adds strided slices."""
    out = x[..., 0]
    for k in range(1, x.shape[-1]):
        out = out + x[..., k]
    return out


def _cholesky_solve(H: jnp.ndarray, rhs_list: list[jnp.ndarray]) -> list[jnp.ndarray]:
    """Solve H x = r for each r in ``rhs_list``; H (n, n) SPD, unrolled Cholesky."""
    n = H.shape[0]
    L = [[None] * n for _ in range(n)]
    for j in range(n):
        s = H[j, j]
        for k in range(j):
            s = s - L[j][k] * L[j][k]
        L[j][j] = jnp.sqrt(jnp.maximum(s, 1e-300))
        inv = 1.0 / L[j][j]
        for i in range(j + 1, n):
            t = H[i, j]
            for k in range(j):
                t = t - L[i][k] * L[j][k]
            L[i][j] = t * inv
    out = []
    for r in rhs_list:
        y = [None] * n
        for i in range(n):
            t = r[i]
            for k in range(i):
                t = t - L[i][k] * y[k]
            y[i] = t / L[i][i]
        x = [None] * n
        for i in reversed(range(n)):
            t = y[i]
            for k in range(i + 1, n):
                t = t - L[k][i] * x[k]
            x[i] = t / L[i][i]
        out.append(jnp.stack(x))
    return out


def _householder(A_e: jnp.ndarray):
    """Householder QR of A_eᵀ (12, 6) = Q R, unrolled, Q kept as its six reflections.

    Returns vs (six unit vectors, lengths 12…7), R (6, 6) upper triangular, rank_ok (bool:
    every |R_kk| is above 1e-10 of the largest entry, i.e. the contacts span a full-rank
    grasp map). Column-wise updates and never forming the full Q measured 2.1× faster than
    updating (12, 6)/(12, 12) arrays in place (less memory traffic per batch element).
    LAPACK's QR is not an option: its custom call wedged XLA:CPU under pmap.
    """
    X = A_e.T
    m, n = X.shape
    cols = [X[:, j] for j in range(n)]
    vs, diag = [], []
    scale = jnp.max(jnp.abs(X)) + 1e-300
    for k in range(n):
        x = cols[k][k:]
        alpha = -jnp.where(x[0] >= 0, 1.0, -1.0) * jnp.sqrt(_sum_minor(x * x))
        v = x.at[0].add(-alpha)
        nv = jnp.sqrt(_sum_minor(v * v))
        v = v / jnp.where(nv > 0, nv, 1.0)
        for j in range(k, n):
            cj = cols[j]
            cols[j] = jnp.concatenate([cj[:k], cj[k:] - 2.0 * v * _sum_minor(v * cj[k:])])
        vs.append(v)
        diag.append(alpha)
    rank_ok = jnp.min(jnp.abs(jnp.stack(diag))) > 1e-10 * scale
    return vs, jnp.stack(cols, axis=1)[:n], rank_ok


def _q_apply(vs, Y: jnp.ndarray) -> jnp.ndarray:
    """Q Y = H_0 H_1 … H_5 Y for Y (12, c)."""
    for k in reversed(range(len(vs))):
        v, Yk = vs[k], Y[k:]
        Y = jnp.concatenate([Y[:k], Yk - 2.0 * v[:, None] * _sum_minor((v[:, None] * Yk).T)[None, :]], 0)
    return Y


def _forward_sub(R, rank_ok, b):
    """u = R^{-T} b (6,), forward substitution."""
    n = R.shape[0]
    u = []
    for i in range(n):
        t = b[i]
        for k in range(i):
            t = t - R[k, i] * u[k]
        u.append(t / jnp.where(rank_ok, R[i, i], 1.0))
    return jnp.stack(u)


def _least_norm(vs, R, rank_ok, b):
    """Least-norm f with A_e f = b, from A_e = Rᵀ Q1ᵀ: f = Q1 R^{-T} b = Q [u; 0]."""
    u = _forward_sub(R, rank_ok, b)
    pad = jnp.zeros((vs[0].shape[0] - u.shape[0],), u.dtype)
    return _q_apply(vs, jnp.concatenate([u, pad])[:, None])[:, 0]


def _householder_nullspace(A_e: jnp.ndarray, b_e: jnp.ndarray, qr=None):
    """Orthonormal null space N (12, 6), least-norm solution f0 (12,) of A_e f = b_e, rank_ok.

    qr : the factors of :func:`_householder` when the caller already has them."""
    vs, R, rank_ok = _householder(A_e) if qr is None else qr
    m, n = A_e.shape[1], R.shape[0]
    u = _forward_sub(R, rank_ok, b_e)
    # One pass of the reflections over [u; 0 | I[:, n:]] gives f0 and N together.
    Y = jnp.concatenate(
        [jnp.concatenate([u, jnp.zeros((m - n,), u.dtype)])[:, None], jnp.eye(m, dtype=u.dtype)[:, n:]], 1
    )
    Y = _q_apply(vs, Y)
    return Y[:, 1:], Y[:, 0], rank_ok


#: Orthonormal basis (4, 3) of the vectors of R^4 whose entries sum to 0 (Helmert's).
_H4 = np.array([[1, 1, 1], [-1, 1, 1], [0, -2, 1], [0, 0, -3]]) / np.sqrt([2.0, 6.0, 12.0])


def _is_grasp_map(A_e: jnp.ndarray) -> jnp.ndarray:
    """True when A_e (6, 12) is [G(p_0) … G(p_3)], G(p) = [I; S(p)] (eq. 26's form)."""
    top = A_e[:3].reshape(3, 4, 3)
    S = A_e[3:].reshape(3, 4, 3).transpose(1, 0, 2)  # (4, 3, 3) the blocks S(p_i)
    eye = jnp.eye(3, dtype=A_e.dtype)
    return jnp.all(top == eye[:, None, :]) & jnp.all(S == -jnp.swapaxes(S, 1, 2))


def _grasp_nullspace(A_e: jnp.ndarray, b_e: jnp.ndarray):
    """:func:`_householder_nullspace` for A_e = [G(p_0) … G(p_3)] (see :func:`_is_grasp_map`),
    by a 3×9 factorization instead of the 6×12 one (solve_margin measured 12 % faster).

    Write f_i = a/2 + Σ_j H4[i, j] g_j (a ∈ R³, g = (g_0, g_1, g_2) ∈ R⁹, H4 orthonormal with
    columns summing to 0), an orthogonal change of variables. The force rows give Σ_i f_i =
    2a = b_F; the moment rows give C g = b_M − S(P) a with q_j = Σ_i H4[i, j] p_i,
    C = [S(q_0) S(q_1) S(q_2)] (3, 9) and P = Σ_i p_i / 2. So the null space is g ∈ null(C)
    (a = 0), orthonormal through H4, and the least-norm solution has the least-norm g.
    Returns N (12, 6), f0 (12,), rank_ok like :func:`_householder_nullspace`.
    """
    dt = A_e.dtype
    S = A_e[3:].reshape(3, 4, 3).transpose(1, 0, 2)  # (4, 3, 3)
    p = jnp.stack([S[:, 2, 1], S[:, 0, 2], S[:, 1, 0]], axis=-1)  # (4, 3)
    H4 = jnp.asarray(_H4, dt)
    q = [sum(H4[i, j] * p[i] for i in range(4)) for j in range(3)]
    C = jnp.concatenate([skew(qj) for qj in q], axis=1)  # (3, 9)
    vs, R, _ = _householder(C)
    # The rank test on the scale of the general factorization (entries of A_e, >= 1).
    scale = jnp.maximum(1.0, jnp.max(jnp.abs(p)))
    rank_ok = jnp.min(jnp.abs(jnp.diagonal(R))) > 1e-10 * scale
    a = 0.5 * b_e[:3]
    P = 0.5 * (p[0] + p[1] + p[2] + p[3])
    u = _forward_sub(R, rank_ok, b_e[3:] - jnp.cross(P, a))
    Y = jnp.concatenate([jnp.concatenate([u, jnp.zeros((6,), dt)])[:, None], jnp.eye(9, dtype=dt)[:, 3:]], 1)
    Y = _q_apply(vs, Y).reshape(3, 3, 7)  # (j, k, ·): g_j's component k
    fN = [sum(H4[i, j] * Y[j] for j in range(3)) for i in range(4)]  # (3, 7) per finger
    F = jnp.concatenate(fN, axis=0)  # (12, 7)
    f0 = F[:, 0] + jnp.tile(0.5 * a, 4)
    return F[:, 1:], f0, rank_ok


# ----------------------------------------------------------------------------------------
# The IPM, one grasp, on the structured LP
#
#     max t   s.t.   Â_i (N_i y) + a_t,r t <= c_r   for every row r of finger i,
#
# i.e. the inequality-form LP in w = (y, t) ∈ R^7 with M = [Â N | a_t]. M is never formed:
# products go through the per-finger blocks Â_i (R, 3) and N_i (3, 6), which halves the
# memory traffic, and Mᵀ D M is assembled from the 3×3 matrices Σ_r d_r â_r â_rᵀ.


class _LP(NamedTuple):
    Ah: jnp.ndarray  # (4, R, 3) normalized rows (0 for masked rows)
    N4: jnp.ndarray  # (4, 3, 6) null-space blocks
    a_t: jnp.ndarray  # (4, R) column of the maximized variable
    c: jnp.ndarray  # (4, R)
    mask: jnp.ndarray  # (4, R) bool
    t_cap: jnp.ndarray  # () upper bound on t (keeps unbounded problems finite)


class _State(NamedTuple):
    y: jnp.ndarray  # (6,)
    t: jnp.ndarray  # ()
    s: jnp.ndarray  # (4, R) slacks
    z: jnp.ndarray  # (4, R) duals
    s_cap: jnp.ndarray  # () slack of t <= t_cap
    z_cap: jnp.ndarray  # ()
    done: jnp.ndarray  # () bool
    it: jnp.ndarray  # () int32


def _Mw(lp: _LP, y, t):
    df = jnp.sum(lp.N4 * y[None, None, :], axis=-1)  # (4, 3)
    return jnp.sum(lp.Ah * df[:, None, :], axis=-1) + lp.a_t * t


def _MTz(lp: _LP, z, z_cap):
    u = jnp.sum(lp.Ah * z[..., None], axis=1)  # (4, 3)
    return jnp.sum(lp.N4 * u[:, :, None], axis=(0, 1)), jnp.sum(lp.a_t * z) + z_cap


def _residuals(lp: _LP, st: _State):
    ry, rt = _MTz(lp, st.z, st.z_cap)
    rt = rt - 1.0  # g = -e_t
    r_p = jnp.where(lp.mask, _Mw(lp, st.y, st.t) + st.s - lp.c, 0.0)
    r_cap = st.t + st.s_cap - lp.t_cap
    return ry, rt, r_p, r_cap


def _normal_matrix(lp: _LP, d, d_cap):
    """Mᵀ diag(d) M (7, 7) from the finger blocks."""
    Ad = lp.Ah * d[..., None]  # (4, R, 3)
    S = jnp.sum(Ad[:, :, :, None] * lp.Ah[:, :, None, :], axis=1)  # (4, 3, 3)
    SN = jnp.sum(S[:, :, :, None] * lp.N4[:, None, :, :], axis=2)  # (4, 3, 6)
    Hyy = jnp.sum(lp.N4[:, :, :, None] * SN[:, :, None, :], axis=(0, 1))  # (6, 6)
    v = jnp.sum(Ad * lp.a_t[..., None], axis=1)  # (4, 3)
    Hyt = jnp.sum(lp.N4 * v[:, :, None], axis=(0, 1))  # (6,)
    Htt = jnp.sum(d * lp.a_t * lp.a_t) + d_cap
    top = jnp.concatenate([Hyy, Hyt[:, None]], axis=1)
    bot = jnp.concatenate([Hyt, Htt[None]])[None, :]
    return jnp.concatenate([top, bot], axis=0)


def _max_step(x, dx, mask):
    ratio = jnp.where((dx < 0) & mask, -x / jnp.where(dx < 0, dx, -1.0), jnp.inf)
    return jnp.min(ratio)


def _gap_ok(lp: _LP, st: _State):
    ry, rt, r_p, r_cap = _residuals(lp, st)
    gap = jnp.sum(jnp.where(lp.mask, st.s * st.z, 0.0)) + st.s_cap * st.z_cap
    return (
        (jnp.maximum(jnp.max(jnp.abs(r_p)), jnp.abs(r_cap)) <= TOL * (1.0 + jnp.max(jnp.abs(lp.c))))
        & (jnp.maximum(jnp.max(jnp.abs(ry)), jnp.abs(rt)) <= TOL)
        & (gap <= TOL * (1.0 + jnp.abs(st.t)))
    )


def _ipm_init(lp: _LP) -> _State:
    m_eff = jnp.sum(lp.mask, dtype=lp.c.dtype) + 1.0
    # w = 0; shift the slacks positive and balance them against uniform duals (Mehrotra).
    s = jnp.where(lp.mask, lp.c, 1.0)
    shift = jnp.maximum(-1.5 * jnp.min(jnp.where(lp.mask, s, jnp.inf)), 0.0) + 0.1
    s = jnp.where(lp.mask, s + shift, 1.0)
    s_cap = lp.t_cap
    z = jnp.where(lp.mask, 1.0 / m_eff, 0.0)
    z_cap = 1.0 / m_eff
    sz = jnp.sum(s * z) + s_cap * z_cap
    sum_s = jnp.sum(jnp.where(lp.mask, s, 0.0)) + s_cap
    sum_z = jnp.sum(z) + z_cap
    s = jnp.where(lp.mask, s + 0.5 * sz / sum_z, 1.0)
    s_cap = s_cap + 0.5 * sz / sum_z
    z = jnp.where(lp.mask, z + 0.5 * sz / sum_s, 0.0)
    z_cap = z_cap + 0.5 * sz / sum_s
    zero = jnp.zeros((), lp.c.dtype)
    return _State(jnp.zeros((6,), lp.c.dtype), zero, s, z, s_cap, z_cap, jnp.asarray(False), jnp.asarray(0, jnp.int32))


def _ipm_step(lp: _LP, st: _State) -> _State:
    """One Mehrotra predictor–corrector step; a converged (done) grasp is left unchanged."""
    mask = lp.mask
    m_eff = jnp.sum(mask, dtype=lp.c.dtype) + 1.0
    s, z = st.s, st.z
    ry, rt, r_p, r_cap = _residuals(lp, st)
    mu = (jnp.sum(jnp.where(mask, s * z, 0.0)) + st.s_cap * st.z_cap) / m_eff
    d = jnp.where(mask, z / s, 0.0)
    d_cap = st.z_cap / st.s_cap
    H = _normal_matrix(lp, d, d_cap)
    H = H + (1e-13 * jnp.trace(H) / 7.0 + 1e-30) * jnp.eye(7, dtype=H.dtype)

    def solve(r_sz, r_sz_cap):
        q = jnp.where(mask, d * r_p - r_sz / s, 0.0)
        q_cap = d_cap * r_cap - r_sz_cap / st.s_cap
        qy, qt = _MTz(lp, q, q_cap)
        rhs = jnp.concatenate([-ry - qy, (-rt - qt)[None]])
        (dw,) = _cholesky_solve(H, [rhs])
        dy, dt = dw[:6], dw[6]
        Mdw = _Mw(lp, dy, dt)
        ds = jnp.where(mask, -r_p - Mdw, 0.0)
        dz = jnp.where(mask, d * (Mdw + r_p) - r_sz / s, 0.0)
        ds_cap = -r_cap - dt
        dz_cap = d_cap * (dt + r_cap) - r_sz_cap / st.s_cap
        return dy, dt, ds, dz, ds_cap, dz_cap

    def steps(ds, dz, ds_cap, dz_cap):
        ap = jnp.minimum(
            _max_step(s, ds, mask), jnp.where(ds_cap < 0, -st.s_cap / jnp.where(ds_cap < 0, ds_cap, -1.0), jnp.inf)
        )
        ad = jnp.minimum(
            _max_step(z, dz, mask), jnp.where(dz_cap < 0, -st.z_cap / jnp.where(dz_cap < 0, dz_cap, -1.0), jnp.inf)
        )
        return ap, ad

    r_sz = jnp.where(mask, s * z, 0.0)
    _, _, ds_a, dz_a, dsc_a, dzc_a = solve(r_sz, st.s_cap * st.z_cap)
    ap, ad = steps(ds_a, dz_a, dsc_a, dzc_a)
    ap, ad = jnp.minimum(ap, 1.0), jnp.minimum(ad, 1.0)
    mu_aff = (
        jnp.sum(jnp.where(mask, (s + ap * ds_a) * (z + ad * dz_a), 0.0))
        + (st.s_cap + ap * dsc_a) * (st.z_cap + ad * dzc_a)
    ) / m_eff
    sigma = jnp.clip((mu_aff / jnp.maximum(mu, 1e-300)) ** 3, 0.0, 1.0)
    r_sz = jnp.where(mask, s * z + ds_a * dz_a - sigma * mu, 0.0)
    r_sz_cap = st.s_cap * st.z_cap + dsc_a * dzc_a - sigma * mu
    dy, dt, ds, dz, ds_cap, dz_cap = solve(r_sz, r_sz_cap)
    ap, ad = steps(ds, dz, ds_cap, dz_cap)
    # One step length for primal and dual: with separate ones the dual residual stalled on
    # ~3 % of the LPs (measured); with a common one on ~0.3 %.
    ap = ad = jnp.minimum(1.0, 0.995 * jnp.minimum(ap, ad))
    new = _State(
        st.y + ap * dy,
        st.t + ap * dt,
        jnp.where(mask, s + ap * ds, 1.0),
        jnp.where(mask, z + ad * dz, 0.0),
        st.s_cap + ap * ds_cap,
        st.z_cap + ad * dz_cap,
        st.done,
        st.it + 1,
    )
    finite = (
        jnp.isfinite(new.t) & jnp.all(jnp.isfinite(new.y)) & jnp.all(jnp.isfinite(new.s)) & jnp.all(jnp.isfinite(new.z))
    )
    hold = st.done | ~finite
    out = jax.tree_util.tree_map(lambda a, b: jnp.where(hold, a, b), st, new)
    return out._replace(done=hold | _gap_ok(lp, out))


def _vertex(Mfull, c, mask, rows, t_ipm, t_cap):
    """Solve the rows ``rows`` (7,) as equalities; (w, z_B, certified)."""
    MB, cB = Mfull[rows], c[rows]
    g = jnp.zeros((7,), c.dtype).at[-1].set(-1.0)
    w = _linalg.solve(MB, cB)
    zB = _linalg.solve(MB.T, -g)
    viol = jnp.max(jnp.where(mask, jnp.sum(Mfull * w[None, :], axis=1) - c, -jnp.inf))
    cscale = 1.0 + jnp.max(jnp.where(mask, jnp.abs(c), 0.0))
    ok = (
        jnp.all(jnp.isfinite(w))
        & jnp.all(jnp.isfinite(zB))
        & jnp.all(mask[rows])
        & (viol <= 1e-9 * cscale)
        & (w[-1] <= t_cap * (1 - 1e-9))
        & (jnp.min(zB) >= -1e-9)
        & (jnp.abs(w[-1] - t_ipm) <= 1e-6 * (1.0 + jnp.abs(t_ipm)))
    )
    return w, zB, ok


def _crossover(lp: _LP, st: _State):
    """Polish the IPM point to an optimal vertex, with a KKT certificate.

    Two candidate bases: the 7 rows with the largest duals, and the 7 with the smallest
    slacks (the IPM's duals can stall on degenerate problems while its primal point is
    right). A vertex is accepted only if it satisfies every row (primal feasible) and its
    multipliers are non-negative (dual feasible). Returns (y, t, z, certified).
    """
    R = lp.c.shape[1]
    m = 4 * R
    Mfull = jnp.concatenate(
        [jnp.sum(lp.Ah[:, :, :, None] * lp.N4[:, None, :, :], axis=2).reshape(m, 6), lp.a_t.reshape(m, 1)], axis=1
    )
    mask = lp.mask.reshape(m)
    c = lp.c.reshape(m)
    _, rows_z = jax.lax.top_k(jnp.where(mask, st.z.reshape(m), -1.0), 7)
    _, rows_s = jax.lax.top_k(jnp.where(mask, -st.s.reshape(m), -jnp.inf), 7)
    w1, z1, ok1 = _vertex(Mfull, c, mask, rows_z, st.t, lp.t_cap)
    w2, z2, ok2 = _vertex(Mfull, c, mask, rows_s, st.t, lp.t_cap)
    w = jnp.where(ok1, w1, w2)
    rows = jnp.where(ok1, rows_z, rows_s)
    zB = jnp.where(ok1, z1, z2)
    ok = ok1 | ok2
    z = jnp.zeros((m,), c.dtype).at[rows].set(zB).reshape(4, R)
    return jnp.where(ok, w[:6], st.y), jnp.where(ok, w[-1], st.t), jnp.where(ok, z, st.z), ok


#: The first pass stops here; the few grasps still running get a second pass of their own.
FIRST_PASS_ITERS = 24
#: Batch sizes of the second pass are multiples of this.
STRAGGLER_BUCKET = 128


def _run_ipm(lp: _LP, st: _State, max_iters: int) -> _State:
    """IPM over a batch (leading axis B); stops when every grasp is done or at max_iters."""
    step = jax.vmap(_ipm_step)

    def cond(carry):
        st_, k = carry
        return (k < max_iters) & ~jnp.all(st_.done)

    def body(carry):
        st_, k = carry
        return step(lp, st_), k + 1

    return jax.lax.while_loop(cond, body, (st, jnp.asarray(0, jnp.int32)))[0]


@jax.jit
def _ipm_first(lp: _LP):
    st = jax.vmap(_ipm_init)(lp)
    return _run_ipm(lp, st, FIRST_PASS_ITERS)


@jax.jit
def _ipm_more(lp: _LP, st: _State):
    return _run_ipm(lp, st, MAX_ITERS)


@jax.jit
def _finish(lp: _LP, st: _State):
    return jax.vmap(_crossover)(lp, st)


#: Pivot budgets of the simplex passes. A chunk's loop runs as long as its slowest LP, and
#: the pivot counts are skewed (measured on the benchmark instances: median 11, p75 14,
#: p90 18, p99 ~50), so a short first pass over everything, then passes that *resume* the LPs
#: still pivoting (compacted into batches of their own, their basis carried over) waste far
#: fewer idle lanes than one long pass. What the passes leave goes to the IPM. Each pass
#: also pays a fixed set-up and certificate (~5 µs an LP), so with the cheaper pivots of
#: the row buckets three passes beat four (13, 10, 40 against 13, 7, 8, 40: 5-9 % faster,
#: interleaved in one process).
SIMPLEX_PIVOTS = (13, 10, 40)


def _simplex_rows(lp: _LP):
    """One LP in the simplex's form: rows M = :class:`simplex.Blocks` (4R rows, then the cap
    t <= t_cap), right-hand side c (4R+1,) and mask (4R+1,)."""
    c = jnp.concatenate([lp.c.reshape(-1), lp.t_cap[None]])
    mask = jnp.concatenate([lp.mask.reshape(-1), jnp.ones((1,), bool)])
    return simplex.Blocks(lp.Ah, lp.N4, lp.a_t), c, mask


def _simplex_pass_core(lp: _LP, start: simplex.Resume, max_pivots: int):
    """One simplex pass. Returns ((y (B,6), t (B,), z (B,4,R), certified, pivots), active, resume)."""
    M, c, mask = jax.vmap(_simplex_rows)(lp)
    cnorm = 1.0 + jnp.max(jnp.where(lp.mask, jnp.abs(lp.c), 0.0), axis=(1, 2))
    res = simplex.solve(M, c, mask, start, cnorm, max_pivots)
    B, R = lp.c.shape[0], lp.c.shape[2]
    out = (res.w[:, :6], res.w[:, 6], res.z[:, :-1].reshape(B, 4, R), res.certified, res.pivots)
    return out, res.active, res.resume


_simplex_pass = jax.jit(_simplex_pass_core, static_argnums=2)


def _take(tree, idx):
    """tree[idx] for every leaf, on the device (numpy gather, then one transfer per leaf)."""
    return jax.tree_util.tree_map(lambda x: jax.device_put(np.asarray(x)[idx]), tree)


def _simplex_passes(run, n: int):
    """Drive the passes of :data:`SIMPLEX_PIVOTS` on the host.

    ``run(idx, start, max_pivots)`` solves the subset ``idx`` (None: all n) from ``start``
    (None: fresh) and returns (out, certified, active, resume) as numpy trees, out's leaves
    with leading axis len(idx). Returns (out, certified) merged over the passes.

    Only ``out`` and ``certified`` are kept for the whole batch (written in place); the
    resume states stay in the last pass's order, with ``rows`` mapping them to the batch.
    """
    first, *more = SIMPLEX_PIVOTS
    out, certified, active, resume = run(None, None, first)
    out = jax.tree_util.tree_map(np.array, out)  # writable copies, merged into in place
    certified = np.array(certified)
    rows = np.arange(n)  # batch index of each row of resume / active / cert
    cert = certified
    for budget in more:
        left = np.flatnonzero(active & ~cert)  # in the last pass's rows
        if not left.size:
            break
        idx = _bucket_idx(left, pow2=True)
        o2, cert, active, resume = run(rows[idx], jax.tree_util.tree_map(lambda x: x[idx], resume), budget)
        rows = rows[idx]
        k = left.size
        dest = rows[:k]
        for a, b in zip(jax.tree_util.tree_leaves(out), jax.tree_util.tree_leaves(o2)):
            a[dest] = b[:k]
        certified[dest] = cert[:k]
        # the padding repeats (rows[k:]) are duplicates of rows[0]: never resumed twice
        active = active.copy()
        active[k:] = False
    return out, certified


def _solve_lp(lp: _LP, w0):
    """Batched LP solve: simplex fast path, IPM + crossover for what it leaves.

    lp leaves have leading axis B; w0 (B, 7) are feasible starting points.
    Returns (y (B,6), t (B,), z (B,4,R), certified (B,), ipm_done (B,), steps (B,)).
    """

    def run(idx, start, budget):
        sub = lp if idx is None else _take(lp, idx)
        start = simplex.fresh(jax.device_put(w0)) if start is None else jax.device_put(start)
        out, active, resume = _host(_simplex_pass(sub, start, budget))
        return out, out[3], active, resume

    (y, t, z, certified, steps), certified = _simplex_passes(run, w0.shape[0])
    out = (y, t, z, certified, np.zeros_like(certified), steps)
    left = np.flatnonzero(~certified)
    if left.size:
        # LPs the simplex did not certify within its budget (long pivot paths, trouble at
        # degenerate vertices) are solved by the interior-point method, in a bucket of their own.
        idx = _bucket_idx(left)
        yi, ti, zi, ci, di, ii = _solve_lp_ipm(_take(lp, idx))
        out = _merge(out, (yi, ti, zi, ci, di, ii + sum(SIMPLEX_PIVOTS)), left)
    return out


def _solve_lp_ipm(lp: _LP):
    """Batched IPM + crossover. lp leaves have leading axis B.

    Returns (y (B,6), t (B,), z (B,4,R), certified (B,), ipm_done (B,), iterations (B,)).
    """
    st = _host(_ipm_first(lp))
    left = np.flatnonzero(~st.done)
    if left.size:
        # Stragglers (degenerate or badly scaled problems) continue in a batch of their own,
        # so that they do not hold the whole batch in the loop.
        idx = _bucket_idx(left)
        take = lambda x: jax.device_put(np.asarray(x)[idx])
        st2 = _ipm_more(jax.tree_util.tree_map(take, lp), jax.tree_util.tree_map(take, st))
        st = _merge(st, _host(st2), left)
    y, t, z, certified = _host(_finish(lp, jax.device_put(st)))
    return y, t, z, certified, st.done, st.it


def _normalize_rows(A_f, b_f):
    nrm = jnp.sqrt(_sum_minor(A_f * A_f))  # (4, R)
    pad = (nrm == 0) | jnp.isinf(b_f)
    safe = jnp.where(pad, 1.0, nrm)
    Ah = jnp.where(pad[..., None], 0.0, A_f / safe[..., None])
    bh = jnp.where(pad, 0.0, b_f / safe)
    return Ah, bh, ~pad


def _margin_lp(A_e, b_e, A_f, b_f, nullspace=_householder_nullspace):
    """One grasp → (_LP in scaled units, N (12, 6), f0 (12,), rank_ok, scale)."""
    Ah, bh, mask = _normalize_rows(A_f, b_f)
    N, f0, rank_ok = nullspace(A_e, b_e)
    c = bh - _sum_minor(Ah * f0.reshape(4, 1, 3))
    # Work in units where |c| <= 1 so that the tolerances are relative.
    scale = jnp.maximum(jnp.max(jnp.where(mask, jnp.abs(c), 0.0)), 1e-3)
    a_t = jnp.where(mask, 1.0, 0.0)
    lp = _LP(Ah, N.reshape(4, 3, 6), a_t, jnp.where(mask, c / scale, 0.0), mask, jnp.asarray(V_CAP, c.dtype))
    return lp, N, f0, rank_ok, scale


_margin_lp_b = jax.jit(jax.vmap(_margin_lp))


@jax.jit
def _margin_start(lp: _LP):
    """A feasible point of every margin LP: f = f0 (y = 0) and V just below the smallest c."""
    B = lp.c.shape[0]
    cmin = jnp.min(jnp.where(lp.mask, lp.c, jnp.inf).reshape(B, -1), axis=1)
    cmin = jnp.where(jnp.isfinite(cmin), cmin, 0.0)
    return jnp.zeros((B, 7), lp.c.dtype).at[:, 6].set(cmin - 1e-3)


@jax.jit
def _margin_result(lp, N, f0, rank_ok, scale, y, t, z, certified, ipm_done, iters):
    B = t.shape[0]
    V = t * scale
    f = f0 + _sum_minor(N * (y * scale[:, None])[:, None, :])
    unbounded = t >= 0.5 * V_CAP
    converged = (certified | ipm_done) & rank_ok & ~unbounded
    status = jnp.where(
        ~rank_ok, DEGENERATE, jnp.where(unbounded, UNBOUNDED, jnp.where(converged, OPTIMAL, NOT_CONVERGED))
    )
    margin = jnp.where(~rank_ok, -jnp.inf, jnp.where(unbounded, jnp.inf, V))
    return MarginResult(margin, f.reshape(B, 4, 3), converged, status.astype(jnp.int32), z, iters)


def _margin_setup(A_e, b_e, A_f, b_f):
    """The batch's LPs (:func:`_margin_lp`) and the padding-contract flag (B,): a row with
    b = +inf but a != 0. The flag is computed here, in the same pass over A_f as the row
    norms, rather than by numpy on the host (a 5 ms pass per 10k grasps)."""
    # Grasp-map equilibria (the pipeline's, eq. 26) take the cheaper structured null space;
    # any other A_e in the batch sends the whole batch through the general one.
    structured = jnp.all(jax.vmap(_is_grasp_map)(A_e))
    general = lambda args: jax.vmap(_margin_lp)(*args)
    grasp = lambda args: jax.vmap(functools.partial(_margin_lp, nullspace=_grasp_nullspace))(*args)
    built = jax.lax.cond(structured, grasp, general, (A_e, b_e, A_f, b_f))
    bad = jnp.any(jnp.isinf(b_f) & jnp.any(A_f != 0, axis=-1), axis=(1, 2))
    return built, bad


def _margin_pass(built, bad, start, max_pivots: int):
    """Simplex pass and result for a batch built by :func:`_margin_setup`.

    start: None (a fresh start at f = f0) or a previous pass's :class:`simplex.Resume`."""
    lp, N, f0, rank_ok, scale = built
    if start is None:
        start = simplex.fresh(_margin_start.__wrapped__(lp))
    (y, t, z, certified, steps), active, resume = _simplex_pass_core(lp, start, max_pivots)
    res = _margin_result.__wrapped__(lp, N, f0, rank_ok, scale, y, t, z, certified, jnp.zeros_like(certified), steps)
    res = res._replace(status=jnp.where(bad, _BAD_PADDING, res.status))
    return res, certified, active, resume


@functools.cache
def _margin_fast(max_pivots: int, parallel: bool, resume: bool):
    """Set-up, then a simplex pass: two programs (jitted, or pmapped across CPU devices), the
    set-up's outputs staying on the devices. One fused program was measured 5-7 ms slower
    per 5,120 LPs than the two (XLA:CPU schedules the fused one worse)."""
    wrap = jax.pmap if parallel else jax.jit
    setup = _margin_setup_fns[parallel]
    if resume:
        pas = wrap(functools.partial(_margin_pass, max_pivots=max_pivots))
        return lambda A_e, b_e, A_f, b_f, start: pas(*setup(A_e, b_e, A_f, b_f), start)
    pas = wrap(lambda built, bad: _margin_pass(built, bad, None, max_pivots))
    return lambda A_e, b_e, A_f, b_f: pas(*setup(A_e, b_e, A_f, b_f))


_margin_setup_fns = {False: jax.jit(_margin_setup), True: jax.pmap(_margin_setup)}


def _on_devices(make, arrays, B):
    """Run a batch function on all local CPU devices (one per core, see :mod:`jaxgrasp._jax`)
    by splitting the batch, or on the default device when that does not apply."""
    devs = jax.local_devices()
    nd = len(devs)
    if nd > 1 and devs[0].platform == "cpu" and B % (nd * simplex.CHUNK) == 0:
        split = jax.tree_util.tree_map(lambda a: np.asarray(a).reshape((nd, B // nd) + a.shape[1:]), arrays)
        out = _host(make(True)(*split))
        return jax.tree_util.tree_map(lambda x: x.reshape((B,) + x.shape[2:]), out)
    return _host(make(False)(*arrays))


def _solve_margin_flat(A_e, b_e, A_f, b_f) -> MarginResult:
    B = A_e.shape[0]
    inputs = (A_e, b_e, A_f, b_f)

    def run(idx, start, budget):
        if idx is None:
            return _on_devices(lambda par: _margin_fast(budget, par, False), inputs, B)
        sub = [np.asarray(a)[idx] for a in inputs]
        return _on_devices(lambda par: _margin_fast(budget, par, True), (*sub, start), idx.size)

    res, certified = _simplex_passes(run, B)
    if (res.status == _BAD_PADDING).any():
        raise _PaddingError
    left = np.flatnonzero(~certified)
    if left.size:
        # What the simplex did not certify within its pivot budget: the IPM, in a bucket of its own.
        idx = _bucket_idx(left)
        sub_in = [jax.device_put(np.asarray(a)[idx]) for a in inputs]
        lp, N, f0, rank_ok, scale = _margin_lp_b(*sub_in)
        y, t, z, cert, done, it = _solve_lp_ipm(lp)
        sub = _margin_result(lp, N, f0, rank_ok, scale, y, t, z, cert, done, it + sum(SIMPLEX_PIVOTS))
        res = _merge(res, _host(sub), left)
    return res


#: Largest batch solved in one go (a bucket size); larger ones are sliced.
MAX_SLICE = 16384


def bucket_size(n: int, minimum: int = 256) -> int:
    """Batch sizes are padded up to these buckets so repeated calls reuse compiled code:
    ``minimum``, then powers of two up to 4096, then multiples of 2048."""
    if n <= minimum:
        return minimum
    if n <= 4096:
        return 1 << (n - 1).bit_length()
    return -(-n // 2048) * 2048


def _pad_batch(arrays, n, nb, order=None, device: bool = True):
    """Pad the flat batch (n, …) to nb by repeating the first element (a valid problem),
    taking the elements in ``order`` (a permutation of n, or None: as they are).

    Host-side (numpy), then one ``device_put``: eager jnp padding would compile a new small
    program for every batch size. ``device=False`` keeps them on the host (numpy), for a
    caller that places them itself (the split across devices)."""
    idx = None
    if order is not None:
        idx = np.concatenate([order, np.full(nb - n, order[0])]) if nb != n else order
    out = []
    for a in arrays:
        a = np.asarray(a)
        if idx is not None:
            a = a[idx]
        elif nb != n:
            a = np.concatenate([a, np.broadcast_to(a[:1], (nb - n,) + a.shape[1:])], 0)
        a = np.ascontiguousarray(a)
        out.append(jax.device_put(a) if device else a)
    return out


def _row_order(b_f: np.ndarray):
    """A permutation that groups the LPs by how many rows per finger they use, or None.

    The pivot loop runs each chunk of :data:`simplex.CHUNK` LPs on the fewest rows per finger
    that hold its LPs' real rows (:func:`simplex.row_buckets`); sorted, the chunks are
    homogeneous, so LPs with short polyhedra in a batch padded for long ones do not pay for
    the padding. None when every LP falls in the same size (nothing to gain).
    b_f (n, 4, R); padding rows (b = +inf) are masked by the LP.
    """
    R = b_f.shape[-1]
    sizes = simplex.row_buckets(R)
    if len(sizes) == 1:
        return None
    # b = +inf marks padding; a zero row with a finite b counts as used (it is masked by the
    # LP anyway, so keeping it costs only speed). Strided reads of A_f would cost 3x this.
    real = b_f != np.inf
    used = np.max(real.reshape(len(b_f), -1, R).any(axis=1) * np.arange(1, R + 1, dtype=np.int8), axis=1)
    k = np.searchsorted(np.asarray(sizes), used)
    if k.min() == k.max():
        return None
    return np.argsort(k, kind="stable")


def _unpermute(x: np.ndarray, order: np.ndarray) -> np.ndarray:
    """y with y[order] = x (x in the order ``order``)."""
    y = np.empty_like(x)
    y[order] = x
    return y


def _host(tree):
    """Device → host (numpy) for a pytree: merges and slicing then compile nothing."""
    return jax.tree_util.tree_map(np.asarray, tree)


def _bucket_idx(left: np.ndarray, pow2: bool = False) -> np.ndarray:
    """Indices ``left`` padded (repeating the first) to a multiple of STRAGGLER_BUCKET, or
    (pow2) to :func:`bucket_size` — fewer distinct shapes, for subsets that can be large."""
    nb = (
        bucket_size(left.size, minimum=STRAGGLER_BUCKET)
        if pow2
        else -(-left.size // STRAGGLER_BUCKET) * STRAGGLER_BUCKET
    )
    return np.concatenate([left, np.full(nb - left.size, left[0])])


def _merge(full, part, left):
    """full[left] = part[:len(left)] for every leaf (numpy, in place on copies)."""

    def put(a, b):
        a = np.array(a)
        a[left] = np.asarray(b)[: left.size]
        return a

    return jax.tree_util.tree_map(put, full, part)


def _flatten(lead, *arrays_core):
    """Broadcast each (array, core ndim) to the batch shape ``lead`` and flatten it: (n, *core)."""
    out = []
    for a, c in arrays_core:
        core = a.shape[a.ndim - c :]
        out.append(np.broadcast_to(a, lead + core).reshape((-1,) + core))
    return out


class _PaddingError(Exception):
    """Raised inside the solve when a grasp breaks the padding contract (see _check_padding)."""


def _check_padding(A_f, b_f) -> None:
    """b = +inf only on padding rows (a = 0): numpy, with the index of the first offender."""
    inf_b = np.broadcast_to(b_f == np.inf, np.broadcast_shapes(A_f.shape[:-1], b_f.shape))
    if not ((A_f != 0) & inf_b[..., None]).any():  # elementwise: no length-3 reduction
        return
    bad = inf_b & np.any(np.broadcast_to(A_f, inf_b.shape + (3,)) != 0, axis=-1)
    if bad.any():
        raise ValueError(
            f"b_f: +inf on a row whose a is not zero at index {np.argwhere(bad)[0].tolist()} (padding rows are a = 0, b = +inf)"
        )


def _check_margin_inputs(A_e, b_e, A_f, b_f, padding: bool = True):
    """The boundary checks of solve_margin / disturbance_resistance. ``padding=False`` leaves
    the b = +inf rows to the caller (solve_margin checks them on the device)."""
    A_e = Val.as_float_array("A_e", A_e, (6, 12))
    b_e = Val.as_float_array("b_e", b_e, (6,))
    A_f = Val.as_float_array("A_f", A_f, (4, None, 3))
    b_f = Val.as_float_array("b_f", b_f, (4, None), allow_posinf=True)
    if A_f.shape[-2] != b_f.shape[-1]:
        raise ValueError(f"A_f has {A_f.shape[-2]} rows per finger but b_f has {b_f.shape[-1]}")
    # Padding rows are (a = 0, b = +inf). Only the rows with b < 0 (few) are gathered: numpy
    # reduces over a length-3 axis of the whole A_f ~20x slower. (No BLAS product here
    # either: it leaves OpenBLAS threads spinning on the cores the solve is about to use,
    # measured +30 ms.)
    if b_f.size and b_f.min() < 0:
        neg = np.broadcast_to(b_f < 0, np.broadcast_shapes(A_f.shape[:-1], b_f.shape))
        zero = ~np.any(np.broadcast_to(A_f, neg.shape + (3,))[neg] != 0, axis=-1)
        if zero.any():
            raise ValueError("A_f/b_f: a zero row with b < 0 can never be satisfied (padding rows are a = 0, b = +inf)")
    if padding:
        _check_padding(A_f, b_f)
    lead = Val.batch_shape({"A_e": A_e.shape[:-2], "b_e": b_e.shape[:-1], "A_f": A_f.shape[:-3], "b_f": b_f.shape[:-2]})
    return A_e, b_e, A_f, b_f, lead


def solve_margin(A_e, b_e, A_f, b_f) -> MarginResult:
    """Max–min normalized distance of the finger forces from their polyhedra (paper (34)-(36)).

    Problem (per grasp)::

        V* = max_{f, V} V  s.t.  A_e f = b_e,  (b_il - a_il·f)/||a_il|| >= V  for all rows.

    A_e : (…, 6, 12) equilibrium matrix (26);   b_e : (…, 6)
    A_f : (…, 4, R, 3) polyhedron rows per finger; b_f : (…, 4, R)
    A padding row has a = 0 and b = +inf. Leading shapes broadcast.

    Returns :class:`MarginResult` of numpy arrays. Batches are padded to bucketed sizes
    (:func:`bucket_size`) so that repeated calls of similar size do not recompile.
    Raises ValueError on NaN/inf input, mismatched shapes or malformed padding rows.
    """
    A_e, b_e, A_f, b_f, lead = _check_margin_inputs(A_e, b_e, A_f, b_f, padding=False)
    try:
        return _solve_margin_checked(A_e, b_e, A_f, b_f, lead)
    except _PaddingError:
        _check_padding(A_f, b_f)  # raises, naming the first offending row
        raise ValueError("b_f: +inf on a row whose a is not zero (padding rows are a = 0, b = +inf)") from None


def _solve_margin_checked(A_e, b_e, A_f, b_f, lead) -> MarginResult:
    flat = _flatten(lead, (A_e, 2), (b_e, 1), (A_f, 3), (b_f, 2))
    n = flat[0].shape[0]
    parts = []
    # Large batches go through in slices: same throughput, bounded working memory.
    for lo in range(0, n, MAX_SLICE):
        sl = [a[lo : lo + MAX_SLICE] for a in flat]
        k = sl[0].shape[0]
        order = _row_order(sl[3])
        res = _solve_margin_flat(*_pad_batch(sl, k, bucket_size(k), order, device=False))
        res = jax.tree_util.tree_map(lambda x: x[:k], res)
        if order is not None:  # back to the caller's order
            res = jax.tree_util.tree_map(lambda x: _unpermute(x, order), res)
        parts.append(res)
    res = parts[0] if len(parts) == 1 else jax.tree_util.tree_map(lambda *xs: np.concatenate(xs, 0), *parts)
    return jax.tree_util.tree_map(lambda x: x.reshape(lead + x.shape[1:]), res)


# ----------------------------------------------------------------------------------------
# Exact disturbance resistance: one LP per grasp and direction


class Resistance(NamedTuple):
    """Result of :func:`disturbance_resistance`."""

    resist: jnp.ndarray  #: (…, D) largest disturbance force along each direction [N]
    resist_min: jnp.ndarray  #: (…) minimum over the directions [N]
    directions: jnp.ndarray  #: (D, 3) unit directions in Σ_h
    converged: jnp.ndarray  #: (…) bool: every direction's LP certified


def default_directions() -> np.ndarray:
    """The 26 directions of a cube's faces, edges and corners (unit, (26, 3)).

    Symmetric, deterministic, and it contains ±Y_h, the gravity axis of a pick."""
    d = np.array(
        [(i, j, k) for i in (-1, 0, 1) for j in (-1, 0, 1) for k in (-1, 0, 1) if (i, j, k) != (0, 0, 0)], float
    )
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def _resistance_lps(A_e, b_e, A_f, b_f, p_m, U):
    """One grasp, D directions → D LPs: max t s.t. A_e f = b_e - G(p_m) u t, A_f f <= b_f."""
    Ah, bh, mask = _normalize_rows(A_f, b_f)
    vs, R, rank_ok = _householder(A_e)
    N, f0, _ = _householder_nullspace(A_e, b_e, (vs, R, rank_ok))
    c = jnp.where(mask, bh - jnp.sum(Ah * f0.reshape(4, 1, 3), axis=-1), 0.0)
    scale = jnp.maximum(jnp.max(jnp.abs(c)), 1e-3)
    G = grasp_map(p_m)

    def one(u):
        f_u = _least_norm(vs, R, rank_ok, -(G @ u))
        a_t = jnp.where(mask, jnp.sum(Ah * f_u.reshape(4, 1, 3), axis=-1), 0.0)
        return _LP(Ah, N.reshape(4, 3, 6), a_t, c / scale, mask, jnp.asarray(V_CAP, c.dtype))

    return jax.vmap(one)(U), rank_ok, scale


@jax.jit
def _resistance_problems(A_e, b_e, A_f, b_f, p_m, U):
    lps, rank_ok, scale = jax.vmap(_resistance_lps, in_axes=(0, 0, 0, 0, 0, None))(A_e, b_e, A_f, b_f, p_m, U)
    B, D = lps.c.shape[:2]
    flat = jax.tree_util.tree_map(lambda x: x.reshape((B * D,) + x.shape[2:]), lps)
    return flat, rank_ok, scale


def disturbance_resistance(A_e, b_e, A_f, b_f, p_m, directions=None) -> Resistance:
    """Largest disturbance force at the centre of mass that the grasp resists, per direction.

    Problem (per grasp and unit direction u)::

        t*(u) = max_{f, t} t  s.t.  A_e f = b_e - G(p_m) u t,   A_f f <= b_f

    i.e. admissible finger forces (raw polyhedron rows) balance gravity plus a force t·u at
    p_m. Where the grasp cannot hold the object at all (no admissible force at t = 0) the
    resistance is reported as 0.

    A_e (…, 6, 12), b_e (…, 6), A_f (…, 4, R, 3), b_f (…, 4, R), p_m (…, 3) in Σ_h;
    directions (D, 3), default :func:`default_directions` (26).
    """
    A_e, b_e, A_f, b_f, lead = _check_margin_inputs(A_e, b_e, A_f, b_f)
    p_m = Val.as_float_array("p_m", p_m, (3,))
    lead = Val.batch_shape({"A_e..b_f": lead, "p_m": p_m.shape[:-1]})
    U = (
        default_directions()
        if directions is None
        else Val.as_float_array("directions", directions, (3,)).reshape(-1, 3)
    )
    nrm = np.linalg.norm(U, axis=1)
    if (nrm < 1e-9).any():
        raise ValueError("directions: zero-length direction")
    U = U / nrm[:, None]
    flat = _flatten(lead, (A_e, 2), (b_e, 1), (A_f, 3), (b_f, 2), (p_m, 1))
    n, D = flat[0].shape[0], U.shape[0]
    nb = bucket_size(n, minimum=8)  # (resistance LPs are n·D: keep n small)
    padded = _pad_batch(flat, n, nb)
    # The margin LP first: its optimal forces are a feasible start (t = 0) of every
    # direction's LP whenever the grasp holds the object at all (V* >= 0).
    lp_m, _, _, _, _ = _margin_lp_b(*padded[:4])
    y_m, t_m, _, cert_m, done_m, _ = _solve_lp(lp_m, _margin_start(lp_m))
    holds = t_m >= 0
    lps, rank_ok, scale = _host(_resistance_problems(*padded, jax.device_put(U)))
    w0 = np.repeat(np.concatenate([y_m, np.zeros((nb, 1))], axis=1), D, axis=0)
    keep = np.flatnonzero(np.repeat(holds, D))
    t = np.zeros(nb * D)
    ok = np.zeros(nb * D, bool)
    if keep.size:
        kb = bucket_size(keep.size, minimum=128)
        idx = np.concatenate([keep, np.full(kb - keep.size, keep[0])])
        sub = jax.tree_util.tree_map(lambda x: jax.device_put(x[idx]), lps)
        _, t_k, _, cert_k, done_k, _ = _solve_lp(sub, jax.device_put(w0[idx]))
        t[keep] = t_k[: keep.size]
        ok[keep] = (cert_k | done_k)[: keep.size]
    sc = np.repeat(scale, D)
    t = (t * sc).reshape(nb, D)
    hit_cap = t >= 0.5 * V_CAP * sc.reshape(nb, D)
    ok = ok.reshape(nb, D) & ~hit_cap
    holds_ok = (cert_m | done_m) & rank_ok
    resist = np.where(holds[:, None], np.where(ok, np.maximum(t, 0.0), 0.0), 0.0)
    conv = holds_ok & np.where(holds, np.all(ok, axis=1), True)
    return Resistance(resist[:n].reshape(lead + (D,)), resist.min(axis=1)[:n].reshape(lead), U, conv[:n].reshape(lead))
