"""The paper's worked examples, reproduced with the engine.

:func:`example3_forces` is Example 3 *before* optimization: the paper's initial contacts A–D,
q_s = 0 and p_m,xz = (10, 63) mm; the engine chooses every finger's IK branch (the
combination with the largest margin, all combinations solved as one batch), solves the
max–min force LP and the disturbance ellipsoid, and reports them beside the paper's
ξ = 7.1 N. The paper's numbers are read from ``data/paper_examples.json`` (a verbatim copy
of the seed's ``examples.json``).
"""

from __future__ import annotations

import importlib.resources
import json
from functools import lru_cache

import jax
import numpy as np

import jaxgrasp as jg
from jaxgrasp.grasp import branch_combinations, branch_problems, finger_constraints
from jaxgrasp.kinematics import EXAMPLE_R_HM, example_contacts_in_hand, example_p_m

G_MS2 = 9.81
LETTERS = "ABCD"


@lru_cache(maxsize=1)
def paper_examples() -> dict:
    """The paper's numbers (Sec. 2.1, Examples 1-3) in the paper's units (mm, deg, N, kg)."""
    with importlib.resources.files("pipeline").joinpath("data/paper_examples.json").open() as f:
        return json.load(f)


_constraints = jax.jit(finger_constraints, static_argnames=("K", "mode"))


def evaluate_configuration(hand, contacts_h, normals_h, q_s, p_m, mg, mu, K=8, mode="paper"):
    """Best IK-branch combination of one grasp configuration: dict of arrays (SI, Σ_h)."""
    fc = _constraints(hand, np.asarray(contacts_h), np.asarray(normals_h), np.asarray(q_s), np.float64(mu), K=K, mode=mode)
    valid = np.asarray(fc.valid)
    combos = branch_combinations(valid)
    if len(combos) == 0:
        bad = [LETTERS[i] for i in range(4) if not valid[i].any()]
        raise ValueError(f"contact(s) {', '.join(bad)} cannot be reached by their finger at q_s = {np.round(np.asarray(q_s) * 1e3, 1).tolist()} mm")
    A_e, b_e, A_f, b_f = branch_problems(fc, combos, contacts_h, p_m, mg)
    res = jg.solve_margin(A_e, b_e, A_f, b_f)
    k = int(np.argmax(np.where(np.asarray(res.converged), np.asarray(res.margin), -np.inf)))
    branch = combos[k]
    margin = float(res.margin[k])
    ell = jg.disturbance_ellipsoid(contacts_h, p_m, margin)
    forces = np.asarray(res.forces[k])
    JT = np.asarray(fc.JT)[np.arange(4), branch]  # (4, 4, 3)
    return {
        "margin_N": margin,
        "converged": bool(res.converged[k]),
        "forces_h_N": forces,
        "sigma": np.asarray(ell.sigma),
        "xi_N": float(ell.xi),
        "joints": np.asarray(fc.q)[np.arange(4), branch],
        "torques": np.einsum("ijk,ik->ij", JT, forces),
        "branches": branch,
        "n_combinations": len(combos),
        "A_f": A_f[k],
        "b_f": b_f[k],
        "A_e": A_e[k],
        "b_e": b_e[k],
    }


def example3_forces(K: int = 8, mode: str = "paper", hand=None) -> dict:
    """Example 3, forces only, at the paper's initial configuration. Returns a JSON-able dict."""
    ex = paper_examples()["example_3"]
    init = ex["initial"]
    hand = jg.paper_hand() if hand is None else hand
    c_m = np.array([ex["contacts_m_mm"][k] for k in LETTERS], float) * 1e-3
    n_m = np.array([ex["normals_m"][k] for k in LETTERS], float)
    p_m = example_p_m("example_3_initial")
    contacts_h, normals_h = example_contacts_in_hand(c_m, n_m, p_m)
    mass = float(ex["derived_not_printed"]["mass_kg"])
    mg = mass * G_MS2 * np.asarray(ex["derived_not_printed"]["gravity_direction_h"], float)
    mu = float(paper_examples()["hand_sec_2_1"]["friction_mu_urethane_mirror"])
    q_s = np.asarray(init["q_s_mm"], float) * 1e-3
    ours = evaluate_configuration(hand, contacts_h, normals_h, q_s, p_m, mg, mu, K=K, mode=mode)
    # The paper's ellipsoid mixes N and N·m; with positions in mm the moment rows weigh 1000×
    # more. Its σ depend on the length unit, so we also report them as if computed in mm.
    ell_mm = jg.disturbance_ellipsoid(contacts_h * 1e3, p_m * 1e3, ours["margin_N"])
    res = jg.disturbance_resistance(ours["A_e"], ours["b_e"], ours["A_f"], ours["b_f"], p_m)
    R_hm = EXAMPLE_R_HM
    return {
        "paper": {"xi_N": init["xi_N"], "forces_N": init["forces_N"], "q_s_mm": init["q_s_mm"], "p_m_xz_mm": init["p_m_xz_mm"]},
        "ours": {
            "xi_N": ours["xi_N"],
            "margin_N": ours["margin_N"],
            "dmin_sigma_N": (ours["margin_N"] * ours["sigma"]).tolist(),
            "xi_mm_units_N": float(ell_mm.xi),
            "dmin_sigma_mm_units_N": (ours["margin_N"] * np.asarray(ell_mm.sigma)).tolist(),
            "resist_min_N": float(res.resist_min),
            "forces_hand_N": ours["forces_h_N"].tolist(),
            "forces_part_N": (ours["forces_h_N"] @ R_hm).tolist(),
            "joints": ours["joints"].tolist(),
            "torques": ours["torques"].tolist(),
            "q_s_m": q_s.tolist(),
            "p_m_xz_m": [float(p_m[0]), float(p_m[2])],
            "converged": ours["converged"],
            "ik_branches": ours["branches"].tolist(),
            "ik_combinations_solved": ours["n_combinations"],
        },
        "choices": {
            "polyhedron": f"{mode} (eq. 28: inscribed {K}-gon cone capped at Theorem 3's edge maxima)" if mode == "paper" else f"exact ({K}-gon cone ∩ |Jᵀf| <= τ_max)",
            "K": K,
            "mass_kg": mass,
            "gravity": "m·g along +Y_h (ERRATA: derived from the printed force sums)",
            "mu": mu,
            "p_m_y_m": float(p_m[1]),
            "frame_map": "(X_h, Y_h, Z_h) = (Z_m, Y_m, -X_m) (the printed map is a reflection; see jaxgrasp/kinematics.py)",
            "tau_max": "joints 2..5: 2.8, 11.2, 5.6 N·m and 120 N (see jaxgrasp/data/paper_hand.yaml)",
            "ik_branch": "per finger, the branch combination with the largest margin",
            "units": "SI; the ellipsoid's σ mix N and N·m, so they depend on the length unit (mm variant reported too)",
        },
    }


def example3_sensitivity(K: int = 8) -> dict:
    """ξ at Example 3's initial configuration under other readings of the joint limits.

    The joint-side limits are the largest inferred quantity (ERRATA): the paper gives motor
    torques (1.4 / 0.3 N·m) and gear ratios, not joint limits. This reruns the example with the
    motor torques taken literally as joint limits (no gear multiplication).
    """
    import dataclasses

    hand = jg.paper_hand()
    literal = np.asarray(hand.tau_max).copy()
    literal[:, :3] = 1.4  # joints 2..4: motor torque, no gear
    literal[:, 3] = np.asarray(hand.tau_max)[:, 3] / 4.0  # joint 5: no 1:4 gear
    lit = dataclasses.replace(hand, tau_max=jax.numpy.asarray(literal))
    out = {}
    for name, h in (("geared (ours)", hand), ("motor torques as joint limits", lit)):
        r = example3_forces(K=K, hand=h)["ours"]
        out[name] = {"xi_N": r["xi_N"], "margin_N": r["margin_N"], "tau_max_finger0": np.asarray(h.tau_max)[0].tolist()}
    return out
