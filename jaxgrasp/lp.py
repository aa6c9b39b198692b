"""The max–min force problem (34)-(36) and the exact disturbance resistance, batched.

For one grasp the margin problem is the LP

    V* = max_{f ∈ R^12, V}  V   s.t.  A_e f = b_e,                       (26)
                                   (b_il - a_il·f) / ||a_il|| >= V  ∀ i, l   (34)-(36)

i.e. the largest normalized distance of the finger forces from the planes of their
constraint polyhedra, with the forces in equilibrium. :func:`solve_margin` solves it for
thousands of grasps at once:

1. Rows are normalized (so V is a distance in N) and padding rows (a = 0, b = +inf) masked.
2. The equalities are eliminated exactly: ``f = f0 + N y`` with ``N`` (12, 6) an orthonormal
   null-space basis of ``A_e`` and ``f0`` its least-norm solution (Householder QR, or for a
   grasp-map A_e a 3×9 factorization: :mod:`jaxgrasp._linalg`), which leaves an
   inequality-form LP in w = (y, V) ∈ R^7:  max w_7  s.t.  M w <= c  (:class:`_ipm.LP`).
   Forces therefore satisfy the equilibrium to rounding error whatever the LP does.
3. The batched primal simplex (:mod:`jaxgrasp.simplex`) solves it in passes, the batch split
   across the CPU devices; each vertex is accepted only with a KKT certificate.
4. What the simplex leaves uncertified goes to the interior-point method with crossover
   (:mod:`jaxgrasp._ipm`); :mod:`jaxgrasp._fallback` is that driver.

``converged`` is true only with a KKT certificate (simplex or crossover) or when the IPM's
last point has its duality gap and residuals below :data:`_ipm.TOL` (1e-10 relative; an IPM
frozen at a step that would turn non-finite has not converged: see :func:`_ipm.solve`);
everything else reports ``converged = False`` (status 2).

:func:`disturbance_resistance` solves, per grasp and direction u, the LP of the largest
force t·u at the centre of mass that admissible finger forces can balance, by the same driver.

Batches are flattened, padded to bucketed sizes and sliced by :mod:`jaxgrasp._batch`. The
naive reference is scipy's HiGHS on one grasp at a time (``tests/reference.py``).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxgrasp import (
    _batch,
    _fallback,
    _ipm,
    _jax,  # noqa: F401  (float64)
    _linalg,
    _validate,
    simplex,
)
from jaxgrasp._batch import MAX_SLICE, bucket_size
from jaxgrasp._ipm import LP
from jaxgrasp.equilibrium import grasp_map

OPTIMAL, UNBOUNDED, NOT_CONVERGED, DEGENERATE = 0, 1, 2, 3
#: Internal: a row with b = +inf but a != 0 (malformed padding). Never returned: solve_margin
#: raises ValueError when any grasp has it.
_BAD_PADDING = -1

#: Box on the maximized variable (scaled units): reaching it means "unbounded".
V_CAP = 1e6


class MarginResult(NamedTuple):
    """Result of :func:`solve_margin` (numpy arrays); all fields share the batch shape ``…``."""

    margin: jnp.ndarray  #: (…) V* [N]; negative when no admissible force exists, +inf if unbounded, -inf degenerate
    forces: jnp.ndarray  #: (…, 4, 3) optimal finger forces f_i in Σ_h [N]
    converged: jnp.ndarray  #: (…) bool: V* certified (KKT certificate, or IPM gap below 1e-10 relative)
    status: jnp.ndarray  #: (…) int32: 0 optimal, 1 unbounded, 2 not converged, 3 degenerate A_e
    duals: jnp.ndarray  #: (…, 4, R) multipliers of the normalized rows (sum to 1 at the optimum)
    #: (…) int32 simplex pivots; for a grasp the IPM solved, the simplex budget (63) plus its iterations
    iterations: jnp.ndarray


# ----------------------------------------------------------------------------------------
# The margin LP


def _normalize_rows(A_f, b_f):
    """One grasp's rows A_f (4, R, 3), b_f (4, R) → unit rows Ah (4, R, 3), bh (4, R) and the
    mask (4, R) of real rows; padding rows (a = 0 or b = +inf) become Ah = 0, bh = 0."""
    nrm = jnp.sqrt(_linalg.sum_minor(A_f * A_f))  # (4, R)
    pad = (nrm == 0) | jnp.isinf(b_f)
    safe = jnp.where(pad, 1.0, nrm)
    Ah = jnp.where(pad[..., None], 0.0, A_f / safe[..., None])
    bh = jnp.where(pad, 0.0, b_f / safe)
    return Ah, bh, ~pad


def _margin_lp(A_e, b_e, A_f, b_f, nullspace=_linalg.householder_nullspace):
    """One grasp → (LP in scaled units, N (12, 6), f0 (12,), rank_ok (), scale ()).

    nullspace: :func:`_linalg.householder_nullspace` (any A_e) or
    :func:`_linalg.grasp_nullspace` (A_e a grasp map). The LP's t is V / scale."""
    Ah, bh, mask = _normalize_rows(A_f, b_f)
    N, f0, rank_ok = nullspace(A_e, b_e)
    c = bh - _linalg.sum_minor(Ah * f0.reshape(4, 1, 3))
    # Work in units where |c| <= 1 so that the tolerances are relative.
    scale = jnp.maximum(jnp.max(jnp.where(mask, jnp.abs(c), 0.0)), 1e-3)
    # a strong float, not jnp.where(mask, 1.0, 0.0): a weak-typed leaf made the passes of
    # these LPs programs apart from those of the resistance LPs (same shapes, strong a_t)
    a_t = mask.astype(c.dtype)
    lp = LP(Ah, N.reshape(4, 3, 6), a_t, jnp.where(mask, c / scale, 0.0), mask, jnp.asarray(V_CAP, c.dtype))
    return lp, N, f0, rank_ok, scale


_margin_lp_b = jax.jit(jax.vmap(_margin_lp))


@jax.jit
def _margin_start(lp: LP):
    """A feasible point w0 (B, 7) of every margin LP: f = f0 (y = 0), V just below the smallest c."""
    B = lp.c.shape[0]
    cmin = jnp.min(jnp.where(lp.mask, lp.c, jnp.inf).reshape(B, -1), axis=1)
    cmin = jnp.where(jnp.isfinite(cmin), cmin, 0.0)
    return jnp.zeros((B, 7), lp.c.dtype).at[:, 6].set(cmin - 1e-3)


@jax.jit
def _margin_result(lp, N, f0, rank_ok, scale, y, t, z, certified, ipm_ok, iters):
    """The batch's :class:`MarginResult` (B, …) from the LP solution (y (B, 6), t (B,), z (B, 4, R))
    in scaled units, with the null space N (B, 12, 6), f0 (B, 12), rank_ok (B,), scale (B,)."""
    B = t.shape[0]
    V = t * scale
    f = f0 + _linalg.sum_minor(N * (y * scale[:, None])[:, None, :])
    unbounded = t >= 0.5 * V_CAP
    converged = (certified | ipm_ok) & rank_ok & ~unbounded
    status = jnp.where(
        ~rank_ok, DEGENERATE, jnp.where(unbounded, UNBOUNDED, jnp.where(converged, OPTIMAL, NOT_CONVERGED))
    )
    margin = jnp.where(~rank_ok, -jnp.inf, jnp.where(unbounded, jnp.inf, V))
    return MarginResult(margin, f.reshape(B, 4, 3), converged, status.astype(jnp.int32), z, iters)


def _margin_setup(A_e, b_e, A_f, b_f):
    """The batch's LPs (:func:`_margin_lp`) and the padding-contract flag (B,): a row with
    b = +inf but a != 0. The flag is computed here, in the same pass over A_f as the row
    norms, rather than by a separate numpy pass on the host.

    Inputs (B, …) as :func:`solve_margin`'s, flat. Returns ((lp, N, f0, rank_ok, scale), bad (B,))."""
    # Grasp-map equilibria (the pipeline's, eq. 26) take the cheaper structured null space;
    # any other A_e in the batch sends the whole batch through the general one.
    structured = jnp.all(jax.vmap(_linalg.is_grasp_map)(A_e))
    general = lambda args: jax.vmap(_margin_lp)(*args)
    grasp = lambda args: jax.vmap(functools.partial(_margin_lp, nullspace=_linalg.grasp_nullspace))(*args)
    built = jax.lax.cond(structured, grasp, general, (A_e, b_e, A_f, b_f))
    bad = jnp.any(jnp.isinf(b_f) & jnp.any(A_f != 0, axis=-1), axis=(1, 2))
    return built, bad


def _margin_pass(built, bad, start, max_pivots):
    """Simplex pass and result for a batch built by :func:`_margin_setup`.

    start: a :class:`simplex.Resume` (the set-up's fresh start, or a previous pass's);
    max_pivots: the budget, an int32 scalar (traced: one program serves every pass).
    Returns (MarginResult (B, …), certified (B,), active (B,), resume), the run of
    :func:`_fallback.simplex_passes`."""
    lp, N, f0, rank_ok, scale = built
    (y, t, z, certified, steps), active, resume = _fallback.simplex_pass_core(lp, start, max_pivots)
    res = _margin_result.__wrapped__(lp, N, f0, rank_ok, scale, y, t, z, certified, jnp.zeros_like(certified), steps)
    res = res._replace(status=jnp.where(bad, _BAD_PADDING, res.status))
    return res, certified, active, resume


def _margin_setup_start(A_e, b_e, A_f, b_f):
    """:func:`_margin_setup` and the fresh simplex start of every LP (f = f0)."""
    built, bad = _margin_setup(A_e, b_e, A_f, b_f)
    return built, bad, simplex.fresh(_margin_start.__wrapped__(built[0]))


@functools.cache
def _margin_fast(parallel: bool, resume: bool):
    """Set-up, then a simplex pass: two programs (jitted, or pmapped across CPU devices), the
    set-up's outputs staying on the devices. Two, not one fused program: XLA:CPU schedules
    the fused one worse. The first pass runs the resume pass's program from the set-up's
    fresh start, and the budget is an argument: a batch size compiles one pass program for
    the first pass and every resumed one. ``resume``: the call takes (A_e, b_e, A_f, b_f,
    start) and sets the batch up again with the same set-up program, whose fresh start (a
    few cheap arrays) it leaves unused: a batch size then compiles one set-up, not two."""
    pas = _margin_pass_fns[parallel]
    setup = _margin_setup_start_fns[parallel]
    if resume:
        return lambda budget: (
            lambda A_e, b_e, A_f, b_f, start: pas(*setup(A_e, b_e, A_f, b_f)[:2], start, np.int32(budget))
        )
    return lambda budget: lambda A_e, b_e, A_f, b_f: pas(*setup(A_e, b_e, A_f, b_f), np.int32(budget))


_margin_setup_start_fns = {False: jax.jit(_margin_setup_start), True: jax.pmap(_margin_setup_start)}
_margin_pass_fns = {False: jax.jit(_margin_pass), True: jax.pmap(_margin_pass, in_axes=(0, 0, 0, None))}


def _solve_margin_flat(A_e, b_e, A_f, b_f) -> MarginResult:
    """:func:`_fallback.solve` on one padded flat batch (B, …) of host arrays; numpy result."""
    B = A_e.shape[0]
    inputs = (A_e, b_e, A_f, b_f)

    def run(idx, start, budget):
        if idx is None:
            res, certified, active, resume = _batch.on_devices(lambda par: _margin_fast(par, False)(budget), inputs, B)
            if (res.status == _BAD_PADDING).any():  # the first pass sees every grasp
                raise _PaddingError
            return res, certified, active, resume
        sub = [np.asarray(a)[idx] for a in inputs]
        return _batch.on_devices(lambda par: _margin_fast(par, True)(budget), (*sub, start), idx.size)

    def ipm(idx):
        # Built again with the general null space, on the default device: few LPs get here.
        lp, N, f0, rank_ok, scale = _margin_lp_b(*_batch.take(list(inputs), idx))
        y, t, z, cert, ipm_ok, it = _ipm.solve(lp)
        return _batch.host(
            _margin_result(lp, N, f0, rank_ok, scale, y, t, z, cert, ipm_ok, it + _fallback.IPM_AFTER_PIVOTS)
        )

    return _fallback.solve(run, B, ipm)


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
    A_e = _validate.as_float_array("A_e", A_e, (6, 12))
    b_e = _validate.as_float_array("b_e", b_e, (6,))
    A_f = _validate.as_float_array("A_f", A_f, (4, None, 3))
    b_f = _validate.as_float_array("b_f", b_f, (4, None), allow_posinf=True)
    if A_f.shape[-2] != b_f.shape[-1]:
        raise ValueError(f"A_f has {A_f.shape[-2]} rows per finger but b_f has {b_f.shape[-1]}")
    # Padding rows are (a = 0, b = +inf). Only the rows with b < 0 (few) are gathered: numpy
    # reduces over a length-3 axis of the whole A_f much more slowly. (No BLAS product here
    # either: it leaves OpenBLAS threads spinning on the cores the solve is about to use.)
    if b_f.size and b_f.min() < 0:
        neg = np.broadcast_to(b_f < 0, np.broadcast_shapes(A_f.shape[:-1], b_f.shape))
        zero = ~np.any(np.broadcast_to(A_f, neg.shape + (3,))[neg] != 0, axis=-1)
        if zero.any():
            raise ValueError("A_f/b_f: a zero row with b < 0 can never be satisfied (padding rows are a = 0, b = +inf)")
    if padding:
        _check_padding(A_f, b_f)
    lead = _validate.batch_shape(
        {"A_e": A_e.shape[:-2], "b_e": b_e.shape[:-1], "A_f": A_f.shape[:-3], "b_f": b_f.shape[:-2]}
    )
    return A_e, b_e, A_f, b_f, lead


def solve_margin(A_e, b_e, A_f, b_f) -> MarginResult:
    """Max–min normalized distance of the finger forces from their polyhedra (paper (34)-(36)).

    Problem (per grasp)::

        V* = max_{f, V} V  s.t.  A_e f = b_e,  (b_il - a_il·f)/||a_il|| >= V  for all rows.

    A_e : (…, 6, 12) equilibrium matrix (26);   b_e : (…, 6)
    A_f : (…, 4, R, 3) polyhedron rows per finger; b_f : (…, 4, R)
    A padding row has a = 0 and b = +inf. Leading shapes broadcast.

    Returns :class:`MarginResult` of numpy arrays. Batches are padded to bucketed sizes
    (:func:`jaxgrasp._batch.batch_bucket`: 16 for a few grasps, on one device; else
    :func:`bucket_size`) so that repeated calls of similar size do not recompile.
    Raises ValueError on NaN/inf input, mismatched shapes or malformed padding rows.
    """
    A_e, b_e, A_f, b_f, lead = _check_margin_inputs(A_e, b_e, A_f, b_f, padding=False)
    try:
        return _solve_margin_checked(A_e, b_e, A_f, b_f, lead)
    except _PaddingError:
        _check_padding(A_f, b_f)  # raises, naming the first offending row
        raise ValueError("b_f: +inf on a row whose a is not zero (padding rows are a = 0, b = +inf)") from None


def _solve_margin_checked(A_e, b_e, A_f, b_f, lead) -> MarginResult:
    flat = _batch.flatten(lead, (A_e, 2), (b_e, 1), (A_f, 3), (b_f, 2))
    n = flat[0].shape[0]
    parts = []
    # Large batches go through in slices: same throughput, bounded working memory.
    for lo in range(0, n, MAX_SLICE):
        sl = [a[lo : lo + MAX_SLICE] for a in flat]
        k = sl[0].shape[0]
        order = _batch.row_order(sl[3])
        res = _solve_margin_flat(*_batch.pad_batch(sl, k, _batch.batch_bucket(k), order, device=False))
        res = jax.tree_util.tree_map(lambda x: x[:k], res)
        if order is not None:  # back to the caller's order
            res = jax.tree_util.tree_map(lambda x: _batch.unpermute(x, order), res)
        parts.append(res)
    res = parts[0] if len(parts) == 1 else jax.tree_util.tree_map(lambda *xs: np.concatenate(xs, 0), *parts)
    return jax.tree_util.tree_map(lambda x: x.reshape(lead + x.shape[1:]), res)


# ----------------------------------------------------------------------------------------
# Exact disturbance resistance: one LP per grasp and direction


class Resistance(NamedTuple):
    """Result of :func:`disturbance_resistance` (numpy arrays)."""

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
    """One grasp, D directions U (D, 3) → D LPs: max t s.t. A_e f = b_e - G(p_m) u t, A_f f <= b_f.

    f = f0 + N y + f_u t with f_u the least-norm solution of A_e f_u = -G(p_m) u. Returns
    (LP with leading axis D, in scaled units t / scale, rank_ok (), scale ())."""
    Ah, bh, mask = _normalize_rows(A_f, b_f)
    vs, R, rank_ok = _linalg.householder(A_e)
    N, f0, _ = _linalg.householder_nullspace(A_e, b_e, (vs, R, rank_ok))
    c = jnp.where(mask, bh - jnp.sum(Ah * f0.reshape(4, 1, 3), axis=-1), 0.0)
    scale = jnp.maximum(jnp.max(jnp.abs(c)), 1e-3)
    G = grasp_map(p_m)

    def one(u):
        f_u = _linalg.least_norm(vs, R, rank_ok, -(G @ u))
        a_t = jnp.where(mask, jnp.sum(Ah * f_u.reshape(4, 1, 3), axis=-1), 0.0)
        return LP(Ah, N.reshape(4, 3, 6), a_t, c / scale, mask, jnp.asarray(V_CAP, c.dtype))

    return jax.vmap(one)(U), rank_ok, scale


@jax.jit
def _resistance_problems(A_e, b_e, A_f, b_f, p_m, U):
    """:func:`_resistance_lps` over a batch (B, …): the B·D LPs flat (grasp-major),
    rank_ok (B,), scale (B,)."""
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
    Returns :class:`Resistance` of numpy arrays. Raises ValueError like :func:`solve_margin`.
    """
    A_e, b_e, A_f, b_f, lead = _check_margin_inputs(A_e, b_e, A_f, b_f)
    p_m = _validate.as_float_array("p_m", p_m, (3,))
    lead = _validate.batch_shape({"A_e..b_f": lead, "p_m": p_m.shape[:-1]})
    U = (
        default_directions()
        if directions is None
        else _validate.as_float_array("directions", directions, (3,)).reshape(-1, 3)
    )
    nrm = np.linalg.norm(U, axis=1)
    if (nrm < 1e-9).any():
        raise ValueError("directions: zero-length direction")
    U = U / nrm[:, None]
    flat = _batch.flatten(lead, (A_e, 2), (b_e, 1), (A_f, 3), (b_f, 2), (p_m, 1))
    n, D = flat[0].shape[0], U.shape[0]
    nb = bucket_size(n, minimum=8)  # (resistance LPs are n·D: keep n small)
    padded = _batch.pad_batch(flat, n, nb)
    # The margin LP first: its optimal forces are a feasible start (t = 0) of every
    # direction's LP whenever the grasp holds the object at all (V* >= 0).
    lp_m, _, _, _, _ = _margin_lp_b(*padded[:4])
    y_m, t_m, _, cert_m, ipm_ok_m, _ = _fallback.solve_lp(lp_m, _margin_start(lp_m))
    holds = t_m >= 0
    lps, rank_ok, scale = _batch.host(_resistance_problems(*padded, jax.device_put(U)))
    w0 = np.repeat(np.concatenate([y_m, np.zeros((nb, 1))], axis=1), D, axis=0)
    keep = np.flatnonzero(np.repeat(holds, D))
    t = np.zeros(nb * D)
    ok = np.zeros(nb * D, bool)
    if keep.size:
        idx = _batch.bucket_idx(keep, pow2=True)
        sub = _batch.take(lps, idx)
        _, t_k, _, cert_k, ipm_ok_k, _ = _fallback.solve_lp(sub, jax.device_put(w0[idx]))
        t[keep] = t_k[: keep.size]
        ok[keep] = (cert_k | ipm_ok_k)[: keep.size]
    sc = np.repeat(scale, D)
    t = (t * sc).reshape(nb, D)
    hit_cap = t >= 0.5 * V_CAP * sc.reshape(nb, D)
    ok = ok.reshape(nb, D) & ~hit_cap
    holds_ok = (cert_m | ipm_ok_m) & rank_ok
    resist = np.where(holds[:, None], np.where(ok, np.maximum(t, 0.0), 0.0), 0.0)
    conv = holds_ok & np.where(holds, np.all(ok, axis=1), True)
    return Resistance(resist[:n].reshape(lead + (D,)), resist.min(axis=1)[:n].reshape(lead), U, conv[:n].reshape(lead))
