"""Benchmark: one full grasp synthesis (grid, projected gradient (44), contact rounds (45)).

Runs Example 3 from the paper's initial values on the mirror-like point set
(pipeline.examples.mirror_point_set), for one object and one orientation, in the paper's scope
(x = p_m,xz, q_s and the contacts) and extended (also p_m,y and ψ about Y_h), with eq. (28) as
printed ("printed", Example 3's polyhedron) and with its hull cap ("hull", the catalog's);
then with the motor torques read literally as joint limits (the sensitivity case of
`graspdb example3`), paper scope. Each case runs once to compile (or load the persistent cache),
then ``--repeat`` times; the best run is reported with its stage times and the number of
grasps evaluated (LPs solved). Bar (issue 3): <= 5 s per synthesis on 2 CPU cores after
compilation.

    python bench/bench_synthesis.py [--repeat 3]
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime as _dt
import os
import platform
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import numpy as np


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3, help="timed runs per case after the compile run (best reported)")
    args = ap.parse_args(argv)

    from jaxgrasp._jax import enable_compilation_cache

    enable_compilation_cache(ROOT / ".jax_cache")
    import jax

    import jaxgrasp as jg
    from jaxgrasp import synthesis as S
    from pipeline.examples import EXAMPLE_R_HM, example3_forces, example_p_m, mirror_point_set, paper_examples

    print(
        f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores; {platform.platform()}; {_dt.datetime.now(_dt.UTC).isoformat(timespec='seconds')}"
    )
    print(f"jax {jax.__version__} ({jax.default_backend()}, {jax.device_count()} device(s))")
    pts, nrm, idx = mirror_point_set()
    ex = paper_examples()
    obj = S.ObjectModel(
        pts,
        nrm,
        ex["example_3"]["derived_not_printed"]["mass_kg"],
        ex["hand_sec_2_1"]["friction_mu_urethane_mirror"],
        name="mirror",
    )
    hand = jg.paper_hand()
    lit = np.asarray(hand.tau_max).copy()
    lit[:, :3] = 1.4
    lit[:, 3] /= 4.0
    hands = {
        "geared (default)": hand,
        "motor torques as limits": dataclasses.replace(hand, tau_max=jax.numpy.asarray(lit)),
    }
    paper_scope = {"grid_y": (0.0,), "grid_psi": (0.0,)}
    # (hand, polyhedron, scope): eq. (28) as printed ("printed", Example 3's) and the hull cap
    # ("hull", the catalog's default); each in the paper's scope and extended.
    cases = [
        ("geared (default)", mode, sname, kw)
        for mode in ("printed", "hull")
        for sname, kw in (("paper scope", paper_scope), ("extended (+p_m,y, psi)", {}))
    ]
    cases += [("motor torques as limits", mode, "paper scope", paper_scope) for mode in ("printed", "hull")]
    p0 = example_p_m("example_3_initial")
    print(f"point set: {len(pts)} points; initial contacts A-D = indices {idx.tolist()}")
    worst = 0.0
    for hname, mode, sname, kw in cases:
        h = hands[hname]
        opt = S.SynthesisOptions(mode=mode, **kw)
        xi0 = example3_forces(hand=h, mode=mode)["ours"]["xi_N"]
        t0 = time.perf_counter()
        S.synthesize(h, obj, EXAMPLE_R_HM, idx, p0, (0.0, 0.0), opt)
        t_first = time.perf_counter() - t0
        best = None
        for _ in range(args.repeat):
            t0 = time.perf_counter()
            r = S.synthesize(h, obj, EXAMPLE_R_HM, idx, p0, (0.0, 0.0), opt)
            t = time.perf_counter() - t0
            if best is None or t < best[0]:
                best = (t, r)
        t, r = best
        worst = max(worst, t)
        g = r.grasps[0]
        ds = g.margin * g.sigma
        stages = ", ".join(f"{k} {v:.2f} s" for k, v in r.stats["seconds"].items())
        print(
            f"\n[{hname} | cap {mode!r} | {sname}] first call {t_first:.1f} s; best of {args.repeat}: {t:.2f} s ({stages})"
        )
        print(f"  grasps evaluated (LPs): {r.stats['grasps_evaluated']:,}; grasps returned: {len(r.grasps)}")
        print(f"  xi {xi0:.2f} -> {g.xi:.2f} N ({g.xi / xi0:.2f}x; paper 7.1 -> 22 N, 3.1x); V* {g.margin:.2f} N; "
              f"d_min*sigma max/min {ds.max() / ds.min():.3f}; resist_min {g.resist_min:.1f} N")  # fmt: skip
        print(f"  p_m = {np.round(g.p_m * 1e3, 1).tolist()} mm, q_s = {np.round(g.q_s * 1e3, 1).tolist()} mm; "
              f"V after each stage: {[round(v, 2) for _, v in r.stats['history'][0]]}")  # fmt: skip
    print(
        f"\nSUMMARY bench_synthesis: slowest synthesis {worst:.2f} s after compilation (bar 5 s) -> {'PASS' if worst <= 5 else 'MISS'}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
