"""Disturbance resistance of a grasp: the paper's ellipsoid (39)-(43) and an exact LP bound.

Paper: with the optimal margin d_min, any force perturbation δf with ||δf|| <= d_min keeps
every finger inside its polyhedron; it balances the disturbance f_d = -G(p_m)^+ A_e δf, so
the resisted disturbances form the ellipsoid with axes U and half-sizes d_min σ_k, where
U Σ Vᵀ is the SVD of G(p_m)^+ A_e (3×12). ξ = d_min · min σ (43).

Beyond the paper, :func:`disturbance_resistance` answers the question exactly for a force at
the centre of mass: for each direction u, the largest t such that some admissible forces
balance gravity plus t·u. Both are computed in Σ_h, in SI units (the paper's ellipsoid
mixes N and N·m, so its σ depend on the length unit; ours are for metres).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxgrasp import (
    _batch,
    _jax,  # noqa: F401  (float64)
    _linalg,
    _validate,
)
from jaxgrasp.equilibrium import equilibrium, grasp_map


class Ellipsoid(NamedTuple):
    sigma: jnp.ndarray  #: (…, 3) singular values of G(p_m)^+ A_e, descending
    axes: jnp.ndarray  #: (…, 3, 3) left singular vectors U (columns), in Σ_h
    xi: jnp.ndarray  #: (…) ξ = margin · min σ [N]


def _sym3_eigh(A: jnp.ndarray, sweeps: int = 4):
    """Eigen-decomposition of a symmetric 3×3 A by cyclic Jacobi rotations (unrolled).

    Jacobi converges quadratically: four sweeps reach rounding in σ against numpy's SVD on
    the benchmark grasps (three do not; more change nothing). It is accurate to rounding for
    small eigenvalues too, and it vectorizes under vmap where LAPACK's syevd would run once
    per grasp. The rotations update the six distinct entries and the two touched columns of
    V as scalars (Numerical Recipes' form), cheaper than 3×3 products.
    Returns (w (3,) descending, V (3, 3) columns).
    """
    a = {(i, j): A[i, j] for i in range(3) for j in range(i, 3)}
    get = lambda i, j: a[(min(i, j), max(i, j))]
    V = [[jnp.asarray(1.0 if i == j else 0.0, A.dtype) for j in range(3)] for i in range(3)]
    for _ in range(sweeps):
        for p, q in ((0, 1), (0, 2), (1, 2)):
            r = 3 - p - q
            apq, app, aqq = get(p, q), get(p, p), get(q, q)
            small = jnp.abs(apq) <= 1e-300
            theta = (aqq - app) / (2.0 * jnp.where(small, 1.0, apq))
            t = jnp.sign(theta) / (jnp.abs(theta) + jnp.sqrt(theta * theta + 1.0))
            t = jnp.where(theta == 0, 1.0, t)
            t = jnp.where(small, 0.0, t)
            c = 1.0 / jnp.sqrt(t * t + 1.0)
            s = t * c
            arp, arq = get(r, p), get(r, q)
            a[(p, p)] = app - t * apq
            a[(q, q)] = aqq + t * apq
            a[(p, q)] = jnp.zeros_like(apq)
            a[(min(r, p), max(r, p))] = c * arp - s * arq
            a[(min(r, q), max(r, q))] = s * arp + c * arq
            for i in range(3):
                vp, vq = V[i][p], V[i][q]
                V[i][p] = c * vp - s * vq
                V[i][q] = s * vp + c * vq
    w = jnp.stack([a[(0, 0)], a[(1, 1)], a[(2, 2)]])
    Vm = jnp.stack([jnp.stack(row) for row in V])
    order = jnp.argsort(-w)
    return w[order], Vm[:, order]


def _ellipsoid_one_reference(contacts, p_m, margin):
    """The ellipsoid as the paper writes it: W = G^+ A_e by a linear solve, then the
    eigen-decomposition of W Wᵀ. Kept as the reference of :func:`_ellipsoid_one`."""
    A_e, _ = equilibrium(contacts, p_m, jnp.zeros(3, contacts.dtype))
    G = grasp_map(p_m)  # (6, 3)
    GtG = G.T @ G  # I + SᵀS: eigenvalues >= 1, so the explicit inverse is safe
    W = _linalg.lu_solve(GtG, G.T @ A_e)  # G^+ A_e (3, 12)
    lam, U = _sym3_eigh(W @ W.T)
    sigma = jnp.sqrt(jnp.maximum(lam, 0.0))
    return Ellipsoid(sigma, U, margin * sigma[-1])


def _ellipsoid_one(contacts, p_m, margin):
    """W = G(p_m)^+ A_e in closed form, then the eigen-decomposition of W Wᵀ.

    With p = p_m, S = S(p) and G = [I; S]: GᵀG = (1 + |p|²) I − p pᵀ, whose inverse is
    (I + p pᵀ)/(1 + |p|²) (Sherman–Morrison), and Gᵀ G(p_i) = I − S S(p_i) =
    (1 + p·p_i) I − p_i pᵀ, so the block of contact i is

        W_i = ((1 + p·p_i) I + (p − p_i) pᵀ) / (1 + |p|²)      (3, 3)

    a scaled identity plus a rank-one term: a few dozen multiplies instead of a 3×3 solve
    with 12 right-hand sides. W Wᵀ = Σ_i W_i W_iᵀ is summed
    from the W_i themselves, not expanded, which keeps it accurate when |p| is large
    (lengths in mm) and the expanded terms would cancel.
    """
    p = p_m
    s = 1.0 / (1.0 + jnp.sum(p * p))
    c1 = 1.0 + contacts @ p  # (4,) 1 + p·p_i
    D = p[None, :] - contacts  # (4, 3) p − p_i
    W = s * (c1[:, None, None] * jnp.eye(3, dtype=p.dtype)[None] + D[:, :, None] * p[None, None, :])  # (4, 3, 3)
    WWt = sum(W[i] @ W[i].T for i in range(4))
    lam, U = _sym3_eigh(WWt)
    sigma = jnp.sqrt(jnp.maximum(lam, 0.0))
    return Ellipsoid(sigma, U, margin * sigma[-1])


_ellipsoid_flat = jax.jit(jax.vmap(_ellipsoid_one))
_ellipsoid_pmap = jax.pmap(jax.vmap(_ellipsoid_one))


def _ellipsoid_kernel(parallel: bool):
    return _ellipsoid_pmap if parallel else _ellipsoid_flat


def _bucket(n: int) -> int:
    """The padded size of an ellipsoid batch of n <= MAX_SLICE: the engine's small batch, else
    MAX_SLICE itself. Two programs: the kernel costs a few ms even at MAX_SLICE, less than the
    LPs whose margins it takes, and every further size would be a program to compile."""
    return _batch.SMALL_BATCH if n <= _batch.SMALL_BATCH else _batch.MAX_SLICE


def disturbance_ellipsoid(contacts, p_m, margin) -> Ellipsoid:
    """Eqs. (39)-(43): the disturbance ellipsoid of a grasp with margin d_min.

    contacts : (…, 4, 3) contact points in Σ_h [m];  p_m : (…, 3) centre of mass in Σ_h [m]
    margin   : (…) d_min = V* from :func:`solve_margin` [N]
    Returns :class:`Ellipsoid` of numpy arrays (sigma descending, axes U as columns, xi = margin·σ_min).
    """
    contacts = _validate.as_float_array("contacts", contacts, (4, 3))
    p_m = _validate.as_float_array("p_m", p_m, (3,))
    margin = _validate.as_float_array("margin", margin, allow_inf=True)  # ±inf: unbounded / degenerate
    lead = _validate.batch_shape({"contacts": contacts.shape[:-2], "p_m": p_m.shape[:-1], "margin": margin.shape})
    flat = _batch.flatten(lead, (contacts, 2), (p_m, 1), (margin, 0))
    n = flat[0].shape[0]
    parts = []
    for lo in range(0, n, _batch.MAX_SLICE):  # bounded working memory for large batches
        sl = [a[lo : lo + _batch.MAX_SLICE] for a in flat]
        k = sl[0].shape[0]
        nb = _bucket(k)
        out = _batch.on_devices(
            _ellipsoid_kernel, _batch.pad_batch(sl, k, nb, device=False), nb
        )  # split across the cores
        parts.append(jax.tree_util.tree_map(lambda x: x[:k], out))
    res = parts[0] if len(parts) == 1 else jax.tree_util.tree_map(lambda *xs: np.concatenate(xs, 0), *parts)
    return jax.tree_util.tree_map(lambda x: x.reshape(lead + x.shape[1:]), res)
