"""The hand's collision geometry and its batched clearance to the part and the floor (issue 18).

Problem: the paper's reachable area (Sec. 3.2) is purely kinematic, so an IK-valid grasp may
drive a finger's links through the part (a concave part, a flange, a tilted pad) or through
the floor the part rests on. This module gives the hand a body and measures how far it stays
from both, batched in JAX so that the synthesis can treat "collision-free" like the IK mask.

The body (data in the hand file, ``jaxgrasp/data/paper_hand.yaml``, radii INFERRED there):

* each finger is four capsules on the link chain of :func:`finger_links` (link 2, link 3,
  links 4-5, the pad holder), with radii ``hand.link_radius``;
* the pad is a disc of ``hand.pad_radius`` at the contact facing Z5; the hand within
  ``hand.pad_patch`` of the contact is the contact patch and may touch the part;
* each finger base is a box on its q1 carriage (``hand.base_box``), the palm a box in Σ_h.

The part is a signed distance field :class:`PartScene` on a regular grid in Σ_m (positive
outside, built once per part version by :mod:`pipeline.clearance`), with the floor of the
stable pose as a plane in Σ_m (``height = floor_n · x_m - floor_h``) and a few surface samples
for the boxes. The clearance of a capsule is ``sdf(x) - r`` at points ``x`` along its segment
(:data:`SAMPLES` per segment, ~5 mm apart), min over the points; to the floor
``height(x) - r``. A grasp is collision-free when every clearance is >= a margin.

Shapes: joints ``q`` (…, 5) for one finger, (…, 4, B, 5) per finger and IK branch for a batch;
poses ``R_hm`` (…, 3, 3) and ``p_m`` (…, 3) place the part in Σ_h (x_h = R_hm x_m + p_m). SI.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxgrasp import _batch
from jaxgrasp._jax import NO_YNN
from jaxgrasp._validate import as_jax_float_array
from jaxgrasp.hand import N_FINGERS, Hand
from jaxgrasp.kinematics import _check_index, _finger

__all__ = [
    "PartScene",
    "SAMPLES",
    "finger_links",
    "finger_capsules",
    "sdf_lookup",
    "sdf_lipschitz",
    "capsule_samples",
    "grasp_clearance",
    "branch_clearance",
    "free_branches",
    "raster_valid",
    "rasters_valid",
    "RasterJob",
]

#: Sample points along the four capsule segments (link 2, link 3, links 4-5, pad holder),
#: both ends included (the pad holder's up to the pad patch): <= 7 mm apart on the paper's
#: hand (links 4-5 are 166-220 mm long). A
#: point of the part nearest to a segment midway between two samples is seen from them
#: sqrt(d² + h²/4) - d farther than it is: 0.5 mm at h = 7 mm and d = r + margin = 11 mm.
SAMPLES = (10, 11, 33, 5)
_SEG = np.concatenate([np.full(n, k) for k, n in enumerate(SAMPLES)])
_T = np.concatenate([np.linspace(0.0, 1.0, n) for n in SAMPLES])
#: Capsule names, in the order of :func:`finger_capsules`.
CAPSULE_NAMES = ("link 2", "link 3", "links 4-5", "pad holder")
#: A floor that is never reached (a free surface such as Example 3's point set).
NO_FLOOR_M = 1e3


class PartScene(NamedTuple):
    """A part's signed distance field in Σ_m, the floor of one stable pose, and surface samples.

    values  : (L,) float32, the grid's signed distances [m], row-major over ``dims``, positive
              outside (padded past prod(dims) to a bucketed length so that kernels compile
              once); the lookup computes in float64 from them
    dims    : (3,) int32 grid size (nx, ny, nz); origin (3,) the position of cell (0, 0, 0) [m]
    spacing : () grid step [m]
    floor_n : (3,) unit up normal of the floor in Σ_m; floor_h : () the floor's height along it
              [m]: a point's height above the floor is ``floor_n · x_m - floor_h``
    points  : (P, 3) surface samples in Σ_m [m] (the box checks)
    radius  : () the part's radius about the origin of Σ_m (its centre of mass) [m]
    lipschitz : () a Lipschitz constant of :func:`sdf_lookup` over this grid (2 for a true
              distance field, more where the values change faster: the raster bound uses it)
    """

    values: jax.Array
    dims: jax.Array
    origin: jax.Array
    spacing: jax.Array
    floor_n: jax.Array
    floor_h: jax.Array
    points: jax.Array
    radius: jax.Array
    lipschitz: jax.Array


# --------------------------------------------------------------------------- link chain


def _links_i0(F, q):
    """Link points (…, 6, 3) of one finger in Σ_i0: eq. (1) split at its joints."""
    q1, q2, q3, q4, q5 = (q[..., k] for k in range(5))
    c2, s2 = jnp.cos(q2), jnp.sin(q2)
    c3, s3, c34, s34 = jnp.cos(q3), jnp.sin(q3), jnp.cos(q3 + q4), jnp.sin(q3 + q4)
    qb5 = F.x45 + q5
    zero = jnp.zeros_like(q1)

    def M(u, y, w):  # bending-plane coordinates (u, y) and offset w across it -> Σ_i0
        return jnp.stack(jnp.broadcast_arrays(c2 * u + s2 * w, y, q1 + s2 * u - c2 * w), axis=-1)

    u3, y3 = F.x34 * s3 + F.y34 * c3, F.z12 + F.x34 * c3 - F.y34 * s3
    u4, y4 = u3 + qb5 * s34, y3 + qb5 * c34
    base = jnp.stack([zero, zero, zero], axis=-1)
    slide = jnp.stack([zero, zero, q1], axis=-1)
    pts = [base, slide, M(zero, F.z12 + zero, zero), M(u3, y3, zero), M(u4, y4, zero),
           M(u4 + F.y45 * c34, y4 - F.y45 * s34, F.z45 + zero)]  # fmt: skip
    return jnp.stack(pts, axis=-2)


def _links_h(hand: Hand, i: int, q):
    return hand.p_h_i0[i] + _links_i0(_finger(hand, i), q) @ hand.R_h_i0[i].T


_links_h_jit = jax.jit(_links_h)  # the finger index traced: one program for the four fingers


def finger_links(hand: Hand, i: int, q) -> jax.Array:
    """Link points of finger i at joints q (…, 5) in Σ_h: (…, 6, 3) [m], pad last.

    Eq. (1) split at its joints (the chain of :func:`jaxgrasp.finger_fk`): the base origin of
    Σ_i0, the prismatic slide q1 along z_b, the joint-3 axis (Z12 along y_b), joint 4 (after
    link 3), the end of the extending link 5 (q̄5 = X45 + q5), and the pad origin after the
    pad offsets Y45 (in the bending plane) and Z45 (across it). The last point is FK(q).
    """
    _check_index(hand, i)
    return _links_h_jit(hand, np.int32(i), as_jax_float_array("q", q, (5,)))


def finger_capsules(hand: Hand, i: int, q) -> tuple[jax.Array, jax.Array, jax.Array]:
    """The four capsules of finger i at joints q (…, 5), in Σ_h.

    Returns (a (…, 4, 3), b (…, 4, 3), r (4,)): segment ends [m] and radii [m] of link 2
    (slide → joint 3), link 3 (joint 3 → joint 4), links 4-5 (joint 4 → end of link 5) and
    the pad holder (end of link 5 → pad), i.e. consecutive points 1..5 of :func:`finger_links`.
    """
    pts = finger_links(hand, i, q)
    return pts[..., 1:5, :], pts[..., 2:6, :], hand.link_radius[i]


# --------------------------------------------------------------------------- distance fields


def sdf_lookup(scene: PartScene, x_m):
    """Signed distance (…,) [m] of points x_m (…, 3) in Σ_m: trilinear in the grid, and outside
    it the value at the nearest grid point plus the distance to it (the grid extends past the
    part by more than any clearance asked for, so that is a bound well above any margin)."""
    dims = scene.dims
    hi = (dims - 1).astype(x_m.dtype)
    g = (x_m - scene.origin) / scene.spacing
    gc = jnp.clip(g, 0.0, hi)
    out = jnp.sqrt(jnp.sum((g - gc) ** 2, axis=-1)) * scene.spacing
    i0 = jnp.clip(jnp.floor(gc), 0.0, hi - 1.0)
    f = gc - i0
    i0 = i0.astype(jnp.int32)
    ny, nz = dims[1], dims[2]
    base = (i0[..., 0] * ny + i0[..., 1]) * nz + i0[..., 2]  # the cell's first corner; the others at fixed offsets
    wx, wy, wz = ((1.0 - f[..., k], f[..., k]) for k in range(3))
    v = 0.0
    for dx in (0, 1):
        for dy in (0, 1):
            wxy = wx[dx] * wy[dy]
            for dz in (0, 1):
                v = v + (wxy * wz[dz]) * scene.values[base + ((dx * ny + dy) * nz + dz)].astype(x_m.dtype)
    return v + out


def sdf_lipschitz(grid: np.ndarray, spacing: float) -> float:
    """A Lipschitz constant of :func:`sdf_lookup` over a grid (nx, ny, nz) of step ``spacing`` [m].

    Trilinear interpolation changes along an axis at most as fast as the grid's steepest edge
    along it (slope s = max |Δv| / spacing, 1 for a distance field), so inside the grid its
    gradient is at most sqrt(3)·s; outside, the lookup adds the distance to the grid, and the
    projection onto the grid box being firmly nonexpansive, the two add up to sqrt(3 s² + 1):
    2 for a true distance field. A field with sign errors (a free surface's nearest-sample
    sign, a mesh the ray parity misreads) has steeper edges, and its constant says so: the
    raster bound of :func:`rasters_valid` relies on it. With room for rounding."""
    s = max([float(np.abs(np.diff(grid, axis=a)).max()) for a in range(3) if grid.shape[a] > 1], default=0.0)
    s = max(1.0, s / spacing)
    return float(np.sqrt(3.0 * s * s + 1.0) * (1.0 + 1e-6))


def _box_sdf(x, centre, half):
    d = jnp.abs(x - centre) - half
    return jnp.sqrt(jnp.sum(jnp.maximum(d, 0.0) ** 2, axis=-1)) + jnp.minimum(jnp.max(d, axis=-1), 0.0)


def _corners(centre, half):
    s = jnp.asarray(np.array(np.meshgrid([-1.0, 1.0], [-1.0, 1.0], [-1.0, 1.0], indexing="ij")).reshape(3, 8).T)
    return centre + s * half  # (8, 3)


def _samples(hand: Hand, i: int, q):
    """Capsule sample points (…, S, 3) in Σ_h, radii (S,), in-patch mask (…, S), pad (…, 3).

    The pad holder is sampled from the end of link 5 to the patch boundary (pad_patch from the
    contact), so its part that must clear the part is sampled as densely as the rest."""
    pts = _links_h(hand, i, q)  # (…, 6, 3)
    seg, t = jnp.asarray(_SEG), jnp.asarray(_T)
    hold = pts[..., 5, :] - pts[..., 4, :]
    L = jnp.sqrt(jnp.sum(hold * hold, axis=-1))
    t_max = jnp.clip(1.0 - hand.pad_patch[i] / jnp.where(L > 0, L, 1.0), 0.0, 1.0)
    t = jnp.where(seg == 3, t * t_max[..., None], t)
    a, b = pts[..., 1:5, :][..., seg, :], pts[..., 2:6, :][..., seg, :]
    x = a + t[..., None] * (b - a)
    d_pad = jnp.sqrt(jnp.sum((x - pts[..., 5:6, :]) ** 2, axis=-1))
    return x, hand.link_radius[i][seg], d_pad < hand.pad_patch[i] * (1.0 - 1e-9), pts[..., 5, :]


def capsule_samples(hand: Hand, i: int, q) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Where finger i's capsules are checked at joints q (…, 5): points (…, S, 3) in Σ_h [m],
    their capsule radii (S,) [m], and (…, S) True inside the pad patch (exempt from the part)."""
    _check_index(hand, i)
    x, r, patch, _ = _samples_jit(hand, np.int32(i), as_jax_float_array("q", q, (5,)))
    return np.asarray(x), np.asarray(r), np.asarray(patch)


def _finger_clearance(hand: Hand, i: int, q, R_hm, p_m, scene: PartScene):
    """One finger, one pose: (part, floor) clearance [m] of its capsules; q (5,)."""
    x_h, r, near_pad, _ = _samples(hand, i, q)
    x_m = (x_h - p_m) @ R_hm  # Σ_h -> Σ_m
    d_part = sdf_lookup(scene, x_m) - r
    part = jnp.min(jnp.where(near_pad, jnp.inf, d_part))
    floor = jnp.min(_height(x_m, scene) - r)
    return part, floor


def _height(x_m, scene: PartScene):
    """Height (…,) [m] of points x_m (…, 3) above the floor. Written out: as a dot product XLA
    materialized x_m once more for it (bench/README.md, "The representatives' minima")."""
    n = scene.floor_n
    return x_m[..., 0] * n[0] + x_m[..., 1] * n[1] + x_m[..., 2] * n[2] - scene.floor_h


def _finger_floor(hand: Hand, i: int, q, R_hm, p_m, scene: PartScene):
    """One finger, one pose: its capsules' floor clearance [m] (no distance lookup)."""
    x_h, r, _, _ = _samples(hand, i, q)
    return jnp.min(_height((x_h - p_m) @ R_hm, scene) - r)


_samples_jit = jax.jit(_samples)


def _boxes(hand: Hand, q1s):
    """The palm and the four bases as (centre, half sizes, R, o), a box frame being x = (x_h - o) R."""
    out = [(hand.palm[0], hand.palm[1], jnp.eye(3), jnp.zeros(3))]
    for i in range(N_FINGERS):
        c = hand.base_box[i, 0] + jnp.stack([0.0, 0.0, q1s[i]])
        out.append((c, hand.base_box[i, 1], hand.R_h_i0[i], hand.p_h_i0[i]))
    return out


def _body_bound(hand: Hand, q1s, R_hm, p_m, scene: PartScene):
    """Palm and bases, one configuration: (a lower bound of their clearance to the part, their
    floor clearance) [m]; the reference of :func:`_body_bound_np` (tests/test_collision.py).

    The bound is a box's distance to the centre of mass minus the part's radius about it
    (every point of the part is that close to it); :func:`branch_clearance` replaces it by the
    value at the part's surface samples where it is small."""
    up_h = R_hm @ scene.floor_n
    h0 = scene.floor_h + up_h @ p_m  # height in Σ_h: up_h · x_h - h0
    part, floor = jnp.inf, jnp.inf
    for c, h, R, o in _boxes(hand, q1s):
        part = jnp.minimum(part, _box_sdf((p_m - o) @ R, c, h) - scene.radius)
        floor = jnp.minimum(floor, jnp.min((o + _corners(c, h) @ R.T) @ up_h - h0))
    return part, floor


_CORNER_SIGNS = np.array(np.meshgrid([-1.0, 1.0], [-1.0, 1.0], [-1.0, 1.0], indexing="ij")).reshape(3, 8).T  # (8, 3)


def _body_bound_np(hand: Hand, q1s, R_hm, p_m, scene: PartScene) -> tuple[np.ndarray, np.ndarray]:
    """:func:`_body_bound` of C configurations on the host: q1s (C, 4), R_hm (C, 3, 3), p_m
    (C, 3); returns (part (C,), floor (C,)) [m]. A few dozen numpy operations: a jitted call
    of a few configurations (the synthesis narrows a few dozen at a time) paid more for its
    dispatch and padding than for the boxes."""
    palm = np.asarray(hand.palm)
    box = np.asarray(hand.base_box)  # (4, 2, 3): centre at q1 = 0, half sizes
    R_b, o_b = np.asarray(hand.R_h_i0), np.asarray(hand.p_h_i0)  # (4, 3, 3), (4, 3)
    n, h_f, rad = np.asarray(scene.floor_n), float(scene.floor_h), float(scene.radius)
    C = len(p_m)
    # The five boxes' centres (C, 5, 3) and half sizes (5, 3) in their own frames, the frames
    # (5, 3, 3) and origins (5, 3) in Σ_h: the palm's is Σ_h itself.
    c = np.concatenate([np.broadcast_to(palm[0], (C, 1, 3)), box[None, :, 0] + q1s[:, :, None] * [0.0, 0.0, 1.0]],
                       axis=1)  # fmt: skip
    half = np.concatenate([palm[1][None], box[:, 1]])
    R = np.concatenate([np.eye(3)[None], R_b])
    o = np.concatenate([np.zeros((1, 3)), o_b])
    x = np.einsum("cbj,bjk->cbk", p_m[:, None, :] - o[None], R)  # the centre of mass in each box's frame
    d = np.abs(x - c) - half
    sdf = np.sqrt(np.sum(np.maximum(d, 0.0) ** 2, axis=-1)) + np.minimum(np.max(d, axis=-1), 0.0)
    up_h = np.einsum("cij,j->ci", R_hm, n)
    h0 = h_f + np.einsum("ci,ci->c", up_h, p_m)
    corners = o[None, :, None, :] + np.einsum("cbsj,bkj->cbsk", c[:, :, None, :] + _CORNER_SIGNS * half[:, None, :], R)
    height = np.einsum("cbsk,ck->cbs", corners, up_h) - h0[:, None, None]
    return np.min(sdf, axis=1) - rad, np.min(height, axis=(1, 2))


def _body_exact(hand: Hand, q1s, R_hm, p_m, scene: PartScene):
    """Palm and bases: clearance to the part's surface samples [m]."""
    P_h = scene.points @ R_hm.T + p_m
    part = jnp.inf
    for c, h, R, o in _boxes(hand, q1s):
        part = jnp.minimum(part, jnp.min(_box_sdf((P_h - o) @ R, c, h)))
    return part


# The finger index is data here (its parameters gathered per element): one program serves
# all four fingers, so a batch mixing them compiles once per size.
_fingers_kernel = jax.jit(jax.vmap(_finger_clearance, in_axes=(None, 0, 0, 0, 0, None)), compiler_options=NO_YNN)


_floor_kernel = jax.jit(jax.vmap(_finger_floor, in_axes=(None, 0, 0, 0, 0, None)), compiler_options=NO_YNN)
_body_exact_kernel = jax.jit(jax.vmap(_body_exact, in_axes=(None, 0, 0, 0, None)), compiler_options=NO_YNN)
#: Below this bound [m] the palm and bases are checked against the part's surface samples.
BODY_EXACT_BELOW_M = 0.05


#: Largest batch of one kernel call; larger ones are split, and each call is padded to 256 or
#: 1024 (:func:`jaxgrasp._batch.sliced`): the raster checks come in every size, and each size
#: would be a program of each kernel. Not smaller than 256: below it a call's cost is mostly
#: its dispatch.
MAX_CHUNK = 1024
MIN_CHUNK = 256


def _run(kernel, hand, arrays, scene, minimum: int = MIN_CHUNK, maximum: int = MAX_CHUNK) -> list:
    out = _batch.sliced(lambda *a: kernel(hand, *a, scene), arrays, minimum, maximum)
    return list(out) if isinstance(out, tuple) else [out]


def branch_clearance(hand: Hand, q, R_hm, p_m, scene: PartScene, valid=None) -> dict:
    """Clearances of C grasp configurations, every finger and IK branch.

    q (C, 4, B, 5) joints; R_hm (C, 3, 3), p_m (C, 3) the part in Σ_h; scene :class:`PartScene`;
    valid (C, 4, B) bool: only these branches are checked (the others get +inf), so the cost
    follows the IK-valid branches. Returns numpy {"part" (C, 4, B), "floor" (C, 4, B): the
    finger's capsules; "body_part" (C,), "body_floor" (C,): the palm and bases, +inf where some
    finger has no valid branch} [m]. Each finger's valid branches are one bucketed batch.
    """
    q = np.asarray(q, float)
    C, _, B, _ = q.shape
    R_hm = np.broadcast_to(np.asarray(R_hm, float), (C, 3, 3))
    p_m = np.broadcast_to(np.asarray(p_m, float), (C, 3))
    valid = np.ones((C, 4, B), bool) if valid is None else np.asarray(valid, bool)
    part, floor = np.full((C, 4, B), np.inf), np.full((C, 4, B), np.inf)
    c, i, b = np.nonzero(valid)
    if len(c):  # every finger's valid branches in one batch
        part[c, i, b], floor[c, i, b] = _run(
            _fingers_kernel, hand, (i.astype(np.int32), q[c, i, b], R_hm[c], p_m[c]), scene
        )
    live = valid.any(axis=2).all(axis=1)  # configurations every finger reaches
    body_part, body_floor = _body_clearance(hand, q, R_hm, p_m, scene, live)
    return {"part": part, "floor": floor, "body_part": body_part, "body_floor": body_floor}


def _body_clearance(hand: Hand, q, R_hm, p_m, scene: PartScene, live) -> tuple[np.ndarray, np.ndarray]:
    """The palm's and bases' (part, floor) clearances (C,), (C,) [m] of the configurations
    ``live`` (C,) bool, +inf for the others: the bound, and the part's surface samples where
    the bound is under :data:`BODY_EXACT_BELOW_M`."""
    C = len(live)
    body_part, body_floor = np.full(C, np.inf), np.full(C, np.inf)
    idx = np.flatnonzero(live)
    if len(idx):
        body_part[idx], body_floor[idx] = _body_bound_np(hand, q[idx, :, 0, 0], R_hm[idx], p_m[idx], scene)
        near = idx[body_part[idx] < BODY_EXACT_BELOW_M]
        if len(near):
            (body_part[near],) = _run(_body_exact_kernel, hand, (q[near, :, 0, 0], R_hm[near], p_m[near]), scene)
    return body_part, body_floor


def free_branches(hand: Hand, q, R_hm, p_m, collision: Collision, valid) -> np.ndarray:
    """The collision-free branches of C configurations whose fingers stay together (the
    candidate screen): (C, 4, B) bool, :func:`clear_mask` of :func:`branch_clearance` for every
    configuration in which each finger keeps a free branch, and all False for the others.

    q (C, 4, B, 5), R_hm (C, 3, 3), p_m (C, 3), valid (C, 4, B) as for :func:`branch_clearance`.
    Cheapest test first, and a configuration is dropped as soon as one finger has no free
    branch left: the floor clearance of every valid branch (no distance lookup), then the
    part for the configurations still alive (one batch), then the palm and bases. So a
    configuration's mask is partial when it is rejected; where fingers are recombined across
    configurations (the contact search of (45)), use :func:`narrow_valid`."""
    q = np.asarray(q, float)
    C = q.shape[0]
    R_hm = np.broadcast_to(np.asarray(R_hm, float), (C, 3, 3))
    p_m = np.broadcast_to(np.asarray(p_m, float), (C, 3))
    m, scene = float(collision.margin), collision.scene
    ok = np.array(valid, bool)
    ok &= ok.any(axis=2).all(axis=1)[:, None, None]
    c, i, b = np.nonzero(ok)
    if len(c):
        (floor,) = _run(_floor_kernel, hand, (i.astype(np.int32), q[c, i, b], R_hm[c], p_m[c]), scene)
        ok[c, i, b] = floor >= m
    ok &= ok.any(axis=2).all(axis=1)[:, None, None]
    c, i, b = np.nonzero(ok)
    if len(c):  # one batch: finger by finger would pad four batches
        part, _ = _run(_fingers_kernel, hand, (i.astype(np.int32), q[c, i, b], R_hm[c], p_m[c]), scene)
        ok[c, i, b] = part >= m
    live = ok.any(axis=2).all(axis=1)
    body_part, body_floor = _body_clearance(hand, q, R_hm, p_m, scene, live)
    return ok & (live & (body_part >= m) & (body_floor >= m))[:, None, None]


def finger_clearance(hand: Hand, i: int, q, R_hm, p_m, scene: PartScene) -> tuple[np.ndarray, np.ndarray]:
    """Finger i's capsules only, for N configurations: q (N, 5), R_hm (N, 3, 3), p_m (N, 3).

    Returns (part (N,), floor (N,)) clearances [m] (the reachable-area rasters use it)."""
    _check_index(hand, i)
    q = np.asarray(q, float)
    N = len(q)
    if N == 0:
        return np.zeros(0), np.zeros(0)
    R_hm = np.broadcast_to(np.asarray(R_hm, float), (N, 3, 3))
    p_m = np.broadcast_to(np.asarray(p_m, float), (N, 3))
    part, floor = _run(_fingers_kernel, hand, (np.full(N, i, np.int32), q, R_hm, p_m), scene)
    return part, floor


# --------------------------------------------------------------------------- reachable-area rasters
#
# A raster check (every IK-valid cell and branch of a reachable area, the finger's capsules
# against the part placed at the cell) is exact and costs a full distance lookup (8 grid
# values) at every sample point of every pair. Most pairs are far from any collision, and a
# pair's sample points are close to those of the same branch at a nearby cell. The lookup is
# Lipschitz with the constant L = ``scene.lipschitz`` (:func:`sdf_lipschitz`:
# 2 for a true distance field, measured on each part's grid, since a field with sign errors
# is steeper). So one representative pair per block of RASTER_BLOCK² cells (its centre, same
# branch) gives, per capsule k, a bound for every pair of the block:
# min_j (lookup(x_j) - r_j) >= min_j (lookup(x_rep,j) - r_j) - L·max_j |x_j - x_rep,j|
# over the capsule's samples j. A capsule's samples are fixed convex combinations of its two
# ends (the pad holder's up to the patch boundary, a fixed fraction of its constant length),
# so x_j - x_rep,j is an affine function of the sample's t and its norm is largest at an end:
# max_j |x_j - x_rep,j| is the larger of the two ends' displacements, and the floor clearance
# (affine in the points) is smallest at an end. So the bound and the exact floor clearance
# need only the pair's five capsule ends (FK, no lookup) and the representative's ends and
# four clearances (computed once per block); where it proves the pair clear, no lookup of its
# own is made. Only the pairs neither decides are checked exactly, so the result is the exact
# check's, cell for cell (tests/test_collision.py).

#: Slices of the raster bound's batch (five points of FK per pair, so a slice of 4096 costs
#: less per pair than one of 1024 and pays a quarter of the dispatches).
BOUND_CHUNK = 4096
#: Cells per side of a raster block with one representative pair per branch (its centre).
RASTER_BLOCK = 4
#: A bound decides a pair only with this much to spare [m] (the exact kernel rounds differently).
BOUND_TOL_M = 1e-9


def _ends_m(hand: Hand, i: int, q, R_hm, p_m):
    """The five capsule ends (5, 3) in Σ_m [m]: capsule k spans ends k and k + 1 (the pad
    holder's end is the patch boundary, where :func:`_samples` stops)."""
    pts = _links_h(hand, i, q)  # (6, 3)
    hold = pts[5] - pts[4]
    L = jnp.sqrt(jnp.sum(hold * hold))
    t_max = jnp.clip(1.0 - hand.pad_patch[i] / jnp.where(L > 0, L, 1.0), 0.0, 1.0)
    ends = jnp.concatenate([pts[1:5], (pts[4] + t_max * hold)[None]])
    return (ends - p_m) @ R_hm


def _rep_clearance(hand: Hand, i: int, q, R_hm, p_m, scene: PartScene):
    """A representative pair's part clearance per capsule (4,) [m], over all its samples (the
    pad patch included: a lower bound of the patch-exempt value), and its capsule ends (5, 3)
    in Σ_m (for its block's bounds)."""
    x_h, r, _, _ = _samples(hand, i, q)
    c = sdf_lookup(scene, (x_h - p_m) @ R_hm) - r
    # one segmented reduction: four mins over slices of c each recomputed the lookups
    # (bench/README.md, "The representatives' minima")
    per_capsule = jax.ops.segment_min(c, jnp.asarray(_SEG), num_segments=len(SAMPLES), indices_are_sorted=True)
    return per_capsule, _ends_m(hand, i, q, R_hm, p_m)


def _bounded(hand: Hand, i: int, q, p_m, e_r, c_rep, R_hm, scene: PartScene):
    """A lower bound of a pair's part clearance from its representative's capsule ends e_r
    (5, 3) in Σ_m and clearances c_rep (4,), and the pair's exact floor clearance [m]: no
    distance lookup, five points of FK."""
    e = _ends_m(hand, i, q, R_hm, p_m)
    d = jnp.sqrt(jnp.sum((e - e_r) ** 2, axis=-1))  # (5,)
    r = hand.link_radius[i]
    lb = jnp.min(c_rep - scene.lipschitz * jnp.maximum(d[:-1], d[1:]))
    h = e @ scene.floor_n - scene.floor_h
    return lb, jnp.min(jnp.minimum(h[:-1], h[1:]) - r)


_rep_kernel = jax.jit(jax.vmap(_rep_clearance, in_axes=(None, 0, 0, 0, 0, None)), compiler_options=NO_YNN)
_bound_kernel = jax.jit(jax.vmap(_bounded, in_axes=(None, 0, 0, 0, 0, 0, 0, None)), compiler_options=NO_YNN)


def raster_valid(hand: Hand, i: int, X, Z, y_h, n_h, R_hm, c_m, collision: Collision, stats: dict | None = None):
    """The reachable-area raster of finger i with the collision check: (nx, nz) bool.

    X (nx,), Z (nz,) the raster in Σ_h [m], y_h its height, n_h (3,) the inward normal in Σ_h;
    the part (orientation R_hm) is placed so that its point c_m (3,) of Σ_m is at the cell. A
    cell is valid when some IK branch reaches it (q1 = 0) and clears the part and the floor by
    ``collision.margin``: the same mask as checking every IK-valid (cell, branch) with
    :func:`finger_clearance`, computed with the bound above for every branch at once, then
    exactly branch by branch for the cells no branch has cleared yet. stats: if given,
    "pairs", "bounded" (proved clear by the bound), "floor" (proved to collide by the exact
    floor clearance) and "exact" are added. One raster of :func:`rasters_valid`."""
    job = RasterJob(i, np.asarray(X, float), np.asarray(Z, float), float(y_h), np.asarray(n_h, float),
                    np.asarray(R_hm, float), np.asarray(c_m, float))  # fmt: skip
    return rasters_valid(hand, [job], collision, stats)[0]


class RasterJob(NamedTuple):
    """One raster of :func:`rasters_valid`: finger i, cells X (nx,) × Z (nz,) at height y_h
    [m] in Σ_h, the contact's inward normal n_h (3,), the part's orientation R_hm (3, 3) and its
    point c_m (3,) [m] that sits at the cell."""

    finger: int
    X: np.ndarray
    Z: np.ndarray
    y_h: float
    n_h: np.ndarray
    R_hm: np.ndarray
    c_m: np.ndarray


def rasters_valid(hand: Hand, jobs: list[RasterJob], collision: Collision, stats: dict | None = None) -> list:
    """:func:`raster_valid` of several rasters (the reachable areas of every start of a
    synthesis step), each kernel called once per stage over all of them: a raster has a few
    thousand IK-valid pairs and a few hundred representatives, so checked one at a time every
    call was padded to a bucket and paid its own dispatch. Returns one (nx, nz) bool mask per
    job, each the same as the raster's alone."""
    from jaxgrasp.reach import _ik_raster_jit

    m, scene = float(collision.margin), collision.scene
    k = RASTER_BLOCK
    count = {"pairs": 0, "bounded": 0, "floor": 0, "exact": 0}
    shapes, P = [], []  # per job: its raster's shape and its IK-valid pairs
    for w in jobs:
        # host arrays into the jitted IK (jnp.asarray would compile a small program per shape)
        q, ok = (np.asarray(a) for a in _ik_raster_jit(hand, w.finger, w.X, w.Z, np.float64(w.y_h), w.n_h))
        nx, nz, B = ok.shape
        shapes.append((nx, nz))
        off = w.R_hm @ w.c_m
        ix, iz, br = np.nonzero(ok)
        # the representative of a pair: its block's centre cell, the same branch, if IK-valid there
        rx, rz = np.minimum((ix // k) * k + k // 2, nx - 1), np.minimum((iz // k) * k + k // 2, nz - 1)
        has = ok[rx, rz, br]
        keys, inv = np.unique(((br * nx + rx) * nz + rz)[has], return_inverse=True)
        kb, ab = np.divmod(keys, nx * nz)
        a, b = np.divmod(ab, nz)

        def where(a, b, w=w, off=off):  # the part's position p_m when its point c_m is at cells (a, b)
            return np.stack([w.X[a] - off[0], np.full(len(a), w.y_h - off[1]), w.Z[b] - off[2]], axis=1)

        P.append({"ix": ix, "iz": iz, "br": br, "q": q[ix, iz, br], "p": where(ix, iz), "has": has, "inv": inv,
                  "rep_q": q[a, b, kb], "rep_p": where(a, b), "B": B})  # fmt: skip
    if not any(len(d["ix"]) for d in P):
        return [np.zeros(sh, bool) for sh in shapes]
    # The pairs of every job as one batch (job j's rows, in order), their finger and orientation.
    n_pairs = np.array([len(d["ix"]) for d in P])
    n_reps = np.array([len(d["rep_q"]) for d in P])
    job_of = np.repeat(np.arange(len(jobs)), n_pairs)
    fingers = np.array([w.finger for w in jobs], np.int32)
    R = np.stack([w.R_hm for w in jobs])
    cat = lambda key: np.concatenate([d[key] for d in P])
    ix, iz, br, q, p = cat("ix"), cat("iz"), cat("br"), cat("q"), cat("p")
    # Representatives: one batch for every job.
    rep_job = np.repeat(np.arange(len(jobs)), n_reps)
    c_rep = np.full((len(ix), 4), -np.inf)  # no representative: no bound
    rep_of = np.full(len(ix), -1)
    base = np.concatenate([[0], np.cumsum(n_reps)[:-1]])
    has = cat("has")
    rep_of[has] = np.concatenate([d["inv"] + base[j] for j, d in enumerate(P)])
    if len(rep_job):
        c, x = _run(_rep_kernel, hand, (fingers[rep_job], cat("rep_q"), R[rep_job], cat("rep_p")), scene)
        c_rep[has] = c[rep_of[has]]
    else:
        x = np.zeros((0, 5, 3))
    # The bound for every pair (a pair without a representative gets c_rep = -inf: no bound).
    e_rep = x[np.maximum(rep_of, 0)] if len(x) else np.zeros((len(ix), 5, 3))
    # every pair of every raster: tens of thousands, in slices of BOUND_CHUNK (1024 or 4096 each)
    lb, floor = _run(_bound_kernel, hand, (fingers[job_of], q, p, e_rep, c_rep, R[job_of]), scene, 1024, BOUND_CHUNK)
    good = (lb >= m + BOUND_TOL_M) & (floor >= m + BOUND_TOL_M)
    bad = floor < m - BOUND_TOL_M  # exact: a pair below the floor margin collides whatever the part
    # Every job's mask in one flat array (views of it are returned): cell c of job j is at
    # start[j] + c.
    sizes = np.array([a * b for a, b in shapes])
    start = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    flat = np.zeros(int(sizes.sum()), bool)
    nz_of = np.array([b for _, b in shapes])
    cell = start[job_of] + ix * nz_of[job_of] + iz
    flat[cell[good]] = True
    count["pairs"] += len(ix)
    count["bounded"] += int(good.sum())
    count["floor"] += int(bad.sum())
    undecided = ~good & ~bad
    # Exactly, branch by branch over every job, for the cells no branch has cleared yet.
    for b_ in range(max(d["B"] for d in P)):
        sel = np.flatnonzero(undecided & (br == b_) & ~flat[cell])
        if len(sel):
            part, fl = _run(_fingers_kernel, hand, (fingers[job_of[sel]], q[sel], R[job_of[sel]], p[sel]), scene)
            flat[cell[sel]] |= (part >= m) & (fl >= m)
            count["exact"] += len(sel)
    valid = [flat[a : a + n].reshape(sh) for a, n, sh in zip(start, sizes, shapes)]
    if stats is not None:
        for name, v in count.items():
            stats[name] = stats.get(name, 0) + v
    return valid


def grasp_clearance(hand: Hand, joints, R_hm, p_m, scene: PartScene) -> dict:
    """The clearances of N grasps at their joints (N, 4, 5) (a stored grasp's ``fingers[i].joints``).

    Returns {"part" (N, 4), "floor" (N, 4), "body_part" (N,), "body_floor" (N,), "min" (N,)} [m].
    """
    j = np.asarray(joints, float)
    out = branch_clearance(hand, j[:, :, None, :], R_hm, p_m, scene)
    out = {k: (v[:, :, 0] if v.ndim == 3 else v) for k, v in out.items()}
    out["min"] = np.minimum.reduce(
        [out["part"].min(axis=1), out["floor"].min(axis=1), out["body_part"], out["body_floor"]]
    )
    return out


def clear_mask(clear: dict, margin: float) -> np.ndarray:
    """(C, 4, B) bool from :func:`branch_clearance`: the branch clears the part and the floor by
    ``margin`` and so do the palm and bases of its configuration."""
    body = (clear["body_part"] >= margin) & (clear["body_floor"] >= margin)
    return (clear["part"] >= margin) & (clear["floor"] >= margin) & body[:, None, None]


class Collision(NamedTuple):
    """What the synthesis checks a configuration against: the part (and its floor) and the margin."""

    scene: PartScene
    margin: float  #: smallest clearance accepted [m]


def clear_branches(hand: Hand, q, valid, R_hm, p_m, scene: PartScene, margin):
    """:func:`narrow_valid` of one configuration, traced (the synthesis calls it inside its
    finger_constraints program for small batches, :func:`jaxgrasp.synthesis._constraints_clear`,
    where a kernel call of its own cost more in dispatch than in work).

    q (4, B, 5) joints, valid (4, B) the IK mask, R_hm (3, 3), p_m (3,), margin () [m].
    Returns (4, B) bool: valid, and the finger's capsules clear the part and the floor by the
    margin, and so do the palm and bases where every finger has a valid branch (as
    :func:`branch_clearance` checks them only there). Every branch is checked, valid or not,
    and the palm and bases at their surface samples where their bound is under
    :data:`BODY_EXACT_BELOW_M`: the same decisions as the host path's."""
    B = q.shape[1]
    fingers = jnp.repeat(jnp.arange(N_FINGERS, dtype=jnp.int32), B)
    part, floor = jax.vmap(_finger_clearance, in_axes=(None, 0, 0, None, None, None))(
        hand, fingers, q.reshape(N_FINGERS * B, 5), R_hm, p_m, scene
    )
    ok = valid & (part >= margin).reshape(N_FINGERS, B) & (floor >= margin).reshape(N_FINGERS, B)
    q1s = q[:, 0, 0]
    bound, body_floor = _body_bound(hand, q1s, R_hm, p_m, scene)
    body_part = jnp.where(bound < BODY_EXACT_BELOW_M, _body_exact(hand, q1s, R_hm, p_m, scene), bound)
    live = jnp.all(jnp.any(valid, axis=1))
    return ok & (~live | ((body_part >= margin) & (body_floor >= margin)))


def narrow_valid(hand: Hand, fc, R_hm, p_m, collision: Collision | None):
    """A :class:`jaxgrasp.grasp.FingerConstraints` (numpy, batched (C, 4, B, …)) with its IK mask
    narrowed to the branches that clear the part and the floor by the margin (and whose palm
    and bases do): collision-free becomes part of validity, like the joint limits."""
    if collision is None:
        return fc
    clear = branch_clearance(hand, fc.q, R_hm, p_m, collision.scene, valid=fc.valid)
    return fc._replace(valid=np.asarray(fc.valid) & clear_mask(clear, collision.margin))
