"""``graspdb control-sim``: the Sec. 4 force controller on simulated fingers, for a stored or Example 3 grasp.

:func:`example3_grasp` and :func:`stored_grasp` give the controller's inputs (joints at first
contact, the optimal forces as references, the contact normals, the pad friction);
:func:`run` simulates many random plants in one batch (:func:`jaxgrasp.control.simulate`) and
summarizes them in the JSON form of docs/contracts.md (Command line, control-sim); :func:`plot` draws force against time for one trial
(matplotlib, imported lazily, Agg backend).
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from jaxgrasp import control
from jaxgrasp.polyhedron import DEFAULT_MODE


def example3_grasp() -> dict:
    """Example 3 at the paper's initial configuration (pipeline.examples.example3_forces): the
    engine's optimal forces are the references. Returns the controller inputs (SI, Σ_h).

    The forces come from the hull-cap polyhedron (mode "hull"), the one the catalog's stored
    grasps use, so the default run and a ``--db`` run are alike; Example 3 itself is reported
    with eq. (28) as printed ("printed"), whose initial forces are about half as large."""
    from pipeline.examples import (
        example3_contacts_m,
        example3_forces,
        example_contacts_in_hand,
        example_p_m,
        paper_examples,
    )

    ours = example3_forces(mode=DEFAULT_MODE)["ours"]
    c_m, n_m = example3_contacts_m()
    _, n_h = example_contacts_in_hand(c_m, n_m, example_p_m("example_3_initial"))
    mu = float(paper_examples()["hand_sec_2_1"]["friction_mu_urethane_mirror"])
    return {"source": "example 3 (initial configuration, engine's optimal forces, hull cap)", "joints": np.asarray(ours["joints"]),
            "f_d_hand": np.asarray(ours["forces_hand_N"]), "normals_hand": n_h, "mu": mu}  # fmt: skip


def stored_grasp(db: str, part_id: str, stable_pose: int | None = None) -> dict:
    """The best stored grasp of ``part_id`` (optionally of one stable pose) as controller inputs."""
    from db.store import Store

    if not Path(db).exists():
        raise FileNotFoundError(f"{db}: no such database")
    with Store(db, readonly=True) as st:
        gs = st.grasps(part_id, stable_pose=stable_pose, limit=1)
        parts = {p["id"]: p for p in st.parts()}
    if not gs:
        where = f" in stable pose {stable_pose}" if stable_pose is not None else ""
        raise ValueError(f"{part_id}: no grasps stored{where}")
    g = gs[0]
    try:
        fingers = g["fingers"]
        R = np.asarray(g["object_in_hand"]["rotation"], float)
        joints = np.array([f["joints"] for f in fingers], float)
        f_d = np.array([f["force_hand_N"] for f in fingers], float)
        n_h = np.array([f["normal_part"] for f in fingers], float) @ R.T
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"{db}: grasp {g.get('grasp_id')}: malformed record ({exc})") from None
    mu = float(parts.get(part_id, {}).get("friction", 1.0))
    return {"source": f"{db}: {part_id} pose {g['stable_pose']} rank {g['rank']} (grasp {g['grasp_id']})", "joints": joints,
            "f_d_hand": f_d, "normals_hand": n_h, "mu": mu, "hand_model": g.get("hand_model")}  # fmt: skip


def run(grasp: dict, trials: int = 128, duration_s: float = 10.0, friction_share: float = 0.2, seed: int = 0,
        gains: control.ControlGains | None = None, mode: str = "paper", dither: control.Dither | None = None) -> tuple[dict, control.SimResult]:  # fmt: skip
    """Simulate ``trials`` random plants on ``grasp`` and summarize (docs/contracts.md, Command line: control-sim's JSON).

    Keys: ``mode`` ("paper": the paper's controller; "dither": with the torque dither);
    ``controlled_force`` (what ``settle_s`` and ``final_error_rel`` refer to); ``trials``;
    ``settle_s`` (median over trials of the time after which every finger's controlled force f̂
    stays within 5 % of f_d); ``final_error_rel`` (max over trials and fingers of ‖f̂ - f_d‖/‖f_d‖
    at the end); ``friction_share`` (the friction bounds' upper limit as a share of τ_max); the
    same for the simulated true force f (``true_force``, ``settle_s_true``, ``settle_s_true_max``,
    ``true_within_5pct_share``: the share of trials whose true force stays within 5 % of f_d on
    every finger from some time <= the duration until the end); the ripple of the instantaneous
    true force; and the estimation error: f against f̂ and f_d. In mode "dither" every force is
    the average over one dither period.
    """
    import jaxgrasp as jg

    gains = control.ControlGains() if gains is None else gains
    hand = jg.paper_hand()
    if grasp.get("hand_model") not in (None, hand.name):
        raise ValueError(
            f"hand_model: the grasp was computed for {grasp['hand_model']!r}, only {hand.name!r} is simulated"
        )
    if trials < 1 or trials > 100_000:
        raise ValueError(f"--trials: must be in 1..100000, got {trials}")
    if not 0 < duration_s <= 120:
        raise ValueError(f"--duration: must be in (0, 120] s, got {duration_s}")
    tr = control.random_trials(trials, seed=seed, friction_share=friction_share, hand=hand)
    t0 = time.perf_counter()
    res = control.simulate(hand, grasp["joints"], grasp["f_d_hand"], grasp["normals_hand"], tr, mu=grasp["mu"],
                     duration_s=duration_s, gains=gains, mode=mode, dither=dither)  # fmt: skip
    secs = time.perf_counter() - t0
    settled = res.settle_s <= duration_s - gains.dt * 0.5
    settled_true = res.settle_true_s <= duration_s - gains.dt * 0.5
    true_ok = np.max(res.f_tracking_err_rel, axis=1) <= control.SETTLE_TOL
    pct = lambda x, q: float(np.percentile(x, q))
    avg = " averaged over one dither period" if mode == "dither" else ""
    out = {
        "mode": mode,
        "controlled_force": "f̂ = (Jᵀ)⁺(τ + mean of Υ) (47)-(48)"
        + (avg + ", then the 50 ms low-pass" if mode == "dither" else ", through the 50 ms low-pass"),
        "true_force": "f, the simulated contact force" + avg,
        "trials": int(trials),
        "settle_s": float(np.median(res.settle_s)),
        "final_error_rel": float(np.max(res.f_hat_tracking_err_rel)),
        "friction_share": float(friction_share),
        "settle_s_max": float(np.max(res.settle_s)),
        "settle_s_p90": pct(res.settle_s, 90),
        "settled_share": float(np.mean(settled)),
        "duration_s": float(duration_s),
        "settle_s_true": float(np.median(res.settle_true_s)),
        "settle_s_true_p90": pct(res.settle_true_s, 90),
        "settle_s_true_max": float(np.max(res.settle_true_s)),
        "true_within_5pct_share": float(np.mean(settled_true)),
        "ripple": {
            "what": "peak-to-peak of the instantaneous true force over the last second, ‖max f - min f‖ (componentwise)/‖f_d‖",
            "ripple_rel_median": float(np.median(res.ripple_rel)),
            "ripple_rel_p90": pct(res.ripple_rel, 90),
            "ripple_rel_max": float(np.max(res.ripple_rel)),
            "ripple_rel_max_per_finger": np.max(res.ripple_rel, axis=0).tolist(),
        },
        "estimation": {
            "what": "f = simulated contact force, f̂ = (Jᵀ)⁺(τ + mean of Υ) (47)-(48); relative to ‖f_d‖, at the end"
            + avg,
            "est_error_rel_median": float(np.median(res.estimation_err_rel)),
            "est_error_rel_max": float(np.max(res.estimation_err_rel)),
            "est_error_rel_max_per_finger": np.max(res.estimation_err_rel, axis=0).tolist(),
            "est_error_rel_median_per_finger": np.median(res.estimation_err_rel, axis=0).tolist(),
            "bound_rel_max_per_finger": np.max(res.estimation_bound_rel, axis=0).tolist(),
            "within_bound": bool(np.all(res.estimation_err_rel <= res.estimation_bound_rel * (1 + 1e-6) + 1e-9)),
            "true_error_rel_max": float(np.max(res.f_tracking_err_rel)),
            "true_within_5pct_share": float(np.mean(true_ok)),
            "true_settle_s_median": float(np.median(res.settle_true_s)),
        },
        "saturated_steps_share_max": float(np.max(res.saturated_share)),
        "sim_seconds": secs,
        "steps_per_s": float(trials * 4 * len(res.t) / secs),
        "grasp": grasp["source"],
        "choices": {
            "friction": f"Coulomb with stiction, bounds uniform in [0, {friction_share}·τ_max] per finger, joint and direction; "
            "the estimator knows each trial's Υ",
            "contact": "fixed object, linear springs at the contact, k_n log-uniform 10..100 kN/m, k_t = 0.5..1 k_n, tangential capped at mu·f_n",
            "dynamics": "diagonal joint inertia (link masses lumped at the pad + inferred rotor inertia), semi-implicit Euler",
            "rate": f"control at {1 / gains.dt:.0f} Hz, {gains.substeps} physics steps per period",
            "gains": gains._asdict(),
        },
    }
    if mode == "dither":
        d = control.Dither() if dither is None else dither
        amp = control.dither_amplitude(d, tr.tau_fm, tr.tau_fp, np.asarray(hand.tau_max)[None])
        out["choices"]["dither"] = {
            **d._asdict(),
            "what": "d_j = A_j sin(2π hz t) added to each joint torque of (49), A_j = min(max(gain·max(τ_fm,j, τ_fp,j), floor·τ_max,j), cap·τ_max,j); "
            "f̂ and the settling test averaged over one period",
            "amplitude_share_of_tau_max_max": (np.max(amp, axis=(0, 1)) / np.asarray(hand.tau_max)[0]).tolist(),
        }
    return out, res


def plot(res: control.SimResult, grasp: dict, path: str, title: str | None = None) -> None:
    """Force against time for the traced trial: ‖f̂_i‖, ‖f_i‖ and ‖f_d,i‖ (top), the relative
    errors of the estimate f̂ (the controlled force) and of the true force f, with the 5 % line
    (bottom). In mode "dither" the true force is drawn averaged over one dither period (dotted)
    and instantaneous (thin, faint: the ripple). Writes a PNG."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise ValueError("--plot: matplotlib is not installed (pip install 'matplotlib>=3.8,<4')") from None
    import jaxgrasp as jg

    R = np.asarray(jg.paper_hand().R_h_i0)
    f_d = np.einsum("iba,ib->ia", R, np.asarray(grasp["f_d_hand"]))
    fdn = np.linalg.norm(f_d, axis=-1)
    dith = res.mode == "dither" and res.trace_f_avg is not None
    f_tr = res.trace_f_avg if dith else res.trace_f
    lab = "‖f‖ (true, period average)" if dith else "‖f‖ (true)"
    fig, (a0, a1) = plt.subplots(2, 1, figsize=(8, 6.5), sharex=True, constrained_layout=True)
    colors = ["C0", "C1", "C2", "C3"]
    for i in range(4):
        if dith:
            a0.plot(res.t, np.linalg.norm(res.trace_f[:, i], axis=-1), color=colors[i], lw=0.3, alpha=0.35)
        a0.plot(
            res.t,
            np.linalg.norm(res.trace_f_hat[:, i], axis=-1),
            color=colors[i],
            lw=1.4,
            label=f"finger {i}: ‖f̂‖ (estimate)",
        )
        a0.plot(res.t, np.linalg.norm(f_tr[:, i], axis=-1), color=colors[i], lw=0.9, ls=":", label=f"finger {i}: {lab}")
        a0.axhline(fdn[i], color=colors[i], lw=0.8, ls="--")
        err = np.linalg.norm(res.trace_f_hat[:, i] - f_d[i], axis=-1) / fdn[i]
        err_t = np.linalg.norm(f_tr[:, i] - f_d[i], axis=-1) / fdn[i]
        a1.semilogy(res.t, np.maximum(err, 1e-6), color=colors[i], lw=1.2, label=f"finger {i}")
        a1.semilogy(res.t, np.maximum(err_t, 1e-6), color=colors[i], lw=0.9, ls=":")
    a1.axhline(control.SETTLE_TOL, color="k", ls="--", lw=0.8, label="5 %")
    a0.set_ylabel("force [N]" + ("; faint: instantaneous ‖f‖" if dith else ""))
    a0.legend(fontsize=7, ncol=2, loc="lower right")
    a1.set_ylabel("‖f̂ - f_d‖/‖f_d‖ (solid), ‖f - f_d‖/‖f_d‖ (dotted)", fontsize=8)
    a1.set_xlabel("time [s]")
    a1.legend(fontsize=7, ncol=5, loc="upper right")
    a0.set_title(
        title or f"Sec. 4 force control ({res.mode}), {grasp['source'].split(' (')[0]}, trial 0: dashed = f_d",
        fontsize=10,
    )
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
