"""Sec. 4 force control (jaxgrasp.control): the estimator (46)-(48) against numpy's pinv/lstsq, the
IK under q3 + q4 = Q34 against the FK, and the simulated controller's steady state against the
spring model's static equilibrium and the statics (18).

One simulation batch (6 trials × 4 fingers, 10 s at 1 kHz; compiled once) is shared by the
simulation tests and the CLI test: trials 0-2 have no joint friction, trials 3-5 friction up
to 20 % of τ_max. The dither mode has its own batch of the same shape (one more compilation),
with trial 5's friction symmetric at the full 20 %, shared with its CLI test.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

import jaxgrasp as jg
from jaxgrasp import control
from jaxgrasp.kinematics import finger_fk, finger_jacobian, finger_torques

N_RAND = 200
T_SIM = 6


def _random_J(rng, n):
    """Finger-like Jacobians (n, 3, 4): three columns with lever arms 0.01..0.3 m, one unit column."""
    J = rng.normal(size=(n, 3, 4)) * rng.uniform(0.01, 0.3, size=(n, 1, 4))
    J[:, :, 3] = rng.normal(size=(n, 3))
    J[:, :, 3] /= np.linalg.norm(J[:, :, 3], axis=-1, keepdims=True)
    return J


# --------------------------------------------------------------------------- estimator (46)-(48)


def test_estimate_zero_friction_is_exact_pinv():
    rng = np.random.default_rng(1)
    J = _random_J(rng, N_RAND)
    f = rng.normal(scale=20.0, size=(N_RAND, 3))
    tau = np.einsum("nij,ni->nj", J, f)  # Jᵀ f
    z = np.zeros((N_RAND, 4))
    est = np.asarray(control.estimate_force(J, tau, z, z))
    ref = np.stack([np.linalg.lstsq(J[k].T, tau[k], rcond=None)[0] for k in range(N_RAND)])
    assert np.allclose(est, ref, rtol=0, atol=1e-9 * np.abs(f).max())
    assert np.allclose(est, f, rtol=0, atol=1e-9 * np.abs(f).max())
    # τ not in the range of Jᵀ: still the least-squares solution (numpy's pinv)
    tau2 = tau + rng.normal(size=tau.shape)
    est2 = np.asarray(control.estimate_force(J, tau2, z, z))
    ref2 = np.einsum("nij,nj->ni", np.linalg.pinv(np.swapaxes(J, 1, 2)), tau2)
    assert np.allclose(est2, ref2, rtol=1e-9, atol=1e-9)


def test_estimate_known_friction_error_within_pinv_image_of_upsilon():
    rng = np.random.default_rng(2)
    J = _random_J(rng, N_RAND)
    f = rng.normal(scale=20.0, size=(N_RAND, 3))
    fm = rng.uniform(0, 1.0, size=(N_RAND, 4))
    fp = rng.uniform(0, 1.0, size=(N_RAND, 4))
    tau_f = rng.uniform(-fm, fp)  # the true friction, somewhere in Υ
    tau = np.einsum("nij,ni->nj", J, f) - tau_f  # (46): τ + τ_f = Jᵀ f
    est = np.asarray(control.estimate_force(J, tau, fm, fp))
    P = np.linalg.pinv(np.swapaxes(J, 1, 2))  # (Jᵀ)⁺ by numpy's SVD
    expected = f + np.einsum("nij,nj->ni", P, 0.5 * (fp - fm) - tau_f)
    assert np.allclose(est, expected, rtol=0, atol=1e-9)
    bound = np.asarray(control.estimate_error_bound(J, fm, fp))
    assert np.allclose(bound, np.einsum("nij,nj->ni", np.abs(P), 0.5 * (fm + fp)), rtol=1e-10, atol=0)
    assert np.all(np.abs(est - f) <= bound + 1e-9)
    # the bound is attained: friction at the vertex of Υ that pushes component 0 furthest
    vert = np.where(P[:, 0, :] > 0, -fm, fp)
    est_v = np.asarray(control.estimate_force(J, np.einsum("nij,ni->nj", J, f) - vert, fm, fp))
    assert np.allclose(np.abs(est_v - f)[:, 0], bound[:, 0], rtol=1e-9, atol=1e-9)
    # the mean of Υ itself is estimated exactly
    est_m = np.asarray(control.estimate_force(J, np.einsum("nij,ni->nj", J, f) - 0.5 * (fp - fm), fm, fp))
    assert np.allclose(est_m, f, rtol=0, atol=1e-9)


def test_estimate_on_the_paper_finger_and_batch_shapes():
    hand = jg.paper_hand()
    rng = np.random.default_rng(3)
    q = np.array([0.0, 0.3, -0.4, 0.5, -0.03]) + rng.normal(scale=0.1, size=(2, 5, 5)) * [0, 1, 1, 1, 0.1]
    f = rng.normal(scale=10.0, size=(2, 5, 3))
    J = np.asarray(finger_jacobian(hand, 0, q))[..., 1:]
    tau = np.asarray(finger_torques(hand, 0, q, f))  # eq. (18), independent code path
    z = np.zeros((2, 5, 4))
    est = np.asarray(control.estimate_force(J, tau, z, z))
    assert est.shape == (2, 5, 3)
    assert np.allclose(est, f, atol=1e-8)


@pytest.mark.parametrize(
    "args, match",
    [
        ((np.zeros((3, 3)), np.zeros(4), np.zeros(4), np.zeros(4)), "J: expected shape"),
        ((np.zeros((3, 4)), np.zeros(3), np.zeros(4), np.zeros(4)), "tau: expected shape"),
        ((np.eye(3, 4), np.zeros(4), -np.ones(4), np.zeros(4)), "tau_fm: friction bounds must be >= 0"),
        ((np.eye(3, 4), np.full(4, np.nan), np.zeros(4), np.zeros(4)), "tau: contains NaN"),
    ],
)
def test_estimate_rejects_bad_input(args, match):
    with pytest.raises(ValueError, match=match):
        control.estimate_force(*args)


# --------------------------------------------------------------------------- g(p) under q3 + q4 = Q34


@pytest.fixture(scope="module")
def ex3():
    from pipeline.control_sim import example3_grasp

    return example3_grasp()


def test_ik_fixed_q34_round_trip(ex3):
    hand = jg.paper_hand()
    rng = np.random.default_rng(4)
    for i in range(4):
        q0 = ex3["joints"][i]
        p0 = np.asarray(finger_fk(hand, i, q0))
        q34 = q0[2] + q0[3]
        qa, ok = control.ik_fixed_q34(hand, i, p0, q34, q0[0], q0[1:])
        assert bool(ok) and np.allclose(np.asarray(qa), q0[1:], atol=1e-10), (i, np.asarray(qa) - q0[1:])
        dp = rng.normal(scale=0.001, size=(32, 3))  # a 1 mm squeeze
        qa, ok = control.ik_fixed_q34(hand, i, p0 + dp, np.full(32, q34), np.full(32, q0[0]), np.tile(q0[1:], (32, 1)))
        qa, ok = np.asarray(qa), np.asarray(ok)
        # finger 2's pad is almost on its joint-2 axis (σ3(J) = 3 mm): about half the moves are out of reach
        assert ok.all() if i != 2 else ok.mean() > 0.25, (i, ok.mean())
        full = np.concatenate([np.full((32, 1), q0[0]), qa], axis=1)
        resid = np.linalg.norm(np.asarray(finger_fk(hand, i, full)) - (p0 + dp), axis=-1)
        assert np.all(resid[ok] < 1e-12) and np.all(resid[~ok] > 1e-9) and np.all(resid < 0.005)
        assert np.allclose(qa[:, 1] + qa[:, 2], q34, atol=1e-12)
        # the branch nearest to the contact joints: a 0.1 mm step moves the joints continuously
        qs, ok = control.ik_fixed_q34(
            hand, i, p0 + dp / 30, np.full(32, q34), np.full(32, q0[0]), np.tile(q0[1:], (32, 1))
        )
        assert np.asarray(ok).all() and np.max(np.abs(np.asarray(qs) - q0[1:])) < 0.05


# --------------------------------------------------------------------------- the simulation


@pytest.fixture(scope="module")
def sim(ex3):
    hand = jg.paper_hand()
    tr = control.random_trials(T_SIM, seed=11, friction_share=0.2, hand=hand)
    fm, fp = tr.tau_fm.copy(), tr.tau_fp.copy()
    fm[:3] = 0.0
    fp[:3] = 0.0
    tr = control.Trials(fm, fp, tr.k_n, tr.k_t)
    res = control.simulate(hand, ex3["joints"], ex3["f_d_hand"], ex3["normals_hand"], tr, mu=ex3["mu"], duration_s=10.0)
    return tr, res


def _f_d_fingers(ex3):
    R = np.asarray(jg.paper_hand().R_h_i0)
    return np.einsum("iba,ib->ia", R, ex3["f_d_hand"])


def test_steady_state_without_friction_matches_the_spring_equilibrium(ex3, sim):
    tr, res = sim
    hand = jg.paper_hand()
    f_d = _f_d_fingers(ex3)
    R = np.asarray(hand.R_h_i0)
    for t in range(3):
        assert res.settle_s[t] <= 10.0 and res.settle_true_s[t] <= 10.0
        assert np.all(res.f_tracking_err_rel[t] < 0.02), res.f_tracking_err_rel[t]
        assert np.all(np.abs(res.qdot_final[t]) < 1e-2)
        for i in range(4):
            n = R[i].T @ ex3["normals_hand"][i]
            n /= np.linalg.norm(n)
            K = tr.k_n[t, i] * np.outer(n, n) + tr.k_t[t, i] * (np.eye(3) - np.outer(n, n))
            q0 = ex3["joints"][i]
            p_eq = np.asarray(finger_fk(hand, i, q0)) + np.linalg.solve(K, f_d[i])  # spring statics: K δ = f_d
            q_fin = np.concatenate([[q0[0]], res.q_final[t, i]])
            p_fin = np.asarray(finger_fk(hand, i, q_fin))
            assert np.linalg.norm(p_fin - p_eq) < 0.02 * np.linalg.norm(p_eq - finger_fk(hand, i, q0)) + 1e-6
            # statics (18): without friction the motor holds exactly Jᵀ f_d (to the remaining force error)
            tau_d = np.asarray(finger_torques(hand, i, q_fin, f_d[i]))
            assert np.allclose(res.tau_final[t, i], tau_d, rtol=0, atol=0.02 * np.abs(tau_d).max())
            # the pad's bending angle is held: q3 + q4 = Q34(q2⁰)
            assert abs(res.q_final[t, i, 1] + res.q_final[t, i, 2] - (q0[2] + q0[3])) < 1e-3


def test_with_friction_the_estimate_settles_and_its_error_is_the_friction_image(ex3, sim):
    tr, res = sim
    hand = jg.paper_hand()
    for t in range(3, T_SIM):
        assert res.settle_s[t] <= 10.0
        assert np.all(res.f_hat_tracking_err_rel[t] <= control.SETTLE_TOL)
        assert np.all(np.abs(res.qdot_final[t]) < 1e-4)  # (nearly) stuck: the hyperstatic case
        # friction inside Υ, and Jᵀ f = τ + τ_f at rest (46)
        assert np.all(res.tau_f_final[t] >= -tr.tau_fm[t] - 1e-12) and np.all(
            res.tau_f_final[t] <= tr.tau_fp[t] + 1e-12
        )
        for i in range(4):
            q = np.concatenate([[ex3["joints"][i, 0]], res.q_final[t, i]])
            J = np.asarray(finger_jacobian(hand, i, q))[:, 1:]
            assert np.allclose(J.T @ res.f_final[t, i], res.tau_final[t, i] + res.tau_f_final[t, i], atol=1e-4)
            P = np.linalg.pinv(J.T)
            err = res.f_hat_final[t, i] - res.f_final[t, i]
            mean = 0.5 * (tr.tau_fp[t, i] - tr.tau_fm[t, i])
            assert np.allclose(err, P @ (mean - res.tau_f_final[t, i]), atol=1e-3 * np.linalg.norm(res.f_final[t, i]))
            assert np.all(np.abs(err) <= np.abs(P) @ (0.5 * (tr.tau_fm[t, i] + tr.tau_fp[t, i])) + 1e-9)
    assert np.all(res.estimation_err_rel[3:] <= res.estimation_bound_rel[3:] + 1e-9)
    assert np.all(res.estimation_err_rel[:3] < 1e-3)  # no friction: the estimate is exact at rest (to the last creep)


def test_trace_and_no_recompilation(ex3, sim):
    _, res = sim
    assert res.t.shape == (10_000,) and res.trace_f.shape == (10_000, 4, 3)
    assert np.allclose(res.trace_f[-1], res.f_final[0], atol=1e-3 * np.abs(res.f_final[0]).max())
    n0 = control._sim_jit._cache_size()
    tr2 = control.random_trials(T_SIM, seed=12, hand=jg.paper_hand())
    control.simulate(
        jg.paper_hand(), ex3["joints"], ex3["f_d_hand"], ex3["normals_hand"], tr2, mu=ex3["mu"], duration_s=10.0
    )
    assert control._sim_jit._cache_size() == n0


def test_simulate_rejects_bad_input(ex3):
    hand = jg.paper_hand()
    tr = control.random_trials(2, seed=0, hand=hand)
    with pytest.raises(ValueError, match="joints"):
        control.simulate(hand, ex3["joints"][:3], ex3["f_d_hand"], ex3["normals_hand"], tr)
    with pytest.raises(ValueError, match="f_d_hand"):
        control.simulate(hand, ex3["joints"], np.zeros((4, 3)), ex3["normals_hand"], tr)
    with pytest.raises(ValueError, match="trace_trial"):
        control.simulate(hand, ex3["joints"], ex3["f_d_hand"], ex3["normals_hand"], tr, trace_trial=5)
    with pytest.raises(ValueError, match="friction_share"):
        control.random_trials(2, friction_share=1.5)


# --------------------------------------------------------------------------- mode "dither"


@pytest.fixture(scope="module")
def sim_dither(ex3, sim):
    hand = jg.paper_hand()
    tr, _ = sim
    fm, fp = tr.tau_fm.copy(), tr.tau_fp.copy()
    fm[5] = fp[5] = 0.2 * np.asarray(hand.tau_max)  # symmetric Υ at the full 20 %: its mean is 0
    tr = control.Trials(fm, fp, tr.k_n, tr.k_t)
    res = control.simulate(
        hand, ex3["joints"], ex3["f_d_hand"], ex3["normals_hand"], tr, mu=ex3["mu"], duration_s=10.0, mode="dither"
    )
    return tr, res


def test_dither_period_averaged_friction_is_the_mean_of_upsilon(ex3, sim_dither):
    """The principle of the mode: a joint that slides back and forth all the time sees -τ_fm and
    +τ_fp for equal times, so its friction averaged over a dither period is (τ_fp - τ_fm)/2, the
    mean of Υ that (48) assumes; at rest (the paper's mode) it can be anywhere in Υ."""
    tr, res = sim_dither
    tmax = np.asarray(jg.paper_hand().tau_max)
    mean, w = 0.5 * (tr.tau_fp - tr.tau_fm), 0.5 * (tr.tau_fp + tr.tau_fm)
    dev = np.abs(res.tau_f_avg_final - mean)
    # exact (to rounding) where the joint slid in every physics step of the last period ...
    assert np.mean(dev[3:] <= 1e-9 * tmax) > 0.9, dev[3:]
    # ... and within 15 % of Υ's half-width everywhere: joint 4 of finger 0 holds 3.5 of its 5.6 N·m,
    # so the dither peaks saturate there and with the full 20 % of friction it sticks for a few steps
    assert np.all(dev <= 0.15 * w + 1e-12), (dev / np.maximum(w, 1e-12)).max()
    assert np.allclose(mean[5], 0.0) and np.median(np.abs(res.tau_f_avg_final[5])) <= 1e-9
    # and it keeps sliding: the instantaneous friction of the last step is at a bound of Υ
    fric = tr.tau_fm[3:] + tr.tau_fp[3:] > 0
    at_bound = np.isclose(res.tau_f_final[3:], -tr.tau_fm[3:], atol=1e-9) | np.isclose(
        res.tau_f_final[3:], tr.tau_fp[3:], atol=1e-9
    )
    assert np.mean(at_bound[fric]) > 0.9


def test_dither_true_force_reaches_f_d(ex3, sim, sim_dither):
    _, res = sim_dither
    _, paper = sim
    f_d = _f_d_fingers(ex3)
    assert res.mode == "dither" and paper.mode == "paper"
    # the period-averaged true force settles within 5 % of f_d in 10 s in every trial (the paper's mode: estimate only)
    assert np.all(res.settle_true_s <= 10.0) and np.all(res.f_tracking_err_rel <= control.SETTLE_TOL), (
        res.settle_true_s,
        res.f_tracking_err_rel,
    )
    assert np.all(res.settle_s <= 10.0) and np.all(res.f_hat_tracking_err_rel <= control.SETTLE_TOL)
    assert np.all(paper.settle_true_s[3:] >= 10.0)
    # independent of the estimator: the final period average of the simulated contact force against f_d
    assert np.all(
        np.linalg.norm(res.f_final - f_d[None], axis=-1) <= control.SETTLE_TOL * np.linalg.norm(f_d, axis=-1)[None]
    )
    # the estimate is unbiased again: its error is a small fraction of the paper mode's on the same plants
    assert np.max(res.estimation_err_rel[3:5]) < 0.01 and np.max(paper.estimation_err_rel[3:5]) > 0.1
    # the price is a ripple on the instantaneous force (the dither's floor dithers a joint without friction too)
    assert np.all(res.ripple_rel.max(axis=1) > 0.01) and np.all(res.ripple_rel < 0.3)
    assert np.all(paper.ripple_rel[:3] < 0.02)
    assert res.trace_f_avg.shape == res.trace_f.shape
    assert np.allclose(res.trace_f_avg[-1], res.f_final[0], atol=1e-9)


def test_dither_rejects_bad_input(ex3):
    hand = jg.paper_hand()
    tr = control.random_trials(2, seed=0, hand=hand)
    args = (hand, ex3["joints"], ex3["f_d_hand"], ex3["normals_hand"], tr)
    with pytest.raises(ValueError, match="mode"):
        control.simulate(*args, mode="sliding")
    with pytest.raises(ValueError, match="dither: only with mode='dither'"):
        control.simulate(*args, dither=control.Dither())
    with pytest.raises(ValueError, match="dither.hz"):
        control.simulate(*args, mode="dither", dither=control.Dither(hz=300.0))


def test_cli_control_sim_dither_json(capsys, sim_dither):
    from graspdb.cli import main

    n0 = control._sim_jit._cache_size()
    assert main(["control-sim", "--json", "--trials", str(T_SIM), "--mode", "dither"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert control._sim_jit._cache_size() == n0  # the fixture's compilation is reused
    for k in (
        "trials",
        "settle_s",
        "final_error_rel",
        "friction_share",
        "mode",
        "settle_s_true",
        "true_within_5pct_share",
    ):
        assert k in rep, k
    assert rep["mode"] == "dither" and "period" in rep["controlled_force"] and "period" in rep["true_force"]
    assert rep["true_within_5pct_share"] >= 5 / 6 and rep["settle_s_true"] <= 10.0
    assert rep["choices"]["dither"]["hz"] == control.Dither().hz
    amp = rep["choices"]["dither"]["amplitude_share_of_tau_max_max"]
    assert control.Dither().floor - 1e-12 <= min(amp) and max(amp) <= control.Dither().cap + 1e-12
    assert 0 < rep["ripple"]["ripple_rel_max"] < 0.5


# --------------------------------------------------------------------------- CLI


def test_cli_control_sim_json_and_plot(tmp_path, capsys, sim):
    from graspdb.cli import main

    png = tmp_path / "f.png"
    rc = main(["control-sim", "--json", "--trials", str(T_SIM), "--plot", str(png)])
    out = capsys.readouterr().out
    assert rc == 0
    rep = json.loads(out)
    for k in ("trials", "settle_s", "final_error_rel", "friction_share"):
        assert k in rep
    assert rep["trials"] == T_SIM and rep["friction_share"] == 0.2 and rep["mode"] == "paper"
    assert rep["settle_s"] <= 10.0 and rep["final_error_rel"] <= control.SETTLE_TOL
    assert rep["estimation"]["within_bound"]
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_cli_control_sim_stored_grasp_equals_example3(tmp_path, capsys, ex3, sim):
    """The Example 3 grasp stored as a grasp record (docs/contracts.md) gives the same simulation as the default."""
    from db.store import Store
    from graspdb.cli import main
    from pipeline.examples import EXAMPLE_R_HM, example3_contacts_m

    c_m, n_m = example3_contacts_m()
    rec = {"stable_pose": 0, "quality": {"margin_N": 1.0, "xi_N": 1.0, "sigma": [1.0, 1.0, 1.0], "resist_min_N": 1.0},
           "object_in_hand": {"position_m": [0.0, 0.3, 0.0], "rotation": EXAMPLE_R_HM.tolist()}, "prismatic_m": [0.0, 0.0],
           "fingers": [{"contact_part_m": c_m[i].tolist(), "normal_part": n_m[i].tolist(), "force_hand_N": ex3["f_d_hand"][i].tolist(),
                        "joints": ex3["joints"][i].tolist(), "torques_Nm": [0.0] * 4} for i in range(4)]}  # fmt: skip
    db = tmp_path / "g.db"
    with Store(db) as st:
        st.upsert_part("mirror", "mesh", 2.32, ex3["mu"])
        st.replace_part(
            "mirror", "h", jg.paper_hand().name, {}, [{"rotation": np.eye(3).tolist(), "probability": 1.0}], [rec]
        )
    args = ["control-sim", "--json", "--trials", str(T_SIM)]
    assert main([*args, "--db", str(db), "mirror", "--stable-pose", "0"]) == 0
    stored = json.loads(capsys.readouterr().out)
    assert main(args) == 0
    default = json.loads(capsys.readouterr().out)
    assert "mirror pose 0 rank 1" in stored["grasp"]
    for k in ("settle_s", "final_error_rel", "settle_s_max"):
        assert stored[k] == pytest.approx(default[k], rel=1e-9, abs=1e-12), k
    assert stored["estimation"]["est_error_rel_max"] == pytest.approx(
        default["estimation"]["est_error_rel_max"], rel=1e-9
    )


def test_cli_control_sim_errors(tmp_path, capsys):
    from graspdb.cli import main

    assert main(["control-sim", "--db", str(tmp_path / "none.db"), "part"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("graspdb: error:") and "none.db" in err and err.count("\n") == 1
    assert main(["control-sim", "--friction-share", "2"]) == 2
    assert "--friction-share" in capsys.readouterr().err


def test_public_exports():
    assert jg.estimate_force is control.estimate_force and jg.simulate_control is control.simulate
    assert jg.ik_fixed_q34 is control.ik_fixed_q34 and jg.ControlGains is control.ControlGains
