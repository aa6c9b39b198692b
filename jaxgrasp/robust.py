"""Robust grasp quality: P(hold) and the 5th-percentile ξ of a grasp under the cell's uncertainty.

A stored grasp is optimal at its nominal configuration: the exact pose, the catalog's friction
and mass, the centre of mass where the model puts it. At the cell none of these is exact, and
a grasp at the edge of its object area loses reach or balance with the smallest error. This
module draws N seeded samples of that uncertainty (:class:`Uncertainty`) and evaluates every
sample exactly, the way the nominal grasp was evaluated (the IK with its validity mask, at
the grasp's branches; the polyhedra, the max-min LP, the ellipsoid): the samples'
configurations and polyhedra built on the device :data:`GRASP_CHUNK` grasps at a time, the
LPs of all samples of all grasps as one engine batch.

One sample s of grasp g (draws z ~ N(0, 1), see :func:`draws` for their layout):

* the part is displaced: rotated by exp(S(ω)) about its centre of mass, ω = σ_rot·z_ω, and
  shifted by δp = R_hw (σ_xyz ⊙ z_p): the spreads are along the cell's world axes, mapped
  into Σ_h by the grasp's world→hand rotation R_hw;
* the hand closes on its planned targets t_i = p_m + R_hm c_i (the nominal contacts in Σ_h)
  plus contact noise σ_c·z_ci (Σ_h), with q_s as planned;
* each finger meets the displaced surface at the **nearest surface sample** to its target
  (in the part's frame) among the samples whose inward normal is within 60° of the planned
  normal (the finger does not land on a perpendicular face), and the contact is the target
  projected onto that sample's tangent plane, with that sample's normal. The projection makes
  the contact move continuously on a face although the samples are a few mm apart; a target
  farther than ``MISS_SPACINGS`` sample spacings (tangentially) from every such sample is off
  the surface and the sample does not hold. The nearest point (not a ray along the finger's
  approach) because a finger closing on a point set has no exact approach line: its pad
  moves on an arc, and the nearest point is what the pad's compliance finds for mm errors.
  Only the ``PATCH`` nearest compatible samples of each planned contact are searched (a
  radius of ~6 sample spacings, far beyond the mm errors this models);
* friction μ(1 + s_μ z_μ) and mass m(1 + s_m z_m) (factors clipped at ``MIN_FACTOR``: a
  normal draw of a negative friction is meaningless), the centre of mass shifted by σ_com·z_c
  in the part's frame; gravity stays along +Y_h with the sampled mass;
* IK at the new contacts on the nominal grasp's IK branches (the hand closes with its planned
  arm configuration; it does not re-plan elbows for an error it does not know) with the
  validity mask (reach, joint limits, constraint (2)), the polyhedra with the sampled μ, the
  equilibrium with the sampled mass and centre of mass: V*, then ξ = V*·σ_min.

A sample **holds** when every finger is on the surface, reaches its contact, and V* > 0.
Per grasp: P(hold) (share of samples that hold), its standard error sqrt(p(1-p)/N), and
ξ_q05, the 5th percentile of the samples' ξ with ξ := 0 N for a sample that does not hold (it
resists no disturbance). Every grasp draws the same z (common random numbers: the seed alone
fixes them), so grasps are compared on the same errors and their order is not noise.

All SI: lengths [m], angles [rad] (the catalog gives ``rotation_deg``), forces [N].
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxgrasp import _jax  # noqa: F401  (float64)
from jaxgrasp._validate import as_float_array
from jaxgrasp.ellipsoid import disturbance_ellipsoid
from jaxgrasp.equilibrium import skew
from jaxgrasp.grasp import branch_constraints
from jaxgrasp.hand import Hand
from jaxgrasp.lp import bucket_size
from jaxgrasp.polyhedron import check_mode

#: World → hand rotation of the cell (fingers pointing down: X_h = X_w, Y_h = -Z_w), the
#: default R_hw (pipeline.candidates.R_HW is the same matrix).
R_HW_CELL = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
PATCH = 128  #: surface samples searched per finger (the nearest compatible ones to the planned contact)
COS_COMPATIBLE = 0.5  #: a finger lands only on samples whose normal is within 60° of the planned one
MISS_SPACINGS = 2.0  #: a target farther than this many sample spacings from the surface misses it
MIN_FACTOR = 0.05  #: friction and mass factors 1 + s·z are clipped below at this
N_DRAWS = 23  #: standard normals per sample: position 3, rotation 3, contacts 12, friction, mass, com 3

#: The default model (the catalog's units): stereo and registration errors of a millimetre and
#: a degree, friction to ±20 % (oil, surface finish), mass to ±5 %, the centre of mass of a
#: mesh to 2 mm, a fingertip's landing point to 0.5 mm. A capture's centre of mass is
#: estimated from a hull of the visible cloud: CAPTURE_COM_M instead.
DEFAULTS = {
    "position_m": [0.001, 0.001, 0.001],
    "rotation_deg": 1.0,
    "friction_rel": 0.2,
    "mass_rel": 0.05,
    "com_m": 0.002,
    "contact_m": 0.0005,
    "samples": 256,
}
CAPTURE_COM_M = 0.005

UNCERTAINTY_FIELDS = ("position_m", "rotation_deg", "friction_rel", "mass_rel", "com_m", "contact_m", "samples")


class Uncertainty(NamedTuple):
    """The uncertainty model of one part (a pytree; SI, rotation in rad). Build it with
    :func:`uncertainty`, which validates; all zeros is the nominal model."""

    position_m: np.ndarray  #: (3,) σ of the part's position along the world axes [m]
    rotation_rad: float  #: σ of each component of the rotation vector [rad]
    friction_rel: float  #: relative σ of μ
    mass_rel: float  #: relative σ of the mass
    com_m: float  #: σ of each coordinate of the centre of mass [m]
    contact_m: float  #: σ of each coordinate of a fingertip's landing point [m]
    samples: int = 256  #: N
    seed: int = 0


def _spread(where: str, name: str, v) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)):
        raise ValueError(f"{where}{name}: must be a number >= 0, got {v!r}")
    if not math.isfinite(float(v)) or float(v) < 0:
        raise ValueError(f"{where}{name}: must be a finite number >= 0, got {v!r}")
    return float(v)


def uncertainty(
    position_m=(0.0, 0.0, 0.0),
    rotation_deg: float = 0.0,
    friction_rel: float = 0.0,
    mass_rel: float = 0.0,
    com_m: float = 0.0,
    contact_m: float = 0.0,
    samples: int = 256,
    seed: int = 0,
    where: str = "",
) -> Uncertainty:
    """A validated :class:`Uncertainty` (units as the catalog's: ``rotation_deg`` in degrees).

    Raises ValueError naming the field (prefixed by ``where``, e.g. "catalog.yaml: parts[2]
    (l-bracket): uncertainty: ") for a negative or non-finite spread, a position that is not
    three numbers, or samples < 1."""
    w = f"{where}" if not where or where.endswith(" ") else f"{where}: "
    pos = position_m
    if isinstance(pos, (int, float)) and not isinstance(pos, bool):
        raise ValueError(f"{w}position_m: expected three spreads [σx, σy, σz] in m, got {pos!r}")
    try:
        pos = list(pos)
    except TypeError:
        raise ValueError(f"{w}position_m: expected three spreads [σx, σy, σz] in m, got {position_m!r}") from None
    if len(pos) != 3:
        raise ValueError(f"{w}position_m: expected three spreads [σx, σy, σz] in m, got {position_m!r}")
    pos = np.array([_spread(w, f"position_m[{k}]", v) for k, v in enumerate(pos)])
    if isinstance(samples, bool) or not isinstance(samples, (int, np.integer)) or samples < 1:
        raise ValueError(f"{w}samples: must be an integer >= 1, got {samples!r}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"{w}seed: must be an integer >= 0, got {seed!r}")
    return Uncertainty(
        position_m=pos,
        rotation_rad=math.radians(_spread(w, "rotation_deg", rotation_deg)),
        friction_rel=_spread(w, "friction_rel", friction_rel),
        mass_rel=_spread(w, "mass_rel", mass_rel),
        com_m=_spread(w, "com_m", com_m),
        contact_m=_spread(w, "contact_m", contact_m),
        samples=int(samples),
        seed=int(seed),
    )


def as_mapping(u: Uncertainty) -> dict:
    """The catalog form of a model (the inverse of :func:`uncertainty`)."""
    return {
        "position_m": [float(v) for v in u.position_m],
        "rotation_deg": math.degrees(u.rotation_rad),
        "friction_rel": u.friction_rel,
        "mass_rel": u.mass_rel,
        "com_m": u.com_m,
        "contact_m": u.contact_m,
        "samples": u.samples,
    }


class GraspPose(NamedTuple):
    """What the robust evaluation needs of a grasp (a :class:`jaxgrasp.Grasp` has these fields)."""

    contacts_m: np.ndarray  #: (4, 3) planned contacts in Σ_m [m]
    normals_m: np.ndarray  #: (4, 3) their inward normals in Σ_m
    R_hm: np.ndarray  #: (3, 3) x_h = R_hm x_m + p_m
    p_m: np.ndarray  #: (3,) centre of mass in Σ_h [m]
    q_s: np.ndarray  #: (2,) prismatic joints [m]


def pose_of(grasp) -> GraspPose:
    """A :class:`GraspPose` of a :class:`jaxgrasp.Grasp` or of a stored grasp record (dict)."""
    if isinstance(grasp, dict):
        f = grasp["fingers"]
        return GraspPose(
            np.array([x["contact_part_m"] for x in f], float),
            np.array([x["normal_part"] for x in f], float),
            np.array(grasp["object_in_hand"]["rotation"], float),
            np.array(grasp["object_in_hand"]["position_m"], float),
            np.array(grasp["prismatic_m"], float),
        )
    return GraspPose(*(np.asarray(getattr(grasp, k), float) for k in GraspPose._fields))


class RobustResult(NamedTuple):
    """Per grasp (axis 0, G grasps) and sample (axis 1, N samples)."""

    p_hold: np.ndarray  #: (G,) share of samples that hold
    p_hold_se: np.ndarray  #: (G,) its standard error sqrt(p(1-p)/N)
    xi_q05: np.ndarray  #: (G,) 5th percentile of ξ (0 N for a sample that does not hold) [N]
    nominal_margin: np.ndarray  #: (G,) V* at the nominal configuration [N] (-inf: unreachable)
    nominal_xi: np.ndarray  #: (G,) ξ at the nominal configuration [N]
    branches: np.ndarray  #: (G, 4) the nominal IK branches, kept by every sample
    holds: np.ndarray  #: (G, N) bool
    reachable: np.ndarray  #: (G, N) bool: every finger on the surface and reaching its contact
    margin: np.ndarray  #: (G, N) V* [N] (-inf: not reachable)
    xi: np.ndarray  #: (G, N) ξ = V*·σ_min [N] (-inf: not reachable)
    contacts_h: np.ndarray  #: (G, N, 4, 3) sampled contacts in Σ_h [m]
    normals_h: np.ndarray  #: (G, N, 4, 3)
    com_h: np.ndarray  #: (G, N, 3) sampled centre of mass in Σ_h [m]
    mg_h: np.ndarray  #: (G, N, 3) sampled gravity force in Σ_h [N]
    mu: np.ndarray  #: (G, N) sampled friction
    samples: int

    def record(self, g: int) -> dict:
        """The ``robust`` field of grasp g's record (the contract)."""
        return {
            "p_hold": float(self.p_hold[g]),
            "p_hold_se": float(self.p_hold_se[g]),
            "xi_q05_N": float(self.xi_q05[g]),
            "samples": int(self.samples),
        }


# ----------------------------------------------------------------------------------------
# Samples


def draws(u: Uncertainty) -> np.ndarray:
    """The standard normals (N, 23) of a model's seed, per sample: position (3, world axes),
    rotation vector (3), contact offsets of fingers 0..3 (4×3, Σ_h), friction, mass,
    centre of mass (3, Σ_m). Every grasp evaluated with this model uses the same draws."""
    return np.random.default_rng(u.seed).standard_normal((u.samples, N_DRAWS))


def _rodrigues(w):
    """exp(S(w)) (3, 3) for a rotation vector w (3,) (exact at w = 0)."""
    th2 = jnp.sum(w * w)
    small = th2 < 1e-24
    th = jnp.sqrt(jnp.where(small, 1.0, th2))
    a = jnp.where(small, 1.0, jnp.sin(th) / th)
    b = jnp.where(small, 0.5, (1.0 - jnp.cos(th)) / jnp.where(small, 1.0, th2))
    S = skew(w)
    return jnp.eye(3, dtype=w.dtype) + a * S + b * (S @ S)


def _sample_one(pose: GraspPose, patch_p, patch_n, spacing, R_hw, mass_mg, mu, sig, z):
    """One sample of one grasp (traceable). patch_p, patch_n (4, PATCH, 3) in Σ_m, spacing (4,),
    R_hw (3, 3), mass_mg () m·g [N], mu (), sig: the model's spreads as arrays, z (23,).
    Returns contacts_h, normals_h (4, 3), on_surface (4,) bool, com_h (3,), mg_h (3,), mu ()."""
    pos, rot, fr, ms, com, con = sig
    dR = _rodrigues(rot * z[3:6])
    R = dR @ pose.R_hm
    p = pose.p_m + R_hw @ (pos * z[0:3])
    targets = pose.p_m + pose.contacts_m @ pose.R_hm.T + con * z[6:18].reshape(4, 3)
    u = (targets - p) @ R  # targets in the displaced part's frame (R^T (t - p))
    d2 = jnp.sum((patch_p - u[:, None, :]) ** 2, axis=-1)  # (4, PATCH)
    k = jnp.argmin(d2, axis=1)
    s = patch_p[jnp.arange(4), k]
    n = patch_n[jnp.arange(4), k]
    off = u - s
    along = jnp.sum(off * n, axis=1)
    tang = off - along[:, None] * n
    c = u - along[:, None] * n  # the target on the sample's tangent plane
    on = jnp.sqrt(jnp.sum(tang * tang, axis=1)) <= MISS_SPACINGS * spacing
    ch = p + c @ R.T
    nh = n @ R.T
    com_h = p + R @ (com * z[20:23])
    f_m = jnp.maximum(1.0 + ms * z[19], MIN_FACTOR)
    f_mu = jnp.maximum(1.0 + fr * z[18], MIN_FACTOR)
    return ch, nh, on, com_h, mass_mg * f_m * jnp.array([0.0, 1.0, 0.0]), mu * f_mu


def surface_patches(points_m, normals_m, contacts_m, normals_plan):
    """Per planned contact, the PATCH nearest surface samples with a compatible normal.

    points_m, normals_m (P, 3): the part's surface samples in Σ_m; contacts_m, normals_plan
    (G, 4, 3). Returns patch points, normals (G, 4, PATCH, 3) (padded by repeating the
    nearest) and the sample spacing (G, 4) [m]: the median nearest-neighbour distance among
    the patch's distinct points (0 when it has one).

    All contacts at once (numpy): a (C, P) distance matrix with the incompatible samples at
    +inf, the PATCH smallest by a partition and a stable sort (ties by sample index), and
    each patch's (PATCH, PATCH) distances. Repeated (contact, normal) pairs, e.g. one contact
    set at many placements, are searched once."""
    P = as_float_array("points_m", points_m, (3,))
    N = as_float_array("normals_m", normals_m, (3,))
    c_all = as_float_array("contacts_m", contacts_m, (4, 3)).reshape(-1, 3)
    nc_all = as_float_array("normals_plan", normals_plan, (4, 3)).reshape(-1, 3)
    key, inv = np.unique(np.concatenate([c_all, nc_all], axis=1), axis=0, return_inverse=True)
    c, nc = key[:, :3], key[:, 3:]
    C, npts = len(c), len(P)
    compat = (nc @ N.T) >= COS_COMPATIBLE  # (C, P)
    d = np.linalg.norm(P[None, :, :] - c[:, None, :], axis=-1)
    # A contact without a compatible sample keeps the nearest sample of any normal.
    none = ~compat.any(axis=1)
    compat[np.flatnonzero(none), np.argmin(d[none], axis=1)] = True
    n_compat = compat.sum(axis=1)
    d = np.where(compat, d, np.inf)
    k = min(PATCH, npts)
    # The k nearest, ties by sample index (as a stable sort of all would take them): every
    # sample nearer than the k-th distance, then the lowest-indexed of those at it.
    kth = np.partition(d, k - 1, axis=1)[:, k - 1 : k]
    below = d < kth
    at = (d == kth) & (np.cumsum(d == kth, axis=1) <= k - below.sum(axis=1, keepdims=True))
    part = np.nonzero(below | at)[1].reshape(C, k)
    keep = np.take_along_axis(part, np.argsort(np.take_along_axis(d, part, axis=1), axis=1, kind="stable"), axis=1)
    # Fewer than PATCH compatible samples: pad by repeating the nearest.
    slot = np.arange(PATCH)[None, :]
    keep = np.concatenate([keep, np.zeros((C, PATCH - k), keep.dtype)], axis=1)
    keep = np.where(slot < n_compat[:, None], keep, keep[:, :1])
    out_p, out_n = P[keep], N[keep]  # (C, PATCH, 3)
    D = np.linalg.norm(out_p[:, :, None, :] - out_p[:, None, :, :], axis=-1)  # (C, PATCH, PATCH)
    same = D == 0.0
    first = ~np.any(np.tril(same, -1), axis=2)  # the first occurrence of each distinct point
    D = np.where(same, np.inf, D)
    nn = np.where(first, D.min(axis=2), np.nan)
    n_distinct = first.sum(axis=1)
    spacing = np.zeros(C)
    many = n_distinct > 1
    if many.any():
        spacing[many] = np.nanmedian(nn[many], axis=1)
    lead = np.shape(contacts_m)[:-2]
    return (
        out_p[inv].reshape(lead + (4, PATCH, 3)),
        out_n[inv].reshape(lead + (4, PATCH, 3)),
        spacing[inv].reshape(lead + (4,)),
    )


def _row(hand, stack, patch_p, patch_n, spacing, R_hw, branches, mass_mg, mu, sig, z, g, s, K: int, mode: str):
    """Sample s of grasp g (traceable): its configuration (:func:`_sample_one`) and the
    finger constraints at the grasp's nominal IK branches (:func:`jaxgrasp.grasp.branch_constraints`)."""
    pose = jax.tree_util.tree_map(lambda a: a[g], stack)
    cfg = _sample_one(pose, patch_p[g], patch_n[g], spacing[g], R_hw[g], mass_mg, mu, sig, z[s])
    ch, nh, _, _, _, mu_s = cfg
    return cfg, branch_constraints(hand, ch, nh, pose.q_s, mu_s, branches[g], K, mode)


@functools.cache
def _rows_batch(K: int, mode: str, parallel: bool):
    """:func:`_row` over rows (g, s), one program: the sampled configurations never leave the
    device before their polyhedra are built. ``parallel``: pmapped over the local CPU
    devices (row indices (devices, rows/devices); the per-grasp arrays are replicated)."""
    f = jax.vmap(
        lambda *a: _row(*a, K, mode), in_axes=(None,) * 11 + (0, 0)
    )  # hand, stack, patches, normals, spacing, R_hw, branches, m·g, μ, σ, z: shared; g, s: per row
    if parallel:
        return jax.pmap(f, in_axes=(None,) * 11 + (0, 0))
    return jax.jit(f)


def _pad_lead(x: np.ndarray, n: int) -> np.ndarray:
    """x padded along axis 0 to n by repeating its first element (a valid problem)."""
    return np.concatenate([x, np.broadcast_to(x[:1], (n - len(x),) + x.shape[1:])]) if n > len(x) else x


#: The sampled rows are built GRASP_CHUNK grasps at a time, each chunk padded to GRASP_CHUNK
#: grasps: one program per (K, mode, N) whatever a part's grasp count.
GRASP_CHUNK = 8


def _sampled_rows(hand, stack: GraspPose, points_m, normals_m, branches, mass_kg, mu, u: Uncertainty, R_hw, K, mode):
    """Every sample of G grasps: (configurations, finger constraints), as numpy with leading
    axis G·N (row g·N + s), the constraints' branch axis of length 1.

    Built on the device in chunks of :data:`GRASP_CHUNK` grasps, each padded to that many (by
    repeating its first grasp: a valid problem), with the samples bucketed to
    :func:`bucket_size`: parts with other grasp counts reuse the compiled program."""
    from jaxgrasp.synthesis import G_MS2

    G, N = len(stack.p_m), u.samples
    patch_p, patch_n, spacing = surface_patches(points_m, normals_m, stack.contacts_m, stack.normals_m)
    R_hw = np.broadcast_to(np.asarray(R_HW_CELL if R_hw is None else R_hw, float), (G, 3, 3))
    per_grasp = (stack, patch_p, patch_n, spacing, R_hw, np.asarray(branches, np.int64))
    common = (
        np.float64(mass_kg * G_MS2),
        np.float64(mu),
        tuple(
            np.asarray(v, np.float64)
            for v in (u.position_m, u.rotation_rad, u.friction_rel, u.mass_rel, u.com_m, u.contact_m)
        ),
        _pad_lead(draws(u), bucket_size(N, minimum=8)),
    )
    gb = GRASP_CHUNK
    mb = bucket_size(gb * N, minimum=8)
    g_idx = _pad_lead(np.repeat(np.arange(gb), N), mb)
    s_idx = _pad_lead(np.tile(np.arange(N), gb), mb)
    devs = jax.local_devices()
    nd = len(devs)
    parallel = nd > 1 and devs[0].platform == "cpu" and mb % nd == 0 and mb >= 256
    kernel = _rows_batch(K, mode, parallel)
    if parallel:
        g_idx, s_idx = g_idx.reshape(nd, -1), s_idx.reshape(nd, -1)
    flat = (lambda a: np.asarray(a).reshape((mb,) + a.shape[2:])) if parallel else np.asarray
    outs = []
    for lo in range(0, G, gb):
        k = min(gb, G - lo)
        chunk = jax.tree_util.tree_map(lambda a: _pad_lead(np.asarray(a)[lo : lo + k], gb), per_grasp)
        out = kernel(hand, *chunk, *common, g_idx, s_idx)
        outs.append(jax.tree_util.tree_map(lambda a: flat(a)[: k * N], out))
    if len(outs) == 1:
        return outs[0]
    return jax.tree_util.tree_map(lambda *xs: np.concatenate(xs, 0), *outs)


def sample_configurations(poses, points_m, normals_m, mass_kg, mu, u: Uncertainty, R_hw=None) -> dict:
    """The sampled configurations of G grasps, as numpy:
    contacts_h, normals_h (G, N, 4, 3), on_surface (G, N, 4), com_h (G, N, 3), mg_h (G, N, 3),
    mu (G, N). ``poses``: a list of :class:`GraspPose` (or grasps/records, see :func:`pose_of`);
    R_hw (3, 3) or (G, 3, 3) world → hand per grasp (default :data:`R_HW_CELL`). (Computed
    with the polyhedra of the paper hand's branch 0, which are dropped.)"""
    import jaxgrasp as jg

    ps = [p if isinstance(p, GraspPose) else pose_of(p) for p in poses]
    G, N = len(ps), u.samples
    stack = GraspPose(*(np.stack([np.asarray(getattr(p, f), float) for p in ps]) for f in GraspPose._fields))
    cfg, _ = _sampled_rows(
        jg.paper_hand(), stack, points_m, normals_m, np.zeros((G, 4), int), mass_kg, mu, u, R_hw, 8, "exact"
    )
    keys = ("contacts_h", "normals_h", "on_surface", "com_h", "mg_h", "mu")
    return {k: v.reshape((G, N) + v.shape[1:]) for k, v in zip(keys, cfg)}


# ----------------------------------------------------------------------------------------
# The batched evaluation


def _finish_rows(fc, contacts_h, com_h, mg_h, branches=None):
    """V* (one LP batch over the reachable rows) and ξ of M configurations whose constraints
    ``fc`` are built. Returns (reachable, margin, xi, branches) as :func:`evaluate_rows`."""
    from jaxgrasp.synthesis import _solve_rows

    M = len(contacts_h)
    ev = _solve_rows(fc, np.repeat(np.arange(M)[:, None], 4, axis=1), contacts_h, com_h, np.asarray(mg_h, float))
    br = ev.branches if branches is None else np.asarray(branches)
    xi = np.full(M, -np.inf)
    ok = np.isfinite(ev.margin)
    if ok.any():
        xi[ok] = np.asarray(disturbance_ellipsoid(contacts_h[ok], com_h[ok], ev.margin[ok]).xi)
    return ev.reachable, ev.margin, xi, br


def evaluate_rows(
    hand: Hand, contacts_h, normals_h, q_s, com_h, mg_h, mu, K: int = 8, mode: str | None = None, branches=None
):
    """V* and ξ of M configurations with per-row friction and gravity (one engine batch).

    contacts_h, normals_h (M, 4, 3), q_s (M, 2), com_h (M, 3), mg_h (M, 3) in Σ_h, mu (M,).
    branches (M, 4) int fixes every finger's IK branch (None: the best combination of all).
    Returns (reachable (M,) bool, margin (M,) [N], xi (M,) [N], branches (M, 4)); margin and
    xi are -inf where some finger has no valid IK branch (or not the fixed one)."""
    from jaxgrasp.synthesis import SynthesisOptions, _constraints

    mode = check_mode(SynthesisOptions.mode if mode is None else mode)
    M = len(contacts_h)
    if branches is None:  # the synthesis's own kernel and sizes: no programs of its own
        fc = _constraints(hand, contacts_h, normals_h, q_s, mu, K, mode)
    else:
        nb = bucket_size(M, minimum=8)
        args = [_pad_lead(np.asarray(a, float), nb) for a in (contacts_h, normals_h, q_s, mu)]
        fc = _fc_batch_branch(K, mode)(hand, *args, _pad_lead(np.asarray(branches, np.int64), nb))
        fc = jax.tree_util.tree_map(lambda a: np.asarray(a)[:M], fc)
    return _finish_rows(fc, np.asarray(contacts_h, float), np.asarray(com_h, float), mg_h, branches)


@functools.cache
def _fc_batch_branch(K: int, mode: str):
    return jax.jit(
        jax.vmap(
            lambda hand, c, n, qs, mu, br: branch_constraints(hand, c, n, qs, mu, br, K, mode),
            in_axes=(None, 0, 0, 0, 0, 0),
        )
    )


def robust_evaluate(
    hand: Hand,
    poses,
    points_m,
    normals_m,
    mass_kg: float,
    mu: float,
    u: Uncertainty,
    R_hw=None,
    K: int = 8,
    mode: str | None = None,
) -> RobustResult:
    """The robust metric of G grasps of one part: the G nominal configurations in one engine
    batch, then every sample of every grasp in another (see the module docstring for the model).

    poses : G grasps (:class:`GraspPose`, :class:`jaxgrasp.Grasp` or stored records);
    points_m, normals_m (P, 3) the part's surface samples in Σ_m (inward normals);
    mass_kg, mu : the nominal mass and friction;  u : the model (:func:`uncertainty`);
    R_hw : (3, 3) or (G, 3, 3) world → hand rotation of each grasp (default :data:`R_HW_CELL`).
    """
    from jaxgrasp.synthesis import G_MS2, GRAVITY_H, SynthesisOptions

    if not isinstance(u, Uncertainty):
        raise ValueError(
            f"u: expected an Uncertainty (build it with jaxgrasp.robust.uncertainty), got {type(u).__name__}"
        )
    for name, v in (("mass_kg", mass_kg), ("mu", mu)):
        if not (np.isfinite(v) and v > 0):
            raise ValueError(f"{name}: must be a finite number > 0, got {v!r}")
    mode = check_mode(SynthesisOptions.mode if mode is None else mode)
    ps = [p if isinstance(p, GraspPose) else pose_of(p) for p in poses]
    G, N = len(ps), u.samples
    if G == 0:
        z = np.zeros(0)
        e = np.zeros((0, N))
        return RobustResult(z, z, z, z, z, np.zeros((0, 4), int), e.astype(bool), e.astype(bool), e, e,
                            np.zeros((0, N, 4, 3)), np.zeros((0, N, 4, 3)), np.zeros((0, N, 3)), np.zeros((0, N, 3)), e, N)  # fmt: skip
    stack = GraspPose(*(np.stack([np.asarray(getattr(p, f), float) for p in ps]) for f in GraspPose._fields))
    # The nominal configurations, placed exactly as the synthesis does, at the best IK-branch
    # combination; the samples keep those branches: the hand closes with its planned arm
    # configuration, it does not re-plan elbows for an error it does not know.
    nom_c = np.stack([p.p_m + p.contacts_m @ p.R_hm.T for p in ps])
    nom_n = np.stack([p.normals_m @ p.R_hm.T for p in ps])
    mg0 = np.broadcast_to(mass_kg * G_MS2 * GRAVITY_H, (G, 3))
    _, nom_margin, nom_xi, nom_br = evaluate_rows(
        hand, nom_c, nom_n, stack.q_s, stack.p_m, mg0, np.full(G, float(mu)), K, mode
    )
    cfg, fc = _sampled_rows(hand, stack, points_m, normals_m, nom_br, mass_kg, mu, u, R_hw, K, mode)
    ch, nh, on_f, com_h, mg_h, mu_s = cfg
    # A sample off the surface, or of a grasp that does not reach at its nominal
    # configuration, holds nowhere: no LP for it.
    on = on_f.all(axis=-1) & np.repeat(np.isfinite(nom_margin), N)
    fc = fc._replace(valid=fc.valid & on[:, None, None])
    reach, margin, xi, _ = _finish_rows(fc, ch, com_h, mg_h, branches=np.zeros((G * N, 4), int))
    r = reach.reshape(G, N)
    m = np.where(r, margin.reshape(G, N), -np.inf)
    x = np.where(r, xi.reshape(G, N), -np.inf)
    holds = r & (m > 0)
    p = holds.mean(axis=1)
    xi_hold = np.where(holds, x, 0.0)
    return RobustResult(
        p_hold=p,
        p_hold_se=np.sqrt(p * (1.0 - p) / N),
        xi_q05=np.quantile(xi_hold, 0.05, axis=1),
        nominal_margin=nom_margin,
        nominal_xi=nom_xi,
        branches=nom_br,
        holds=holds,
        reachable=r,
        margin=m,
        xi=x,
        contacts_h=ch.reshape(G, N, 4, 3),
        normals_h=nh.reshape(G, N, 4, 3),
        com_h=com_h.reshape(G, N, 3),
        mg_h=mg_h.reshape(G, N, 3),
        mu=mu_s.reshape(G, N),
        samples=N,
    )


def robust_order(p_hold, xi_q05) -> np.ndarray:
    """Indices that sort grasps in the robust order: P(hold) descending, then ξ_q05 descending."""
    return np.lexsort((-np.asarray(xi_q05, float), -np.asarray(p_hold, float)))
