"""The paper's worked examples, reproduced with the engine, and their data.

Problem: the paper's figures can only be compared with ours once its examples are placed in
our frames (the printed Σ_m -> Σ_h map is a reflection, p_m,y is not printed): this module holds
that reading (:data:`EXAMPLE_R_HM`, :func:`example_p_m`, :func:`example_contacts_in_hand`) and
runs the examples with it.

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
from jaxgrasp.grasp import best_combination, branch_combinations, branch_problems
from jaxgrasp.polyhedron import DEFAULT_MODE
from jaxgrasp.synthesis import finger_constraints_batch

G_MS2 = 9.81
LETTERS = "ABCD"

# ----------------------------------------------------------------------------------------
# Where the paper's examples put the object in Σ_h
# The paper's Examples 1 and 3 place the door mirror in Σ_h; these constants give our reading of
# them (the contacts/normals themselves are data: seed/examples.json, mirror frame Σ_m, mm).
# Found and checked by bench/search_hand_layout.py; see also jaxgrasp/data/paper_hand.yaml.

#: Rotation Σ_m -> Σ_h for Examples 1 and 3: (X_h, Y_h, Z_h) = (Z_m, Y_m, -X_m). The paper prints
#: "(X_h, Y_h, Z_h) coincides with (Z_m, Y_m, X_m)", a reflection (det -1) that two right-handed
#: frames cannot satisfy; negating Z keeps X_h, Y_h (gravity along +Y_h) and Example 3's p_m,xz
#: as printed.
EXAMPLE_R_HM = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])

#: Object position p_m,xz = (x, z) in Σ_h [m], all with q_s = (q11, q21) = 0 except "optimized".
#: Example 3 as printed. Example 1's printed (5, -35) mm (a note on Fig. 9, whose axes are the
#: mirror's) is used with z = +35 mm: with the printed sign no base layout reaches both examples
#: (the best finger-0 axis for Example 1 alone would sit 75 mm from Example 3's in Z), with
#: +35 mm the two examples' best layouts agree within 4 mm. At "example_3_optimized" (q_s = (36,
#: 13) mm in the paper) only C and D are the printed contacts (the paper moved A and B); C is
#: reachable there, D needs a 47.5 deg tilt (> theta_bar = 40 deg).
EXAMPLE_P_M_XZ: dict[str, tuple[float, float]] = {
    "example_1": (0.005, 0.035),
    "example_3_initial": (0.010, 0.063),
    "example_3_optimized": (-0.0028, 0.076),
}

#: p_m,y [m] (object centre of mass along Y_h from the base plane), not printed in the paper,
#: chosen per example by bench/search_hand_layout.py to keep the pads inside the q5 range with the
#: most margin ("the distance of the contact points from the hand in Y_h should be middle within
#: the red area"). The optimized Example 3 pose keeps the initial height (the paper optimizes x, z only).
EXAMPLE_P_M_Y: dict[str, float] = {
    "example_1": 0.3195,
    "example_3_initial": 0.3295,
    "example_3_optimized": 0.3295,
}


def example_p_m(key: str) -> np.ndarray:
    """p_m (3,) [m] in Σ_h for ``key`` in :data:`EXAMPLE_P_M_XZ` (our reading of the paper's example)."""
    if key not in EXAMPLE_P_M_XZ:
        raise ValueError(f"key: unknown example {key!r} (known: {', '.join(EXAMPLE_P_M_XZ)})")
    x, z = EXAMPLE_P_M_XZ[key]
    return np.array([x, EXAMPLE_P_M_Y[key], z])


def example_contacts_in_hand(contacts_m, normals_m, p_m) -> tuple[np.ndarray, np.ndarray]:
    """Map an example's contacts (4, 3) [m] and normals (4, 3) from Σ_m to Σ_h (eq. 23, R_m = EXAMPLE_R_HM).

    p_m : (3,) object position in Σ_h [m], e.g. :func:`example_p_m`.
    Returns (contacts_h (4, 3) [m], unit normals_h (4, 3)); normal i is touched by finger i.
    """
    c = np.asarray(contacts_m, dtype=np.float64)
    nm = np.asarray(normals_m, dtype=np.float64)
    nh = nm @ EXAMPLE_R_HM.T
    return np.asarray(p_m, dtype=np.float64) + c @ EXAMPLE_R_HM.T, nh / np.linalg.norm(nh, axis=-1, keepdims=True)


@lru_cache(maxsize=1)
def paper_examples() -> dict:
    """The paper's numbers (Sec. 2.1, Examples 1-3) in the paper's units (mm, deg, N, kg)."""
    with importlib.resources.files("pipeline").joinpath("data/paper_examples.json").open() as f:
        return json.load(f)


def example3_contacts_m() -> tuple[np.ndarray, np.ndarray]:
    """Example 3's initial contacts A-D (4, 3) [m] and inward unit normals (4, 3), in Σ_m."""
    ex = paper_examples()["example_3"]
    c_m = np.array([ex["contacts_m_mm"][k] for k in LETTERS], float) * 1e-3
    n_m = np.array([ex["normals_m"][k] for k in LETTERS], float)
    return c_m, n_m / np.linalg.norm(n_m, axis=1, keepdims=True)


def evaluate_configuration(hand, contacts_h, normals_h, q_s, p_m, mg, mu, K=8, mode=DEFAULT_MODE):
    """Best IK-branch combination of one grasp configuration: dict of arrays (SI, Σ_h)."""
    fc = finger_constraints_batch(hand, np.asarray(contacts_h)[None], np.asarray(normals_h)[None],
                                  np.asarray(q_s)[None], float(mu), K, mode)  # fmt: skip
    fc = jax.tree_util.tree_map(lambda a: a[0], fc)
    valid = np.asarray(fc.valid)
    _, combos = branch_combinations(valid[None])
    if len(combos) == 0:
        bad = [LETTERS[i] for i in range(4) if not valid[i].any()]
        raise ValueError(
            f"contact(s) {', '.join(bad)} cannot be reached by their finger at q_s = {np.round(np.asarray(q_s) * 1e3, 1).tolist()} mm"
        )
    A_e, b_e, A_f, b_f = branch_problems(fc, combos, contacts_h, p_m, mg)
    res = jg.solve_margin(A_e, b_e, A_f, b_f)
    _, (k,) = best_combination(
        np.where(np.asarray(res.converged), np.asarray(res.margin), -np.inf), np.zeros(len(combos), int)
    )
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


#: The polyhedron Example 3 is reproduced with: eq. (28) as printed (K + C(K,3) rows, a cap
#: plane through every triple of tips). With it the initial pose is in the paper's regime (the
#: LP friction-bound on every finger, like the printed forces); with the hull cap (the
#: catalog's :data:`jaxgrasp.polyhedron.DEFAULT_MODE`) it is about three times stronger than
#: printed. Figures: bench/README.md.
EXAMPLE3_MODE = "printed"

POLYHEDRON_TEXT = {
    "hull": "hull (eq. 28 read tightly: inscribed {K}-gon cone capped by the hull faces of Theorem 3's edge maxima, 2K-2 rows)",
    "printed": "printed (eq. 28 as printed: inscribed {K}-gon cone and a cap plane through every triple of Theorem 3's edge maxima, K + C(K,3) rows)",
    "exact": "exact ({K}-gon cone ∩ |Jᵀf| <= τ_max)",
}


def _other_cap(mode: str) -> str:
    """The cap reading of eq. (28) to show beside ``mode``."""
    return "hull" if mode == "printed" else "printed"


def example3_forces(K: int = 8, mode: str = EXAMPLE3_MODE, hand=None) -> dict:
    """Example 3, forces only, at the paper's initial configuration. Returns a JSON-able dict."""
    ex = paper_examples()["example_3"]
    init = ex["initial"]
    hand = jg.paper_hand() if hand is None else hand
    c_m, n_m = example3_contacts_m()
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
        "paper": {
            "xi_N": init["xi_N"],
            "forces_N": init["forces_N"],
            "q_s_mm": init["q_s_mm"],
            "p_m_xz_mm": init["p_m_xz_mm"],
        },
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
            "polyhedron": POLYHEDRON_TEXT[mode].format(K=K),
            "K": K,
            "mass_kg": mass,
            "gravity": "m·g along +Y_h (ERRATA: derived from the printed force sums)",
            "mu": mu,
            "p_m_y_m": float(p_m[1]),
            "frame_map": "(X_h, Y_h, Z_h) = (Z_m, Y_m, -X_m) (the printed map is a reflection; see pipeline/examples.py)",
            "tau_max": "joints 2..5: {:g}, {:g}, {:g} N·m and {:g} N (see jaxgrasp/data/paper_hand.yaml)".format(
                *np.asarray(hand.tau_max)[0]
            ),
            "ik_branch": "per finger, the branch combination with the largest margin",
            "units": "SI; the ellipsoid's σ mix N and N·m, so they depend on the length unit (mm variant reported too)",
        },
    }


def motor_limits_hand(hand=None):
    """The paper's hand with the motor torques read literally as the joint-side limits: 1.4 N·m
    at joints 2..4 (no gear multiplication) and f5 without the 1:4 rack-and-pinion gear."""
    import dataclasses

    hand = jg.paper_hand() if hand is None else hand
    literal = np.asarray(hand.tau_max).copy()
    literal[:, :3] = 1.4  # joints 2..4: motor torque, no gear
    literal[:, 3] = np.asarray(hand.tau_max)[:, 3] / 4.0  # joint 5: no 1:4 gear
    return dataclasses.replace(hand, tau_max=jax.device_put(literal))


def example3_sensitivity(K: int = 8, mode: str = EXAMPLE3_MODE) -> dict:
    """ξ at Example 3's initial configuration under the other readings the paper leaves open.

    The joint-side limits are the largest inferred quantity (ERRATA): the paper gives motor
    torques (1.4 / 0.3 N·m) and gear ratios, not joint limits; and how the torque cap is faceted
    from the K tips is a choice. This reruns the example with the motor torques taken literally
    as joint limits (no gear multiplication), and with the other cap of eq. (28).
    """
    hand = jg.paper_hand()
    lit = motor_limits_hand(hand)
    other = _other_cap(mode)
    out = {}
    for name, h, m in (
        ("geared (ours)", hand, mode),
        ("motor torques as joint limits", lit, mode),
        (f"geared, cap '{other}'", hand, other),
    ):
        r = example3_forces(K=K, hand=h, mode=m)["ours"]
        out[name] = {
            "xi_N": r["xi_N"],
            "margin_N": r["margin_N"],
            "tau_max_finger0": np.asarray(h.tau_max)[0].tolist(),
            "mode": m,
        }
    return out


# ----------------------------------------------------------------------------------------
# Example 3 optimized: a mirror-like point set through the paper's contacts, then synthesis


#: The mirror-like point set's shape: caps of this radius of curvature [m] extending this far
#: along the surface [m] around each contact, on an ellipsoid body of these semi-axes [m].
MIRROR_CURVATURE_RADIUS_M = 0.12
MIRROR_PATCH_RADIUS_M = 0.03
MIRROR_SEMI_AXES_M = (0.090, 0.045, 0.060)


def mirror_point_set(
    patch_radius: float = MIRROR_PATCH_RADIUS_M,
    curvature_radius: float = MIRROR_CURVATURE_RADIUS_M,
    spacing: float = 0.002,
):
    """A door-mirror-like point set in Σ_m that passes through Example 3's contacts A-D.

    The paper's point cloud (Fig. 8) is not available, so we build one (returns points (P, 3)
    [m], inward unit normals (P, 3), and the indices (4,) of A-D in it):

    * around each printed contact, a spherical cap of radius ``curvature_radius`` tangent to
      the surface there: its centre lies on the inward normal, so the cap passes through the
      contact with exactly the printed normal, and its normals turn as a convex housing's do
      (1 rad per 0.12 m); the cap extends ``patch_radius`` along the surface, sampled on a
      ``spacing`` grid;
    * the rest of the body is an ellipsoid shell through the contacts' extent (semi-axes
      90, 45 and 60 mm along X_m, Y_m, Z_m), with the shell points within ``patch_radius``
      + 5 mm of a contact removed, so only cap points lie near the contacts.
    """
    c_m, n_m = example3_contacts_m()
    pts, nrm, idx = [], [], []
    u = np.arange(-patch_radius, patch_radius + 1e-12, spacing)
    U, W = np.meshgrid(u, u, indexing="ij")
    disc = U**2 + W**2 <= patch_radius**2
    U, W = U[disc], W[disc]
    for p, n in zip(c_m, n_m):
        t1 = np.cross(n, [0.0, 1.0, 0.0] if abs(n[1]) < 0.9 else [1.0, 0.0, 0.0])
        t1 /= np.linalg.norm(t1)
        t2 = np.cross(n, t1)
        centre = p + curvature_radius * n
        ang_u, ang_w = U / curvature_radius, W / curvature_radius
        d = np.cos(np.hypot(ang_u, ang_w))[:, None] * n + np.sin(ang_u)[:, None] * t1 + np.sin(ang_w)[:, None] * t2
        d /= np.linalg.norm(d, axis=1, keepdims=True)  # inward normal at each cap point
        idx.append(sum(len(x) for x in pts) + int(np.argmin(U**2 + W**2)))
        pts.append(centre - curvature_radius * d)
        nrm.append(d)
    # Ellipsoid body (Fibonacci sphere, scaled); normals from the implicit function.
    semi = np.array(MIRROR_SEMI_AXES_M)
    k = np.arange(3000) + 0.5
    phi = np.arccos(1 - 2 * k / len(k))
    th = np.pi * (1 + 5**0.5) * k
    s = np.stack([np.cos(th) * np.sin(phi), np.sin(th) * np.sin(phi), np.cos(phi)], axis=1)
    body = s * semi
    bn = -body / semi**2
    bn /= np.linalg.norm(bn, axis=1, keepdims=True)
    far = np.min(np.linalg.norm(body[:, None, :] - c_m[None], axis=2), axis=1) > patch_radius + 0.005
    pts.append(body[far])
    nrm.append(bn[far])
    return np.concatenate(pts), np.concatenate(nrm), np.array(idx)


def example3_optimized(K: int = 8, mode: str = EXAMPLE3_MODE, extended: bool = False, options=None, hand=None) -> dict:
    """Example 3 optimized from the paper's initial values on :func:`mirror_point_set`.

    ``extended=False`` is the paper's problem: x = (p_m,xz, q_s) and the contacts, with the
    orientation and p_m,y fixed. ``extended=True`` also searches p_m,y and ψ about Y_h.
    Returns a JSON-able dict (the optimized grasp, stage times, choices).
    """
    from jaxgrasp.synthesis import ObjectModel, SynthesisOptions, synthesize

    ex = paper_examples()["example_3"]
    pts, nrm, idx = mirror_point_set()
    mass = float(ex["derived_not_printed"]["mass_kg"])
    mu = float(paper_examples()["hand_sec_2_1"]["friction_mu_urethane_mirror"])
    obj = ObjectModel(pts, nrm, mass, mu, name="example-3 mirror")
    opt = options or SynthesisOptions(K=K, mode=mode, **({} if extended else {"grid_y": (0.0,), "grid_psi": (0.0,)}))
    p_m0 = example_p_m("example_3_initial")
    res = synthesize(jg.paper_hand() if hand is None else hand, obj, EXAMPLE_R_HM, idx, p_m0, (0.0, 0.0), opt)
    if not res.grasps:
        raise ValueError(f"example 3: synthesis found no grasp: {res.reason}")
    g = res.grasps[0]
    return {"grasp": g, "stats": res.stats, "n_points": len(pts), "contact_idx_initial": idx.tolist()}


def _summary(g, initial_xi: float, stats: dict, hand) -> dict:
    from jaxgrasp import reach

    ds = g.margin * g.sigma
    rel = g.R_hm @ EXAMPLE_R_HM.T
    off = (g.contacts_m @ g.R_hm.T)[:, [0, 2]]
    x = np.array([g.p_m[0], g.p_m[2], g.q_s[0], g.q_s[1]])
    contacts_h = g.p_m + g.contacts_m @ g.R_hm.T
    normals_h = g.normals_m @ g.R_hm.T
    q1 = [g.q_s[0], g.q_s[1], 0.0, 0.0]
    inside = all(
        len(reach.containing(reach.finger_area(hand, i, contacts_h[i], normals_h[i], q1=q1[i]), i, x, off[i])) > 0
        for i in range(4)
    )
    q_hi = np.asarray(hand.q_upper)[:2, 0]
    inside = bool(inside and np.all(g.q_s >= -1e-12) and np.all(g.q_s <= q_hi + 1e-12))
    return {
        "xi_N": g.xi,
        "q_s_m": g.q_s.tolist(),
        "p_m_xz_m": [float(g.p_m[0]), float(g.p_m[2])],
        "dmin_sigma_N": ds.tolist(),
        "p_m_y_m": float(g.p_m[1]),
        "psi_rad": float(np.arctan2(rel[0, 2], rel[0, 0])),  # rel = rot_y(psi)
        "margin_N": g.margin,
        "xi_gain": g.xi / initial_xi,
        "dmin_sigma_ratio": float(ds.max() / ds.min()),
        "inside_object_area": inside,
        "resist_min_N": g.resist_min,
        "contacts_part_m": g.contacts_m.tolist(),
        "normals_part": g.normals_m.tolist(),
        "forces_hand_N": g.forces_h.tolist(),
        "joints": g.joints.tolist(),
        "torques": g.torques.tolist(),
        "converged": g.converged,
        "grasps_evaluated": int(stats["grasps_evaluated"]),
        "seconds": stats["seconds"],
    }


def example3_optimized_summary(K: int = 8, mode: str = EXAMPLE3_MODE, initial_xi: float | None = None) -> dict:
    """Both optimizations of Example 3 (paper scope and extended) as JSON-able summaries
    (computed once per process and (K, mode): the synthesis is deterministic)."""
    import copy

    return copy.deepcopy(_example3_optimized_summary(K, mode, initial_xi))


@lru_cache(maxsize=8)
def _example3_optimized_summary(K: int, mode: str, initial_xi: float | None) -> dict:
    hand = jg.paper_hand()
    if initial_xi is None:
        initial_xi = example3_forces(K=K, mode=mode)["ours"]["xi_N"]
    out = {}
    for key, ext in (("paper_scope", False), ("extended", True)):
        r = _example3_run(K, mode, ext, False)
        out[key] = _summary(r["grasp"], initial_xi, r["stats"], hand)
    # The sensitivity cases, in the paper's scope, each gain from its own initial ξ: the motor
    # torques as the joint limits, and the other cap of eq. (28).
    lit = motor_limits_hand(hand)
    r = _example3_run(K, mode, False, True)
    out["paper_scope_motor_limits"] = _summary(
        r["grasp"], example3_forces(K=K, mode=mode, hand=lit)["ours"]["xi_N"], r["stats"], lit
    )
    other = _other_cap(mode)
    other_initial = example3_forces(K=K, mode=other)["ours"]
    r = _example3_run(K, other, False, False)
    out["paper_scope_other_cap"] = dict(_summary(r["grasp"], other_initial["xi_N"], r["stats"], hand), mode=other)
    out["choices"] = {
        "point_set": "door-mirror-like (pipeline.examples.mirror_point_set): spherical caps "
        f"(R = {MIRROR_CURVATURE_RADIUS_M:g} m, {MIRROR_PATCH_RADIUS_M * 1e3:g} mm) tangent at A-D with the printed normals, "
        f"on an ellipsoid body ({'/'.join(f'{a * 1e3:g}' for a in MIRROR_SEMI_AXES_M)} mm)",
        "synthesis": "grid of starts -> projected gradient (44) (envelope-theorem gradient, exact projection) <-> contact search (45), "
        "see jaxgrasp/synthesis.py",
        "why_gain": _why_gain(K, mode, initial_xi, other_initial["xi_N"], out),
    }
    return out


@lru_cache(maxsize=16)
def _example3_run(K: int, mode: str, extended: bool, motor_limits: bool) -> dict:
    """:func:`example3_optimized` with the default options, once per process: the summaries
    of both caps share runs (the hull's paper scope is the printed cap's "other cap", and
    the other way round), and the synthesis is deterministic."""
    return example3_optimized(K=K, mode=mode, extended=extended, hand=motor_limits_hand() if motor_limits else None)


def _why_gain(K: int, mode: str, initial_xi: float, other_initial_xi: float, out: dict) -> str:
    """The explanation beside the optimized Example 3, with this run's figures."""
    ex = paper_examples()["example_3"]
    popt = ex["optimized"]
    ps, ext, oc = out["paper_scope"], out["extended"], out["paper_scope_other_cap"]
    V0 = example3_forces(K=K, mode=mode)["ours"]["margin_N"]
    reach = "short of" if ext["xi_N"] < popt["xi_N"] else "against"
    return (
        f"with the cap {mode!r} the initial pose gives xi_0 = {initial_xi:.2f} N (paper {ex['initial']['xi_N']} N), "
        f"V* = {V0:.2f} N. The synthesis reaches {ps['xi_N']:.2f} N in the paper's scope ({ps['xi_gain']:.2f}x) and "
        f"{ext['xi_N']:.2f} N with p_m,y and psi ({ext['xi_gain']:.2f}x), {reach} the paper's {popt['xi_N']} N: the "
        f"paper's optimum (q_s = {tuple(popt['q_s_mm'])} mm, p_m,xz = {tuple(popt['p_m_xz_mm'])} mm) lies outside our "
        f"inferred reachable set (Fig. 5, the layout, is missing). With the cap {oc['mode']!r} the initial pose gives "
        f"xi_0 = {other_initial_xi:.2f} N and the gain is {oc['xi_gain']:.2f}x; no base layout changes that "
        "(bench/search_hand_layout.py --xi0). Figures: bench/README.md."
    )
