"""The simplex fast path against the interior-point path of the same LPs (and HiGHS via test_lp).

Both solve ``max t s.t. M w <= c`` built by :mod:`jaxgrasp.lp` from the shared instances; the
IPM + crossover (:mod:`jaxgrasp._ipm`) is the slow, independent method next to the fast one. Also: a highly
degenerate LP (symmetric cones, many ties at the optimum) where an unperturbed simplex
would cycle.
"""

from __future__ import annotations

import numpy as np

import jaxgrasp.lp as L
from jaxgrasp import _batch, _ipm, equilibrium, exact_polyhedron, simplex, solve_margin
from jaxgrasp._fallback import SIMPLEX_PIVOTS, simplex_pass


def _lp(inst):
    args = _batch.pad_batch([inst.A_e, inst.b_e, inst.A_f, inst.b_f], len(inst.A_e), _batch.bucket_size(len(inst.A_e)))
    lp, N, f0, rank_ok, scale = L._margin_lp_b(*args)
    return lp, np.asarray(scale), np.asarray(rank_ok)


def test_simplex_equals_ipm(lp_instances):
    lp, scale, rank_ok = _lp(lp_instances)
    (y_s, t_s, z_s, cert_s, piv), _, _ = _batch.host(
        simplex_pass(lp, simplex.fresh(L._margin_start(lp)), sum(SIMPLEX_PIVOTS))
    )
    y_i, t_i, z_i, cert_i, ok_i, it = _ipm.solve(lp)
    both = cert_s & (cert_i | ok_i) & rank_ok
    assert both.mean() > 0.95, f"only {both.mean():.3f} certified by both paths"
    V_s, V_i = t_s * scale, t_i * scale
    err = np.abs(V_s - V_i)[both] / np.maximum(1.0, np.abs(V_i[both]))
    assert err.max() <= 1e-8, f"simplex and IPM differ by {err.max():.2e}"
    # The certified simplex duals are a distribution over the rows (Σz = 1 for the margin LP).
    assert np.allclose(z_s[cert_s].reshape(cert_s.sum(), -1).sum(axis=1), 1.0, atol=1e-8)
    assert (z_s[cert_s] >= -1e-9).all()


def test_ipm_frozen_at_a_non_finite_step_has_not_converged(lp_instances):
    """An LP with a row of norm 1e200 overflows the IPM's normal matrix, so its first step is
    non-finite; the IPM freezes it at its last finite point (the start), and that is no
    convergence: neither certified nor ipm_ok, and the regular LPs beside it are unaffected."""
    import jax

    lp, _, rank_ok = _lp(lp_instances)
    lp = jax.tree_util.tree_map(lambda a: np.asarray(a)[:8].copy(), lp)
    lp.Ah[0, 0, 0] = 1e200  # the first LP only
    y, t, z, cert, ok, it = _ipm.solve(lp)
    assert np.isfinite(t[0]) and not cert[0] and not ok[0]
    assert (cert[1:] | ok[1:])[rank_ok[1:8]].all()
    res = L._margin_result(
        lp, *[np.zeros((8, 12, 6)), np.zeros((8, 12)), np.ones(8, bool), np.ones(8)], y, t, z, cert, ok, it
    )
    assert not bool(res.converged[0]) and int(res.status[0]) == L.NOT_CONVERGED


def test_resumed_passes_equal_one_pass(lp_instances):
    """Stopping a pass and resuming from its basis ends where one uninterrupted pass ends."""
    lp, scale, rank_ok = _lp(lp_instances)
    start = simplex.fresh(L._margin_start(lp))
    (_, t1, _, c1, p1), _, _ = _batch.host(simplex_pass(lp, start, 60))
    (_, _, _, c_a, p_a), active, resume = _batch.host(simplex_pass(lp, start, 5))
    assert active.mean() > 0.5  # the short pass really stopped most LPs mid-way
    (_, t2, _, c2, p2), _, _ = _batch.host(simplex_pass(lp, resume, 55))
    done = c1 & c2
    assert done.mean() > 0.95
    assert np.array_equal(p1[done], p2[done])  # the same pivot path
    assert np.abs(t1[done] - t2[done]).max() <= 1e-10


def test_degenerate_symmetric_grasp():
    """Four identical, symmetric fingers around the object: many rows tie at the optimum."""
    n = 64
    ang = np.arange(4) * np.pi / 2
    contacts = np.stack([0.05 * np.cos(ang), np.zeros(4), 0.05 * np.sin(ang)], -1)
    normals = -contacts / np.linalg.norm(contacts, axis=-1, keepdims=True)
    JT = np.tile(np.array([[0.1, 0, 0], [0, 0.1, 0], [0, 0, 0.1], [0.1, 0.1, 0]]), (4, 1, 1))
    A_f, b_f = exact_polyhedron(normals, 1.0, 8, JT, np.full((4, 4), 2.0))
    A_e, b_e = equilibrium(contacts, np.zeros(3), np.array([0.0, 9.81, 0.0]))
    res = solve_margin(
        np.broadcast_to(A_e, (n, 6, 12)),
        np.broadcast_to(b_e, (n, 6)),
        np.broadcast_to(A_f, (n,) + A_f.shape),
        np.broadcast_to(b_f, (n,) + b_f.shape),
    )
    assert res.converged.all()
    assert np.allclose(res.margin, res.margin[0], rtol=0, atol=1e-12)
    # Independent check: the distances of the returned forces, min over rows, equal the margin.
    f = res.forces[0]
    nrm = np.linalg.norm(A_f, axis=-1)
    d = (b_f - np.einsum("irk,ik->ir", A_f, f)) / nrm
    assert abs(d.min() - res.margin[0]) <= 1e-9 * max(1.0, abs(res.margin[0]))
    assert np.abs(A_e @ f.reshape(12) - b_e).max() <= 1e-9 * (1 + np.abs(b_e).max())
