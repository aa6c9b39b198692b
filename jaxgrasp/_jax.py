"""JAX set-up shared by the whole engine: XLA's flags, float64 and the persistent compilation cache.

Importing :mod:`jaxgrasp` adds to XLA_FLAGS, before JAX's backends start, one CPU device per
core (:func:`_cpu_devices`) and XLA:CPU's loop emitters (:func:`_cpu_compiler_flags`). The
force LP needs float64: the acceptance bar (|V - V_HiGHS| <= 1e-6, equilibrium to 1e-9
relative) is out of reach in float32, so the import also turns on ``jax_enable_x64`` for the
process.
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path


def _cpu_devices() -> None:
    """One XLA CPU device per core, so batched kernels can be split across the cores.

    XLA:CPU runs one small-op-heavy program (our simplex) mostly on one thread; with one
    device per core, :func:`jaxgrasp.lp.solve_margin` runs half the batch on each (measured
    1.3-1.6× on 2 cores). Only set when the process has not chosen itself: an explicit
    ``--xla_force_host_platform_device_count`` in XLA_FLAGS wins, ``GRASPDB_CPU_DEVICES=1``
    turns it off, and nothing changes once JAX's backends are up (the flag is read then).
    """
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_force_host_platform_device_count" in flags:
        return
    if "jax" in sys.modules:
        try:
            from jax._src import xla_bridge

            if xla_bridge.backends_are_initialized():
                return
        except Exception:  # pragma: no cover - private API moved; leave the process alone
            return
    n = os.environ.get("GRASPDB_CPU_DEVICES") or str(os.cpu_count() or 1)
    if n.isdigit() and int(n) > 1:
        os.environ["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count={int(n)}".strip()


#: XLA:CPU flags the process gets unless XLA_FLAGS already names them, on the jaxlib versions
#: they were measured on (an unknown flag in XLA_FLAGS aborts the process). The loop emitters
#: instead of the MLIR fusion emitters: the engine's kernels compile faster and run as fast,
#: so a cold start (empty compilation cache) is shorter; results agree to rounding (the
#: figures: bench/README.md, "The loop emitters").
CPU_COMPILER_FLAGS = {"xla_cpu_use_fusion_emitters": "false"}
CPU_COMPILER_FLAGS_JAXLIB = ((0, 10),)


def _jaxlib_major_minor() -> tuple[int, ...] | None:
    """The installed jaxlib's (major, minor), or None without package metadata (a source build)."""
    try:
        from importlib.metadata import version

        return tuple(int(x) for x in version("jaxlib").split(".")[:2])
    except Exception:
        return None


def _cpu_compiler_flags() -> None:
    """Add :data:`CPU_COMPILER_FLAGS` to XLA_FLAGS (read once, when JAX's backends start).
    ``GRASPDB_XLA_DEFAULTS=1`` leaves XLA's own defaults."""
    if os.environ.get("GRASPDB_XLA_DEFAULTS") == "1" or _jaxlib_major_minor() not in CPU_COMPILER_FLAGS_JAXLIB:
        return
    flags = os.environ.get("XLA_FLAGS", "")
    add = [f"--{k}={v}" for k, v in CPU_COMPILER_FLAGS.items() if k not in flags]
    if add:
        os.environ["XLA_FLAGS"] = " ".join([flags, *add]).strip()


_cpu_devices()
_cpu_compiler_flags()

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)


#: Compiler options of the gather- and elementwise-heavy kernels (the clearance lookups, the
#: rasters' IK, the envelope gradient): XLA:CPU's YNNPACK fusions off. XLA 0.10 hands the
#: elementwise tail of a large batch to a YNN fusion and then emits each of the lookup's eight
#: gathers as a loop of its own over the batch; without it they stay in one loop fusion,
#: several times faster, results within an ulp. Not for every kernel: the LP and the IK +
#: polyhedra batch run slower without it (measured per kernel: bench/bench_ynn.py and
#: bench/README.md, "YNN fusions").
#: A field of XLA's DebugOptions that only the CPU compiler reads.
NO_YNN = {"xla_cpu_experimental_ynn_fusion_type": ""}


#: The cache's size bound [bytes] when ``JAX_COMPILATION_CACHE_MAX_SIZE`` does not set one. JAX
#: takes its file lock around reads and writes only when the cache has a bound, and the
#: processes of one run share a cache (the server's runs, Ray's workers, the test workers):
#: a bound far above what a run writes gives every one of them the lock.
CACHE_MAX_BYTES = 16 << 30


def enable_compilation_cache(path: str | os.PathLike | None = None) -> Path:
    """Turn on JAX's persistent compilation cache (shared by the CLI, tests and benchmarks).

    path : folder for the cache; default ``$GRASPDB_JAX_CACHE`` or ``~/.cache/graspdb/jax``.
    The size bound is ``$JAX_COMPILATION_CACHE_MAX_SIZE`` (bytes; -1: none, no locking) or
    :data:`CACHE_MAX_BYTES`. Returns the folder used.
    """
    folder = Path(path or os.environ.get("GRASPDB_JAX_CACHE") or Path.home() / ".cache" / "graspdb" / "jax")
    folder.mkdir(parents=True, exist_ok=True)
    max_bytes = int(os.environ.get("JAX_COMPILATION_CACHE_MAX_SIZE") or CACHE_MAX_BYTES)
    if max_bytes != -1:
        _add_access_times(folder)
    jax.config.update("jax_compilation_cache_dir", str(folder))
    jax.config.update("jax_compilation_cache_max_size", max_bytes)
    # Cache everything that took noticeable time to compile; the engine's kernels all do.
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.2)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return folder


def _add_access_times(folder: Path) -> None:
    """Give every entry an access-time file. A bounded cache reads one for every entry before
    each write, and an entry written without a bound has none: JAX then fails every write
    (a warning per program, nothing cached), so one unbounded run into a shared folder would
    leave every later run compiling from scratch."""
    stamp = time.time_ns().to_bytes(8, "little")
    for entry in folder.glob("*-cache"):
        atime = entry.with_name(entry.name[: -len("-cache")] + "-atime")
        if not atime.exists():
            try:
                atime.write_bytes(stamp)
            except OSError:  # a read-only shared cache: JAX reports its own write failures
                pass
