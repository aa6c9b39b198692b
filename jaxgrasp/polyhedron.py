"""Constraint polyhedra of one finger force, paper eqs. (27)-(28).

Problem: the max–min force LP needs the admissible forces of each finger as linear
inequalities. A finger force ``f`` (3,) in Σ_h is admissible when it lies in the polyhedron
``A f <= b``. Three constructions are provided, all starting from the inscribed K-gon friction
cone (27), named by the ``mode`` of the grasp and synthesis functions (:data:`MODES`):

* ``"hull"``, :func:`hull_polyhedron`: the K cone edges ``v_k`` are cut at the largest force
  the joints can push along them, ``f_max,k`` (Theorem 3), and the cone is capped by the
  faces of ``conv{0, f_max,1 v_1, …, f_max,K v_K}`` that do not contain the origin. A convex
  K-gon's cap has at most K-2 faces, so the polyhedron has ``2K - 2`` rows; unused cap slots
  are padding rows (``a = 0``, ``b = +inf``). This is the tight reading of eq. (28): every
  point of the hull is a convex combination of admissible tip forces. :data:`DEFAULT_MODE`.
* ``"printed"``, :func:`printed_polyhedron`: eq. (28) as printed: ``A_f`` has ``K + N_K``
  rows with ``N_K = C(K, 3)``, i.e. EVERY triple of tips spans a cap plane (oriented to keep
  the origin), not only the hull's faces. Planes through non-adjacent tips cut into the hull,
  so this set is smaller than the hull's wherever the edge maxima differ. It reproduces the
  paper's Example 3 regime (see bench/README.md), so the paper's figures were computed with it.
* ``"exact"``, :func:`exact_polyhedron`: the cone intersected with the joint-torque
  half-spaces ``|J^T f| <= tau_max`` (``K + 8`` rows), the true admissible set under the cone
  model. printed ⊆ hull ⊆ exact.

``JT`` (4, 3) maps the finger force to the torques of joints 2..5 (``tau = JT f``), i.e. the
transpose of the position Jacobian's columns 2..5, expressed for forces in Σ_h.
"""

from __future__ import annotations

import functools
import itertools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxgrasp import (
    _batch,
    _jax,  # noqa: F401  (float64)
    _validate,
)

#: Edge maxima above this are clipped (N): a joint that cannot resist a direction at all
#: (u = 0) would otherwise put a tip at infinity and break the cap's geometry.
F_MAX_CLIP = 1.0e6


class Cone(NamedTuple):
    A: jnp.ndarray  #: (…, K, 3) unit outward facet normals, A f <= 0
    b: jnp.ndarray  #: (…, K) zeros
    edges: jnp.ndarray  #: (…, K, 3) unit edge directions v_k


def tangent_basis(n: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray, jnp.ndarray]:
    """Unit normal and two unit tangents (t_x, t_y) with t_x × t_y = n̂. n : (3,)."""
    n = n / jnp.linalg.norm(n)
    # Cross with the coordinate axis least aligned with n: never degenerate, branch-free.
    e = jnp.eye(3, dtype=n.dtype)[jnp.argmin(jnp.abs(n))]
    t_x = jnp.cross(e, n)
    t_x = t_x / jnp.linalg.norm(t_x)
    t_y = jnp.cross(n, t_x)
    return n, t_x, t_y


def _cone_one(n, mu, K: int):
    n, t_x, t_y = tangent_basis(n)
    theta = 2.0 * jnp.pi * jnp.arange(K, dtype=n.dtype) / K
    v = n[None, :] + mu * (jnp.cos(theta)[:, None] * t_x[None, :] + jnp.sin(theta)[:, None] * t_y[None, :])
    v = v / jnp.linalg.norm(v, axis=-1, keepdims=True)
    # Facet k spans edges k and k+1; v_k × v_{k+1} points inward for counter-clockwise edges.
    a = -jnp.cross(v, jnp.roll(v, -1, axis=0))
    a = a / jnp.linalg.norm(a, axis=-1, keepdims=True)
    return a, jnp.zeros((K,), n.dtype), v


def edge_maxima(JT: jnp.ndarray, tau_max: jnp.ndarray, v: jnp.ndarray) -> jnp.ndarray:
    """Theorem 3 along each edge: f_max,k = min_j tau_max_j / |(JT v_k)_j|.

    JT : (4, 3), tau_max : (4,), v : (K, 3) unit directions → (K,) in N, clipped to F_MAX_CLIP.
    """
    u = jnp.abs(v @ JT.T)  # (K, 4)
    safe = jnp.where(u > 0, u, 1.0)
    ratio = jnp.where(u > 0, tau_max[None, :] / safe, jnp.inf)
    return jnp.minimum(jnp.min(ratio, axis=-1), F_MAX_CLIP)


@functools.cache
def _triples(K: int) -> np.ndarray:
    return np.array(list(itertools.combinations(range(K), 3)), dtype=np.int64)


@functools.cache
def _lower_others(K: int) -> np.ndarray:
    """(K, T) bool: tip k is not in triple t and has a lower index than the triple's largest."""
    tri, idx = _triples(K), np.arange(K)[:, None]
    member = (idx == tri[None, :, 0]) | (idx == tri[None, :, 1]) | (idx == tri[None, :, 2])
    return ~member & (idx < tri[None, :, 2])


def _triple_planes(tips: jnp.ndarray, K: int):
    """The plane through every triple of tips: unit w (T, 3) and d (T,) with w·f <= d keeping
    the origin inside, ok (T,) False for degenerate triples (collinear tips, or a plane
    through the origin), the triples (T, 3) and the tips' scale."""
    tri = _triples(K)  # (T, 3) static
    P0, P1, P2 = tips[tri[:, 0]], tips[tri[:, 1]], tips[tri[:, 2]]
    w = jnp.cross(P1 - P0, P2 - P0)  # (T, 3)
    wn = jnp.linalg.norm(w, axis=-1)
    scale = jnp.max(jnp.linalg.norm(tips, axis=-1))
    ok = wn > 1e-12 * scale * scale
    w = w / jnp.where(ok, wn, 1.0)[:, None]
    d = jnp.sum(w * P0, axis=-1)
    flip = jnp.where(d < 0, -1.0, 1.0)  # orient so that the origin is inside
    w, d = w * flip[:, None], d * flip
    return w, d, ok & (d > 1e-12 * scale), tri, scale


def _cap_hull_one(tips: jnp.ndarray, K: int):
    """Faces of conv{0, tips} not through the origin, as ≤ K-2 rows (a, b) plus padding.

    Every triple of tips spans a candidate plane; it is a face when no tip lies beyond it.
    Coplanar tips make several triples span one face: only the triple made of the three
    lowest-indexed tips on that plane is kept, so each face appears once.
    """
    w, d, ok, _, scale = _triple_planes(tips, K)
    # h[k, t] = tips[k]·w[t] - d[t] > 0: tip k beyond plane t. Written out: as a (K, 3) @
    # (3, T) product per branch, XLA:CPU ran a batched matmul of tiny dots (the same values).
    h = tips[:, None, 0] * w[None, :, 0] + tips[:, None, 1] * w[None, :, 1] + tips[:, None, 2] * w[None, :, 2]
    h = h - d[None, :]
    tol = 1e-9 * scale
    valid = ok & jnp.all(h <= tol, axis=0)
    on_plane = jnp.abs(h) <= tol  # (K, T)
    # Canonical: no other on-plane tip with a lower index than the triple's largest one.
    canonical = valid & ~jnp.any(on_plane & _lower_others(K), axis=0)
    # The first K - 2 canonical triples in index order (slot j: the triple of rank j), found
    # by a running count: lax.top_k over the T scores cost most of the cap.
    n_cap = K - 2
    rank = jnp.cumsum(canonical.astype(jnp.int32)) - 1
    slot = canonical[:, None] & (rank[:, None] == jnp.arange(n_cap, dtype=jnp.int32)[None, :])  # (T, n_cap)
    pick, keep = jnp.argmax(slot, axis=0), jnp.any(slot, axis=0)
    A = jnp.where(keep[:, None], w[pick], 0.0)
    b = jnp.where(keep, d[pick], jnp.inf)
    return A, b


def _cap_printed_one(tips: jnp.ndarray, K: int):
    """Eq. (28)'s N_K = C(K, 3) cap rows as printed: every triple's plane; degenerate triples
    become padding rows (a = 0, b = +inf)."""
    w, d, ok, _, _ = _triple_planes(tips, K)
    return jnp.where(ok[:, None], w, 0.0), jnp.where(ok, d, jnp.inf)


def _capped_one(n, mu, JT, tau_max, K: int, cap):
    """The cone (27) and the cap ``cap(tips, K)`` over Theorem 3's edge maxima."""
    a, b0, v = _cone_one(n, mu, K)
    f_max = edge_maxima(JT, tau_max, v)
    A_cap, b_cap = cap(f_max[:, None] * v, K)
    return jnp.concatenate([a, A_cap], 0), jnp.concatenate([b0, b_cap], 0)


def _hull_one(n, mu, JT, tau_max, K: int):
    return _capped_one(n, mu, JT, tau_max, K, _cap_hull_one)


def _printed_one(n, mu, JT, tau_max, K: int):
    return _capped_one(n, mu, JT, tau_max, K, _cap_printed_one)


def _exact_one(n, mu, JT, tau_max, K: int):
    a, b0, _ = _cone_one(n, mu, K)
    return jnp.concatenate([a, JT, -JT], 0), jnp.concatenate([b0, tau_max, tau_max], 0)


def _batched(fn, n_core: int):
    """vmap ``fn`` over any common leading shape of its first ``n_core`` array arguments.

    Concrete inputs are flattened and padded to a bucketed batch on the host and run through
    one jitted kernel per (K, bucket); traced inputs (inside the caller's jit) take the jnp path.
    """

    @functools.cache
    def kernel(K):
        return jax.jit(jax.vmap(lambda *xs: fn(*xs, K)))

    def call(arrays, core_ndims, K):
        shapes = [np.shape(x)[: np.ndim(x) - c] for x, c in zip(arrays, core_ndims)]
        lead = np.broadcast_shapes(*shapes)
        if _validate.is_concrete(*arrays):
            flat = [
                np.broadcast_to(np.asarray(x, np.float64), lead + np.shape(x)[np.ndim(x) - c :]).reshape(
                    (-1,) + np.shape(x)[np.ndim(x) - c :]
                )
                for x, c in zip(arrays, core_ndims)
            ]
            n = flat[0].shape[0]
            out = _batch.host(kernel(K)(*_batch.pad_batch(flat, n, _batch.bucket_size(n, minimum=8))))
            return tuple(o[:n].reshape(lead + o.shape[1:]) for o in out)
        arrays = [jnp.asarray(x, jnp.float64) for x in arrays]
        flat = [
            jnp.broadcast_to(x, lead + x.shape[x.ndim - c :]).reshape((-1,) + x.shape[x.ndim - c :])
            for x, c in zip(arrays, core_ndims)
        ]
        out = jax.vmap(lambda *xs: fn(*xs, K))(*flat)
        return tuple(o.reshape(lead + o.shape[1:]) for o in out)

    return call


_cone_b = _batched(_cone_one, 2)
_hull_b = _batched(_hull_one, 4)
_exact_b = _batched(_exact_one, 4)
_printed_b = _batched(_printed_one, 4)


def _check(n, mu, K, JT=None, tau_max=None):
    K = _validate.check_K(K)
    if _validate.is_concrete(n, mu, JT, tau_max):
        n_ = _validate.as_float_array("n", n, (3,))
        _validate.check_normals("n", n_)
        mu_ = _validate.as_float_array("mu", mu)
        _validate.check_friction(mu_)
        shapes = {"n": n_.shape[:-1], "mu": mu_.shape}
        if JT is not None:
            JT_ = _validate.as_float_array("JT", JT, (4, 3))
            tm = _validate.as_float_array("tau_max", tau_max, (4,))
            if (tm <= 0).any():
                raise ValueError(f"tau_max: joint limits must be > 0, got {float(tm.min())}")
            shapes.update({"JT": JT_.shape[:-2], "tau_max": tm.shape[:-1]})
        _validate.batch_shape(shapes)
    return K


def friction_cone(n, mu, K: int) -> Cone:
    """Inscribed K-gon friction cone (27): ``A f <= 0`` ⇒ ``|t·f| <= mu n·f`` approximately.

    Problem: the polyhedral cone spanned by K unit edges ``v_k ∝ n + mu (cos θ_k t_x +
    sin θ_k t_y)``, θ_k = 2πk/K, which touches the circular cone from inside.

    n  : (…, 3) inward contact normal (the finger pushes along +n); normalized here.
    mu : (…) friction coefficient > 0.
    K  : number of edges >= 3 (static).
    Returns :class:`Cone` with A (…, K, 3), b (…, K), edges (…, K, 3).
    """
    K = _check(n, mu, K)
    return Cone(*_cone_b((n, mu), (1, 0), K))


def hull_polyhedron(n, mu, K: int, JT, tau_max) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Mode ``"hull"``: the cone (27) capped by the hull faces of Theorem 3's edge maxima (28).

    n (…, 3), mu (…), JT (…, 4, 3), tau_max (…, 4) → A (…, 2K-2, 3), b (…, 2K-2).
    Rows 0..K-1 are the cone facets (b = 0), rows K.. the cap faces, padded with a = 0, b = +inf.
    """
    K = _check(n, mu, K, JT, tau_max)
    return _hull_b((n, mu, JT, tau_max), (1, 0, 2, 1), K)


def printed_polyhedron(n, mu, K: int, JT, tau_max) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Mode ``"printed"``, eq. (28) as printed: the cone capped by the planes through every triple
    of Theorem 3's tips.

    n (…, 3), mu (…), JT (…, 4, 3), tau_max (…, 4) → A (…, K + C(K,3), 3), b (…, K + C(K,3)).
    Rows 0..K-1 are the cone facets (b = 0), then one row per tip triple in
    ``itertools.combinations`` order (degenerate ones padded with a = 0, b = +inf).
    """
    K = _check(n, mu, K, JT, tau_max)
    return _printed_b((n, mu, JT, tau_max), (1, 0, 2, 1), K)


def exact_polyhedron(n, mu, K: int, JT, tau_max) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Mode ``"exact"``: cone (27) ∩ {|JT f| <= tau_max}: the admissible forces under the K-gon cone model.

    n (…, 3), mu (…), JT (…, 4, 3), tau_max (…, 4) → A (…, K+8, 3), b (…, K+8).
    """
    K = _check(n, mu, K, JT, tau_max)
    return _exact_b((n, mu, JT, tau_max), (1, 0, 2, 1), K)


# ----------------------------------------------------------------------------------------
# The modes by name

#: The polyhedron kinds by name (the ``mode`` of grasp, synthesis, the batch and the CLI).
MODES = ("hull", "printed", "exact")

#: The one default wherever a polyhedron is chosen (synthesis, the catalog's batch, the CLI's
#: batch commands, inspection): the hull cap, the tight and still safe reading of Theorem 3
#: (printed ⊆ hull ⊆ exact). Example 3 uses the printed cap instead (it reproduces the paper):
#: ``pipeline.examples.EXAMPLE3_MODE``.
DEFAULT_MODE = "hull"

#: Names used before the modes were named for what they are, refused with the new name.
RENAMED_MODES = {"paper": "hull", "triples": "printed"}

#: Per-finger traced builders (n, mu, JT, tau_max, K) -> (A, b) of each mode, for callers that
#: vmap over IK branches inside their own jit (:mod:`jaxgrasp.grasp`).
ONE_FINGER = {"hull": _hull_one, "printed": _printed_one, "exact": _exact_one}

_BUILDERS = {"hull": hull_polyhedron, "printed": printed_polyhedron, "exact": exact_polyhedron}


def check_mode(mode) -> str:
    """``mode`` if it names a polyhedron (:data:`MODES`), else ValueError listing the names (and,
    for a former name, what it was renamed to)."""
    if isinstance(mode, str) and mode in MODES:
        return mode
    allowed = ", ".join(repr(m) for m in MODES)
    if isinstance(mode, str) and mode in RENAMED_MODES:
        raise ValueError(f"mode: {mode!r} was renamed to {RENAMED_MODES[mode]!r} (allowed: {allowed})")
    raise ValueError(f"mode: expected one of {allowed}, got {mode!r}")


def constraint_polyhedron(n, mu, K: int, JT, tau_max, mode: str = DEFAULT_MODE) -> tuple[jnp.ndarray, jnp.ndarray]:
    """The polyhedron of ``mode`` (:data:`MODES`): :func:`hull_polyhedron`,
    :func:`printed_polyhedron` or :func:`exact_polyhedron` with the same arguments."""
    return _BUILDERS[check_mode(mode)](n, mu, K, JT, tau_max)
