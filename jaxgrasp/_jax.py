"""JAX set-up shared by the whole engine: float64 and the persistent compilation cache.

The force LP needs float64: the acceptance bar (|V - V_HiGHS| <= 1e-6, equilibrium to 1e-9
relative) is out of reach in float32. Importing :mod:`jaxgrasp` therefore turns on
``jax_enable_x64`` for the process.
"""

from __future__ import annotations

import os
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)


def enable_compilation_cache(path: str | os.PathLike | None = None) -> Path:
    """Turn on JAX's persistent compilation cache (shared by the CLI, tests and benchmarks).

    path : folder for the cache; default ``$GRASPDB_JAX_CACHE`` or ``~/.cache/graspdb/jax``.
    Returns the folder used.
    """
    folder = Path(path or os.environ.get("GRASPDB_JAX_CACHE") or Path.home() / ".cache" / "graspdb" / "jax")
    folder.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(folder))
    # Cache everything that took noticeable time to compile; the engine's kernels all do.
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.2)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return folder
