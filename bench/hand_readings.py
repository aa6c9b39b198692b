"""Example 3 under other readings of the hand's unknown drive parameters (issue 3 investigation).

For each reading of the joint-side limits (τ2, τ3, τ4 [N·m], f5 [N]) and θ̄, prints ξ at the
paper's initial configuration, the synthesis' ξ (paper scope, bench_synthesis options) and the
gain. Then checks the paper's printed forces against our kinematics: with D's z component
read as +4.3 / +10.4 N (the printed -4.3 / -10.4 leave a z sum of -8.6 / -20.9 N and put D
outside its friction cone; with the sign flipped both sets balance gravity to <= 0.6 N), the
torques τ = Jᵀf they need at the initial and the optimized configuration.

    python bench/hand_readings.py
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import numpy as np

READINGS = [  # name, (τ2, τ3, τ4, f5), θ̄ [deg]
    ("geared, r = 10 mm (default)", (2.8, 11.2, 5.6, 120.0), 40),
    ("motor torques as limits", (1.4, 1.4, 1.4, 30.0), 40),
    ("geared, joint 3 one motor", (2.8, 5.6, 5.6, 120.0), 40),
    ("geared, f5 = 30 N", (2.8, 11.2, 5.6, 30.0), 40),
    ("geared, f5 = 12.5 N", (2.8, 11.2, 5.6, 12.5), 40),
    ("1.4 at the joint, joint 3 two motors", (1.4, 2.8, 1.4, 30.0), 40),
    ("tau3 = 2.8, tau2/tau4 geared", (2.8, 2.8, 5.6, 120.0), 40),
    ("geared, theta_bar 50", (2.8, 11.2, 5.6, 120.0), 50),
    ("motor torques as limits, theta_bar 60", (1.4, 1.4, 1.4, 30.0), 60),
]


def main() -> int:
    from jaxgrasp._jax import enable_compilation_cache

    enable_compilation_cache(ROOT / ".jax_cache")
    import jax.numpy as jnp

    import jaxgrasp as jg
    from jaxgrasp import synthesis as S
    from jaxgrasp.equilibrium import equilibrium
    from pipeline.examples import (
        EXAMPLE_R_HM,
        G_MS2,
        _constraints,
        evaluate_configuration,
        example3_contacts_m,
        example_contacts_in_hand,
        example_p_m,
        mirror_point_set,
        paper_examples,
    )

    ex = paper_examples()
    mass, mu = ex["example_3"]["derived_not_printed"]["mass_kg"], ex["hand_sec_2_1"]["friction_mu_urethane_mirror"]
    mg = mass * G_MS2 * np.array([0.0, 1.0, 0.0])
    base = jg.paper_hand()

    def hand(tau, tb):
        return dataclasses.replace(
            base, tau_max=jnp.asarray(np.tile(np.asarray(tau, float), (4, 1))), theta_bar=jnp.full(4, np.radians(tb))
        )

    pts, nrm, idx = mirror_point_set()
    obj = S.ObjectModel(pts, nrm, mass, mu, name="mirror")
    opt = S.SynthesisOptions(grid_y=(0.0,), grid_psi=(0.0,))
    c_m, n_m = example3_contacts_m()
    p0 = example_p_m("example_3_initial")
    ch0, nh0 = example_contacts_in_hand(c_m, n_m, p0)
    print(f"{'reading':40s} {'tau2..4 [N·m], f5 [N]':24s} tb   xi_0 -> xi_opt (gain)  [paper 7.1 -> 22 N, 3.1x]")
    for name, tau, tb in READINGS:
        h = hand(tau, tb)
        xi0 = evaluate_configuration(h, ch0, nh0, np.zeros(2), p0, mg, mu)["xi_N"]
        g = S.synthesize(h, obj, EXAMPLE_R_HM, idx, p0, (0.0, 0.0), opt).grasps[0]
        print(
            f"{name:40s} {tau!s:24s} {tb:2d} {xi0:6.2f} -> {g.xi:6.2f} ({g.xi / xi0:4.2f}x)  p_m,xz = ({g.p_m[0] * 1e3:.1f}, {g.p_m[2] * 1e3:.1f}) mm, q_s = {np.round(g.q_s * 1e3, 1).tolist()} mm"
        )

    print("\nThe paper's printed forces (Sigma_m, D's z sign flipped) under our kinematics, geared hand, theta_bar 55:")
    h = hand((2.8, 11.2, 5.6, 120.0), 55)
    for key, qs in (("initial", (0.0, 0.0)), ("optimized", (0.036, 0.013))):
        F = np.array(ex["example_3"][key]["forces_N"], float)
        F[3, 2] = -F[3, 2]
        Fh = F @ EXAMPLE_R_HM.T
        p = example_p_m(f"example_3_{key}")
        ch, nh = example_contacts_in_hand(c_m, n_m, p)  # optimized: A, B moved in the paper (unknown), C, D as printed
        A_e, b_e = equilibrium(ch, p, mg)
        res = np.asarray(A_e) @ Fh.reshape(-1) - np.asarray(b_e)
        fc = _constraints(h, ch, nh, np.asarray(qs), np.float64(mu), K=8, mode="hull")
        print(
            f"  {key}: equilibrium residual |force| {np.abs(res[:3]).max():.2f} N, |moment| {np.abs(res[3:]).max():.3f} N·m"
        )
        for i in range(4):
            br = np.flatnonzero(np.asarray(fc.valid)[i])
            if br.size == 0:
                print(f"    finger {i}: contact not reachable here")
                continue
            tau = np.asarray(fc.JT)[i, br[0]] @ Fh[i]
            A, b = np.asarray(fc.A)[i, br[0]], np.asarray(fc.b)[i, br[0]]
            nr = np.linalg.norm(A, axis=1)
            d = ((b - A @ Fh[i]) / np.where(nr > 0, nr, 1))[nr > 0]
            print(f"    finger {i}: |f| {np.linalg.norm(Fh[i]):5.1f} N, |tau2..4| {np.round(np.abs(tau[:3]), 2).tolist()} N·m, |f5| {abs(tau[3]):.1f} N, "
                  f"min distance to the geared polyhedron {d.min():.2f} N")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
