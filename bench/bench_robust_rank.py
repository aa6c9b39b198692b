"""Benchmark: what the robust order changes, and what it costs the batch, part by part.

Runs the batch's per-part computation (pipeline.precompute._part_grasps, what ``graspdb
precompute`` stores) over the sample catalog (pipeline.samples) and, with ``--meshes``, the
public meshes that bench/bench_collision.py also uses (rescaled the same way). For every
stable pose with grasps: the nominal top-1 (largest ξ) and the robust top-1 (P(hold), then
ξ_q05; jaxgrasp.robust.robust_order), their P(hold) and ξ_q05, and how much the order changes
(Kendall's τ between the two orders, 1 = the same order; whether the top-1 changes). Per
part: the time of the robust evaluation (jaxgrasp.robust.robust_evaluate of all the part's
optimized grasps, one batch) beside the part's whole time.

    python bench/bench_robust_rank.py [--meshes /tmp/meshes --only a,b] [--max-poses 2] [--candidates 600]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import numpy as np


def pose_rows(part_id: str, records: list) -> list[dict]:
    """One row per stable pose with grasps: the two top-1 grasps and the orders' agreement."""
    from scipy.stats import kendalltau

    from jaxgrasp.robust import robust_order

    rows = []
    for k in sorted({r["stable_pose"] for r in records}):
        rs = [r for r in records if r["stable_pose"] == k]
        xi = np.array([r["quality"]["xi_N"] for r in rs])
        ph = np.array([r["robust"]["p_hold"] for r in rs])
        q05 = np.array([r["robust"]["xi_q05_N"] for r in rs])
        nom = np.argsort(-xi, kind="stable")
        rob = robust_order(ph, q05)
        rank_nom = np.empty(len(rs), int)
        rank_nom[nom] = np.arange(len(rs))
        rank_rob = np.empty(len(rs), int)
        rank_rob[rob] = np.arange(len(rs))
        tau = float(kendalltau(rank_nom, rank_rob).statistic) if len(rs) > 1 else float("nan")
        a, b = int(nom[0]), int(rob[0])
        rows.append({"part": part_id, "pose": k, "grasps": len(rs),
                     "nominal_top1": {"xi_N": xi[a], "p_hold": ph[a], "xi_q05_N": q05[a]},
                     "robust_top1": {"xi_N": xi[b], "p_hold": ph[b], "xi_q05_N": q05[b], "nominal_rank": int(rank_nom[b]) + 1},
                     "top1_changed": a != b, "kendall_tau": tau})  # fmt: skip
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--meshes", type=Path, help="folder of public meshes (not committed; see bench_collision.py)")
    ap.add_argument("--only", default="", help="comma-separated part ids (default: all)")
    ap.add_argument("--max-poses", type=int, default=2)
    ap.add_argument("--candidates", type=int, default=600)
    ap.add_argument("--yaws", type=int, default=1, help="1: yaw 0; 2: yaws 0 and 90 deg")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)

    from jaxgrasp._jax import enable_compilation_cache

    enable_compilation_cache()
    import jaxgrasp as jg
    from pipeline import precompute as P
    from pipeline.catalog import load_catalog
    from pipeline.samples import CATALOG, write_sample_catalog

    tmp = Path(tempfile.mkdtemp(prefix="bench-robust-rank-"))
    write_sample_catalog(tmp)
    lines = []
    if args.meshes:
        from bench.bench_collision import _public_parts

        lines, _ = _public_parts(args.meshes, tmp, 120.0)
    (tmp / "catalog.yaml").write_text(CATALOG + "\n".join(lines) + "\n")
    only = set(filter(None, args.only.split(",")))
    specs = [s for s in load_catalog(tmp / "catalog.yaml").parts if not only or s.id in only]
    hand = jg.paper_hand()
    opt = P.PrecomputeOptions(max_poses=args.max_poses, yaws=(0.0, 1.5707963267948966)[: args.yaws],
                              n_candidates=args.candidates)  # fmt: skip
    timed = {}
    add_robust = P._add_robust

    def _timed_add_robust(hand, spec, obj, optimized, records, opt):  # the robust batch, timed
        t0, c0 = time.perf_counter(), time.process_time()
        add_robust(hand, spec, obj, optimized, records, opt)
        timed[spec.id] = (time.perf_counter() - t0, time.process_time() - c0, len(optimized))

    P._add_robust = _timed_add_robust
    rows, parts = [], []
    for spec in specs:
        t0 = time.perf_counter()
        try:
            pstats: list = []
            _, _, records, _, _ = P._part_grasps(hand, spec, opt, pstats)
            sel = next((d["robust_selection"] for d in pstats if "robust_selection" in d), None)
        except ValueError as exc:
            print(f"[{spec.id}] skipped: {exc}", flush=True)
            continue
        wall = time.perf_counter() - t0
        rw, rc, ng = timed.get(spec.id, (0.0, 0.0, 0))
        n = spec.uncertainty.samples if spec.uncertainty is not None else 256
        parts.append({"part": spec.id, "grasps": ng, "samples": n, "robust_wall_s": rw, "robust_cpu_s": rc,
                      "part_wall_s": wall, "load": os.getloadavg()[0], "selection": sel})  # fmt: skip
        rows += pose_rows(spec.id, records)
        print(f"[{spec.id}] {ng} grasps, robust {rw:.2f} s wall ({rc:.2f} s CPU) of {wall:.1f} s", flush=True)

    print(
        "\n| part | pose | grasps | nominal top-1: ξ [N] | P(hold) | ξ_q05 [N] | robust top-1: ξ [N] | P(hold) | ξ_q05 [N] | its nominal rank | Kendall τ |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        a, b = r["nominal_top1"], r["robust_top1"]
        tau = "–" if np.isnan(r["kendall_tau"]) else f"{r['kendall_tau']:.2f}"
        print(f"| {r['part']} | {r['pose']} | {r['grasps']} | {a['xi_N']:.2f} | {a['p_hold']:.2f} | {a['xi_q05_N']:.2f} | "
              f"{b['xi_N']:.2f} | {b['p_hold']:.2f} | {b['xi_q05_N']:.2f} | {b['nominal_rank']} | {tau} |")  # fmt: skip
    multi = [r for r in rows if r["grasps"] > 1]
    if multi:
        taus = [r["kendall_tau"] for r in multi if not np.isnan(r["kendall_tau"])]
        print(f"\nposes with 2+ grasps: {len(multi)}; top-1 changed in {sum(r['top1_changed'] for r in multi)}; "
              f"Kendall tau median {np.median(taus):.2f}, min {min(taus):.2f}")  # fmt: skip
    print("\n| part | grasps | samples | robust evaluation: wall [s] | CPU [s] | part total wall [s] | load |")
    print("|---|---|---|---|---|---|---|")
    for p in parts:
        print(f"| {p['part']} | {p['grasps']} | {p['samples']} | {p['robust_wall_s']:.2f} | {p['robust_cpu_s']:.2f} | "
              f"{p['part_wall_s']:.1f} | {p['load']:.1f} |")  # fmt: skip
    print("\nThe robust selection (the robust metric of every distinct optimum chooses the stored ones):")
    print(
        "| part | optima evaluated | stored | pose-orientations | changed | top-1 P(hold): nominal selection → robust |"
    )
    print("|---|---|---|---|---|---|")
    for p in parts:
        s = p["selection"]
        if s:
            t1 = ", ".join(f"{a:.2f}→{b:.2f}" for _, _, a, b in s["top1"])
            print(f"| {p['part']} | {s['evaluated']} | {s['kept']} | {s['groups']} | {s['groups_changed']} | {t1} |")
    if args.json:
        args.json.write_text(json.dumps({"poses": rows, "parts": parts}, indent=1, default=float))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
