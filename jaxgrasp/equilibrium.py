"""Force and moment equilibrium of the grasp, paper eqs. (25)-(26).

All quantities are in the hand frame Σ_h, SI units. The grasp map of a point x is
``G(x) = [I_3; S(x)]`` (6×3), where ``S(x) y = x × y``; the equilibrium of the four finger
forces ``f = (f_0, …, f_3)`` (12,) with the gravity force ``m g`` acting at the centre of mass
``p_m`` is ``A_e f = b_e`` with ``A_e = [G(p_0) … G(p_3)]`` and ``b_e = -G(p_m) m g``.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from jaxgrasp import _jax  # noqa: F401  (float64)


def skew(x: jnp.ndarray) -> jnp.ndarray:
    """Cross-product matrix. x : (…, 3) → S(x) : (…, 3, 3) with S(x) y = x × y."""
    x = jnp.asarray(x)
    z = jnp.zeros_like(x[..., 0])
    return jnp.stack(
        [
            jnp.stack([z, -x[..., 2], x[..., 1]], axis=-1),
            jnp.stack([x[..., 2], z, -x[..., 0]], axis=-1),
            jnp.stack([-x[..., 1], x[..., 0], z], axis=-1),
        ],
        axis=-2,
    )


def grasp_map(x: jnp.ndarray) -> jnp.ndarray:
    """G(x) = [I_3; S(x)] : (…, 6, 3) for a point x : (…, 3). Maps a force at x to a wrench."""
    x = jnp.asarray(x)
    eye = jnp.broadcast_to(jnp.eye(3, dtype=x.dtype), x.shape[:-1] + (3, 3))
    return jnp.concatenate([eye, skew(x)], axis=-2)


def equilibrium(contacts: jnp.ndarray, p_m: jnp.ndarray, mg: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray]:
    """The equality constraint (26) of the force problem.

    contacts : (…, 4, 3) contact points p_i in Σ_h [m]
    p_m      : (…, 3) centre of mass in Σ_h [m]
    mg       : (…, 3) gravity force m·g in Σ_h [N]
    Returns A_e : (…, 6, 12) and b_e : (…, 6) such that A_e f = b_e is eq. (25).
    """
    contacts = jnp.asarray(contacts)
    G = grasp_map(contacts)  # (…, 4, 6, 3)
    A_e = jnp.concatenate([G[..., 0, :, :], G[..., 1, :, :], G[..., 2, :, :], G[..., 3, :, :]], axis=-1)
    b_e = -jnp.einsum("...ij,...j->...i", grasp_map(p_m), jnp.asarray(mg))
    return A_e, b_e


def equilibrium_np(contacts, p_m, mg) -> tuple[np.ndarray, np.ndarray]:
    """:func:`equilibrium` in numpy, for host-side callers with varying batch sizes: the
    same A_e (…, 6, 12) and b_e (…, 6), without ~40 eager JAX dispatches per call and without
    a compile per batch shape."""
    p = np.asarray(contacts, dtype=np.float64)  # (…, 4, 3)
    pm = np.asarray(p_m, dtype=np.float64)
    mg = np.asarray(mg, dtype=np.float64)
    lead = np.broadcast_shapes(p.shape[:-2], pm.shape[:-1], mg.shape[:-1])
    A_e = np.zeros(lead + (6, 12))
    for i in range(4):
        x = np.broadcast_to(p[..., i, :], lead + (3,))
        A_e[..., 0, 3 * i], A_e[..., 1, 3 * i + 1], A_e[..., 2, 3 * i + 2] = 1.0, 1.0, 1.0
        # S(x) block: rows 3..5, columns 3i..3i+2
        A_e[..., 3, 3 * i + 1], A_e[..., 3, 3 * i + 2] = -x[..., 2], x[..., 1]
        A_e[..., 4, 3 * i], A_e[..., 4, 3 * i + 2] = x[..., 2], -x[..., 0]
        A_e[..., 5, 3 * i], A_e[..., 5, 3 * i + 1] = -x[..., 1], x[..., 0]
    pm_b, mg_b = np.broadcast_to(pm, lead + (3,)), np.broadcast_to(mg, lead + (3,))
    b_e = -np.concatenate([mg_b, np.cross(pm_b, mg_b)], axis=-1)
    return A_e, b_e
