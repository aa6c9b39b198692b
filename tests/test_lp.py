"""solve_margin and disturbance_resistance against scipy HiGHS (tests/reference.py).

The shared set (conftest.LP_BATCH instances, exact and hull polyhedra, about a third with
V* < 0) is solved in one batch; HiGHS solves it one instance at a time.
"""

from __future__ import annotations

import jax
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tests import instances as I
from tests import reference as ref
from tests.conftest import LP_BATCH, RESIST_BATCH

V_REL = 1e-6  # |V - V_HiGHS| <= V_REL * max(1, |V_HiGHS|)
SIGN_EPS = 1e-6  # the sign of V must be right wherever |V_HiGHS| > SIGN_EPS
EQ_REL = 1e-9  # |A_e f - b_e| <= EQ_REL * (|b_e| + |A_e| |f|)
INSIDE = 1e-7  # each normalized distance of f >= V - INSIDE * max(1, |V|)


def _within(V, V_ref):
    return np.abs(V - V_ref) <= V_REL * np.maximum(1.0, np.abs(V_ref))


def _describe(idx, inst, V, V_ref, conv):
    return "; ".join(
        f"#{j} {inst.kind[j]}/{inst.mode[j]}/K={inst.K[j]}: V={V[j]:.12g} HiGHS={V_ref[j]:.12g} conv={conv[j]}"
        for j in idx[:8]
    )


# --------------------------------------------------------------------------- margin vs HiGHS


def test_reference_solved_everything(lp_highs):
    # The shared set is built with torque rows on every finger: bounded, and A_e has rank 6.
    assert (lp_highs["status"] == "optimal").all(), np.unique(lp_highs["status"], return_counts=True)


def test_instance_mix(lp_instances, lp_highs):
    # The set must exercise both signs and both polyhedron modes.
    neg = lp_highs["V"] < 0
    assert 0.1 <= neg.mean() <= 0.6, neg.mean()
    assert {"exact", "hull"} <= set(lp_instances.mode)
    assert set(lp_instances.K) == {4, 6, 8, 12}


def test_margin_matches_highs(lp_instances, lp_highs, lp_engine):
    V, V_ref, conv = lp_engine["margin"], lp_highs["V"], lp_engine["converged"]
    ok = _within(V, V_ref)
    bad_conv = np.flatnonzero(conv & ~ok)
    assert bad_conv.size == 0, "converged but off HiGHS: " + _describe(bad_conv, lp_instances, V, V_ref, conv)
    assert ok.mean() >= 0.99, f"only {ok.mean():.2%} within bound: " + _describe(
        np.flatnonzero(~ok), lp_instances, V, V_ref, conv
    )


def test_converged_false_wherever_bound_missed(lp_highs, lp_engine):
    missed = ~_within(lp_engine["margin"], lp_highs["V"])
    assert not lp_engine["converged"][missed].any()
    # converged and status agree
    assert ((lp_engine["status"] == 0) == lp_engine["converged"]).all()
    assert np.isfinite(lp_engine["margin"][lp_engine["converged"]]).all()


def test_margin_sign(lp_instances, lp_highs, lp_engine):
    V, V_ref = lp_engine["margin"], lp_highs["V"]
    clear = np.abs(V_ref) > SIGN_EPS
    wrong = np.flatnonzero(clear & (np.sign(V) != np.sign(V_ref)))
    assert wrong.size == 0, "wrong sign: " + _describe(wrong, lp_instances, V, V_ref, lp_engine["converged"])


def test_forces_in_equilibrium(lp_instances, lp_engine):
    conv = lp_engine["converged"]
    f = lp_engine["forces"].reshape(-1, 12)
    A_e, b_e = lp_instances.A_e, lp_instances.b_e
    resid = np.abs(np.einsum("nij,nj->ni", A_e, f) - b_e)
    scale = np.abs(b_e) + np.einsum("nij,nj->ni", np.abs(A_e), np.abs(f))
    rel = resid / scale
    assert np.isfinite(f[conv]).all()
    assert (rel[conv] <= EQ_REL).all(), f"worst relative equilibrium residual {rel[conv].max():.3g}"


def test_forces_attain_margin(lp_instances, lp_engine):
    """The returned forces realize V: every normalized distance >= V - tol (inside the
    polyhedra when V >= 0), and the smallest one equals V."""
    conv = lp_engine["converged"]
    V = lp_engine["margin"]
    d = ref.normalized_distances(lp_instances.A_f, lp_instances.b_f, lp_engine["forces"]).reshape(len(V), -1)
    dmin = d.min(axis=1)
    tol = INSIDE * np.maximum(1.0, np.abs(V))
    short = np.flatnonzero(conv & (dmin < V - tol))
    assert short.size == 0, f"forces fall short of V by up to {np.max((V - dmin)[short]):.3g}"
    pos = conv & (V >= 0)
    assert pos.sum() > 0.3 * len(V)
    assert (d[pos] >= V[pos, None] - tol[pos, None]).all()
    # and V is not under-reported either
    assert np.all(np.abs(dmin - V)[conv] <= V_REL * np.maximum(1.0, np.abs(V[conv])))


def test_duals_certify_optimum(lp_instances, lp_engine):
    """The duals z (of the normalized rows) are a KKT certificate: z >= 0, sum z = 1, zero on
    padding, complementary to the slack d_il - V, and sum_il z_il â_il in the row space of A_e."""
    conv = lp_engine["converged"]
    z = lp_engine["duals"]
    V = lp_engine["margin"]
    A_f = lp_instances.A_f
    real = ref.real_rows(A_f, lp_instances.b_f)
    assert (z[conv] >= -1e-9).all()
    assert np.all(np.abs(z[conv][~real[conv]]) <= 1e-12)
    assert np.allclose(z[conv].sum(axis=(1, 2)), 1.0, atol=1e-8)
    d = ref.normalized_distances(A_f, lp_instances.b_f, lp_engine["forces"])
    slack = np.where(real, d - V[:, None, None], 0.0)
    comp = np.sum(np.where(real, z * slack, 0.0), axis=(1, 2))
    assert np.all(np.abs(comp[conv]) <= 1e-7 * np.maximum(1.0, np.abs(V[conv])))
    nrm = np.linalg.norm(A_f, axis=-1, keepdims=True)
    a_hat = np.where(nrm > 0, A_f / np.where(nrm > 0, nrm, 1.0), 0.0)
    g = np.einsum("nir,nirk->nik", z, a_hat).reshape(len(V), 12)  # sum_l z_il â_il per finger
    for j in np.flatnonzero(conv):
        lam, *_ = np.linalg.lstsq(lp_instances.A_e[j].T, g[j], rcond=None)
        assert np.linalg.norm(lp_instances.A_e[j].T @ lam - g[j]) <= 1e-7 * max(1.0, np.linalg.norm(g[j])), j


@pytest.fixture(scope="module")
def hard_set():
    """A batch of the kinds where the IPM has the most trouble: every normal on one side
    (V* < 0, degenerate optima) and random-ish normals. Same bucket as the shared set."""
    inst = I.random_instances(LP_BATCH, seed=31337, kinds=("same_side", "random_normals"))
    return inst, I.highs_reference(inst)


def test_margin_hard_set(hard_set):
    """converged ⇒ within 1e-6 of HiGHS and the forces attain V; >= 99 % within; no wrong sign."""
    from jaxgrasp import solve_margin

    inst, h = hard_set
    res = solve_margin(inst.A_e, inst.b_e, inst.A_f, inst.b_f)
    V, conv, F = np.asarray(res.margin), np.asarray(res.converged), np.asarray(res.forces)
    ok = _within(V, h["V"])
    bad = np.flatnonzero(conv & ~ok)
    assert bad.size == 0, "converged but off HiGHS: " + _describe(bad, inst, V, h["V"], conv)
    assert ok.mean() >= 0.99
    clear = np.abs(h["V"]) > SIGN_EPS
    assert not np.any(clear & (np.sign(V) != np.sign(h["V"])))
    dmin = ref.normalized_distances(inst.A_f, inst.b_f, F).reshape(len(V), -1).min(axis=1)
    short = np.flatnonzero(conv & (dmin < V - INSIDE * np.maximum(1.0, np.abs(V))))
    assert short.size == 0, "forces fall short of V: " + "; ".join(
        f"#{j}: V={V[j]:.10g} attained {dmin[j]:.10g}" for j in short[:6]
    )


# --------------------------------------------------------------------------- special cases


@pytest.fixture(scope="module")
def special_set():
    """Cone-only (unbounded), collinear-contact (degenerate A_e) and regular instances, in a
    batch of a size that falls in the shared set's bucket."""
    cone = I.cone_only_instances(8, seed=5)
    coll = I.collinear_instances(8, seed=6)
    reg = I.random_instances(LP_BATCH - 16 - 40, seed=7)
    inst = I.Instances.concat([cone, coll, reg])
    return inst, I.highs_reference(inst)


def test_unbounded_and_degenerate(special_set):
    from jaxgrasp import solve_margin

    inst, h = special_set
    res = solve_margin(inst.A_e, inst.b_e, inst.A_f, inst.b_f)
    status, conv, V = np.asarray(res.status), np.asarray(res.converged), np.asarray(res.margin)
    unb = h["status"] == "unbounded"
    assert unb[:8].sum() >= 6, h["status"][:8]  # the reference agrees these are unbounded
    assert (status[unb] == 1).all(), status[unb]
    assert not conv[unb].any()
    # all four contacts on a line: A_e rank 5
    assert (status[8:16] == 3).all(), status[8:16]
    assert not conv[8:16].any()
    # regular ones in the same batch are unaffected
    reg = slice(16, None)
    assert (h["status"][reg] == "optimal").all()
    ok = _within(V[reg], h["V"][reg])
    assert ok[conv[reg]].all() and ok.mean() >= 0.99


# --------------------------------------------------------------------------- compilation


class _CompileCounter:
    """Counts JAX tracing/lowering/compilation events (jax.monitoring)."""

    EVENTS = ("/jax/core/compile/jaxpr_trace_duration", "/jax/core/compile/backend_compile_duration")

    def __init__(self):
        self.events: list[tuple[str, str]] = []

    def __call__(self, event, duration, **kw):
        if event in self.EVENTS:
            self.events.append((event.rsplit("/", 1)[-1], str(kw.get("fun_name", "?"))))

    def __enter__(self):
        jax.monitoring.register_event_duration_secs_listener(self)
        return self

    def __exit__(self, *exc):
        jax.monitoring.unregister_event_duration_listener(self)


def test_no_recompilation_same_batch(lp_instances, lp_engine):
    """A second call with the same batch neither traces nor compiles anything."""
    from jaxgrasp import solve_margin

    with _CompileCounter() as cc:
        r1 = solve_margin(lp_instances.A_e, lp_instances.b_e, lp_instances.A_f, lp_instances.b_f)
        jax.block_until_ready(r1)
    assert cc.events == [], f"recompiled: {cc.events}"
    assert np.array_equal(np.asarray(r1.margin), lp_engine["margin"])


def test_no_recompilation_same_bucket(lp_instances, lp_engine):
    """A batch of another size in the same bucket reuses the compiled kernel, and the padding
    and slicing around it compile nothing either (new batch sizes must be free)."""
    from jaxgrasp import solve_margin

    other = I.random_instances(LP_BATCH - 56, seed=99)  # same bucket as LP_BATCH
    with _CompileCounter() as cc:
        r2 = solve_margin(other.A_e, other.b_e, other.A_f, other.b_f)
        jax.block_until_ready(r2)
    assert r2.margin.shape == (LP_BATCH - 56,)
    kernel = [e for e in cc.events if "solve_margin" in e[1]]
    assert kernel == [], f"the LP kernel recompiled: {kernel}"
    names = sorted({e[1] for e in cc.events})
    assert cc.events == [], f"{len(cc.events) // 2} eager ops traced/compiled for the new batch size: {names}"


def test_no_recompilation_new_data(lp_engine):
    """Same batch size, new data: after a warm-up on a few batches nothing compiles, whatever
    the data (e.g. however many grasps need a second solver pass)."""
    from jaxgrasp import solve_margin

    sets = [
        I.random_instances(LP_BATCH, seed=500 + k, kinds=("same_side", "random_normals", "opposing")) for k in range(6)
    ]
    for x in sets[:3]:
        jax.block_until_ready(solve_margin(x.A_e, x.b_e, x.A_f, x.b_f))
    with _CompileCounter() as cc:
        for x in sets[3:]:
            jax.block_until_ready(solve_margin(x.A_e, x.b_e, x.A_f, x.b_f))
    assert cc.events == [], f"{len(cc.events) // 2} traces/compiles for new data: {sorted({e[1] for e in cc.events})}"


# --------------------------------------------------------------------------- batch shapes


@settings(max_examples=8, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(shape=st.sampled_from([(), (3,), (2, 5)]), data=st.data())
def test_batch_shapes(lp_instances, lp_engine, shape, data):
    """Any leading shape: results equal the ones from the flat batch (per instance)."""
    from jaxgrasp import solve_margin

    n = int(np.prod(shape))
    idx = np.array(data.draw(st.lists(st.integers(0, LP_BATCH - 1), min_size=n, max_size=n)), dtype=int)
    sub = lp_instances.take(idx)
    res = solve_margin(
        sub.A_e.reshape(shape + (6, 12)),
        sub.b_e.reshape(shape + (6,)),
        sub.A_f.reshape(shape + sub.A_f.shape[1:]),
        sub.b_f.reshape(shape + sub.b_f.shape[1:]),
    )
    assert res.margin.shape == shape
    assert res.forces.shape == shape + (4, 3)
    assert res.converged.shape == shape and res.status.shape == shape
    assert res.duals.shape == shape + sub.b_f.shape[1:]
    V = np.asarray(res.margin).reshape(n)
    conv = np.asarray(res.converged).reshape(n)
    both = conv & lp_engine["converged"][idx]
    assert np.allclose(V[both], lp_engine["margin"][idx][both], rtol=1e-9, atol=1e-9)
    assert (conv == lp_engine["converged"][idx]).mean() >= 0.9


def test_small_batch_matches_highs(lp_instances, lp_highs, lp_engine):
    """A batch of a few grasps (a pick-time re-check) is padded to 16, not 256, and runs on
    one device; its resumed passes and IPM stragglers stay within those 16. The 12 LPs that
    took the most steps in the shared batch (resumed passes, the IPM) agree with HiGHS."""
    from jaxgrasp import _batch, solve_margin

    assert [_batch.batch_bucket(n) for n in (1, 12, 16, 17, 300)] == [16, 16, 16, 256, 512]
    assert _batch.bucket_idx(np.array([3, 5]), pow2=True, cap=16).size == 16
    idx = np.argsort(-lp_engine["iterations"], kind="stable")[:12]
    assert lp_engine["iterations"][idx].min() > 13  # past the first pass's budget
    sub = lp_instances.take(idx)
    res = solve_margin(sub.A_e, sub.b_e, sub.A_f, sub.b_f)
    V, V_ref = np.asarray(res.margin), lp_highs["V"][idx]
    assert _within(V, V_ref).all(), _describe(np.flatnonzero(~_within(V, V_ref)), sub, V, V_ref, res.converged)
    np.testing.assert_array_equal(np.asarray(res.converged), lp_engine["converged"][idx])


def test_broadcast_shared_A_e(lp_instances, lp_engine):
    """Leading shapes broadcast: one A_e/b_e against a (3,) batch of identical polyhedra."""
    from jaxgrasp import solve_margin

    j = int(np.flatnonzero(lp_engine["converged"])[0])
    A_f = np.broadcast_to(lp_instances.A_f[j], (3,) + lp_instances.A_f.shape[1:])
    b_f = np.broadcast_to(lp_instances.b_f[j], (3,) + lp_instances.b_f.shape[1:])
    res = solve_margin(lp_instances.A_e[j], lp_instances.b_e[j], A_f, b_f)
    assert res.margin.shape == (3,)
    assert np.allclose(np.asarray(res.margin), lp_engine["margin"][j], rtol=1e-9, atol=1e-9)


# --------------------------------------------------------------------------- bad input


def _one(lp_instances):
    j = 0
    return [np.array(x[j]) for x in (lp_instances.A_e, lp_instances.b_e, lp_instances.A_f, lp_instances.b_f)]


@pytest.mark.parametrize(
    "case",
    [
        "nan_A_e",
        "inf_b_e",
        "nan_A_f",
        "neginf_b_f",
        "posinf_b_on_real_row",
        "A_e_shape",
        "A_f_fingers",
        "rows_mismatch",
        "batch_mismatch",
    ],
)
def test_solve_margin_bad_input(lp_instances, case):
    from jaxgrasp import solve_margin

    A_e, b_e, A_f, b_f = _one(lp_instances)
    if case == "nan_A_e":
        A_e[0, 0] = np.nan
    elif case == "inf_b_e":
        b_e[2] = np.inf
    elif case == "nan_A_f":
        A_f[1, 2, 0] = np.nan
    elif case == "neginf_b_f":
        b_f[0, 1] = -np.inf
    elif case == "posinf_b_on_real_row":
        b_f[0, 0] = np.inf  # row 0 is a cone facet (a != 0)
    elif case == "A_e_shape":
        A_e = A_e[:, :11]
    elif case == "A_f_fingers":
        A_f, b_f = A_f[:3], b_f[:3]
    elif case == "rows_mismatch":
        b_f = b_f[:, :-1]
    elif case == "batch_mismatch":
        A_e = np.stack([A_e] * 3)
        b_e = np.stack([b_e] * 4)
    with pytest.raises(ValueError):
        solve_margin(A_e, b_e, A_f, b_f)


# --------------------------------------------------------------------------- resistance

D_DIRS = 14


@pytest.fixture(scope="module")
def resist_results(resist_instances):
    from jaxgrasp import disturbance_resistance

    inst = resist_instances
    dirs = I.directions(D_DIRS)
    res = disturbance_resistance(inst.A_e, inst.b_e, inst.A_f, inst.b_f, inst.p_m, dirs)
    t_ref = np.full((len(inst), D_DIRS), np.nan)
    st_ref = np.empty((len(inst), D_DIRS), dtype=object)
    for j in range(len(inst)):
        for k in range(D_DIRS):
            t_ref[j, k], _, st_ref[j, k] = ref.highs_resistance(
                inst.A_e[j], inst.b_e[j], inst.A_f[j], inst.b_f[j], inst.p_m[j], dirs[k]
            )
    return res, t_ref, st_ref.astype(str), dirs


def _resist_expected(resist_instances, t_ref):
    """The contract: t*(u) where the grasp holds at t = 0 (V* >= 0), and 0 for every direction
    where it does not (no admissible force without the disturbance)."""
    V = I.highs_reference(resist_instances)["V"]
    holds = V >= 0
    return np.where(holds[:, None], t_ref, 0.0), V


def test_resistance_matches_highs(resist_instances, resist_results):
    res, t_ref, st_ref, dirs = resist_results
    t = np.asarray(res.resist)
    assert t.shape == (RESIST_BATCH, D_DIRS)
    assert np.allclose(np.asarray(res.directions), dirs)
    want, V = _resist_expected(resist_instances, t_ref)
    holds = V > SIGN_EPS
    assert holds.sum() >= 8 and (V < -SIGN_EPS).sum() >= 4  # both cases are exercised
    assert (st_ref[holds] == "optimal").all(), st_ref[holds]
    assert (t_ref[holds] >= -1e-9).all()  # t = 0 is feasible there
    conv = np.asarray(res.converged)
    assert conv.shape == (RESIST_BATCH,)
    ok = np.abs(t - want) <= V_REL * np.maximum(1.0, np.abs(want))
    clear = np.abs(V) > SIGN_EPS
    bad = np.argwhere(conv[:, None] & clear[:, None] & ~ok)
    assert bad.size == 0, "converged but off: " + "; ".join(
        f"#{j} u{k}: resist={t[j, k]:.9g} want={want[j, k]:.9g} (HiGHS t*={t_ref[j, k]:.9g}, {st_ref[j, k]}, V*={V[j]:.3g})"
        for j, k in bad[:6]
    )
    assert ok[clear].mean() >= 0.99
    assert not conv[~ok.all(axis=1) & clear].any()


def test_resistance_zero_where_grasp_fails(resist_instances, resist_results):
    """V* < 0: no direction may report a positive resistance, including directions along which
    a push would make the grasp feasible (HiGHS t* > 0 with t = 0 infeasible)."""
    res, t_ref, _, _ = resist_results
    t = np.asarray(res.resist)
    _, V = _resist_expected(resist_instances, t_ref)
    fails = V < -SIGN_EPS
    assert np.all(t[fails] == 0.0), [(int(j), float(t[j].max())) for j in np.flatnonzero(fails) if t[j].max() != 0][:6]


def test_resistance_min(resist_results):
    res, _, _, _ = resist_results
    t = np.asarray(res.resist)
    assert np.allclose(np.asarray(res.resist_min), t.min(axis=-1), rtol=0, atol=1e-12)


def test_resistance_default_directions(resist_instances):
    from jaxgrasp import disturbance_resistance

    inst = resist_instances.take(np.arange(4))
    res = disturbance_resistance(inst.A_e, inst.b_e, inst.A_f, inst.b_f, inst.p_m, None)
    dirs = np.asarray(res.directions)
    assert dirs.ndim == 2 and dirs.shape[1] == 3 and dirs.shape[0] >= 6
    assert np.allclose(np.linalg.norm(dirs, axis=1), 1.0)
    assert np.asarray(res.resist).shape == (4, dirs.shape[0])
    V = I.highs_reference(inst)["V"]
    j = int(np.argmax(V))
    assert V[j] > 0
    for k in range(0, dirs.shape[0], max(1, dirs.shape[0] // 4)):
        t_ref, _, s = ref.highs_resistance(inst.A_e[j], inst.b_e[j], inst.A_f[j], inst.b_f[j], inst.p_m[j], dirs[k])
        assert s == "optimal"
        assert abs(float(np.asarray(res.resist)[j, k]) - t_ref) <= V_REL * max(1.0, abs(t_ref))


def test_resistance_bad_input(resist_instances):
    from jaxgrasp import disturbance_resistance

    inst = resist_instances.take(np.arange(2))
    p_m = inst.p_m.copy()
    p_m[0, 0] = np.nan
    with pytest.raises(ValueError):
        disturbance_resistance(inst.A_e, inst.b_e, inst.A_f, inst.b_f, p_m, I.directions(6))
    with pytest.raises(ValueError):
        disturbance_resistance(inst.A_e, inst.b_e, inst.A_f, inst.b_f, inst.p_m, np.zeros((6, 2)))
    with pytest.raises(ValueError):
        disturbance_resistance(inst.A_e, inst.b_e, inst.A_f, inst.b_f, inst.p_m[:1].repeat(3, 0), I.directions(6))


# --------------------------------------------------------------------------- row buckets


def test_row_order_groups_by_rows_used(lp_instances):
    """Sorted by the rows they use, the LPs form runs of one bucket each; a batch that all
    uses one bucket is left alone."""
    from jaxgrasp import _batch, simplex

    b_f = lp_instances.b_f
    order = _batch.row_order(b_f)
    assert order is not None and np.array_equal(np.sort(order), np.arange(len(b_f)))
    used = (np.isfinite(b_f) * np.arange(1, b_f.shape[-1] + 1)).max(axis=(1, 2))
    k = np.searchsorted(np.asarray(simplex.row_buckets(b_f.shape[-1])), used)
    assert (np.diff(k[order]) >= 0).all()
    assert len(np.unique(k)) >= 2, "the shared set should mix polyhedron sizes"
    same = np.flatnonzero(k == k[0])
    assert _batch.row_order(b_f[same]) is None


def test_padding_rows_change_nothing(lp_instances, lp_engine):
    """Twenty more padding rows per finger (other row buckets), and the rows of every finger
    shuffled so the padding sits between real rows: the same margins, zero duals on padding.
    (Forces and duals of degenerate LPs may be another optimal vertex: the anti-cycling
    perturbation depends on the row count.)"""
    from jaxgrasp import solve_margin

    A_f, b_f = lp_instances.A_f, lp_instances.b_f
    n, _, R, _ = A_f.shape
    A_pad = np.concatenate([A_f, np.zeros((n, 4, 20, 3))], axis=2)
    b_pad = np.concatenate([b_f, np.full((n, 4, 20), np.inf)], axis=2)
    res = solve_margin(lp_instances.A_e, lp_instances.b_e, A_pad, b_pad)
    conv = np.asarray(res.converged) & lp_engine["converged"]
    assert conv.mean() > 0.97
    assert np.allclose(np.asarray(res.margin)[conv], lp_engine["margin"][conv], rtol=1e-9, atol=1e-9)
    assert (np.asarray(res.duals)[..., R:] == 0).all()

    perm = np.random.default_rng(3).permuted(np.tile(np.arange(2 * R), (n, 4, 1)), axis=-1)  # (n, 4, 2R)
    A_sh = np.take_along_axis(A_pad, perm[..., None], axis=2)
    b_sh = np.take_along_axis(b_pad, perm, axis=2)
    res2 = solve_margin(lp_instances.A_e, lp_instances.b_e, A_sh, b_sh)
    conv2 = np.asarray(res2.converged) & lp_engine["converged"]
    assert conv2.mean() > 0.97
    assert np.allclose(np.asarray(res2.margin)[conv2], lp_engine["margin"][conv2], rtol=1e-9, atol=1e-9)
    assert (np.asarray(res2.duals)[~np.isfinite(b_sh)] == 0).all()


# --------------------------------------------------------------------------- structured null space


def test_grasp_nullspace_matches_householder():
    """The 3×9 null space of a grasp-map A_e against the general 6×12 Householder one: the
    same least-norm f0, the same projector N Nᵀ, orthonormal, A_e N = 0, the same rank test,
    also for collinear contacts (rank-deficient) and tiny or far-away grasps."""
    from jaxgrasp import _linalg
    from jaxgrasp.equilibrium import equilibrium

    inst = I.random_instances(200, seed=77)
    rng = np.random.default_rng(78)
    c = inst.contacts.copy()
    line = c[:20, :1] + rng.uniform(-0.1, 0.1, (20, 4, 1)) * np.array([1.0, 0.3, -0.2])  # collinear
    cs = np.concatenate([c, line, c * 1e-3, c + 20.0])
    mg = np.concatenate([inst.mg, inst.mg[:20], inst.mg, inst.mg])
    pm = np.concatenate([inst.p_m, line.mean(axis=1), inst.p_m * 1e-3, inst.p_m + 20.0])
    A_e, b_e = (np.asarray(x) for x in jax.vmap(equilibrium)(cs, pm, mg))
    assert bool(np.all(jax.vmap(_linalg.is_grasp_map)(A_e)))
    Ng, fg, og = (np.asarray(x) for x in jax.vmap(_linalg.grasp_nullspace)(A_e, b_e))
    Nh, fh, oh = (np.asarray(x) for x in jax.vmap(_linalg.householder_nullspace)(A_e, b_e))
    assert np.array_equal(og, oh) and not og[200:220].any() and og[:200].all()
    ok = og
    scale = np.abs(b_e).max(axis=1, keepdims=True) + np.abs(A_e).max(axis=(1, 2))[:, None] * np.abs(fh).max(
        axis=1, keepdims=True
    )
    assert np.all(np.abs(fg - fh)[ok] <= 1e-12 * scale[ok])
    assert np.allclose((Ng @ Ng.transpose(0, 2, 1))[ok], (Nh @ Nh.transpose(0, 2, 1))[ok], atol=1e-12)
    assert np.allclose(Ng.transpose(0, 2, 1) @ Ng, np.eye(6), atol=1e-12)
    assert np.abs(A_e @ Ng).max() <= 1e-12 * max(1.0, np.abs(A_e).max())
    # an A_e that is not a grasp map is recognised as such (the batch then takes the general path)
    bent = A_e[:3].copy()
    bent[0, 0, 0] = 1.0 + 1e-12
    bent[1, 4, 3] += 1e-9  # a moment block that is not skew
    bent[2, 1, 3] = 0.5
    assert not np.asarray(jax.vmap(_linalg.is_grasp_map)(bent)).any()


def test_solve_margin_general_A_e(lp_instances, lp_highs):
    """A batch whose A_e is not a grasp map (rows mixed by a random orthogonal matrix, which
    keeps the LP's feasible set) goes through the general null space: the same V* as HiGHS."""
    from jaxgrasp import solve_margin

    Q, _ = np.linalg.qr(np.random.default_rng(5).normal(size=(6, 6)))
    A_e = np.einsum("ij,njk->nik", Q, lp_instances.A_e)
    b_e = np.einsum("ij,nj->ni", Q, lp_instances.b_e)
    res = solve_margin(A_e, b_e, lp_instances.A_f, lp_instances.b_f)
    ok = np.asarray(res.converged)
    assert ok.mean() > 0.97
    assert _within(np.asarray(res.margin)[ok], lp_highs["V"][ok]).all()
