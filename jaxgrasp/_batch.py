"""Host-side batching for the engine's jitted kernels: buckets, padding, subsets, devices.

A jitted kernel compiles once per input shape, so a caller with batches of every size would
compile for every call. Batches are therefore flattened to (n, …), padded up to a few bucket
sizes (:func:`bucket_size`) by repeating a valid element, and sliced at :data:`MAX_SLICE`;
subsets that need more work (resumed simplex passes, IPM stragglers) are gathered into
buckets of their own and merged back. All of it is numpy on the host, then one
``device_put`` per array: eager jnp indexing and padding would compile a small program for
every new size. :func:`on_devices` splits a batch across the XLA CPU devices (one per core,
see :mod:`jaxgrasp._jax`).

Used by :mod:`jaxgrasp.lp`, :mod:`jaxgrasp._ipm`, :mod:`jaxgrasp._fallback`,
:mod:`jaxgrasp.ellipsoid` and :mod:`jaxgrasp.polyhedron`.
"""

from __future__ import annotations

import jax
import numpy as np

from jaxgrasp import simplex

#: Largest LP batch solved in one go (a bucket size); larger ones are sliced, so that batch
#: sizes above it compile nothing new (issue 15: every bucket is a program per kernel, and
#: the multiples of 2048 above 4096 were seven more; a slice of 4096 already fills the cores).
MAX_SLICE = 4096
#: Subsets (IPM stragglers, resumed passes) are padded to multiples of this.
STRAGGLER_BUCKET = 128
#: Resumed simplex passes are padded to at least this (capped at their batch's size): the
#: smallest first-pass bucket, whose programs a batch has compiled already; pmapped over two
#: cores it takes about as long as STRAGGLER_BUCKET on one, which would be programs of its own.
RESUME_BUCKET = 256
#: A whole batch of at most this many problems is padded to this size only, and runs on one
#: device (:func:`batch_bucket`): a pick-time re-check of a few stored grasps would otherwise
#: pay for the 256 LPs of the smallest bucket, pmapped (bench/README.md, "Small engine batches").
SMALL_BATCH = 16


def bucket_size(n: int, minimum: int = 256) -> int:
    """Batch sizes are padded up to these buckets so repeated calls reuse compiled code:
    ``minimum``, then powers of two up to 4096, then multiples of 2048."""
    if n <= minimum:
        return minimum
    if n <= 4096:
        return 1 << (n - 1).bit_length()
    return -(-n // 2048) * 2048


def batch_bucket(n: int) -> int:
    """The bucket of a whole engine batch of n problems: :data:`SMALL_BATCH` for a few, else
    :func:`bucket_size`. Subsets of a small batch stay within it (``bucket_idx``'s ``cap``)."""
    return SMALL_BATCH if n <= SMALL_BATCH else bucket_size(n)


def ladder_bucket(n: int, minimum: int, maximum: int, growth: int = 4) -> int:
    """The bucket of a batch of n <= maximum for the kernels called in slices of ``maximum``
    (:func:`sliced`): ``minimum · growth^k``, at most ``maximum``. A coarser ladder than
    :func:`bucket_size` (growth 4: three or four programs per kernel instead of ten) for the
    kernels whose cost is small next to the LPs they feed (IK and polyhedra, clearances)."""
    nb = minimum
    while nb < n and nb < maximum:
        nb *= growth
    return min(nb, maximum)


def sliced(kernel, arrays, minimum: int, maximum: int, growth: int = 4):
    """kernel(*padded) over a host batch (n, …) in slices of ``maximum``, each padded to
    :func:`ladder_bucket` by repeating its first element; the outputs (a pytree of arrays
    with leading axis) as numpy, cut to n and concatenated. So a kernel compiles for the few
    sizes of the ladder, whatever n is."""
    n = len(arrays[0])
    outs = []
    for lo in range(0, max(n, 1), maximum):
        sl = [np.asarray(a)[lo : lo + maximum] for a in arrays]
        k = len(sl[0])
        out = kernel(*pad_batch(sl, k, ladder_bucket(k, minimum, maximum, growth), device=False))
        outs.append(jax.tree_util.tree_map(lambda x: np.asarray(x)[:k], out))
    if len(outs) == 1:
        return outs[0]
    return jax.tree_util.tree_map(lambda *xs: np.concatenate(xs, 0), *outs)


def pad_batch(arrays, n, nb, order=None, device: bool = True):
    """Pad the flat batch (n, …) to nb by repeating the first element (a valid problem),
    taking the elements in ``order`` (a permutation of n, or None: as they are).

    Host-side (numpy), then one ``device_put`` per array. ``device=False`` keeps them on the
    host (numpy), for a caller that places them itself (the split across devices).
    Returns a list of arrays (nb, …)."""
    idx = None
    if order is not None:
        idx = np.concatenate([order, np.full(nb - n, order[0])]) if nb != n else order
    out = []
    for a in arrays:
        a = np.asarray(a)
        if idx is not None:
            a = a[idx]
        elif nb != n:
            a = np.concatenate([a, np.broadcast_to(a[:1], (nb - n,) + a.shape[1:])], 0)
        a = np.ascontiguousarray(a)
        out.append(jax.device_put(a) if device else a)
    return out


def flatten(lead, *arrays_core):
    """Broadcast each (array, core ndim) to the batch shape ``lead`` and flatten it.

    Returns a list of numpy views (n, *core), n = prod(lead)."""
    out = []
    for a, c in arrays_core:
        core = a.shape[a.ndim - c :]
        out.append(np.broadcast_to(a, lead + core).reshape((-1,) + core))
    return out


def row_order(b_f: np.ndarray):
    """A permutation (n,) that groups the LPs by how many rows per finger they use, or None.

    The pivot loop runs each chunk of :data:`simplex.CHUNK` LPs on the fewest rows per finger
    that hold its LPs' real rows (:func:`simplex.row_buckets`); sorted, the chunks are
    homogeneous, so LPs with short polyhedra in a batch padded for long ones do not pay for
    the padding. None when every LP falls in the same size (nothing to gain).
    b_f (n, 4, R); padding rows (b = +inf) are masked by the LP.
    """
    R = b_f.shape[-1]
    sizes = simplex.row_buckets(R)
    if len(sizes) == 1:
        return None
    # b = +inf marks padding; a zero row with a finite b counts as used (it is masked by the
    # LP anyway, so keeping it costs only speed). b_f, not A_f: strided reads of A_f are slower.
    real = b_f != np.inf
    used = np.max(real.reshape(len(b_f), -1, R).any(axis=1) * np.arange(1, R + 1, dtype=np.int8), axis=1)
    k = np.searchsorted(np.asarray(sizes), used)
    if k.min() == k.max():
        return None
    return np.argsort(k, kind="stable")


def unpermute(x: np.ndarray, order: np.ndarray) -> np.ndarray:
    """y with y[order] = x (x in the order ``order``)."""
    y = np.empty_like(x)
    y[order] = x
    return y


def host(tree):
    """Device → host (numpy) for a pytree: merges and slicing then compile nothing."""
    return jax.tree_util.tree_map(np.asarray, tree)


def take(tree, idx):
    """tree[idx] for every leaf, on the device (numpy gather, then one transfer per leaf)."""
    return jax.tree_util.tree_map(lambda x: jax.device_put(np.asarray(x)[idx]), tree)


def bucket_idx(
    left: np.ndarray, pow2: bool = False, cap: int | None = None, minimum: int = STRAGGLER_BUCKET
) -> np.ndarray:
    """Indices ``left`` (k,) padded (repeating the first) to a multiple of
    :data:`STRAGGLER_BUCKET`, or (pow2) to :func:`bucket_size` (at least ``minimum``): fewer
    distinct shapes, for subsets that can be large. ``cap``: at most this many (the subset's
    batch size, so that a subset of a small batch is not padded beyond the batch itself)."""
    nb = bucket_size(left.size, minimum=minimum) if pow2 else -(-left.size // STRAGGLER_BUCKET) * STRAGGLER_BUCKET
    if cap is not None:
        nb = max(left.size, min(nb, cap))
    return np.concatenate([left, np.full(nb - left.size, left[0])])


def merge(full, part, left):
    """full[left] = part[:len(left)] for every leaf (numpy, on copies of full's leaves)."""

    def put(a, b):
        a = np.array(a)
        a[left] = np.asarray(b)[: left.size]
        return a

    return jax.tree_util.tree_map(put, full, part)


def on_devices(make, arrays, B):
    """Run a batch function on all local CPU devices (one per core, see :mod:`jaxgrasp._jax`)
    by splitting the batch, or on the default device when that does not apply.

    make(parallel: bool) returns the function: pmapped (inputs (devices, B/devices, …)) or
    jitted (inputs (B, …)). arrays: a pytree of host arrays with leading axis B. The split
    applies when there are several CPU devices and B is a multiple of devices ×
    :data:`simplex.CHUNK` (so every device's share splits into whole simplex chunks).
    Returns the outputs as numpy, leading axis B."""
    devs = jax.local_devices()
    nd = len(devs)
    if nd > 1 and devs[0].platform == "cpu" and B % (nd * simplex.CHUNK) == 0:
        split = jax.tree_util.tree_map(lambda a: np.asarray(a).reshape((nd, B // nd) + a.shape[1:]), arrays)
        out = host(make(True)(*split))
        return jax.tree_util.tree_map(lambda x: x.reshape((B,) + x.shape[2:]), out)
    return host(make(False)(*arrays))
