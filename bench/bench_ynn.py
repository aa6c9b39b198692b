"""Benchmark: the engine's kernels with and without XLA:CPU's YNNPACK fusions, in one process.

``jaxgrasp._jax.NO_YNN`` turns the YNN fusions off for some kernels only (``compiler_options``
of their ``jax.jit``). This script shows why those: it runs the sample flanged sleeve
(``housing-box``, pose 0, 600 candidates) through ``pipeline.precompute._part_grasps`` with the
collision check once, keeps the inputs of each kernel's largest call, then compiles every
kernel twice (default options and ``NO_YNN``) and times both alternately at the batch sizes
the batch calls them with (the inputs repeated to the size). Reports the best of two
alternations of ``--repeat`` runs per kernel and size, the ratio, and the largest difference between the two outputs.

    python bench/bench_ynn.py [--repeat 20] [--json out.json]

The LP (``jaxgrasp.lp.solve_margin``) is several programs with their own host loop; it is
timed with the flag set for the whole process instead (``XLA_FLAGS=--xla_cpu_experimental_ynn_fusion_type=``
against none, ``bench/bench_engine.py``), see bench/README.md.
"""

from __future__ import annotations

import argparse
import functools
import inspect
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def _capture(hand):
    """The largest call's inputs of each kernel while the sample sleeve's pose 0 is computed."""
    from jaxgrasp import collision as CL
    from jaxgrasp import synthesis as S
    from pipeline import candidates as CA
    from pipeline import precompute as P
    from pipeline.catalog import load_catalog
    from pipeline.samples import write_sample_catalog

    folder = Path(tempfile.mkdtemp(prefix="bench-ynn-"))
    spec = next(s for s in load_catalog(write_sample_catalog(folder)).parts if s.id == "housing-box")
    seen: dict = {}

    def keep(name, size, value):
        if size > seen.get(name, (-1,))[0]:
            seen[name] = (size, value)

    wrapped = []

    def wrap(mod, attr, record):
        orig = getattr(mod, attr)

        @functools.wraps(orig)
        def fn(*a, **k):
            record(*a, **k)
            return orig(*a, **k)

        setattr(mod, attr, fn)
        wrapped.append((mod, attr, orig))

    def narrow(hand, fc, R_hm, p_m, collision):
        keep("fingers", int(np.sum(fc.valid)), (np.asarray(fc.q), np.asarray(fc.valid), np.asarray(R_hm),
                                                 np.asarray(p_m), collision.scene))  # fmt: skip

    def rasters(hand, jobs, collision, stats=None):
        for w in jobs:
            keep("raster", len(w.X) * len(w.Z), w)

    wrap(CL, "narrow_valid", narrow)
    wrap(CL, "rasters_valid", rasters)
    wrap(S, "margin_gradient", lambda hand, *a, **k: keep("grad", len(a[0]), (a, k)))
    wrap(S, "_constraints", lambda hand, *a, **k: keep("constraints", len(a[0]), (a, k)))
    wrap(CA, "screen", lambda hand, ch, nh, *a: keep("screen", len(ch), (ch, nh)))
    try:
        opt = P.PrecomputeOptions(max_poses=1, yaws=(0.0,), n_candidates=600)
        P._part_grasps(hand, spec, opt, [])
    finally:
        for mod, attr, orig in wrapped:
            setattr(mod, attr, orig)
    return {k: v[1] for k, v in seen.items()}


def _bound(fn, hand, call) -> dict:
    """A captured call (args without the hand, kwargs) of fn as {parameter: value}, defaults filled."""
    a, k = call
    b = inspect.signature(fn).bind(hand, *a, **k)
    b.apply_defaults()
    return b.arguments


def _rows(a, n):
    idx = np.arange(n) % len(a)
    return a[idx]


def _diff(x, y) -> float:
    """Largest |x - y| where both are finite; inf where one is finite and the other not."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    fin = np.isfinite(x) & np.isfinite(y)
    if np.any(fin != (np.isfinite(x) | np.isfinite(y))) or np.any((~fin) & (x != y) & ~(np.isnan(x) & np.isnan(y))):
        return float("inf")
    return float(np.max(np.abs(x[fin] - y[fin]), initial=0.0))


def _time(fn, args, repeat):
    import jax

    jax.block_until_ready(fn(*args))
    best = np.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        best = min(best, time.perf_counter() - t0)
    return best


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=20)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)

    from jaxgrasp._jax import enable_compilation_cache

    enable_compilation_cache()
    import jax

    import jaxgrasp as jg
    from jaxgrasp import collision as CL
    from jaxgrasp import reach
    from jaxgrasp import synthesis as S
    from jaxgrasp._jax import NO_YNN
    from jaxgrasp.grasp import finger_constraints
    from pipeline import candidates as CA

    hand = jg.paper_hand()
    cap = _capture(hand)
    q, valid, R, p, scene = cap["fingers"]
    c, i, b = np.nonzero(valid)
    w = cap["raster"]
    (ch, nh) = cap["screen"]
    # the captured calls' arguments by name, however they were passed
    ga = _bound(S.margin_gradient, hand, cap["grad"])
    fa = _bound(S._constraints, hand, cap["constraints"])
    K, mode, gK, gmode = fa["K"], fa["mode"], ga["K"], ga["mode"]

    def both(fn):  # (default options, NO_YNN) versions of one jitted function
        return jax.jit(fn), jax.jit(fn, compiler_options=NO_YNN)

    fingers = both(jax.vmap(CL._finger_clearance, in_axes=(None, 0, 0, 0, 0, None)))
    floor = both(jax.vmap(CL._finger_floor, in_axes=(None, 0, 0, 0, 0, None)))
    g = jax.grad(S._weighted_distance, argnums=1)
    grad = both(jax.vmap(lambda h, *a: g(h, *a, K=gK, mode=gmode), in_axes=(None, 0, 0, 0, 0, 0, 0, 0, 0, None)))
    fcb = both(jax.vmap(lambda h, *a: finger_constraints(h, *a, K=K, mode=mode), in_axes=(None, 0, 0, 0, 0)))
    cases = []
    for n in (64, 256, 1024):
        rows = (_rows(i.astype(np.int32), n), _rows(q[c, i, b], n), _rows(R[c], n), _rows(p[c], n))
        cases.append(("clearance of finger capsules (collision._fingers_kernel)", n, fingers, (hand, *rows, scene)))
        cases.append(("floor clearance (collision._floor_kernel)", n, floor, (hand, *rows, scene)))
    raster_args = (hand, np.int32(w.finger), w.X, w.Z, np.float64(w.y_h), w.n_h)
    cases.append(
        ("raster IK per branch (reach._ik_raster_jit)", len(w.X) * len(w.Z), both(reach._ik_raster), raster_args)
    )
    cases.append(
        ("raster IK mask (reach._valid_raster_jit)", len(w.X) * len(w.Z), both(reach._valid_raster), raster_args)
    )
    for n in (256, 1024):
        cases.append(("candidate screen IK (candidates._ik_fingers)", n, both(CA._ik_fingers.__wrapped__),
                      (hand, _rows(ch, n), _rows(nh, n))))  # fmt: skip
    g_names = ("x", "p_y", "c_m", "n_m", "R_hm", "branches", "forces", "duals")
    for n in (8, 32, 128):
        a = [_rows(np.asarray(ga[k]), n) for k in g_names]
        cases.append(("envelope gradient (synthesis._grad_batch)", n, grad, (hand, *a, np.float64(ga["mu"]))))
    for n in (8, 32, 128, 512):
        a = [_rows(np.asarray(fa[k], float), n) for k in ("contacts_h", "normals_h", "q_s")]
        mu = np.full(n, float(np.asarray(fa["mu"]).reshape(-1)[0]))
        cases.append(("IK + polyhedra (synthesis._fc_batch, kept with YNN)", n, fcb, (hand, *a, mu)))
    out = []
    print(f"{'kernel':58s} {'batch':>6s} {'default [ms]':>12s} {'NO_YNN [ms]':>12s} {'ratio':>6s}  max |diff|")
    for name, n, (k0, k1), a in cases:
        t0, t1 = _time(k0, a, args.repeat), _time(k1, a, args.repeat)
        t0, t1 = min(t0, _time(k0, a, args.repeat)), min(t1, _time(k1, a, args.repeat))  # alternated twice
        d = max(map(_diff, jax.tree_util.tree_leaves(k0(*a)), jax.tree_util.tree_leaves(k1(*a))), default=0.0)
        out.append({"kernel": name, "batch": n, "default_ms": t0 * 1e3, "no_ynn_ms": t1 * 1e3, "max_diff": d})
        print(f"{name:58s} {n:6d} {t0 * 1e3:12.3f} {t1 * 1e3:12.3f} {t0 / t1:6.2f}  {d:.2g}", flush=True)
    import os
    import platform

    print(f"SUMMARY bench_ynn: {len(out)} cases on {platform.processor() or platform.machine()} "
          f"({os.cpu_count()} cores), jax {jax.__version__}")  # fmt: skip
    if args.json:
        args.json.write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
