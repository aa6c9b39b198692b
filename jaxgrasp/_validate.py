"""Boundary checks for the public API and the one YAML loader of graspdb.

The traced numerical core never checks its inputs (Python checks would break ``jit``); every
public entry point calls these helpers on concrete inputs first, so bad data raises a clear
``ValueError`` naming the argument instead of coming back as a silent NaN. A value that is a JAX
tracer (the call sits inside a caller's ``jit``) cannot be inspected and passes unchecked.

The input files (hand, catalog, capture calibration and pose) are YAML mappings; they are read
by :func:`load_yaml_mapping`, whose errors name the file and, where YAML reports one, the line.
"""

from __future__ import annotations

import os

import jax
import numpy as np
import yaml


def is_concrete(*xs) -> bool:
    """True when none of ``xs`` is a JAX tracer (so values can be inspected)."""
    return not any(isinstance(x, jax.core.Tracer) for x in xs)


def as_float_array(
    name: str,
    x,
    trailing: tuple[int | None, ...] | None = None,
    *,
    allow_posinf: bool = False,
    allow_inf: bool = False,
    batch: bool = True,
) -> np.ndarray:
    """Concrete float64 view of ``x`` with its trailing shape and finiteness checked.

    trailing : expected trailing dimensions (None = any size), e.g. ``(4, None, 3)``; None: any shape.
    allow_posinf : accept +inf (padding rows' b); allow_inf : accept ±inf. NaN is always rejected.
    batch : accept leading (batch) dimensions before ``trailing``; False: the shape is ``trailing``.
    Raises ValueError naming ``name``: "expected a float array", "expected shape (..., 4, R, 3)",
    "contains NaN or inf (first at index [i, j]: nan)".
    """
    try:
        arr = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name}: expected a float array, got {type(x).__name__} ({exc})") from None
    if trailing is not None:
        nt = len(trailing)
        if (
            arr.ndim < nt
            or (not batch and arr.ndim != nt)
            or any(t is not None and s != t for s, t in zip(arr.shape[arr.ndim - nt :], trailing))
        ):
            dims = ", ".join("R" if t is None else str(t) for t in trailing)
            want = f"(..., {dims})" if batch else f"({dims}{',' if nt == 1 else ''})"
            raise ValueError(f"{name}: expected shape {want}, got {arr.shape}")
    # The common cases in one reduction and no temporary: a finite sum means no NaN and no
    # inf anywhere; a minimum above -inf means no NaN (it would propagate) and no -inf.
    with np.errstate(invalid="ignore", over="ignore"):  # inf - inf, overflow: checked below
        finite_sum = arr.size == 0 or np.isfinite(arr.sum())
    if finite_sum:
        return arr
    if allow_posinf and arr.min() > -np.inf:  # padding (+inf), but no NaN and no -inf
        return arr
    if allow_inf:
        bad, what = np.isnan(arr), "NaN"
    elif allow_posinf:
        bad, what = np.isnan(arr) | np.isneginf(arr), "NaN or -inf"
    else:
        bad, what = ~np.isfinite(arr), "NaN or inf"
    if bad.any():
        at = np.argwhere(bad)[0]
        raise ValueError(f"{name}: contains {what} (first at index {at.tolist()}: {arr[tuple(at)]})")
    return arr


def as_jax_float_array(name: str, x, trailing: tuple[int | None, ...] | None = None) -> jax.Array:
    """:func:`as_float_array` for a jitted entry point: a checked concrete value as a jax array;
    a tracer passes through unchecked (the call is inside a caller's ``jit``)."""
    if not is_concrete(x):
        return x
    # device_put, not jnp.asarray: that compiles a small "stage" program per shape and process
    return jax.device_put(as_float_array(name, x, trailing))


def batch_shape(name_shapes: dict[str, tuple[int, ...]]) -> tuple[int, ...]:
    """Broadcast the leading (batch) shapes of several arguments, or raise naming them."""
    try:
        return np.broadcast_shapes(*name_shapes.values())
    except ValueError:
        desc = ", ".join(f"{k} {v}" for k, v in name_shapes.items())
        raise ValueError(f"mismatched batch shapes: {desc}") from None


def check_nonzero(name: str, v, what: str = "direction vector", tol: float = 1e-12) -> None:
    """Vectors (…, d) must be longer than ``tol`` (they are normalized downstream); tracers pass."""
    if not is_concrete(v):
        return
    norms = np.linalg.norm(np.asarray(v, dtype=np.float64), axis=-1)
    if (norms < tol).any():
        where = f" at index {np.argwhere(norms < tol)[0].tolist()}" if norms.ndim else ""
        raise ValueError(f"{name}: zero-length {what}{where}")


def check_normals(name: str, n: np.ndarray) -> None:
    """Normals must have a usable length (we normalize them, but not from ~0)."""
    check_nonzero(name, n, "normal", 1e-9)


def check_friction(mu: np.ndarray, name: str = "mu") -> None:
    """A friction coefficient must be > 0."""
    if (mu <= 0).any():
        raise ValueError(f"{name}: friction coefficient must be > 0, got {float(np.min(mu))}")


def check_friction_bounds(tau_fm, tau_fp) -> None:
    """Joint-friction bounds of Υ = [-tau_fm, tau_fp] must be >= 0; tracers pass."""
    for name, t in (("tau_fm", tau_fm), ("tau_fp", tau_fp)):
        if is_concrete(t) and np.any(np.asarray(t) < 0):
            raise ValueError(f"{name}: friction bounds must be >= 0 (Υ = [-tau_fm, tau_fp])")


def check_K(K) -> int:
    """The number of friction-cone edges: an int >= 3."""
    if not isinstance(K, (int, np.integer)) or isinstance(K, bool) or K < 3:
        raise ValueError(f"K: the friction cone needs an integer number of edges >= 3, got {K!r}")
    return int(K)


def check_index(name: str, i, n: int, what: str = "finger index") -> int:
    """An int in 0..n-1 (a static index, e.g. the finger; bool is refused)."""
    if isinstance(i, bool) or not isinstance(i, (int, np.integer)) or not 0 <= int(i) < n:
        raise ValueError(f"{name}: {what} must be a Python int in 0..{n - 1}, got {i!r}")
    return int(i)


# --------------------------------------------------------------------------- YAML files


#: The C (libyaml) safe loader where PyYAML was built with it, else the Python one.
_FAST_LOADER = getattr(yaml, "CSafeLoader", yaml.SafeLoader)


def load_yaml_mapping(path: str | os.PathLike, what: str = "file", error: type[ValueError] = ValueError,
                      label: str | None = None) -> dict:  # fmt: skip
    """Read a YAML file whose top level must be a mapping.

    what : the kind of file, for messages ("catalog file", "hand file"); error : the exception
    class raised (a ValueError subclass); label : an optional prefix (e.g. the part's id).
    Every message starts with ``[label: ]path: ``: "<what> not found", "cannot read <what> (...)",
    "invalid YAML at line L, column C: ..." or "expected a mapping at the top level, got list".
    """
    source = os.fspath(path)
    where = f"{label}: {source}" if label else source
    try:
        with open(source, encoding="utf-8") as fh:
            text = fh.read()
    except FileNotFoundError:
        raise error(f"{where}: {what} not found") from None
    except OSError as exc:
        raise error(f"{where}: cannot read {what} ({exc.strerror or exc})") from None
    except UnicodeDecodeError as exc:
        raise error(f"{where}: cannot read {what} (not UTF-8 text: {exc.reason} at byte {exc.start})") from None
    return parse_yaml_mapping(text, where, error)


def parse_yaml_mapping(text: str, where: str, error: type[ValueError] = ValueError) -> dict:
    """Parse YAML text whose top level must be a mapping; ``where`` (the file) starts every message.

    Parsed by libyaml where PyYAML has it (about 10x faster: a capture's six calibration files
    are read on every pick-time plan); a file it rejects is parsed again by the pure-Python
    loader, whose error (line, column, problem) is the one reported."""
    try:
        try:
            data = yaml.load(text, Loader=_FAST_LOADER)
        except yaml.YAMLError:
            data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        at = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
        raise error(f"{where}: invalid YAML{at}: {problem}") from None
    if not isinstance(data, dict):
        got = "an empty file" if data is None else type(data).__name__
        raise error(f"{where}: expected a mapping at the top level, got {got}")
    return data
