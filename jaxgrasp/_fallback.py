"""The engine's LP driver: primal simplex passes first, the IPM for what they leave.

Every force LP of the engine (the margin LP of :func:`jaxgrasp.lp.solve_margin`, the
per-direction LPs of :func:`jaxgrasp.lp.disturbance_resistance`) is a structured LP
(:class:`jaxgrasp._ipm.LP`) solved by the same strategy:

1. the batched primal simplex (:mod:`jaxgrasp.simplex`) in passes with the pivot budgets
   :data:`SIMPLEX_PIVOTS`: a short first pass over the whole batch, then passes that resume
   only the LPs still pivoting, compacted into batches of their own with their basis
   carried over;
2. the interior-point method with crossover (:mod:`jaxgrasp._ipm`) for every LP the passes
   did not certify (long pivot paths, trouble at degenerate vertices), in a bucket of its own.

:func:`solve` is that driver; the caller says how a pass runs (where the LPs are built, on
which devices) and how the IPM's answer is turned into its result. :func:`solve_lp` is the
plain case: a batch of built LPs and feasible starts.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from jaxgrasp import (
    _batch,
    _ipm,
    _jax,  # noqa: F401  (float64)
    simplex,
)
from jaxgrasp._ipm import LP

#: Pivot budgets of the simplex passes. A chunk's loop runs as long as its slowest LP and
#: the pivot counts are skewed, so a short first pass over everything, then passes that
#: *resume* the LPs still pivoting waste far fewer idle lanes than one long pass. Each pass
#: also pays a fixed set-up and certificate, which bounds the number of passes worth having.
#: (The figures behind the choice: bench/README.md, "The engine".)
SIMPLEX_PIVOTS = (13, 10, 40)
#: What an LP solved by the IPM reports as its step count before the IPM's iterations: the
#: whole simplex budget (its actual pivots are not kept).
IPM_AFTER_PIVOTS = sum(SIMPLEX_PIVOTS)


def simplex_rows(lp: LP):
    """One LP in the simplex's form: rows M = :class:`simplex.Blocks` (4R rows, then the cap
    t <= t_cap), right-hand side c (4R+1,) and mask (4R+1,)."""
    c = jnp.concatenate([lp.c.reshape(-1), lp.t_cap[None]])
    mask = jnp.concatenate([lp.mask.reshape(-1), jnp.ones((1,), bool)])
    return simplex.Blocks(lp.Ah, lp.N4, lp.a_t), c, mask


def simplex_pass_core(lp: LP, start: simplex.Resume, max_pivots: int):
    """One simplex pass over a batch (lp leaves (B, …), start (B, …)), unjitted.

    ``max_pivots`` may be traced (an int32 scalar): the passes of every budget then share one
    program per batch size.
    Returns ((y (B, 6), t (B,), z (B, 4, R), certified (B,), pivots (B,)), active (B,),
    resume): ``active`` marks the LPs still pivoting when the budget ran out, ``resume``
    (:class:`simplex.Resume`) is where to continue them."""
    M, c, mask = jax.vmap(simplex_rows)(lp)
    cnorm = 1.0 + jnp.max(jnp.where(lp.mask, jnp.abs(lp.c), 0.0), axis=(1, 2))
    res = simplex.solve(M, c, mask, start, cnorm, max_pivots)
    B, R = lp.c.shape[0], lp.c.shape[2]
    out = (res.w[:, :6], res.w[:, 6], res.z[:, :-1].reshape(B, 4, R), res.certified, res.pivots)
    return out, res.active, res.resume


_simplex_pass = jax.jit(simplex_pass_core)


def simplex_pass(lp: LP, start: simplex.Resume, max_pivots: int):
    """:func:`simplex_pass_core`, jitted; the budget is an argument, not a static one, so
    that passes with different budgets do not compile programs of their own."""
    return _simplex_pass(lp, start, np.int32(max_pivots))


def simplex_passes(run, n: int):
    """Drive the passes of :data:`SIMPLEX_PIVOTS` on the host.

    ``run(idx, start, max_pivots)`` solves the subset ``idx`` (None: all n) from ``start``
    (None: fresh) and returns (out, certified, active, resume) as numpy trees, out's leaves
    with leading axis len(idx). Returns (out, certified (n,)) merged over the passes.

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
        idx = _batch.bucket_idx(left, pow2=True, cap=n, minimum=_batch.RESUME_BUCKET)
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


def solve(run, n: int, ipm):
    """Simplex passes over a batch of n LPs, then the IPM for what they left uncertified.

    run : as in :func:`simplex_passes`.
    ipm(idx) : solve the LPs ``idx`` (a bucket of batch indices, padded by repetition) with
        the IPM (:func:`jaxgrasp._ipm.solve`) and return a numpy tree like run's ``out``,
        leading axis len(idx).
    Returns run's ``out`` tree for the whole batch (leading axis n), the IPM's rows merged in.
    """
    out, certified = simplex_passes(run, n)
    left = np.flatnonzero(~certified)
    if left.size:
        out = _batch.merge(out, ipm(_batch.bucket_idx(left, pow2=True, cap=n)), left)
    return out


def solve_lp(lp: LP, w0):
    """Batched LP solve from feasible starts: :func:`solve` on built LPs.

    lp: :class:`LP` leaves with leading axis B (B a multiple of :data:`simplex.CHUNK`, or
    smaller); w0 (B, 7) feasible points (y, t).
    Returns numpy (y (B, 6), t (B,), z (B, 4, R), certified (B,), ipm_ok (B,), steps (B,)):
    ipm_ok as :func:`jaxgrasp._ipm.solve` (False where the simplex certified), steps are
    simplex pivots, or :data:`IPM_AFTER_PIVOTS` plus IPM iterations.
    """

    def run(idx, start, budget):
        sub = lp if idx is None else _batch.take(lp, idx)
        start = simplex.fresh(jax.device_put(w0)) if start is None else jax.device_put(start)
        (y, t, z, certified, steps), active, resume = _batch.host(simplex_pass(sub, start, budget))
        return (y, t, z, certified, np.zeros_like(certified), steps), certified, active, resume

    def ipm(idx):
        y, t, z, certified, ipm_ok, it = _ipm.solve(_batch.take(lp, idx))
        return y, t, z, certified, ipm_ok, it + IPM_AFTER_PIVOTS

    return solve(run, w0.shape[0], ipm)
