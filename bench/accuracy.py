"""Accuracy of the batched force LP (jaxgrasp.solve_margin) against scipy HiGHS.

Draws N seeded random grasp instances (tests/instances.py: exact and paper polyhedra, K in
{4, 6, 8, 12}, about 40 % with V* < 0), solves them in one engine batch and one by one with
HiGHS (tight 1e-10 feasibility tolerances), and prints:

- the share of instances with |V - V_HiGHS| <= 1e-6·max(1, |V_HiGHS|), the worst error;
- wrong signs (|V_HiGHS| > 1e-6 and sign(V) != sign(V_HiGHS));
- converged-but-wrong (converged True while the bound is missed);
- the equilibrium residual |A_e f - b_e| / (|b_e| + |A_e||f|) and how far the returned forces
  fall short of V (min normalized distance of f minus V);
- a one-line summary for bench/README.md.

Exit status 1 if the bar fails: >= 99.9 % within bound, zero wrong signs, converged False
wherever the bound is missed.

Usage: python bench/accuracy.py [--n 10000] [--seed 1] [--R 20] [--watchdog 1800]
"""

from __future__ import annotations

import argparse
import faulthandler
import sys
import time
from collections import Counter
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import numpy as np

from jaxgrasp._jax import enable_compilation_cache

enable_compilation_cache(ROOT / ".jax_cache")

import jaxgrasp
from tests import instances as I
from tests import reference as ref

V_REL, SIGN_EPS = 1e-6, 1e-6
BAR_SHARE = 0.999


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=10_000)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--R", type=int, default=20, help="rows per finger (padding to this)")
    ap.add_argument("--watchdog", type=float, default=1800, help="abort with a traceback after this many s (0: off)")
    args = ap.parse_args(argv)
    if args.watchdog > 0:  # a wedged XLA thread pool must fail loudly, not hang the bench
        faulthandler.dump_traceback_later(args.watchdog, exit=True)

    t0 = time.perf_counter()
    inst = I.random_instances(args.n, seed=args.seed, R=args.R)
    t_gen = time.perf_counter() - t0
    t0 = time.perf_counter()
    h = I.highs_reference(inst)
    t_highs = time.perf_counter() - t0
    t0 = time.perf_counter()
    res = jaxgrasp.solve_margin(inst.A_e, inst.b_e, inst.A_f, inst.b_f)
    V = np.asarray(res.margin)
    t_eng = time.perf_counter() - t0
    conv = np.asarray(res.converged)
    status = np.asarray(res.status)
    F = np.asarray(res.forces)

    opt = h["status"] == "optimal"
    V_ref = h["V"]
    err = np.abs(V - V_ref)
    tol = V_REL * np.maximum(1.0, np.abs(V_ref))
    within = opt & (err <= tol)
    share = within[opt].mean() if opt.any() else float("nan")
    clear = opt & (np.abs(V_ref) > SIGN_EPS)
    wrong_sign = int(np.sum(clear & (np.sign(V) != np.sign(V_ref))))
    conv_wrong = int(np.sum(opt & conv & ~within))
    rel_err = np.where(opt, err / np.maximum(1.0, np.abs(V_ref)), 0.0)
    worst = int(np.nanargmax(np.where(np.isfinite(rel_err), rel_err, np.inf)))

    f12 = F.reshape(-1, 12)
    resid = np.abs(np.einsum("nij,nj->ni", inst.A_e, f12) - inst.b_e)
    scale = np.abs(inst.b_e) + np.einsum("nij,nj->ni", np.abs(inst.A_e), np.abs(f12))
    eq_rel = np.max(resid / scale, axis=1)
    dmin = ref.normalized_distances(inst.A_f, inst.b_f, F).reshape(len(V), -1).min(axis=1)
    short = np.where(conv, (V - dmin) / np.maximum(1.0, np.abs(V)), -np.inf)

    print(
        f"instances: {args.n} (seed {args.seed}, R {args.R}); V*<0: {np.mean(V_ref[opt] < 0):.1%}; "
        f"modes {dict(Counter(inst.mode.tolist()))}; K {dict(sorted(Counter(inst.K.tolist()).items()))}"
    )
    print(
        f"HiGHS: {dict(Counter(h['status'].tolist()))}   engine status: {dict(sorted(Counter(status.tolist()).items()))}"
    )
    print(f"time: generate {t_gen:.1f} s, HiGHS {t_highs:.1f} s, engine (incl. compile) {t_eng:.1f} s")
    print(f"within {V_REL:g}·max(1,|V|): {within[opt].sum()}/{opt.sum()} = {share:.4%}")
    print(
        f"converged: {conv.mean():.4%}; converged but off: {conv_wrong}; missed and flagged: "
        f"{int(np.sum(opt & ~within & ~conv))}"
    )
    print(
        f"worst |V - V_HiGHS|/max(1,|V_HiGHS|): {rel_err[worst]:.3g} (#{worst} {inst.kind[worst]}/{inst.mode[worst]}/"
        f"K={inst.K[worst]}: V={V[worst]:.10g}, HiGHS={V_ref[worst]:.10g}, converged={bool(conv[worst])}); "
        f"worst among converged: {np.max(np.where(conv & opt, rel_err, 0.0)):.3g}"
    )
    print(f"wrong signs (|V_HiGHS| > {SIGN_EPS:g}): {wrong_sign} of {clear.sum()}")
    print(
        f"equilibrium residual (relative), converged: max {np.max(eq_rel[conv]) if conv.any() else float('nan'):.3g}, "
        f"p99 {np.percentile(eq_rel[conv], 99) if conv.any() else float('nan'):.3g}"
    )
    print(f"forces short of V (relative), converged: max {max(0.0, float(np.max(short))):.3g}")
    ok = share >= BAR_SHARE and wrong_sign == 0 and conv_wrong == 0
    print(
        f"SUMMARY accuracy: {args.n} random grasps vs HiGHS: {share:.3%} within 1e-6 (bar 99.9%), worst rel "
        f"{rel_err[worst]:.2g}, converged {conv.mean():.2%}, converged-but-wrong {conv_wrong}, wrong signs "
        f"{wrong_sign}, eq. residual {np.max(eq_rel[conv]) if conv.any() else float('nan'):.1g} -> {'PASS' if ok else 'FAIL'}"
    )
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
