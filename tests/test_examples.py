"""pipeline.examples: Example 3's forces re-checked independently with numpy.

The result of :func:`example3_forces` is checked against what it claims, rebuilt from the paper's
data with numpy only (no jaxgrasp in the references): force and moment equilibrium with
m·g = 2.32·9.81 N along +Y_h, the friction cones (mu = 2.86), the joint limits, and the
disturbance ellipsoid (numpy pinv + SVD of G(p_m)^+ A_e). The bundled copy of the paper's
numbers is compared with the seed's examples.json.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

import jaxgrasp as jg
from jaxgrasp.kinematics import finger_fk_hand, finger_torques
from pipeline.examples import (
    EXAMPLE3_MODE,
    evaluate_configuration,
    example3_forces,
    example3_sensitivity,
    paper_examples,
)

ROOT = Path(__file__).resolve().parent.parent
BUNDLED = ROOT / "pipeline" / "data" / "paper_examples.json"
MASS_KG, G, MU = 2.32, 9.81, 2.86
#: Σ_m -> Σ_h: (X_h, Y_h, Z_h) = (Z_m, Y_m, -X_m), written out here independently of the engine.
R_HM = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])
HAND = jg.paper_hand()


def _seed_examples() -> Path:
    env = os.environ.get("GRASPDB_SEED")
    return Path(env) / "examples.json" if env else Path("/work/shared/seed/examples.json")


def _np_skew(x):
    return np.array([[0.0, -x[2], x[1]], [x[2], 0.0, -x[0]], [-x[1], x[0], 0.0]])


def _np_A_e(contacts):
    """[G(p_0) … G(p_3)] with G(p) = [I; S(p)], from numpy cross products (S(p) e_j = p × e_j)."""
    cols = []
    for p in contacts:
        S = np.stack([np.cross(p, e) for e in np.eye(3)], axis=1)
        cols.append(np.vstack([np.eye(3), S]))
    return np.hstack(cols)


@pytest.fixture(scope="module")
def result():
    return example3_forces()


@pytest.fixture(scope="module")
def geometry(result):
    """Contacts, inward normals and p_m in Σ_h [m], rebuilt from the paper's mirror-frame data."""
    ex = json.loads(BUNDLED.read_text())["example_3"]
    o, ch = result["ours"], result["choices"]
    p_m = np.array([o["p_m_xz_m"][0], ch["p_m_y_m"], o["p_m_xz_m"][1]])
    c_m = np.array([ex["contacts_m_mm"][k] for k in "ABCD"], float) * 1e-3
    n_m = np.array([ex["normals_m"][k] for k in "ABCD"], float)
    contacts = p_m + c_m @ R_HM.T
    normals = n_m @ R_HM.T
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    return {"p_m": p_m, "contacts": contacts, "normals": normals, "ex": ex}


def test_configuration_is_the_papers(result, geometry):
    o, ch, ex = result["ours"], result["choices"], geometry["ex"]
    assert o["q_s_m"] == pytest.approx(np.asarray(ex["initial"]["q_s_mm"]) * 1e-3, abs=1e-15)
    assert o["p_m_xz_m"] == pytest.approx(np.asarray(ex["initial"]["p_m_xz_mm"]) * 1e-3, abs=1e-15)
    assert ch["mass_kg"] == MASS_KG and ch["mu"] == MU and ch["K"] == 8
    assert result["paper"]["xi_N"] == ex["initial"]["xi_N"] == 7.1
    assert result["paper"]["forces_N"] == ex["initial"]["forces_N"]


def test_converged_with_positive_margin(result):
    o = result["ours"]
    assert o["converged"] is True
    assert o["margin_N"] > 0 and np.isfinite(o["margin_N"])
    assert o["ik_combinations_solved"] >= 1 and len(o["ik_branches"]) == 4


def test_equilibrium(result, geometry):
    f = np.asarray(result["ours"]["forces_hand_N"])
    assert f.shape == (4, 3)
    mg = MASS_KG * G * np.array([0.0, 1.0, 0.0])
    A_e = _np_A_e(geometry["contacts"])
    b_e = -np.concatenate([mg, np.cross(geometry["p_m"], mg)])
    resid = A_e @ f.reshape(12) - b_e
    scale = max(np.linalg.norm(b_e), np.linalg.norm(np.abs(A_e) @ np.abs(f.reshape(12))))
    assert np.linalg.norm(resid) <= 1e-9 * scale, (resid, scale)
    # The same two balances, written out: forces and moments about the origin of Σ_h.
    np.testing.assert_allclose(f.sum(0), -mg, rtol=0, atol=1e-9 * scale)
    np.testing.assert_allclose(
        np.cross(geometry["contacts"], f).sum(0), -np.cross(geometry["p_m"], mg), rtol=0, atol=1e-9 * scale
    )
    # forces_part_N is the same forces in the mirror frame.
    np.testing.assert_allclose(np.asarray(result["ours"]["forces_part_N"]), f @ R_HM, rtol=0, atol=1e-12)


def test_forces_in_friction_cones(result, geometry):
    f = np.asarray(result["ours"]["forces_hand_N"])
    n = geometry["normals"]
    f_n = np.sum(f * n, axis=1)
    f_t = np.linalg.norm(f - f_n[:, None] * n, axis=1)
    assert np.all(f_n > 0), f_n  # the pads push into the part
    assert np.all(f_t <= MU * f_n + 1e-9), (f_t, MU * f_n)


def test_torques_within_limits(result, geometry):
    o = result["ours"]
    tau = np.asarray(o["torques"])
    tau_max = np.asarray(HAND.tau_max)
    assert tau.shape == (4, 4)
    assert np.all(np.abs(tau) <= tau_max * (1 + 1e-9)), (tau, tau_max)
    # The torques belong to the reported joints and forces (eq. 18 through the finger's own path),
    # and those joints put the pads on the contacts.
    q = np.asarray(o["joints"])
    f = np.asarray(o["forces_hand_N"])
    R_h_i0 = np.asarray(HAND.R_h_i0)
    for i in range(4):
        np.testing.assert_allclose(
            np.asarray(finger_torques(HAND, i, q[i], f[i] @ R_h_i0[i])), tau[i], rtol=1e-9, atol=1e-9
        )
        np.testing.assert_allclose(
            np.asarray(finger_fk_hand(HAND, i, q[i])), geometry["contacts"][i], rtol=0, atol=1e-9
        )


def _np_dmin_sigma(contacts, p_m, margin):
    G_m = np.vstack([np.eye(3), _np_skew(p_m)])
    return margin * np.linalg.svd(np.linalg.pinv(G_m) @ _np_A_e(contacts), compute_uv=False)


def test_ellipsoid(result, geometry):
    o = result["ours"]
    margin, xi = o["margin_N"], o["xi_N"]
    ds = np.asarray(o["dmin_sigma_N"])
    assert ds.shape == (3,) and np.all(np.diff(ds) <= 0)
    assert xi == pytest.approx(margin * np.min(ds / margin), rel=1e-12)
    ref = _np_dmin_sigma(geometry["contacts"], geometry["p_m"], margin)
    np.testing.assert_allclose(ds, ref, rtol=1e-9, atol=0)
    assert xi == pytest.approx(ref.min(), rel=1e-9)
    # The mm variant: the same with lengths in mm (moment rows 1000x heavier).
    ref_mm = _np_dmin_sigma(geometry["contacts"] * 1e3, geometry["p_m"] * 1e3, margin)
    np.testing.assert_allclose(np.asarray(o["dmin_sigma_mm_units_N"]), ref_mm, rtol=1e-9, atol=0)
    assert o["xi_mm_units_N"] == pytest.approx(ref_mm.min(), rel=1e-9)


def test_json_round_trip(result):
    text = json.dumps(result)
    assert json.loads(text) == result


def test_bundled_paper_data():
    bundled = json.loads(BUNDLED.read_text())
    assert paper_examples() == bundled
    seed = _seed_examples()
    if seed.exists():
        assert bundled == json.loads(seed.read_text()), f"{BUNDLED} differs from {seed}"
    else:
        ex = bundled["example_3"]
        assert set("ABCD") <= set(ex["contacts_m_mm"]) and set("ABCD") <= set(ex["normals_m"])
        assert {"q_s_mm", "p_m_xz_mm", "xi_N", "forces_N"} <= set(ex["initial"])
        assert {"mass_kg", "gravity_direction_h"} <= set(ex["derived_not_printed"])
        assert "friction_mu_urethane_mirror" in bundled["hand_sec_2_1"]


def test_sensitivity_smaller_limits_smaller_xi(result):
    s = example3_sensitivity()
    assert len(s) >= 3
    entries = list(s.values())
    pairs = 0
    for a in entries:
        for b in entries:
            ta, tb = np.asarray(a["tau_max_finger0"]), np.asarray(b["tau_max_finger0"])
            if a["mode"] == b["mode"] and np.all(ta <= tb) and np.any(ta < tb):
                assert a["xi_N"] < b["xi_N"], (a, b)
                assert a["margin_N"] < b["margin_N"], (a, b)
                pairs += 1
    assert pairs >= 1
    # One of them is the hand and polyhedron as used by example3_forces.
    ours = [
        e
        for e in entries
        if e["tau_max_finger0"] == np.asarray(HAND.tau_max)[0].tolist() and e["mode"] == EXAMPLE3_MODE
    ]
    assert len(ours) == 1 and ours[0]["xi_N"] == pytest.approx(result["ours"]["xi_N"], rel=1e-12)
    # The printed cap (every tip triple) lies inside the hull cap, so its V* cannot be larger.
    by_mode = {e["mode"]: e for e in entries if e["tau_max_finger0"] == ours[0]["tau_max_finger0"]}
    assert set(by_mode) == {"hull", "printed"}
    assert by_mode["printed"]["margin_N"] <= by_mode["hull"]["margin_N"] + 1e-9


def test_unreachable_contact_names_it(geometry):
    c = geometry["contacts"].copy()
    c[2] += np.array([0.0, 0.5, 0.0])
    mg = MASS_KG * G * np.array([0.0, 1.0, 0.0])
    with pytest.raises(ValueError, match=r"contact\(s\) C "):
        evaluate_configuration(HAND, c, geometry["normals"], np.zeros(2), geometry["p_m"], mg, MU)


def test_working_point_is_example3s_initial_contacts(geometry):
    """The hand's working point (candidates are centred there) is the centroid of the pads at
    the hand file's nominal posture, which is Example 3's initial grasp: every pad on its
    contact (numpy-rebuilt from the paper's data), every joint in range, and the centroid the
    contacts' centroid to rounding (so the batch's candidate placement is unchanged)."""
    from jaxgrasp.kinematics import working_point

    q = np.asarray(HAND.q_nominal)
    pads = np.stack([np.asarray(finger_fk_hand(HAND, i, q[i])) for i in range(4)])
    assert np.abs(pads - geometry["contacts"]).max() <= 1e-12
    assert np.all(q >= np.asarray(HAND.q_lower)) and np.all(q <= np.asarray(HAND.q_upper))
    np.testing.assert_allclose(working_point(HAND), geometry["contacts"].mean(axis=0), rtol=0, atol=1e-15)


def test_explanation_is_formatted_from_the_run(monkeypatch):
    """The text beside the optimized Example 3 prints this run's figures, not typed-in ones."""
    from pipeline import examples

    fake = {"xi_N": 12.345, "xi_gain": 1.5}
    out = {
        "paper_scope": fake,
        "extended": dict(fake, xi_N=23.456, xi_gain=3.25),
        "paper_scope_other_cap": dict(fake, mode="hull", xi_gain=1.125),
    }
    monkeypatch.setattr(examples, "example3_forces", lambda K, mode: {"ours": {"margin_N": 4.321}})
    text = examples._why_gain(8, "printed", 7.777, 9.999, out)
    for s in ("xi_0 = 7.78 N", "V* = 4.32 N", "12.35 N", "(1.50x)", "23.46 N", "(3.25x)", "xi_0 = 10.00 N", "1.12x"):
        assert s in text, (s, text)
