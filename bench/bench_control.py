"""Sec. 4 force control on Example 3: settling and estimation error against the joint-friction level.

    python bench/bench_control.py [--trials 128] [--seeds 2] [--mode paper|dither]

Runs :func:`pipeline.control_sim.run` (one batch of trials × 4 fingers, 10 s at 1 kHz) for several
friction shares (the friction bounds' upper limit as a share of τ_max) and prints one row each:
how fast the controlled force f̂ settles within 5 % of f_d, and how far the true force f is from it
at the end (the estimator's error, (47)-(48) with the mean of Υ), whether and when the true force
settles within 5 % (in mode "dither" averaged over one dither period), and the ripple of the
instantaneous true force over the last second. The first row includes the
compilation; the batch shape is the same for every row, so the others do not recompile.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import jaxgrasp
from pipeline import control_sim


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--trials", type=int, default=128)
    ap.add_argument("--seeds", type=int, default=2)
    ap.add_argument("--shares", default="0,0.02,0.05,0.1,0.2")
    ap.add_argument("--mode", choices=("paper", "dither"), default="paper")
    args = ap.parse_args()
    jaxgrasp.enable_compilation_cache()
    g = control_sim.example3_grasp()
    print(f"Example 3, mode {args.mode}, {args.trials} trials x 4 fingers, 10 s at 1 kHz per row")
    print(f"{'friction':>8s} {'seed':>4s} {'settled':>7s} {'settle med':>10s} {'p90':>6s} {'max':>6s} {'final f^ err':>12s} "
          f"{'est err med':>11s} {'est err max':>11s} {'per finger max':>28s} {'f within 5%':>11s} {'f settled':>9s} {'f settle med':>12s} "
          f"{'f max':>6s} {'ripple med':>10s} {'ripple max':>10s} {'sat max':>7s} {'sim s':>6s}")  # fmt: skip
    for share in (float(x) for x in args.shares.split(",")):
        for seed in range(args.seeds):
            t0 = time.perf_counter()
            r, _ = control_sim.run(g, trials=args.trials, friction_share=share, seed=seed, mode=args.mode)
            rp = r["ripple"]
            e = r["estimation"]
            pf = "(" + ", ".join(f"{x:.3f}" for x in e["est_error_rel_max_per_finger"]) + ")"
            print(f"{share:>8.2f} {seed:>4d} {r['settled_share']:>7.0%} {r['settle_s']:>9.2f}s {r['settle_s_p90']:>5.2f}s {r['settle_s_max']:>5.2f}s "
                  f"{r['final_error_rel']:>12.1e} {e['est_error_rel_median']:>11.3f} {e['est_error_rel_max']:>11.3f} {pf:>28s} "
                  f"{e['true_within_5pct_share']:>11.0%} {r['true_within_5pct_share']:>9.1%} {r['settle_s_true']:>11.2f}s {r['settle_s_true_max']:>5.2f}s "
                  f"{rp['ripple_rel_median']:>10.3f} {rp['ripple_rel_max']:>10.3f} {r['saturated_steps_share_max']:>7.3f} {time.perf_counter() - t0:>6.1f}", flush=True)  # fmt: skip


if __name__ == "__main__":
    main()
