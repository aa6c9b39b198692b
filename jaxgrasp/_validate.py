"""Boundary checks for the public API.

The traced numerical core never checks its inputs (checks would break ``jit``); the public
entry points call these helpers on concrete inputs first, so bad data raises a clear
``ValueError`` naming the argument instead of coming back as a silent NaN.
"""

from __future__ import annotations

import jax
import numpy as np


def is_concrete(*xs) -> bool:
    """True when none of ``xs`` is a JAX tracer (so values can be inspected)."""
    return not any(isinstance(x, jax.core.Tracer) for x in xs)


def as_float_array(
    name: str, x, trailing: tuple[int | None, ...] | None = None, *, allow_posinf: bool = False, allow_inf: bool = False
) -> np.ndarray:
    """Concrete float64 view of ``x`` with its trailing shape and finiteness checked.

    trailing : expected trailing dimensions (None = any size), e.g. ``(4, None, 3)``.
    allow_posinf : accept +inf (padding rows' b); allow_inf : accept ±inf. NaN is always rejected.
    """
    try:
        arr = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name}: expected a float array, got {type(x).__name__} ({exc})") from None
    if trailing is not None:
        nt = len(trailing)
        if arr.ndim < nt or any(t is not None and s != t for s, t in zip(arr.shape[arr.ndim - nt :], trailing)):
            want = "(…, " + ", ".join("R" if t is None else str(t) for t in trailing) + ")"
            raise ValueError(f"{name}: expected shape {want}, got {arr.shape}")
    # The common cases in one reduction and no temporary: a finite sum means no NaN and no
    # inf anywhere; a minimum above -inf means no NaN (it would propagate) and no -inf.
    with np.errstate(invalid="ignore", over="ignore"):  # inf - inf, overflow: checked below
        finite_sum = arr.size == 0 or np.isfinite(arr.sum())
    if finite_sum:
        return arr
    if allow_posinf and arr.min() > -np.inf:  # padding (+inf), but no NaN and no -inf
        return arr
    if np.isnan(arr).any():
        raise ValueError(f"{name}: contains NaN at index {np.argwhere(np.isnan(arr))[0].tolist()}")
    if allow_inf:
        return arr
    bad = np.isneginf(arr) if allow_posinf else ~np.isfinite(arr)
    if bad.any():
        raise ValueError(
            f"{name}: contains {'-inf' if allow_posinf else 'inf'} at index {np.argwhere(bad)[0].tolist()}"
        )
    return arr


def batch_shape(name_shapes: dict[str, tuple[int, ...]]) -> tuple[int, ...]:
    """Broadcast the leading (batch) shapes of several arguments, or raise naming them."""
    try:
        return np.broadcast_shapes(*name_shapes.values())
    except ValueError:
        desc = ", ".join(f"{k} {v}" for k, v in name_shapes.items())
        raise ValueError(f"mismatched batch shapes: {desc}") from None


def check_normals(name: str, n: np.ndarray) -> None:
    """Normals must have a usable length (we normalize them, but not from ~0)."""
    norms = np.linalg.norm(n, axis=-1)
    if (norms < 1e-9).any():
        where = f" at index {np.argwhere(norms < 1e-9)[0].tolist()}" if norms.ndim else ""
        raise ValueError(f"{name}: zero-length normal{where}")


def check_friction(mu: np.ndarray, name: str = "mu") -> None:
    if (mu <= 0).any():
        raise ValueError(f"{name}: friction coefficient must be > 0, got {float(np.min(mu))}")


def check_K(K) -> int:
    if not isinstance(K, (int, np.integer)) or isinstance(K, bool) or K < 3:
        raise ValueError(f"K: the friction cone needs an integer number of edges >= 3, got {K!r}")
    return int(K)
