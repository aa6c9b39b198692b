"""Finger kinematics and statics of the paper's hand (Sec. 2.2): FK, closed-form IK, Jacobian, Theorem 3.

The grasp synthesis must know whether a finger can touch a contact point with its pad along the
contact normal (the IK with constraint (2)), and how much force it can hold there (Theorem 3);
the control needs the Jacobian. Every function is written for ONE finger ``i`` (a static Python int 0..3) and broadcasts over
leading batch axes; wrap with ``jax.jit(fn, static_argnums=1)`` or ``vmap`` as needed. Positions
and directions are in the finger's base frame Σ_i0 unless a name says ``_hand`` (Σ_h). SI units.

- :func:`finger_fk`        eq. (1) in the corrected form of errata item 1 (= matrix form (15)).
- :func:`finger_frames`    the joint-5 axis X5 and the pad normal Z5 (outward of the pad).
- :func:`finger_jacobian`  J = dp/dq by forward-mode autodiff, (…, 3, 5).
- :func:`finger_ik`        Theorems 1-2 with errata items 2-4: all four (q2, q4) branches and a
                           validity mask (joint limits, |q3+q4| <= pi/2, constraint (2)).
- :func:`finger_torques`   eq. (18): τ = J[:, 1:5]ᵀ f for joints 2..5.
- :func:`f_max_along`      Theorem 3: the largest force along n_f within the joint limits.

Public functions check concrete (non-traced) inputs for shape, NaN/inf and zero normals
(:mod:`jaxgrasp._validate`) and raise ``ValueError`` naming the argument; the traced core has no Python checks and never produces NaN (a "safe
where" guards every atan2/acos/sqrt/division, so gradients stay finite as well).

The hand's working point, :func:`working_point`, is the centroid of the pad points at the
hand's nominal grasp posture (``Hand.q_nominal``).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxgrasp import _jax  # noqa: F401  (float64)
from jaxgrasp._validate import as_jax_float_array, batch_shape, check_index, check_nonzero, is_concrete
from jaxgrasp.hand import N_FINGERS, Hand

__all__ = [
    "IKSolution",
    "finger_fk",
    "finger_fk_hand",
    "finger_frames",
    "finger_jacobian",
    "finger_ik",
    "finger_ik_hand",
    "finger_torques",
    "f_max_along",
    "point_finger_to_hand",
    "point_hand_to_finger",
    "dir_finger_to_hand",
    "dir_hand_to_finger",
    "working_point",
    "IK_TOL",
]

#: Tolerance of the IK validity checks: joint limits [rad, m], |X5·n|, the FK round trip [m].
IK_TOL = 1e-9


class IKSolution(NamedTuple):
    """All branches of the closed-form IK (a pytree).

    q     : (…, 4, 5) joints (q1..q5) per branch; invalid branches hold the joint-range
            midpoints (finite filler), never NaN.
    valid : (…, 4) bool, the branch reaches p with X5·n = 0, Z5·n >= cos θ̄ and all joint limits.

    Branch k = 2*b2 + b4: b2 = 0/1 takes q2 = ψ2 ± acos(Z45/r) (eq. 11), b4 = 0/1 takes
    q4 = -β ± acos(l/R) (the (12)/(13) pair; derivation in ``_ik_branches``).
    """

    q: jax.Array
    valid: jax.Array


class _Finger(NamedTuple):
    z12: jax.Array
    x34: jax.Array
    y34: jax.Array
    x45: jax.Array
    y45: jax.Array
    z45: jax.Array
    s: jax.Array  # pad sign
    lo: jax.Array  # (5,)
    hi: jax.Array  # (5,)
    q34_max: jax.Array
    tau_max: jax.Array  # (4,)
    cos_tb: jax.Array


def _finger(hand: Hand, i: int) -> _Finger:
    # Outside a trace, index on the host: eager indexing of the hand's arrays compiles a small
    # program per array shape (dynamic_slice, squeeze, cos) in every process.
    if is_concrete(i, hand.z12):
        at, cos = (lambda a: np.asarray(a)[i]), np.cos
    else:
        at, cos = (lambda a: a[i]), jnp.cos
    return _Finger(
        at(hand.z12), at(hand.x34), at(hand.y34), at(hand.x45), at(hand.y45), at(hand.z45), at(hand.pad_sign),
        at(hand.q_lower), at(hand.q_upper), at(hand.q34_max), at(hand.tau_max), cos(at(hand.theta_bar)),
    )  # fmt: skip


# --------------------------------------------------------------------------- safe primitives


def _safe_atan2(y, x):
    """atan2 with 0 (and zero gradient) at (0, 0) instead of a NaN gradient."""
    zero = (x == 0) & (y == 0)
    return jnp.where(zero, 0.0, jnp.arctan2(y, jnp.where(zero, 1.0, x)))


def _safe_norm(x, axis=-1):
    sq = jnp.sum(x * x, axis=axis)
    pos = sq > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, sq, 1.0)), 0.0)


def _safe_acos(x):
    """acos on |x| < 1; the boundary value (0 or pi, zero gradient) outside, never NaN."""
    inside = jnp.abs(x) < 1
    edge = jax.lax.stop_gradient(jnp.where(x > 0, 0.0, jnp.pi))
    return jnp.where(inside, jnp.arccos(jnp.where(inside, x, 0.0)), edge)


def _wrap(a):
    """Angle wrapped to [-pi, pi]."""
    return a - (2 * jnp.pi) * jnp.round(a / (2 * jnp.pi))


def _unit(v):
    n = _safe_norm(v)[..., None]
    return jnp.where(n > 0, v / jnp.where(n > 0, n, 1.0), 0.0)


def _cs_atan2(y, x):
    """(cos, sin) of :func:`_safe_atan2` (y, x) without evaluating an angle: (1, 0) at (0, 0)."""
    sq = x * x + y * y
    pos = sq > 0
    h = jnp.sqrt(jnp.where(pos, sq, 1.0))  # safe where: a finite gradient at (0, 0) too
    return jnp.where(pos, x / h, 1.0), jnp.where(pos, y / h, 0.0)


def _cs_acos(x):
    """(cos, sin) of :func:`_safe_acos` (x): (x, sqrt(1 - x²)) inside, (±1, 0) at the edges."""
    inside = jnp.abs(x) < 1
    c = jnp.where(inside, x, jnp.where(x > 0, 1.0, -1.0))
    return c, jnp.where(inside, jnp.sqrt(jnp.where(inside, (1.0 - x) * (1.0 + x), 0.0)), 0.0)


class _Trig(NamedTuple):
    """cos and sin of a solution's q2, q3 and q3 + q4, each (…, 4) per branch: the IK builds
    them from the same square roots and quotients as its angles (angle-sum identities), so its
    checks need no trigonometric function (they cost most of a raster's IK)."""

    c2: jax.Array
    s2: jax.Array
    c3: jax.Array
    s3: jax.Array
    c34: jax.Array
    s34: jax.Array


def _fk_trig(F: _Finger, q1, q5, t: _Trig):
    """:func:`_fk` from the joints' cos/sin: q1, q5 (…), t (…) → (…, 3)."""
    qb5 = F.x45 + q5
    a = F.y45 * t.c34 + qb5 * t.s34 + F.x34 * t.s3 + F.y34 * t.c3
    px = t.c2 * a + t.s2 * F.z45
    py = qb5 * t.c34 - F.y45 * t.s34 + F.x34 * t.c3 - F.y34 * t.s3 + F.z12
    pz = q1 + t.s2 * a - t.c2 * F.z45
    return jnp.stack([px, py, pz], axis=-1)


# --------------------------------------------------------------------------- traced core


def _fk(F: _Finger, q):
    q1, q2, q3, q4, q5 = (q[..., k] for k in range(5))
    c2, s2, c3, s3 = jnp.cos(q2), jnp.sin(q2), jnp.cos(q3), jnp.sin(q3)
    c34, s34 = jnp.cos(q3 + q4), jnp.sin(q3 + q4)
    qb5 = F.x45 + q5
    a = F.y45 * c34 + qb5 * s34 + F.x34 * s3 + F.y34 * c3
    px = c2 * a + s2 * F.z45
    py = qb5 * c34 - F.y45 * s34 + F.x34 * c3 - F.y34 * s3 + F.z12
    pz = q1 + s2 * a - c2 * F.z45
    return jnp.stack([px, py, pz], axis=-1)


def _frames(F: _Finger, q):
    q2, q34 = q[..., 1], q[..., 2] + q[..., 3]
    c2, s2, c34, s34 = jnp.cos(q2), jnp.sin(q2), jnp.cos(q34), jnp.sin(q34)
    x5 = jnp.stack([c2 * s34, c34, s2 * s34], axis=-1)
    z5 = F.s[..., None] * jnp.stack([c2 * c34, -s34, s2 * c34], axis=-1)
    return x5, z5


def _jacobian(F: _Finger, q):
    return jnp.vectorize(jax.jacfwd(lambda qq: _fk(F, qq)), signature="(5)->(3,5)")(q)


_SIGNS = np.array([1.0, -1.0])


def _ik_branches(F: _Finger, p, n, q1, s2=_SIGNS, s4=_SIGNS):
    """Closed-form IK of one finger, before the limit checks; p, n (…, 3), q1 (…) broadcast.

    s2 (B2,), s4 (B4,): the signs of ± in q2 and q4 to evaluate (default both of each: the
    four branches, k = 2·b2 + b4); one of each gives the branch they name (B = 1).

    Returns (q (…, B, 5), solvable (…, B) bool, z5n (…, B) = Z5·n̂, n̂ (…, 3), p (…, 3),
    :class:`_Trig` (…, B)), B = B2·B4; q is finite everywhere (safe primitives), and
    meaningful where ``solvable``.

    Derivation (errata items 1-4 applied, no division by cos(q3+q4)):
    - (15), 2nd row: s2 p_x - c2 (p_z - q1) = Z45  ->  q2 = ψ2 ± acos(Z45/r), ψ2 = atan2(p_x, q1 - p_z),
      r = |(p_x, p_z - q1)|  (eq. 11, both branches).
    - Theorem 1: X5·n = 0 and Z5·n > 0 with |q3+q4| <= pi/2 give q3 + q4 = Q34 =
      atan2(-s n_y, s w), w = n_x c2 + n_z s2, s = pad sign: this is -φ34 for s = +1 and
      sgn(φ34)·pi - φ34 for s = -1 (errata item 2), and Z5·n = sqrt(w² + n_y²) (eq. 7).
      (If s·w < 0 no angle with |q3+q4| <= pi/2 exists; the result then fails the q34 check.)
    - (15), 1st row, a := c2 p_x + s2 (p_z - q1) = Y45 c34 + q̄5 s34 + X34 s3 + Y34 c3, and
      (1) p_y - Z12 = q̄5 c34 - Y45 s34 + X34 c3 - Y34 s3. Eliminating q̄5 (a c34 - (p_y-Z12) s34)
      gives Y34 cos q4 - X34 sin q4 = l := a c34 - (p_y - Z12) s34 - Y45, i.e. eq. (17) with the
      corrected l3 (errata item 3) multiplied by c34: q4 = -β ± acos(l/R), R = |(X34, Y34)|,
      β = atan2(X34, Y34); q3 = Q34 - q4 (eq. 13).
    - q̄5 = a s34 + (p_y - Z12) c34 - X34 cos q4 - Y34 sin q4 (eq. 14 without the 1/c34).
    - cos and sin of q2, q4, q3 = Q34 - q4 and Q34 follow from the quotients and square roots
      above by the angle-sum identities (:class:`_Trig`); only the angles themselves (for the
      joint limits) take an atan2 or acos.
    """
    p = jnp.asarray(p)
    n = _unit(jnp.asarray(n))
    q1 = jnp.asarray(q1, dtype=p.dtype)
    batch = jnp.broadcast_shapes(p.shape[:-1], n.shape[:-1], q1.shape)
    p = jnp.broadcast_to(p, batch + (3,))
    n = jnp.broadcast_to(n, batch + (3,))
    q1 = jnp.broadcast_to(q1, batch)

    px, py, pz = p[..., 0], p[..., 1], p[..., 2]
    nx, ny, nz = n[..., 0], n[..., 1], n[..., 2]
    dz = pz - q1
    r = _safe_norm(jnp.stack([px, dz], axis=-1))
    arg2 = F.z45 / jnp.where(r > 0, r, 1.0)
    ok2 = (r > 0) & (jnp.abs(arg2) <= 1.0)
    s2, s4 = jnp.asarray(s2, p.dtype), jnp.asarray(s4, p.dtype)
    B2, B4 = s2.shape[0], s4.shape[0]
    q2 = _wrap(_safe_atan2(px, -dz)[..., None] + s2 * _safe_acos(arg2)[..., None])  # (…, B2)
    c_psi, s_psi = _cs_atan2(px, -dz)
    c_a, s_a = _cs_acos(arg2)
    c2 = (c_psi * c_a)[..., None] - s2 * (s_psi * s_a)[..., None]  # cos(ψ2 ± α2)
    sn2 = (s_psi * c_a)[..., None] + s2 * (c_psi * s_a)[..., None]

    w = nx[..., None] * c2 + nz[..., None] * sn2
    ny2 = jnp.broadcast_to(ny[..., None], w.shape)
    q34 = _safe_atan2(-F.s * ny2, F.s * w)  # (…, B2)
    c34, s34 = _cs_atan2(-F.s * ny2, F.s * w)
    a = c2 * px[..., None] + sn2 * dz[..., None]
    yy = py[..., None] - F.z12
    l = a * c34 - yy * s34 - F.y45
    R = jnp.hypot(F.x34, F.y34)
    beta = jnp.arctan2(F.x34, F.y34)
    arg4 = l / R
    ok4 = jnp.abs(arg4) <= 1.0
    q4 = _wrap(-beta + s4 * _safe_acos(arg4)[..., None])  # (…, B2, B4)
    c_g, s_g = _cs_acos(arg4)
    c_b, s_b = F.y34 / R, F.x34 / R  # cos β, sin β
    c4 = c_b * c_g[..., None] + s4 * (s_b * s_g)[..., None]  # cos(-β ± γ)
    sn4 = -s_b * c_g[..., None] + s4 * (c_b * s_g)[..., None]
    q3 = _wrap(q34[..., None] - q4)
    c3 = c34[..., None] * c4 + s34[..., None] * sn4  # cos(Q34 - q4)
    s3 = s34[..., None] * c4 - c34[..., None] * sn4
    q5 = (a * s34 + yy * c34)[..., None] - F.x34 * c4 - F.y34 * sn4 - F.x45

    shp, B = batch + (B2, B4), B2 * B4
    q = jnp.stack(
        [jnp.broadcast_to(q1[..., None, None], shp), jnp.broadcast_to(q2[..., None], shp), q3, q4, q5], axis=-1
    ).reshape(batch + (B, 5))
    ok = (jnp.broadcast_to(ok2[..., None, None], shp) & jnp.broadcast_to(ok4[..., None], shp)).reshape(batch + (B,))
    per_q2 = lambda x: jnp.broadcast_to(x[..., None], shp).reshape(batch + (B,))
    per_branch = lambda x: x.reshape(batch + (B,))
    t = _Trig(per_q2(c2), per_q2(sn2), per_branch(c3), per_branch(s3), per_q2(c34), per_q2(s34))
    z5 = F.s[..., None] * jnp.stack([t.c2 * t.c34, -t.s34, t.s2 * t.c34], axis=-1)
    z5n = jnp.sum(z5 * n[..., None, :], axis=-1)
    return q, ok, z5n, n, p, t


def _ik(F: _Finger, p, n, q1, s2=_SIGNS, s4=_SIGNS) -> IKSolution:
    """:func:`_ik_branches` plus the validity mask and the finite filler for invalid branches
    (s2, s4: the branches, as there; the robust metric evaluates one)."""
    q, ok, z5n, n, p, t = _ik_branches(F, p, n, q1, s2, s4)
    tol = IK_TOL
    in_lim = jnp.all((q >= F.lo - tol) & (q <= F.hi + tol), axis=-1)
    q34_ok = jnp.abs(q[..., 2] + q[..., 3]) <= F.q34_max + tol
    x5 = jnp.stack([t.c2 * t.s34, t.c34, t.s2 * t.s34], axis=-1)  # _frames' X5
    x5n = jnp.sum(x5 * n[..., None, :], axis=-1)
    resid = _safe_norm(_fk_trig(F, q[..., 0], q[..., 4], t) - p[..., None, :])
    valid = (
        ok
        & in_lim
        & q34_ok
        & (jnp.abs(x5n) <= tol)
        & (z5n >= F.cos_tb - 1e-12)
        & (resid <= tol)
        & jnp.all(jnp.isfinite(q), axis=-1)
        & (_safe_norm(n) > 0)[..., None]
    )
    filler = 0.5 * (F.lo + F.hi)
    return IKSolution(q=jnp.where(valid[..., None], q, filler), valid=valid)


def _ik_branch(F: _Finger, p, n, q1, k):
    """:func:`_ik` of one branch k = 2·b2 + b4 (traced int): (q (5,), valid ()), for the
    callers that keep a configuration's branch (the robust metric's samples, the envelope
    gradient): the same closed form and checks, evaluated for the signs of branch k only."""
    s2 = jnp.where(k // 2 == 0, 1.0, -1.0)[None]
    s4 = jnp.where(k % 2 == 0, 1.0, -1.0)[None]
    sol = _ik(F, p, n, q1, s2, s4)
    return sol.q[0], sol.valid[0]


def _torques(F: _Finger, q, f):
    J = _jacobian(F, q)[..., :, 1:]
    return jnp.einsum("...ij,...i->...j", J, f)


def _f_max(F: _Finger, q, n_f):
    u = jnp.abs(_torques(F, q, _unit(n_f)))
    pos = u > 0
    ratio = jnp.where(pos, F.tau_max / jnp.where(pos, u, 1.0), jnp.inf)
    return jnp.min(ratio, axis=-1)


# Jitted cores: eager calls of the public functions compile once per input shape; inside a
# caller's jit they are inlined.
_fk_jit = jax.jit(_fk)
_frames_jit = jax.jit(_frames)
_jacobian_jit = jax.jit(_jacobian)
_ik_jit = jax.jit(_ik)
_torques_jit = jax.jit(_torques)
_f_max_jit = jax.jit(_f_max)


# --------------------------------------------------------------------------- boundary checks


def _check_index(hand, i) -> None:
    if not isinstance(hand, Hand):
        raise ValueError(f"hand: expected a jaxgrasp Hand, got {type(hand).__name__}")
    check_index("i", i, N_FINGERS)


# --------------------------------------------------------------------------- public API


def finger_fk(hand: Hand, i: int, q) -> jax.Array:
    """Pad origin of finger i in Σ_i0 (eq. 1, errata item 1 form).

    q : (…, 5) joints (q1..q5) [m, rad, rad, rad, m]. Returns p : (…, 3) [m].
    """
    _check_index(hand, i)
    return _fk_jit(_finger(hand, i), as_jax_float_array("q", q, (5,)))


def finger_frames(hand: Hand, i: int, q) -> tuple[jax.Array, jax.Array]:
    """Unit axes X5 (joint-5 axis, = dp/dq5) and Z5 (pad normal, outward of the pad) in Σ_i0.

    q : (…, 5). Returns (X5, Z5), each (…, 3). Z5 = -(c2 c34, -s34, s2 c34) for fingers 0, 2 and
    +(c2 c34, -s34, s2 c34) for fingers 1, 3 (the hand's ``pad_sign``).
    """
    _check_index(hand, i)
    return _frames_jit(_finger(hand, i), as_jax_float_array("q", q, (5,)))


def finger_jacobian(hand: Hand, i: int, q) -> jax.Array:
    """J = dp/dq of :func:`finger_fk` by ``jax.jacfwd``. q : (…, 5). Returns (…, 3, 5)."""
    _check_index(hand, i)
    return _jacobian_jit(_finger(hand, i), as_jax_float_array("q", q, (5,)))


def finger_ik(hand: Hand, i: int, p, n, q1=0.0) -> IKSolution:
    """All closed-form IK branches of finger i for a contact point and normal in Σ_i0.

    Solves (Theorems 1-2, errata items 2-4) for q = (q1, q2..q5) with the given prismatic q1:
        FK(q) = p,  X5·n = 0,  Z5·n >= cos θ̄,  q_lower <= q <= q_upper,  |q3 + q4| <= q34_max.

    p  : (…, 3) contact point [m] in Σ_i0.
    n  : (…, 3) contact normal pointing INTO the object (the pad pushes along it), any length > 0.
    q1 : (…) or scalar, the first (prismatic) joint [m]; must be 0 for fingers 2, 3.
    Returns :class:`IKSolution` with q (…, 4, 5) and valid (…, 4). Angles are wrapped to
    [-pi, pi]. The form used avoids the 1/cos(q3+q4) of (12), (14) and equals them (tested).
    Validity also requires the FK round trip and |X5·n| within :data:`IK_TOL`.
    """
    _check_index(hand, i)
    p = as_jax_float_array("p", p, (3,))
    n = as_jax_float_array("n", n, (3,))
    check_nonzero("n", n)
    q1 = as_jax_float_array("q1", q1)
    batch_shape({"p": jnp.shape(p)[:-1], "n": jnp.shape(n)[:-1], "q1": jnp.shape(q1)})
    return _ik_jit(_finger(hand, i), p, n, q1)


def finger_torques(hand: Hand, i: int, q, f) -> jax.Array:
    """Joint torques/force of joints 2..5, τ = J[:, 1:5]ᵀ f (eq. 18).

    q : (…, 5); f : (…, 3) force [N] that the finger applies on the object, in Σ_i0.
    Returns (…, 4): (τ2, τ3, τ4 [N·m], f5 [N]).
    """
    _check_index(hand, i)
    q, f = as_jax_float_array("q", q, (5,)), as_jax_float_array("f", f, (3,))
    batch_shape({"q": jnp.shape(q)[:-1], "f": jnp.shape(f)[:-1]})
    return _torques_jit(_finger(hand, i), q, f)


def f_max_along(hand: Hand, i: int, q, n_f) -> jax.Array:
    """Theorem 3: the largest force magnitude along n_f that joints 2..5 can hold at q.

        f_max = max f  s.t.  |τ_j(f n̂_f)| <= τ_max,j  (j = 2..5)  =  min_j τ_max,j / |u_j|,
        u = J[:, 1:5]ᵀ n̂_f,  n̂_f = n_f/|n_f|;  a joint with u_j = 0 does not bound f (inf).

    q : (…, 5); n_f : (…, 3) force direction in Σ_i0 (normalized here). Returns (…,) [N].
    """
    _check_index(hand, i)
    q, n_f = as_jax_float_array("q", q, (5,)), as_jax_float_array("n_f", n_f, (3,))
    check_nonzero("n_f", n_f)
    batch_shape({"q": jnp.shape(q)[:-1], "n_f": jnp.shape(n_f)[:-1]})
    return _f_max_jit(_finger(hand, i), q, n_f)


def point_finger_to_hand(hand: Hand, i: int, p) -> jax.Array:
    """Point (…, 3) in Σ_i0 -> Σ_h: p_h = p_h_i0 + R_h_i0 p."""
    _check_index(hand, i)
    return hand.p_h_i0[i] + as_jax_float_array("p", p, (3,)) @ hand.R_h_i0[i].T


def point_hand_to_finger(hand: Hand, i: int, p_h) -> jax.Array:
    """Point (…, 3) in Σ_h -> Σ_i0: p = R_h_i0ᵀ (p_h - p_h_i0)."""
    _check_index(hand, i)
    return (as_jax_float_array("p_h", p_h, (3,)) - hand.p_h_i0[i]) @ hand.R_h_i0[i]


def dir_finger_to_hand(hand: Hand, i: int, v) -> jax.Array:
    """Direction/force (…, 3) in Σ_i0 -> Σ_h: R_h_i0 v."""
    _check_index(hand, i)
    return as_jax_float_array("v", v, (3,)) @ hand.R_h_i0[i].T


def dir_hand_to_finger(hand: Hand, i: int, v_h) -> jax.Array:
    """Direction/force (…, 3) in Σ_h -> Σ_i0: R_h_i0ᵀ v_h."""
    _check_index(hand, i)
    return as_jax_float_array("v_h", v_h, (3,)) @ hand.R_h_i0[i]


def finger_fk_hand(hand: Hand, i: int, q) -> jax.Array:
    """Pad origin of finger i in Σ_h. q : (…, 5). Returns (…, 3) [m]."""
    return point_finger_to_hand(hand, i, finger_fk(hand, i, q))


def finger_ik_hand(hand: Hand, i: int, p_h, n_h, q1=0.0) -> IKSolution:
    """:func:`finger_ik` for a contact point p_h and inward normal n_h given in Σ_h (…, 3)."""
    _check_index(hand, i)
    p_h = as_jax_float_array("p_h", p_h, (3,))
    n_h = as_jax_float_array("n_h", n_h, (3,))
    check_nonzero("n_h", n_h)
    return finger_ik(hand, i, point_hand_to_finger(hand, i, p_h), dir_hand_to_finger(hand, i, n_h), q1)


# --------------------------------------------------------------------------- working point


def working_point(hand: Hand) -> np.ndarray:
    """The hand's working point (3,) in Σ_h [m]: the centroid of the four pad points at the
    hand's nominal grasp posture ``hand.q_nominal`` (FK, :func:`finger_fk_hand`).

    It is a place all four fingers reach with margin; the batch centres its contact
    candidates there (:mod:`pipeline.candidates`). For the paper's hand the posture is Example
    3's initial grasp (see ``jaxgrasp/data/paper_hand.yaml``)."""
    return np.asarray(_pads_h(hand, hand.q_nominal)).mean(axis=0)


@jax.jit
def _pads_h(hand: Hand, q):
    """The four pad origins (4, 3) in Σ_h at joints q (4, 5): :func:`finger_fk_hand` of each
    finger in one program (finger by finger, eagerly, it was a dozen small programs to compile
    in every process)."""
    return jnp.stack([finger_fk_hand(hand, i, q[i]) for i in range(N_FINGERS)])
