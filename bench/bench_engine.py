"""Throughput of the batched grasp evaluation (solve_margin + disturbance_ellipsoid) vs HiGHS.

On the same N seeded random instances (tests/instances.py) in one process:

1. engine: ``solve_margin`` then ``disturbance_ellipsoid`` on the whole batch (forces
   included); the first call (compilation, or a persistent-cache load) is timed on its own,
   then the steady state is the best of ``--repeat`` runs, in grasps/s;
2. scipy: a loop of ``scipy.optimize.linprog(method="highs")`` on the same LPs (default
   options, the problem matrices prepared outside the timing), in LPs/s;
3. the ratio;
4. peak memory per 100,000 grasps: a subprocess builds a 100,000 batch (tiled from N
   instances), records ru_maxrss after import and after building the inputs, runs the
   engine, and reports the peak RSS minus the post-import baseline;
5. with ``--against DIR``: the engine of another checkout (e.g. the main branch) loaded in
   the same process beside this one, both timed on the same batch in alternation (``--repeat``
   rounds, each round one run of each), best of each and their ratio: a before/after check
   that a noisy machine does not skew.

Usage: python bench/bench_engine.py [--n 10000] [--repeat 5] [--highs-n N] [--quick]
       [--mem-n 100000] [--no-mem] [--against DIR] [--watchdog 1800]
"""

from __future__ import annotations

import argparse
import datetime as _dt
import faulthandler
import json
import os
import platform
import resource
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import numpy as np


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def _maxrss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # KiB on Linux


def _block(tree):
    import jax

    return jax.block_until_ready(tree)


def _engine(inst, jg=None):
    import jaxgrasp

    jg = jg or jaxgrasp
    res = jg.solve_margin(inst.A_e, inst.b_e, inst.A_f, inst.b_f)
    ell = jg.disturbance_ellipsoid(inst.contacts, inst.p_m, res.margin)
    return _block((res, ell))


class _Checkout:
    """Another checkout's ``jaxgrasp``, imported beside this one in the same process.

    Its modules are imported under the same names, so they are kept in a dict of their own
    and swapped into ``sys.modules`` around each call (a module that imports lazily, inside
    a function, must find its own siblings). Use ``with other: other.jg.solve_margin(...)``.
    """

    def __init__(self, root: Path):
        mine = {k: v for k, v in sys.modules.items() if k == "jaxgrasp" or k.startswith("jaxgrasp.")}
        for k in mine:
            del sys.modules[k]
        sys.path.insert(0, str(root))
        try:
            import jaxgrasp as other
        finally:
            sys.path.remove(str(root))
        if not Path(other.__file__).resolve().is_relative_to(root.resolve()):
            raise SystemExit(f"--against {root}: imported jaxgrasp from {other.__file__}, not from that checkout")
        self.jg = other
        self.modules = {k: v for k, v in sys.modules.items() if k == "jaxgrasp" or k.startswith("jaxgrasp.")}
        self._mine = mine
        self._swap(self._mine)

    def _swap(self, mods):
        for k in [k for k in sys.modules if k == "jaxgrasp" or k.startswith("jaxgrasp.")]:
            del sys.modules[k]
        sys.modules.update(mods)

    def __enter__(self):
        self._swap(self.modules)
        return self

    def __exit__(self, *exc):
        self._swap(self._mine)


def _interleaved(inst, other: _Checkout, repeat: int):
    """Best times (s) of this engine and the other checkout's, timed in alternation."""
    with other:
        _engine(inst, other.jg)  # compile (or load) outside the timing
    _engine(inst)
    mine, theirs = [], []
    for _ in range(repeat):
        t0 = time.perf_counter()
        _engine(inst)
        mine.append(time.perf_counter() - t0)
        with other:
            t0 = time.perf_counter()
            _engine(inst, other.jg)
            theirs.append(time.perf_counter() - t0)
    return mine, theirs


def _highs_problems(inst, n):
    """The LPs of tests/reference.highs_margin, prepared (rows normalized, padding dropped)."""
    probs = []
    for j in range(n):
        rows, rhs = [], []
        for i in range(4):
            a = inst.A_f[j, i]
            b = inst.b_f[j, i]
            nrm = np.linalg.norm(a, axis=1)
            keep = nrm > 0
            r = np.zeros((keep.sum(), 13))
            r[:, 3 * i : 3 * i + 3] = a[keep] / nrm[keep, None]
            r[:, 12] = 1.0
            rows.append(r)
            rhs.append(b[keep] / nrm[keep])
        probs.append((np.vstack(rows), np.concatenate(rhs), np.hstack([inst.A_e[j], np.zeros((6, 1))]), inst.b_e[j]))
    return probs


def _time_highs(probs):
    from scipy.optimize import linprog

    c = np.zeros(13)
    c[12] = -1.0
    bounds = [(None, None)] * 13
    V = np.empty(len(probs))
    t0 = time.perf_counter()
    for k, (A_ub, b_ub, A_eq, b_eq) in enumerate(probs):
        r = linprog(c, A_ub=A_ub, b_ub=b_ub, A_eq=A_eq, b_eq=b_eq, bounds=bounds, method="highs")
        V[k] = r.x[12] if r.status == 0 else np.nan
    return time.perf_counter() - t0, V


def _memory_child(n_mem: int, n_base: int, seed: int) -> None:
    """Run in a subprocess: print a JSON line with the RSS figures for an n_mem batch."""
    from jaxgrasp._jax import enable_compilation_cache

    enable_compilation_cache(ROOT / ".jax_cache")
    import jax  # noqa: F401

    import jaxgrasp  # noqa: F401
    from tests import instances as I

    base = I.random_instances(n_base, seed=seed)
    rss_import = _maxrss_mb()
    reps = -(-n_mem // n_base)
    big = I.Instances(**{k: np.concatenate([v] * reps)[:n_mem] for k, v in base.__dict__.items()})
    input_mb = sum(getattr(big, k).nbytes for k in ("A_e", "b_e", "A_f", "b_f", "contacts", "p_m")) / 2**20
    rss_inputs = _maxrss_mb()
    t0 = time.perf_counter()
    _engine(big)
    t_first = time.perf_counter() - t0
    rss_peak = _maxrss_mb()
    print(
        json.dumps(
            dict(
                n=n_mem,
                rss_import_mb=rss_import,
                rss_inputs_mb=rss_inputs,
                rss_peak_mb=rss_peak,
                input_mb=input_mb,
                first_call_s=t_first,
            )
        )
    )


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=10_000, help="batch size (default 10000)")
    ap.add_argument("--repeat", type=int, default=5, help="steady-state runs, best is reported")
    ap.add_argument("--highs-n", type=int, default=None, help="HiGHS loop length (default: all n)")
    ap.add_argument("--mem-n", type=int, default=100_000, help="batch for the memory subprocess")
    ap.add_argument("--no-mem", action="store_true", help="skip the memory subprocess")
    ap.add_argument("--quick", action="store_true", help="n=2000, HiGHS on 500, repeat 3, memory on 20000")
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--against", type=Path, default=None, help="another checkout to time in alternation")
    ap.add_argument("--_mem-child", dest="mem_child", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--watchdog", type=float, default=1800, help="abort with a traceback after this many s (0: off)")
    args = ap.parse_args(argv)
    if args.watchdog > 0:  # a wedged XLA thread pool must fail loudly, not hang the bench
        faulthandler.dump_traceback_later(args.watchdog, exit=True)
    if args.quick:
        args.n, args.repeat = min(args.n, 2000), min(args.repeat, 3)
        args.highs_n = args.highs_n or 500
        args.mem_n = min(args.mem_n, 20_000)
    if args.mem_child:
        _memory_child(args.mem_n, min(args.n, 2000), args.seed)
        return 0

    from jaxgrasp._jax import enable_compilation_cache

    cache = enable_compilation_cache(ROOT / ".jax_cache")
    import jax
    import scipy

    import jaxgrasp
    from tests import instances as I

    print(
        f"machine: {_cpu_model()}, {os.cpu_count()} cores; {platform.platform()}; "
        f"{_dt.datetime.now().astimezone().isoformat(timespec='seconds')}"
    )
    print(
        f"jax {jax.__version__} ({jax.default_backend()}, {jax.device_count()} device(s)), numpy {np.__version__}, "
        f"scipy {scipy.__version__}, python {platform.python_version()}; compilation cache {cache}"
    )

    t0 = time.perf_counter()
    inst = I.random_instances(args.n, seed=args.seed)
    print(f"instances: {args.n} (seed {args.seed}), generated in {time.perf_counter() - t0:.1f} s")

    t0 = time.perf_counter()
    res, ell = _engine(inst)
    t_first = time.perf_counter() - t0
    times = []
    for _ in range(args.repeat):
        t0 = time.perf_counter()
        res, ell = _engine(inst)
        times.append(time.perf_counter() - t0)
    best = min(times)
    rate = args.n / best
    conv = float(np.mean(np.asarray(res.converged)))
    print(f"engine first call (compile or cache load + run): {t_first:.2f} s")
    print(
        f"engine steady state: best {best * 1e3:.1f} ms of {[round(t * 1e3, 1) for t in times]} ms "
        f"-> {rate:,.0f} grasps/s (margin LP + forces + ellipsoid), converged {conv:.2%}"
    )
    if args.against is not None:
        other = _Checkout(args.against)
        mine, theirs = _interleaved(inst, other, args.repeat)
        print(
            f"interleaved against {args.against} ({args.repeat} rounds): this checkout best "
            f"{min(mine) * 1e3:.1f} ms of {[round(t * 1e3, 1) for t in mine]}, the other best "
            f"{min(theirs) * 1e3:.1f} ms of {[round(t * 1e3, 1) for t in theirs]}; "
            f"this / other = {min(mine) / min(theirs):.3f}"
        )
    # LP alone, for the like-for-like ratio
    lp_times = []
    for _ in range(args.repeat):
        t0 = time.perf_counter()
        _block(jaxgrasp.solve_margin(inst.A_e, inst.b_e, inst.A_f, inst.b_f))
        lp_times.append(time.perf_counter() - t0)
    lp_rate = args.n / min(lp_times)
    print(f"engine LP alone: best {min(lp_times) * 1e3:.1f} ms -> {lp_rate:,.0f} LPs/s")

    n_h = min(args.highs_n or args.n, args.n)
    probs = _highs_problems(inst, n_h)
    t_h, V_h = _time_highs(probs)
    h_rate = n_h / t_h
    V_e = np.asarray(res.margin)[:n_h]
    agree = np.mean(np.abs(V_e - V_h) <= 1e-6 * np.maximum(1.0, np.abs(V_h)))
    print(
        f"scipy HiGHS loop (default options): {n_h} LPs in {t_h:.2f} s -> {h_rate:,.0f} LPs/s "
        f"({t_h / n_h * 1e3:.2f} ms/LP); engine agrees within 1e-6 on {agree:.2%}"
    )
    print(f"ratio: engine {rate / h_rate:.1f}x HiGHS (LP + ellipsoid vs LP); LP alone {lp_rate / h_rate:.1f}x")

    mem_line = "memory: skipped"
    if not args.no_mem:
        cmd = [
            sys.executable,
            str(Path(__file__).resolve()),
            "--_mem-child",
            "--mem-n",
            str(args.mem_n),
            "--n",
            str(args.n),
            "--seed",
            str(args.seed),
            "--watchdog",
            str(args.watchdog),
        ]
        t0 = time.perf_counter()
        p = subprocess.run(cmd, capture_output=True, text=True)
        if p.returncode != 0:
            mem_line = f"memory: subprocess failed (rc {p.returncode}): {p.stderr.strip().splitlines()[-1:]}"
        else:
            m = json.loads(p.stdout.strip().splitlines()[-1])
            per100k = (m["rss_peak_mb"] - m["rss_import_mb"]) * 100_000 / m["n"]
            mem_line = (
                f"memory: {m['n']:,} grasps: peak RSS {m['rss_peak_mb']:.0f} MB, after import "
                f"{m['rss_import_mb']:.0f} MB, inputs {m['input_mb']:.0f} MB -> {per100k:,.0f} MB per 100,000 "
                f"grasps above the post-import baseline (incl. inputs and compilation; first call "
                f"{m['first_call_s']:.1f} s; subprocess {time.perf_counter() - t0:.0f} s)"
            )
    print(mem_line)
    print(
        f"SUMMARY bench_engine: {args.n:,} grasps on {_cpu_model()} ({os.cpu_count()} cores), jax {jax.__version__}: "
        f"{rate:,.0f} grasps/s (LP+forces+ellipsoid; LP alone {lp_rate:,.0f}/s) vs HiGHS {h_rate:,.0f} LPs/s = "
        f"{rate / h_rate:.1f}x; compile/first call {t_first:.1f} s; {mem_line.split('->')[-1].split('(')[0].strip()}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
