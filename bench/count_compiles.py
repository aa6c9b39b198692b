"""Count the XLA compilations of a `graspdb demo` run, or of another command (issue 15: the cold start).

Runs the demo in this process with a compilation cache of its own (an empty temporary folder
unless --cache names one: "cold"; run it twice with the same --cache for "warm") and counts,
through `jax.monitoring` and JAX's compile log:

- backend compilations (XLA compiles a program: the cold-start cost),
- persistent-cache hits (a program loaded from the cache instead; JAX's backend-compile
  event also fires for these, so the XLA compilations proper are the difference),
- the compile seconds, and the programs by name (the top ones with --top), each with how
  many distinct argument signatures (shapes, dtypes) it was compiled for: a function with
  many signatures is one whose callers do not share shape buckets.
- the tracing and lowering seconds per program: paid in every process, warm cache or not
  (the cache key is computed from the lowered module), so they are a warm process's start-up.

    python bench/count_compiles.py                # cold: a fresh empty cache
    python bench/count_compiles.py --cache DIR    # DIR's cache (warm on the second run)
    python bench/count_compiles.py --json         # the counts as JSON
    python bench/count_compiles.py --shapes NAME  # also list the signatures of programs named NAME* ("all": every one)
    python bench/count_compiles.py --command "example3 --json"   # another graspdb command instead

The demo's own output goes to a log file beside the counts (--log), so the counts stay readable.
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import io
import json
import logging
import os
import re
import shlex
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def _graspdb_main():
    """The `graspdb` console script's function, wherever the CLI lives."""
    from importlib.metadata import entry_points

    (ep,) = [e for e in entry_points(group="console_scripts") if e.name == "graspdb"]
    return ep.load()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cache", help="compilation cache folder (default: a new empty one)")
    ap.add_argument("--out", help="demo output folder (default: a temporary one)")
    ap.add_argument("--log", default=None, help="file for the demo's own output (default: beside --out)")
    ap.add_argument("--top", type=int, default=15, help="programs to list by compile time")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--command", default=None, help='a graspdb command line to count instead of "demo --out OUT"')
    ap.add_argument("--shapes", default=None, help="list the argument signatures of the programs whose name starts so")
    args = ap.parse_args(argv)

    tmp = Path(tempfile.mkdtemp(prefix="graspdb-compiles-"))
    cache = Path(args.cache) if args.cache else tmp / "jax_cache"
    out = Path(args.out) if args.out else tmp / "demo"
    os.environ["GRASPDB_JAX_CACHE"] = str(cache)
    sys.path.insert(0, str(ROOT))

    import jax

    from jaxgrasp._jax import enable_compilation_cache

    enable_compilation_cache(cache)

    counts: collections.Counter = collections.Counter()
    seconds: collections.Counter = collections.Counter()

    def on_duration(event: str, duration: float, **_kw) -> None:
        if event == "/jax/core/compile/backend_compile_duration":
            counts["backend_compiles"] += 1
            seconds["backend_compile_s"] += duration
        elif event == "/jax/core/compile/jaxpr_trace_duration":
            counts["traces"] += 1
            seconds["trace_s"] += duration

    def on_event(event: str, **_kw) -> None:
        if event == "/jax/compilation_cache/cache_hits":
            counts["cache_hits"] += 1

    jax.monitoring.register_event_duration_secs_listener(on_duration)
    jax.monitoring.register_event_listener(on_event)

    by_name: collections.Counter = collections.Counter()
    time_by_name: collections.Counter = collections.Counter()
    signatures: collections.defaultdict = collections.defaultdict(collections.Counter)
    pat = re.compile(r"Finished XLA compilation of (.+?) in ([0-9.eE+-]+) sec")
    # Tracing and lowering are paid in every process, cache or not (a warm process's start-up).
    pat_front = re.compile(
        r"Finished (?:tracing (.+?) for jit|jaxpr to MLIR module conversion (.+?)) in ([0-9.eE+-]+) sec"
    )
    front_by_name: collections.Counter = collections.Counter()

    class _Names(logging.Handler):
        def emit(self, record):
            if record.msg.startswith("Compiling %s with global shapes"):  # lowering: name, avals
                signatures[str(record.args[0])][str(record.args[1])] += 1
                return
            msg = record.getMessage()
            f = pat_front.search(msg)
            if f:
                front_by_name[f.group(1) or f.group(2)] += float(f.group(3))
                return
            m = pat.search(msg)
            if m:
                by_name[m.group(1)] += 1
                time_by_name[m.group(1)] += float(m.group(2))

    for name in ("jax._src.interpreters.pxla", "jax._src.dispatch"):
        lg = logging.getLogger(name)
        lg.setLevel(logging.DEBUG)
        lg.addHandler(_Names())
        lg.propagate = False

    log_path = Path(args.log) if args.log else tmp / "demo.log"
    t0 = time.perf_counter()
    with open(log_path, "w") as f, contextlib.redirect_stdout(f), contextlib.redirect_stderr(io.StringIO()):
        rc = _graspdb_main()(shlex.split(args.command) if args.command else ["demo", "--out", str(out)])
    wall = time.perf_counter() - t0

    def sigs(name: str) -> int:  # the log names programs "jit(f)", the lowering "jit_f"
        key = re.sub(r"^(\w+)\((.*)\)$", r"\1_\2", name)
        return len(signatures.get(key, ())) or len(signatures.get(name, ()))

    rep = {
        "demo_rc": rc,
        "demo_wall_s": round(wall, 1),
        "load_average": [round(x, 2) for x in os.getloadavg()],
        "xla_compiles": counts["backend_compiles"] - counts["cache_hits"],
        "backend_compiles": counts["backend_compiles"],
        "backend_compile_s": round(seconds["backend_compile_s"], 1),
        "cache_hits": counts["cache_hits"],
        "traces": counts["traces"],
        "trace_s": round(seconds["trace_s"], 1),
        "cache": str(cache),
        "log": str(log_path),
        "programs": [
            {"name": n, "compiles": by_name[n], "signatures": sigs(n), "seconds": round(time_by_name[n], 2)}
            for n, _ in time_by_name.most_common(args.top)
        ],
        "trace_and_lower_by_name": [
            {"name": n, "seconds": round(t, 2)} for n, t in front_by_name.most_common(args.top)
        ],
        "programs_by_count": [{"name": n, "compiles": c} for n, c in by_name.most_common(args.top)],
    }
    if args.shapes:
        rep["shapes"] = {
            n: sorted(v) for n, v in signatures.items() if args.shapes == "all" or n.startswith(args.shapes)
        }
    if args.json:
        print(json.dumps(rep, indent=2))
    else:
        print(
            f"{args.command or 'demo'}: rc {rc}, {wall:.1f} s (output in {log_path}); load average {rep['load_average']}"
        )
        print(f"XLA compilations: {rep['xla_compiles']} (backend-compile events {rep['backend_compiles']}, "
              f"{rep['backend_compile_s']} s, of which persistent-cache hits {rep['cache_hits']})")  # fmt: skip
        print(f"traces: {rep['traces']} ({rep['trace_s']} s)")
        print(f"top {args.top} programs by compile time (seconds, compiles, distinct signatures):")
        for p in rep["programs"]:
            print(f"  {p['seconds']:7.2f} s  x{p['compiles']:<3d} sig {p['signatures']:<3d} {p['name']}")
        print(f"top {args.top} programs by compiles:")
        for p in rep["programs_by_count"]:
            print(f"  x{p['compiles']:<3d} {p['name']}")
        print(f"top {args.top} by tracing + lowering (seconds, every process pays them):")
        for p in rep["trace_and_lower_by_name"]:
            print(f"  {p['seconds']:7.2f} s  {p['name']}")
        for n, v in rep.get("shapes", {}).items():
            print(f"{n}: {len(v)} signatures")
            for sig in v:
                print(f"    {sig[:300]}")
    return 0 if rc == 0 else 1


if __name__ == "__main__":
    raise SystemExit(main())
