"""The interior-point method with crossover for the engine's structured LP.

The slow, robust path of the force LPs (:mod:`jaxgrasp._fallback` runs the primal simplex
first and sends here only what it leaves uncertified). For one LP, in w = (y, t) ∈ R^7::

    max t   s.t.   Â_i (N_i y) + a_t,r t <= c_r   for every row r of finger i,
                   t <= t_cap,

an inequality-form LP with M = [Â N | a_t] (see :class:`LP`). M is never formed: products
go through the per-finger blocks Â_i (R, 3) and N_i (3, 6), which halves the memory traffic,
and Mᵀ D M is assembled from the 3×3 matrices Σ_r d_r â_r â_rᵀ.

1. A Mehrotra predictor–corrector IPM, written for one LP and vmapped, every small solve
   unrolled (:func:`jaxgrasp._linalg.cholesky_solve`). An LP is frozen once its residuals
   and duality gap are below :data:`TOL` (relative); the first pass stops at
   :data:`FIRST_PASS_ITERS`, and the LPs still running continue in a batch of their own.
2. A crossover polishes the IPM point to an optimal vertex: 7 rows are solved as equalities
   and the vertex is accepted only if it is primal and dual feasible (a KKT certificate),
   which makes t exact to rounding on non-degenerate problems.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxgrasp import (
    _batch,
    _jax,  # noqa: F401  (float64)
    _linalg,
)

#: An LP is frozen at this relative duality gap / residual.
TOL = 1e-10
#: The first pass stops here; the few LPs still running get a second pass of their own.
FIRST_PASS_ITERS = 24
#: Iteration budget of that second pass.
MAX_ITERS = 40


class LP(NamedTuple):
    """One structured LP (batched: a leading axis B on every field), R rows per finger.

    Row r of finger i reads  Ah[i, r]·(N4[i] y) + a_t[i, r] t <= c[i, r]  where mask[i, r];
    masked-out rows (padding) are ignored. Built by :mod:`jaxgrasp.lp` for the margin LP
    (a_t = 1) and the resistance LPs, in scaled units (|c| <= 1).
    """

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


def _Mw(lp: LP, y, t):
    """M w (4, R) for w = (y (6,), t ())."""
    df = jnp.sum(lp.N4 * y[None, None, :], axis=-1)  # (4, 3)
    return jnp.sum(lp.Ah * df[:, None, :], axis=-1) + lp.a_t * t


def _MTz(lp: LP, z, z_cap):
    """Mᵀ z for row multipliers z (4, R) and the cap's z_cap: the y part (6,) and the t part ()."""
    u = jnp.sum(lp.Ah * z[..., None], axis=1)  # (4, 3)
    return jnp.sum(lp.N4 * u[:, :, None], axis=(0, 1)), jnp.sum(lp.a_t * z) + z_cap


def _residuals(lp: LP, st: _State):
    """Dual residuals (y part (6,), t part ()) and primal residuals (rows (4, R), cap ())."""
    ry, rt = _MTz(lp, st.z, st.z_cap)
    rt = rt - 1.0  # g = -e_t
    r_p = jnp.where(lp.mask, _Mw(lp, st.y, st.t) + st.s - lp.c, 0.0)
    r_cap = st.t + st.s_cap - lp.t_cap
    return ry, rt, r_p, r_cap


def _normal_matrix(lp: LP, d, d_cap):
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


def _gap_ok(lp: LP, st: _State):
    ry, rt, r_p, r_cap = _residuals(lp, st)
    gap = jnp.sum(jnp.where(lp.mask, st.s * st.z, 0.0)) + st.s_cap * st.z_cap
    return (
        (jnp.maximum(jnp.max(jnp.abs(r_p)), jnp.abs(r_cap)) <= TOL * (1.0 + jnp.max(jnp.abs(lp.c))))
        & (jnp.maximum(jnp.max(jnp.abs(ry)), jnp.abs(rt)) <= TOL)
        & (gap <= TOL * (1.0 + jnp.abs(st.t)))
    )


def _ipm_init(lp: LP) -> _State:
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


def _ipm_step(lp: LP, st: _State) -> _State:
    """One Mehrotra predictor–corrector step; a converged (done) LP is left unchanged."""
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
        (dw,) = _linalg.cholesky_solve(H, [rhs])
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
    # One step length for primal and dual: with separate ones the dual residual stalls on
    # many more LPs.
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
    """Solve the rows ``rows`` (7,) of Mfull (m, 7) w <= c (m,) as equalities.

    Returns (w (7,), z_B (7,) their multipliers, certified: primal and dual feasible, below
    the cap, and t within 1e-6 of the IPM's t_ipm)."""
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


def _crossover(lp: LP, st: _State):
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


def _run_ipm(lp: LP, st: _State, max_iters: int) -> _State:
    """IPM over a batch (leading axis B); stops when every LP is done or at max_iters."""
    step = jax.vmap(_ipm_step)

    def cond(carry):
        st_, k = carry
        return (k < max_iters) & ~jnp.all(st_.done)

    def body(carry):
        st_, k = carry
        return step(lp, st_), k + 1

    return jax.lax.while_loop(cond, body, (st, jnp.asarray(0, jnp.int32)))[0]


@jax.jit
def _ipm_first(lp: LP):
    st = jax.vmap(_ipm_init)(lp)
    return _run_ipm(lp, st, FIRST_PASS_ITERS)


@jax.jit
def _ipm_more(lp: LP, st: _State):
    return _run_ipm(lp, st, MAX_ITERS)


@jax.jit
def _finish(lp: LP, st: _State):
    """The crossover, and whether the IPM's last point meets :data:`TOL` (an LP is also frozen
    at a step that would turn non-finite, which is no convergence)."""
    return jax.vmap(_crossover)(lp, st), jax.vmap(_gap_ok)(lp, st)


def solve(lp: LP):
    """Batched IPM + crossover. lp: :class:`LP`, leaves with leading axis B (one compile per B).

    Returns numpy (y (B, 6), t (B,), z (B, 4, R), certified (B,): crossover vertex with a
    KKT certificate, ipm_ok (B,): the IPM's last point has its gap and residuals below
    :data:`TOL`, iterations (B,)).
    Where certified is False, (y, t, z) is the IPM's last point: where the next step would have
    left finite values the LP is frozen at its last finite point, with ipm_ok False.
    """
    st = _batch.host(_ipm_first(lp))
    left = np.flatnonzero(~st.done)
    if left.size:
        # Stragglers (degenerate or badly scaled problems) continue in a batch of their own,
        # so that they do not hold the whole batch in the loop.
        idx = _batch.bucket_idx(left, pow2=True, cap=len(st.done))
        st2 = _ipm_more(_batch.take(lp, idx), _batch.take(st, idx))
        st = _batch.merge(st, _batch.host(st2), left)
    (y, t, z, certified), ipm_ok = _batch.host(_finish(lp, jax.device_put(st)))
    return y, t, z, certified, ipm_ok, st.it
