"""jaxgrasp.synthesis: problems (44)/(45) on Example 3, checked independently.

Every returned grasp is re-checked without the engine: numpy FK of the returned joints puts
each pad on its contact, the joints are within their limits and satisfy constraint (2), the
contacts are points of the set, the forces balance gravity (numpy equilibrium), and the
reported V* is HiGHS's V* at the returned configuration (polyhedra rebuilt by the numpy
reference from finite-difference Jacobians). Also: the envelope-theorem gradient against
finite differences of V*, monotone V, the Example 3 figures, and bad input.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import jaxgrasp as jg
from jaxgrasp import synthesis as S
from jaxgrasp.kinematics import finger_ik_hand
from jaxgrasp.polyhedron import DEFAULT_MODE
from pipeline.examples import (
    EXAMPLE3_MODE,
    EXAMPLE_R_HM,
    example3_forces,
    example_p_m,
    mirror_point_set,
    paper_examples,
)
from tests.reference import highs_margin, np_equilibrium, np_hull_polyhedron, np_printed_polyhedron, pad_rows
from tests.test_kinematics import finger_params, np_fk

HAND = jg.paper_hand()
PAPER_SCOPE = S.SynthesisOptions(grid_y=(0.0,), grid_psi=(0.0,))


@pytest.fixture(scope="module")
def mirror():
    pts, nrm, idx = mirror_point_set()
    ex = paper_examples()
    obj = S.ObjectModel(
        pts,
        nrm,
        ex["example_3"]["derived_not_printed"]["mass_kg"],
        ex["hand_sec_2_1"]["friction_mu_urethane_mirror"],
        name="mirror",
    )
    return obj, idx


@pytest.fixture(scope="module", params=[DEFAULT_MODE, EXAMPLE3_MODE])
def result(mirror, request):
    """Example 3 synthesized in the paper's scope, with the hull cap ("hull", the pipeline's
    default) and with eq. (28) as printed ("printed", Example 3's)."""
    obj, idx = mirror
    opt = dataclasses.replace(PAPER_SCOPE, mode=request.param)
    return S.synthesize(HAND, obj, EXAMPLE_R_HM, idx, example_p_m("example_3_initial"), (0.0, 0.0), opt)


def _mode(result) -> str:
    return result.stats["mode"]


def _np_frames(P, q):
    c2, s2 = np.cos(q[1]), np.sin(q[1])
    c34, s34 = np.cos(q[2] + q[3]), np.sin(q[2] + q[3])
    x5 = np.array([c2 * s34, c34, s2 * s34])
    z5 = P["pad_sign"] * np.array([c2 * c34, -s34, s2 * c34])
    return x5, z5


def _np_jacobian(P, q, h=1e-6):
    J = np.zeros((3, 5))
    for k in range(5):
        e = np.zeros(5)
        e[k] = h
        J[:, k] = (np_fk(P, q + e) - np_fk(P, q - e)) / (2 * h)
    return J


def test_returns_ranked_grasps(result):
    assert result.reason == ""
    assert 1 <= len(result.grasps) <= PAPER_SCOPE.n_results
    V = [g.margin for g in result.grasps]
    assert V == sorted(V, reverse=True)


def test_every_grasp_is_valid_independently(result, mirror):
    obj, _ = mirror
    lo, hi = np.asarray(HAND.q_lower), np.asarray(HAND.q_upper)
    for g in result.grasps:
        assert g.converged and g.status == "optimal"
        # Contacts are points of the set, with the set's normals.
        assert np.array_equal(g.contacts_m, obj.points[g.contact_idx])
        assert np.array_equal(g.normals_m, obj.normals[g.contact_idx])
        contacts_h = g.p_m + g.contacts_m @ g.R_hm.T
        normals_h = g.normals_m @ g.R_hm.T
        A_f, b_f = [], []
        for i in range(4):
            P = finger_params(i)
            q = g.joints[i]
            R, o = np.asarray(HAND.R_h_i0[i]), np.asarray(HAND.p_h_i0[i])
            assert np.abs(o + R @ np_fk(P, q) - contacts_h[i]).max() <= 1e-9  # the pad is on the contact
            assert np.all(q >= lo[i] - 1e-9) and np.all(q <= hi[i] + 1e-9)
            assert abs(q[2] + q[3]) <= float(HAND.q34_max[i]) + 1e-9
            assert q[0] == pytest.approx(g.q_s[i] if i < 2 else 0.0, abs=1e-12)
            x5, z5 = _np_frames(P, q)
            n_i0 = R.T @ normals_h[i]
            assert abs(x5 @ n_i0) <= 1e-9
            assert z5 @ n_i0 >= np.cos(float(HAND.theta_bar[i])) - 1e-9
            JT_h = (_np_jacobian(P, q)[:, 1:]).T @ R.T  # τ = JT_h f_h
            assert np.allclose(JT_h @ g.forces_h[i], g.torques[i], rtol=1e-6, atol=1e-6)
            build = np_printed_polyhedron if _mode(result) == "printed" else np_hull_polyhedron
            A, b = build(normals_h[i], obj.mu, PAPER_SCOPE.K, JT_h, np.asarray(HAND.tau_max)[i])
            if build is np_printed_polyhedron:  # pad to a common row count for the stacked LP
                A, b = pad_rows(A, b, PAPER_SCOPE.K + 56)
            A_f.append(A)
            b_f.append(b)
        A_e, b_e = np_equilibrium(contacts_h, g.p_m, g.mg_h)
        assert np.allclose(g.mg_h, obj.mass_kg * 9.81 * np.array([0, 1.0, 0]))
        assert np.abs(A_e @ g.forces_h.reshape(12) - b_e).max() <= 1e-9 * (1 + np.abs(b_e).max())
        V_ref, _, status = highs_margin(A_e, b_e, np.stack(A_f), np.stack(b_f))
        assert status == "optimal"
        assert g.margin == pytest.approx(V_ref, rel=1e-6, abs=1e-6)
        # ξ and σ from the returned margin (numpy SVD reference is in test_ellipsoid)
        assert g.xi == pytest.approx(g.margin * g.sigma.min(), rel=1e-12)


def test_reported_V_is_the_engine_V_at_the_returned_configuration(result, mirror):
    obj, _ = mirror
    for g in result.grasps:
        ch = g.p_m + g.contacts_m @ g.R_hm.T
        nh = g.normals_m @ g.R_hm.T
        ev = S.evaluate(
            HAND,
            ch[None],
            nh[None],
            g.q_s[None],
            g.p_m[None],
            g.mg_h,
            obj.mu,
            mode=_mode(result),
            branches=g.branches[None],
        )
        assert ev.margin[0] == pytest.approx(g.margin, rel=1e-9, abs=1e-12)


def test_V_never_decreases(result):
    for hist in result.stats["history"]:
        V = [v for _, v in hist]
        assert all(b >= a - 1e-12 for a, b in zip(V, V[1:])), hist


def test_example3_raises_xi_and_balances_the_ellipsoid(result):
    """Issue 3's Example 3 bar: from the paper's initial values, ξ at least 2x with eq. (28) as
    printed (the paper 7.1 -> 22 N; our figures: bench/README.md), d_min·σ nearly equal.
    With the hull cap the initial pose is already strong (23.46 N) and the gain is 1.16x."""
    mode = _mode(result)
    xi0 = example3_forces(mode=mode)["ours"]["xi_N"]
    g = result.grasps[0]
    assert g.xi >= xi0 * (2.0 if mode == "printed" else 1.1), (mode, xi0, g.xi)
    ds = g.margin * g.sigma
    assert ds.max() / ds.min() <= 1.5


def test_gradient_matches_finite_differences(mirror):
    obj, idx = mirror
    pb = S._Problem(HAND, obj, PAPER_SCOPE)
    p0 = example_p_m("example_3_initial")
    R = EXAMPLE_R_HM
    rng = np.random.default_rng(0)
    checked = 0
    for x in np.array([[p0[0], p0[2], 0.004, 0.004]]) + rng.normal(scale=[0.001, 0.001, 0.001, 0.001], size=(12, 4)):
        x[2:] = np.abs(x[2:]) + 0.002
        ev = pb.evaluate(idx[None], R[None], np.array([p0[1]]), x[None])
        if not np.isfinite(ev.margin[0]):
            continue
        g = S.margin_gradient(HAND, x[None], np.array([p0[1]]), obj.points[idx][None], obj.normals[idx][None], R[None],
                              ev.branches, ev.forces, ev.duals, obj.mu)[0]  # fmt: skip

        def fd(h):
            out = np.zeros(4)
            for k in range(4):
                e = np.zeros(4)
                e[k] = h
                Vp = pb.evaluate(idx[None], R[None], np.array([p0[1]]), (x + e)[None], branches=ev.branches).margin[0]
                Vm = pb.evaluate(idx[None], R[None], np.array([p0[1]]), (x - e)[None], branches=ev.branches).margin[0]
                out[k] = (Vp - Vm) / (2 * h)
            return out

        d1, d2 = fd(1e-6), fd(1e-7)
        if not (np.all(np.isfinite(d1)) and np.all(np.isfinite(d2))):
            continue
        if np.abs(d1 - d2).max() > 1e-4 * (1 + np.abs(d1).max()):
            continue  # a kink (the LP's active set changes within ±h): no derivative to compare
        assert np.abs(g - d1).max() <= 1e-4 * (1 + np.abs(d1).max()), (g, d1)
        checked += 1
    assert checked >= 3


def test_unreachable_contacts_give_an_empty_result_with_the_reason(mirror):
    obj, idx = mirror
    far = example_p_m("example_3_initial") + np.array([0.5, 0.0, 0.0])
    res = S.synthesize(HAND, obj, EXAMPLE_R_HM, idx, far, (0.0, 0.0), PAPER_SCOPE)
    assert res.grasps == []
    assert "orientation 0" in res.reason and "reach" in res.reason


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"points": np.zeros((3, 3)), "normals": np.ones((3, 3))}, "P >= 4"),
        ({"points": np.zeros((5, 3)), "normals": np.zeros((5, 3))}, "zero-length normal"),
        ({"points": np.full((5, 3), np.nan), "normals": np.ones((5, 3))}, "NaN"),
        ({"points": np.zeros((5, 3)), "normals": np.ones((4, 3))}, "does not match"),
        ({"points": np.zeros((5, 3)), "normals": np.ones((5, 3)), "mass_kg": 0.0}, "mass_kg"),
        ({"points": np.zeros((5, 3)), "normals": np.ones((5, 3)), "mu": -1.0}, "mu"),
    ],
)
def test_bad_object_is_a_clear_error(kwargs, match):
    args = {"mass_kg": 1.0, "mu": 1.0, "name": "part-x"} | kwargs
    with pytest.raises(ValueError, match=match) as e:
        S.ObjectModel(**args)
    assert "part-x" in str(e.value)


@pytest.mark.parametrize(
    "change, match",
    [
        ({"orientations": np.diag([1.0, 1.0, -1.0])}, "rotation"),
        ({"contacts": np.array([0, 1, 2, 10**6])}, "out of range"),
        ({"contacts": np.array([0.0, 1.0, 2.0, 3.0])}, "integer"),
        ({"contacts": np.array([0, 1, 2])}, "shape"),
        ({"p_m0": np.array([np.nan, 0.0, 0.0])}, "p_m0"),
    ],
)
def test_bad_synthesis_input_is_a_clear_error(mirror, change, match):
    obj, idx = mirror
    args = {"orientations": EXAMPLE_R_HM, "contacts": idx, "p_m0": example_p_m("example_3_initial")} | change
    with pytest.raises(ValueError, match=match):
        S.synthesize(HAND, obj, args["orientations"], args["contacts"], args["p_m0"], (0.0, 0.0), PAPER_SCOPE)


@pytest.mark.parametrize(
    "mode, match", [("paper", "renamed to 'hull'"), ("triples", "renamed to 'printed'"), ("x", "one of")]
)
def test_bad_mode_is_a_clear_error(mode, match):
    with pytest.raises(ValueError, match=match):
        S.SynthesisOptions(mode=mode)


def test_grasp_record_has_the_design_fields(result):
    rec = result.grasps[0].record()
    assert set(rec) >= {"quality", "object_in_hand", "gravity_hand_N", "prismatic_m", "fingers"}
    assert set(rec["quality"]) == {"margin_N", "xi_N", "sigma", "resist_min_N"}
    assert len(rec["fingers"]) == 4
    assert set(rec["fingers"][0]) == {"contact_part_m", "normal_part", "force_hand_N", "joints", "torques_Nm"}
    assert len(rec["fingers"][0]["joints"]) == 5 and len(rec["fingers"][0]["torques_Nm"]) == 4


def test_several_orientations_are_ranked_together(mirror):
    """Two approach orientations in one call: each grasp says which it came from, every
    grasp's object rotation is its orientation's (the paper scope keeps ψ = 0), and the
    ranking runs across both."""
    obj, idx = mirror
    R2 = S.rot_y(np.deg2rad(3.0)) @ EXAMPLE_R_HM
    res = S.synthesize(
        HAND, obj, np.stack([EXAMPLE_R_HM, R2]), idx, example_p_m("example_3_initial"), (0.0, 0.0), PAPER_SCOPE
    )
    assert res.grasps, res.reason
    seen = {g.orientation for g in res.grasps}
    assert seen <= {0, 1} and 0 in seen
    for g in res.grasps:
        assert np.allclose(g.R_hm, [EXAMPLE_R_HM, R2][g.orientation], atol=1e-12)
    V = [g.margin for g in res.grasps]
    assert V == sorted(V, reverse=True)
    # the orientations' rounds run side by side: each ends where it ends alone
    for o, R in enumerate([EXAMPLE_R_HM, R2]):
        alone = S.synthesize(HAND, obj, R, idx, example_p_m("example_3_initial"), (0.0, 0.0), PAPER_SCOPE)
        mine = [g for g in res.grasps if g.orientation == o]
        assert len(mine) == len(alone.grasps)
        assert res.stats["history_by_orientation"].get(o) is not None
        h, h1 = res.stats["history_by_orientation"][o], alone.stats["history_by_orientation"][0]
        assert [n for n, _ in h] == [n for n, _ in h1]
        np.testing.assert_allclose([v for _, v in h], [v for _, v in h1], rtol=0, atol=1e-9)
        for g, g1 in zip(mine, alone.grasps):
            np.testing.assert_array_equal(g.contact_idx, g1.contact_idx)
            assert g.margin == pytest.approx(g1.margin, abs=1e-9)
            np.testing.assert_allclose(g.p_m, g1.p_m, rtol=0, atol=1e-12)


def _start_at(pb, idx, x, p_y, R=EXAMPLE_R_HM):
    ev = pb.evaluate(idx[None], R[None], np.array([p_y]), x[None])
    return S._Start(idx.copy(), R, p_y, x.copy(), float(ev.margin[0]), ev.branches[0], ev.forces[0], ev.duals[0])


def test_contact_round_beats_every_single_finger_move(mirror):
    """(45) tries each finger alone on its n_single nearby points: its result is at least the
    best such move, found here by evaluating every move separately (one LP batch each)."""
    obj, idx = mirror
    opt = S.SynthesisOptions(grid_y=(0.0,), grid_psi=(0.0,), n_single=12)
    pb = S._Problem(HAND, obj, opt)
    p0 = example_p_m("example_3_initial")
    s = _start_at(pb, idx, np.array([p0[0], p0[2], 0.0, 0.0]), p0[1])
    assert np.isfinite(s.V)
    best = s.V
    for i in range(4):
        near = S._neighbours(pb, int(idx[i]), opt.n_single)
        assert len(near) == opt.n_single and near[0] == idx[i]
        assert np.linalg.norm(obj.points[near] - obj.points[idx[i]], axis=1).max() <= opt.r_contact
        moved = np.repeat(idx[None], len(near), axis=0)
        moved[:, i] = near
        ev = pb.evaluate(
            moved,
            np.repeat(EXAMPLE_R_HM[None], len(near), 0),
            np.full(len(near), p0[1]),
            np.repeat(s.x[None], len(near), 0),
        )
        best = max(best, float(ev.margin.max()))
    assert best > s.V + opt.tol_N  # some single move gains here, so the check has teeth
    V0 = s.V
    assert S._contact_round(pb, [s])
    assert s.V >= best - 1e-9 and s.V > V0
    # the reported V is the engine's at the new contacts
    ev = pb.evaluate(s.idx[None], EXAMPLE_R_HM[None], np.array([p0[1]]), s.x[None])
    assert ev.margin[0] == pytest.approx(s.V, rel=1e-9)


def test_cached_reach_areas_cover_only_reachable_positions(mirror):
    """The reach-area cache (per finger, point, R, p_y) serves an area to a start elsewhere:
    it must hold that start's contact, and every corner of its rectangles must be reachable
    by the exact IK at the start's height and normal."""
    obj, idx = mirror
    pb = S._Problem(HAND, obj, PAPER_SCOPE)
    p0 = example_p_m("example_3_initial")
    a = _start_at(pb, idx, np.array([p0[0], p0[2], 0.0, 0.0]), p0[1])
    b = _start_at(pb, idx, np.array([p0[0] + 0.002, p0[2] - 0.002, 0.0, 0.004]), p0[1])
    assert np.isfinite(a.V) and np.isfinite(b.V)
    A = S._areas(pb, a)
    B = S._areas(pb, b)
    assert all(x is y for x, y in zip(A, B))  # cache hits
    off = S._offsets(pb, b)
    for i in range(4):
        assert S.reach.containing(B[i], i, b.x, off[i]).size > 0
        boxes = B[i].boxes[:: max(1, len(B[i].boxes) // 40)]
        corners = np.concatenate([boxes[:, [0, 2]], boxes[:, [0, 3]], boxes[:, [1, 2]], boxes[:, [1, 3]]])
        c_h = obj.points[idx[i]] @ EXAMPLE_R_HM.T + np.array([0.0, p0[1], 0.0])
        n_h = obj.normals[idx[i]] @ EXAMPLE_R_HM.T
        P = np.stack([corners[:, 0], np.full(len(corners), c_h[1]), corners[:, 1]], axis=1)
        sol = finger_ik_hand(HAND, i, P, np.broadcast_to(n_h, P.shape), 0.0)  # the areas are at q_i1 = 0
        assert np.asarray(sol.valid).any(axis=-1).all()


def test_paper_scope_optimizes_n_starts(mirror, monkeypatch):
    """With no extended grid (paper scope), the base starts fill all n_starts slots (they
    used to get half). θ̄ = 60 deg, so that the grid has more than n_starts/2 distinct starts."""
    import dataclasses

    obj, idx = mirror
    hand = dataclasses.replace(HAND, theta_bar=HAND.theta_bar * 0 + np.deg2rad(60.0))
    opt = S.SynthesisOptions(grid_y=(0.0,), grid_psi=(0.0,), rounds=1)
    p0 = example_p_m("example_3_initial")
    distinct = S._distinct_best(
        S._initial_starts_of(S._Problem(hand, obj, opt), idx[None], EXAMPLE_R_HM[None], p0[None], (0.0, 0.0))[0],
        opt.n_starts,
    )
    assert len(distinct) > -(-opt.n_starts // 2)
    seen = []
    real = S._gradient_ascent
    monkeypatch.setattr(S, "_gradient_ascent", lambda pb, starts: (seen.append(len(starts)), real(pb, starts))[1])
    S.synthesize(hand, obj, EXAMPLE_R_HM, idx, p0, (0.0, 0.0), opt)
    assert seen == [len(distinct)]
