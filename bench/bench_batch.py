"""Benchmark: the sample catalog end to end (`graspdb precompute` on pipeline.samples), with a profile.

Runs the batch twice into fresh databases (the first run compiles or loads the persistent
cache; the second is reported) and measures how much of the wall time is spent inside the
engine's calls: the force LPs (solve_margin), the IK + polyhedra kernels, the envelope
gradient, the reachable-area rasters, the ellipsoid and the exact resistance; and, apart,
the stereo reconstruction of the capture part (OpenCV and Open3D, not Python). The rest is
Python glue (sampling, bookkeeping, the QP projection, SQLite). Issue 4 asks for >= 60 %
in the engine.

    python bench/bench_batch.py [--max-poses 2] [--candidates 1500]

With ``--catalog CAT --against DIR`` it instead times fresh ``graspdb precompute`` processes
(issue 15's warm setting: a warm compilation cache, the command's own options) of this
checkout and of another one (DIR, e.g. ``git worktree add /tmp/base COMMIT``), interleaved
(before, after, before, after, …) after one untimed run of each that warms the cache, and
compares the best ξ per part and stable pose:

    python bench/bench_batch.py --catalog CAT --against /tmp/base --max-poses 2 --candidates 3000 --repeat 2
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


def _stored(db: Path) -> dict:
    """{(part, pose): best stored ξ [N]} and the stable poses stored, from a database."""
    import shutil

    from db.store import Store

    # a copy opened for writing: an older checkout's store has an older schema, which the
    # store migrates on open (readonly refuses it)
    copy = db.with_suffix(".read.db")
    shutil.copy(db, copy)
    best, poses = {}, 0
    with Store(copy) as st:
        for p in st.parts():
            poses += p["stable_poses"]
            for g in st.grasps(p["id"]):
                k = (p["id"], g["stable_pose"])
                best[k] = max(best.get(k, -float("inf")), g["quality"]["xi_N"])
    return {"best": best, "poses": poses}


def compare(args) -> int:
    """Fresh precompute processes of DIR ("before") and of this checkout ("after"), interleaved."""
    import subprocess

    cache = Path(args.cache or tempfile.mkdtemp(prefix="graspdb-warm-cache-"))
    roots = {"before": Path(args.against).resolve(), "after": ROOT}
    tmp = Path(tempfile.mkdtemp(prefix="graspdb-warm-"))
    opts = ["--max-poses", str(args.max_poses), "--candidates", str(args.candidates)]
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores; {platform.platform()}; "
          f"{_dt.datetime.now(_dt.UTC).isoformat(timespec='seconds')}; catalog {args.catalog} {' '.join(opts)}; "
          f"before = {roots['before']}, after = {ROOT}; cache {cache}", flush=True)  # fmt: skip
    times: dict = {"before": [], "after": []}
    stored: dict = {}
    for r in range(-1, args.repeat):  # r = -1: the untimed runs that warm the cache
        for label, root in roots.items():
            db = tmp / f"{label}{r}.db"
            env = dict(os.environ, PYTHONPATH=str(root), GRASPDB_JAX_CACHE=str(cache))
            # the console script's module: graspdb.cli now, pipeline.cli in older checkouts
            cli = "graspdb.cli" if (root / "graspdb" / "cli.py").exists() else "pipeline.cli"
            cmd = [sys.executable, "-m", cli, "precompute", str(args.catalog), "--db", str(db), *opts]
            load = os.getloadavg()[0]
            t0 = time.perf_counter()
            proc = subprocess.run(cmd, cwd=root, env=env, capture_output=True, text=True)
            wall = time.perf_counter() - t0
            if proc.returncode not in (0, 1):
                print(proc.stdout[-2000:], proc.stderr[-2000:])
                raise SystemExit(f"{label}: precompute exited {proc.returncode}")
            if not db.exists():
                print(proc.stdout[-2000:], proc.stderr[-2000:])
                raise SystemExit(f"{label}: {' '.join(cmd[1:4])} wrote no database")
            st = _stored(db)
            stored[label] = st
            per = wall / max(st["poses"], 1)
            if r >= 0:
                times[label].append(per)
            print(f"{'warm-up' if r < 0 else f'run {r}'} {label:6s}: {wall:6.1f} s, {st['poses']} stable poses stored, "
                  f"{per:5.2f} s/pose (load average {load:.1f})", flush=True)  # fmt: skip
    b, a = stored["before"]["best"], stored["after"]["best"]
    print(f"\n{'part':24s} {'pose':>4s} {'best xi before':>14s} {'after':>8s} {'change':>8s}")
    worst = 0.0
    for k in sorted(set(b) | set(a)):
        xb, xa = b.get(k), a.get(k)
        ch = (xa - xb) / xb if xb and xa is not None else None
        if xb is not None:
            worst = min(worst, ch if ch is not None else -1.0)
        fmt = lambda x: f"{x:.2f}" if x is not None else "-"
        print(
            f"{k[0][:24]:24s} {k[1]:4d} {fmt(xb):>14s} {fmt(xa):>8s} {f'{100 * ch:+.2f} %' if ch is not None else '':>8s}"
        )
    mb, ma = min(times["before"]), min(times["after"])
    print(f"\nSUMMARY warm precompute: {mb:.2f} -> {ma:.2f} s per stored stable pose (best of {args.repeat}; "
          f"{mb / ma:.2f}x, bar 5x); worst best-xi change {100 * worst:+.2f} % (bar -1 %)")  # fmt: skip
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--max-poses", type=int, default=2)
    ap.add_argument("--candidates", type=int, default=1500)
    ap.add_argument("--catalog", type=Path, help="with --against: the catalog of the warm comparison")
    ap.add_argument("--against", help="another checkout to time against (fresh precompute processes)")
    ap.add_argument("--repeat", type=int, default=2, help="timed runs of each (--against)")
    ap.add_argument("--cache", help="compilation cache of the comparison (default: a new one, warmed first)")
    args = ap.parse_args(argv)
    if args.against:
        if not args.catalog:
            ap.error("--against needs --catalog")
        return compare(args)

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
