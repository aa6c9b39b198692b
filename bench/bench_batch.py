"""Benchmark: the sample catalog end to end (`graspdb precompute` on pipeline.samples), with a profile.

Runs the batch twice into fresh databases (the first run compiles or loads the persistent
cache; the second is reported) and measures how much of the wall time is spent inside the
engine's calls: the force LPs (solve_margin), the IK + polyhedra kernels, the envelope
gradient, the reachable-area rasters, the ellipsoid and the exact resistance; and, apart,
the stereo reconstruction of the capture part (OpenCV and Open3D, not Python). The rest is
Python glue (sampling, bookkeeping, the QP projection, SQLite). Issue 4 asks for >= 60 %
in the engine.

    python bench/bench_batch.py [--max-poses 2] [--candidates 1500]
"""

from __future__ import annotations

import argparse
import datetime as _dt
import functools
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--max-poses", type=int, default=2)
    ap.add_argument("--candidates", type=int, default=1500)
    args = ap.parse_args(argv)

    from jaxgrasp._jax import enable_compilation_cache

    enable_compilation_cache(ROOT / ".jax_cache")
    import io

    import jax

    from jaxgrasp import ellipsoid, lp, reach, synthesis
    from pipeline import precompute as P
    from pipeline.samples import write_sample_catalog

    spent = {}

    def timed(mod, name, label):
        fn = getattr(mod, name)

        @functools.wraps(fn)
        def wrapper(*a, **k):
            t0 = time.perf_counter()
            try:
                return jax.block_until_ready(fn(*a, **k)) if label != "lp" else fn(*a, **k)
            finally:
                spent[label] = spent.get(label, 0.0) + time.perf_counter() - t0

        setattr(mod, name, wrapper)

    timed(synthesis, "solve_margin", "lp")
    timed(synthesis, "_constraints", "ik+polyhedra")
    timed(synthesis, "margin_gradient", "gradient")
    timed(reach, "_valid_raster_jit", "reach rasters")
    timed(synthesis, "disturbance_ellipsoid", "ellipsoid")
    timed(synthesis, "disturbance_resistance", "resistance")
    _ = (ellipsoid, lp)
    from pipeline import capture

    stereo = {}

    def timed_stereo(fn):
        @functools.wraps(fn)
        def wrapper(*a, **k):
            t0 = time.perf_counter()
            try:
                return fn(*a, **k)
            finally:
                stereo["s"] = stereo.get("s", 0.0) + time.perf_counter() - t0

        return wrapper

    capture.process_views = timed_stereo(capture.process_views)

    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores; {platform.platform()}; "
          f"{_dt.datetime.now(_dt.UTC).isoformat(timespec='seconds')}; jax {jax.__version__} ({jax.device_count()} devices)")  # fmt: skip
    opt = P.PrecomputeOptions(max_poses=args.max_poses, yaws=(0.0,), n_candidates=args.candidates)
    with tempfile.TemporaryDirectory() as tmp:
        cat = write_sample_catalog(Path(tmp) / "samples")
        for run in ("first (compile/cache load)", "second"):
            spent.clear()
            stereo.clear()
            t0 = time.perf_counter()
            summary = P.precompute(cat, Path(tmp) / f"{run[:5]}.db", opt, out=io.StringIO())
            wall = time.perf_counter() - t0
            n_eval = sum(r.get("evaluated", 0) for r in summary["parts"])
            engine = sum(spent.values())
            print(f"\n{run} run: {wall:.1f} s wall, {len(summary['parts'])} parts, {summary['failed']} failed, "
                  f"{n_eval:,} grasps evaluated ({n_eval / wall:,.0f}/s)")  # fmt: skip
            for k, v in sorted(spent.items(), key=lambda kv: -kv[1]):
                print(f"  {k:16s} {v:6.1f} s  {100 * v / wall:5.1f} %")
            st_s = stereo.get("s", 0.0)
            glue = wall - engine - st_s
            print(f"  {'engine total':16s} {engine:6.1f} s  {100 * engine / wall:5.1f} %")
            print(
                f"  {'stereo (OpenCV, Open3D)':16s} {st_s:6.1f} s  {100 * st_s / wall:5.1f} %   (rectify, SGBM, fusion, cleanup of the capture part)"
            )
            print(f"  {'Python glue':16s} {glue:6.1f} s  {100 * glue / wall:5.1f} %")
    print(f"\nSUMMARY bench_batch: sample catalog {wall:.1f} s, {n_eval / wall:,.0f} grasps evaluated/s, engine share "
          f"{100 * engine / wall:.0f} % (bar 60 %) -> {'PASS' if engine / wall >= 0.6 else 'MISS'}; stereo {100 * st_s / wall:.0f} %, "
          f"glue {100 * glue / wall:.0f} %")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
