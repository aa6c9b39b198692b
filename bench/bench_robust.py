"""Benchmark: the robust metric (jaxgrasp.robust) of 20 grasps × 256 samples in one batch.

The grasps are Example 3's contacts on the mirror-like point set
(pipeline.examples.mirror_point_set) at 20 placements p_m,xz inside their object area (a
0.5 mm raster of the holding placements, spread over it), with the default uncertainty model
(jaxgrasp.robust.DEFAULTS). Each sample is a full evaluation: the displaced part's landing
points, IK with its validity mask, the polyhedra with the sampled μ, the LP and the ellipsoid.
One run compiles (or loads the persistent cache), then ``--repeat`` timed runs; the best is
reported with the process CPU time beside the wall time (on a loaded machine the CPU time
is the better estimate of the cost). Bar (issue 17): <= 1 s on 2 CPU cores.

    python bench/bench_robust.py [--repeat 3] [--grasps 20] [--samples 256]
"""

from __future__ import annotations

import argparse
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
    ap.add_argument("--repeat", type=int, default=3, help="timed runs after the compile run (best reported)")
    ap.add_argument("--grasps", type=int, default=20)
    ap.add_argument("--samples", type=int, default=256)
    args = ap.parse_args(argv)

    from jaxgrasp._jax import enable_compilation_cache

    enable_compilation_cache(ROOT / ".jax_cache")
    import jaxgrasp as jg
    from jaxgrasp import robust as RB
    from jaxgrasp import synthesis as S
    from pipeline.examples import EXAMPLE_R_HM, example_p_m, mirror_point_set, paper_examples

    pts, nrm, idx = mirror_point_set()
    ex = paper_examples()
    mass = ex["example_3"]["derived_not_printed"]["mass_kg"]
    mu = ex["hand_sec_2_1"]["friction_mu_urethane_mirror"]
    hand = jg.paper_hand()
    R0, p0 = np.asarray(EXAMPLE_R_HM), np.asarray(example_p_m("example_3_initial"))
    g = np.arange(-0.006, 0.003, 0.0005)
    X, Z = np.meshgrid(g, g, indexing="ij")
    P = p0 + np.stack([X.ravel(), np.zeros(X.size), Z.ravel()], 1)
    c, n = pts[idx] @ R0.T, nrm[idx] @ R0.T
    ev = S.evaluate(hand, P[:, None] + c, np.broadcast_to(n, (len(P), 4, 3)), np.zeros((len(P), 2)), P,
                    mass * S.G_MS2 * S.GRAVITY_H, mu)  # fmt: skip
    hold = np.flatnonzero(ev.margin > 0)
    pick = hold[np.linspace(0, len(hold) - 1, args.grasps).round().astype(int)]
    poses = [RB.GraspPose(pts[idx], nrm[idx], R0, P[k], np.zeros(2)) for k in pick]
    u = RB.uncertainty(**dict(RB.DEFAULTS, samples=args.samples))

    t0 = time.perf_counter()
    res = RB.robust_evaluate(hand, poses, pts, nrm, mass, mu, u)
    first = time.perf_counter() - t0
    runs = []
    for _ in range(args.repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        res = RB.robust_evaluate(hand, poses, pts, nrm, mass, mu, u)
        runs.append((time.perf_counter() - t0, time.process_time() - c0))
    wall, cpu = min(runs)
    n_eval = len(poses) * args.samples
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"robust metric: {len(poses)} grasps x {args.samples} samples = {n_eval:,} evaluations "
          f"(IK, polyhedra, LP, ellipsoid) + {len(poses)} nominal")  # fmt: skip
    print(f"  first run (compile or cache load): {first:.2f} s")
    print(f"  best of {args.repeat}: {wall:.3f} s wall, {cpu:.3f} s process CPU ({n_eval / wall:,.0f} evaluations/s)")
    print(f"  machine: {platform.machine()}, {os.cpu_count()} CPUs, load average {load:.1f} at the end")
    print(f"  P(hold) over the grasps: min {res.p_hold.min():.3f}, median {np.median(res.p_hold):.3f}, "
          f"max {res.p_hold.max():.3f}; xi_q05 median {np.median(res.xi_q05):.2f} N; "
          f"nominal xi median {np.median(res.nominal_xi):.2f} N")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
