"""Sensorless force control of the grasp (paper Sec. 4, eqs. (46)-(50)) and a batched simulation of it.

The problem: the grasp synthesis gives optimal contact forces f_d, but the hand has no force
sensor. The paper realizes them with a position-based controller: the force each finger applies
is *estimated* from its joint torques, and a force loop shifts the fingertip reference of a
joint-space PID position loop. At rest the joint friction is hyperstatic (any value in the set
Υ = {-τ_fm <= τ_f <= τ_fp} is possible), so the estimate is biased by an unknown amount that
this module bounds and simulates.

- :func:`estimate_force`        (46)-(48): f̂ = (Jᵀ)⁺ (τ + τ̄_f), τ̄_f the mean of Υ.
- :func:`estimate_error_bound`  the largest |f̂ - f| per component with τ_f anywhere in Υ.
- :func:`ik_fixed_q34`          g(p) of (50): the IK with q3 + q4 held at its value at first contact.
- :func:`simulate`              the controller (49)-(50) on four fingers pressing a compliant
                                object, batched over random plants (``vmap`` over trials ×
                                fingers, ``lax.scan`` over time); :func:`random_trials` draws them.
- :class:`Dither`               ``simulate(mode="dither")``: an extension (NOT in the paper) that
                                adds a torque dither so that the *true* force converges too.

Shapes and frames: τ (…, 4) are the actuated joints 2..5 (τ2, τ3, τ4 [N·m], f5 [N]), the order
of :func:`jaxgrasp.kinematics.finger_torques`; J (…, 3, 4) = dp/d(q2..q5), so (Jᵀ)⁺ is 3×4.
q1 (the prismatic base joint) is fixed during the squeeze. f is the force the finger applies ON
the object, in the finger's base frame Σ_i0.

Choices where the paper is silent (modelling choices, not the paper's; figures: bench/README.md):

- **Friction sign in (46).** At rest Jᵀ f = τ + τ_f with τ_f ∈ Υ, counted like τ.
- **Joint dynamics.** Diagonal constant inertia M_jj = m_tip |J_j|² + I_rot,j (:func:`joint_inertia`):
  the three link masses lumped at the pad, J at the contact pose, plus a reflected rotor
  inertia :data:`I_ROTOR` (INFERRED: the paper gives none). No gravity or Coriolis terms (the
  squeeze moves the joints by a few 0.01 rad). M q̈ = τ + τ_f - Jᵀ f_c, semi-implicit Euler.
- **Joint friction.** Coulomb with stiction at the sliding level, solved implicitly per physics
  step: τ_f is the torque that would stop the joint in this step, clipped to Υ. This is the
  model under which the hyperstatic ambiguity is real. :func:`random_trials` draws the bounds
  per joint and direction; the estimator is given each trial's Υ (identified friction).
- **Contact.** Fixed object; the pad origin touches it at p0 = FK(q0) with zero force at t = 0.
  Linear springs: f_c = k_n max(δ·n, 0) n + k_t δ_t (δ = p - p0, n the inward normal), the
  tangential part capped at mu·(normal force) (the anchor does not slip).
- **Controller.** (49) with diagonal gains scaled by M (:class:`ControlGains`); q̇_d = 0
  (differencing the reference would feed the estimate's noise to the torque); anti-windup (the
  integral frozen while the torque is saturated and the error pushes it further); τ clipped at
  ±τ_max. (50) with matrix gains K_f · C_f, C_f = (S/k_ref + I)⁻¹ (:func:`force_gain_shape`) lowering
  them where the estimate is hypersensitive (the paper only says "positive definite"). f̂ goes
  through a first-order low-pass so that the inertial torques of a transient do not drive the
  force loop; f̂ at step k uses τ of step k-1 and q of step k. g(p_d) takes the branch nearest
  the contact joints; joint limits are not enforced.
- **What the estimate cannot see.** At rest f̂ - f = (Jᵀ)⁺ (τ̄_f - τ_f) exactly: large where J has
  a small singular value. The controller drives f̂ to f_d; :func:`simulate` reports the true
  force's error too.
- **Settling.** A trial settles at the first time after which ‖f̂_i - f_d,i‖ <= SETTLE_TOL ‖f_d,i‖
  for every finger i until the end; ``settle_true_s`` is the same for the true force.

**Mode "dither".** A zero-mean torque dither d_j(t) = A_j sin(2π hz t) on every joint, added to
τ of (49) before the saturation. A joint that slides back and forth every period has τ_f = -τ_fm
while q̇ > 0 and +τ_fp while q̇ < 0 for equal times, so its period average is τ̄_f, exactly the
mean that (48) assumes; the dither and M q̈ average to zero. The period-averaged f̂ is then
unbiased, and driving it to f_d drives the period-averaged true force to f_d (exact in discrete
time when the joint slides in every physics step of the period; tested). The raw estimates of
the last period (a whole number of control steps, so the sampled sinusoid cancels) are
averaged, then low-passed into (50); the settling tests use those averages, and
``SimResult.ripple_rel`` reports the instantaneous force's peak-to-peak. The amplitude must
exceed the friction bound so the joint breaks away every half period; the frequency sits above
the pad-on-contact-spring resonance. The gains of (49)-(50), C_f and the low-pass are the paper
mode's. How amplitude and frequency were chosen: bench/README.md.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxgrasp import _jax  # noqa: F401  (float64)
from jaxgrasp._validate import as_float_array, as_jax_float_array, check_friction_bounds, check_nonzero, is_concrete
from jaxgrasp.hand import N_FINGERS, Hand
from jaxgrasp.kinematics import (
    _check_index,
    _Finger,
    _fk,
    _jacobian,
    _safe_acos,
    _safe_atan2,
    _safe_norm,
    _wrap,
)

__all__ = [
    "MODES",
    "SETTLE_TOL",
    "ControlGains",
    "Dither",
    "SimResult",
    "Trials",
    "estimate_error_bound",
    "estimate_force",
    "dither_amplitude",
    "force_gain_shape",
    "ik_fixed_q34",
    "joint_inertia",
    "random_trials",
    "simulate",
]

#: Relative force error that counts as settled (paper: "the converge of the controlled grasping forces").
SETTLE_TOL = 0.05
#: Reflected rotor inertia of joints 2..5 (kg·m² ×3, kg): INFERRED, see the module docstring.
I_ROTOR = (2e-3, 4e-3, 2e-3, 0.2)


# --------------------------------------------------------------------------- (46)-(48)


def _pinv_JT(J):
    """(Jᵀ)⁺ = (J Jᵀ)⁻¹ J for J (…, 3, 4) of full row rank, by the 3×3 adjugate (vectorizes)."""
    A = J @ jnp.swapaxes(J, -1, -2)
    a, b, c = A[..., 0, 0], A[..., 0, 1], A[..., 0, 2]
    d, e, f = A[..., 1, 1], A[..., 1, 2], A[..., 2, 2]
    adj = jnp.stack(
        [
            jnp.stack([d * f - e * e, c * e - b * f, b * e - c * d], -1),
            jnp.stack([c * e - b * f, a * f - c * c, b * c - a * e], -1),
            jnp.stack([b * e - c * d, b * c - a * e, a * d - b * b], -1),
        ],
        -2,
    )
    det = a * adj[..., 0, 0] + b * adj[..., 0, 1] + c * adj[..., 0, 2]
    return (adj / det[..., None, None]) @ J


def _estimate(J, tau, tau_fm, tau_fp):
    return jnp.einsum("...ij,...j->...i", _pinv_JT(J), tau + 0.5 * (tau_fp - tau_fm))


def _bound(J, tau_fm, tau_fp):
    return jnp.einsum("...ij,...j->...i", jnp.abs(_pinv_JT(J)), 0.5 * (tau_fp + tau_fm))


_estimate_jit = jax.jit(_estimate)
_bound_jit = jax.jit(_bound)


def estimate_force(J, tau, tau_fm, tau_fp) -> jax.Array:
    """Grasping-force estimate (47) with the joint friction at the mean of Υ (48).

        f̂ = (Jᵀ)⁺ (τ + τ̄_f),  τ̄_f = (τ_fp - τ_fm)/2,  Υ = {-τ_fm <= τ_f <= τ_fp},

    the least-squares solution of Jᵀ f = τ + τ̄_f (46). J : (…, 3, 4) the finger Jacobian
    dp/d(q2..q5); tau : (…, 4) the joint torques (τ2, τ3, τ4 [N·m], f5 [N]); tau_fm, tau_fp : (…, 4)
    >= 0, the largest friction in the negative and positive joint directions. Returns (…, 3) [N],
    the force the finger applies on the object in the frame of J.
    """
    J, tau = as_jax_float_array("J", J, (3, 4)), as_jax_float_array("tau", tau, (4,))
    tau_fm, tau_fp = as_jax_float_array("tau_fm", tau_fm, (4,)), as_jax_float_array("tau_fp", tau_fp, (4,))
    check_friction_bounds(tau_fm, tau_fp)
    return _estimate_jit(J, tau, tau_fm, tau_fp)


def estimate_error_bound(J, tau_fm, tau_fp) -> jax.Array:
    """Per-component bound on |f̂ - f| when the true friction τ_f is anywhere in Υ (48).

    With Jᵀ f = τ + τ_f at rest, f̂ - f = (Jᵀ)⁺ (τ̄_f - τ_f) and |τ̄_f - τ_f| <= w = (τ_fm + τ_fp)/2,
    so |f̂ - f|_k <= Σ_j |(Jᵀ)⁺_kj| w_j (tight: τ_f at a vertex of Υ). J : (…, 3, 4); tau_fm,
    tau_fp : (…, 4). Returns (…, 3) [N].
    """
    J = as_jax_float_array("J", J, (3, 4))
    tau_fm, tau_fp = as_jax_float_array("tau_fm", tau_fm, (4,)), as_jax_float_array("tau_fp", tau_fp, (4,))
    check_friction_bounds(tau_fm, tau_fp)
    return _bound_jit(J, tau_fm, tau_fp)


# --------------------------------------------------------------------------- g(p) of (50)


def _ik34(F: _Finger, p, q34, q1, q_ref):
    """q2..q5 (…, 4) with FK(q1, q) = p and q3 + q4 = q34, the branch nearest q_ref (…, 4).

    Same elimination as :func:`jaxgrasp.kinematics._ik_branches` with q3 + q4 given instead of
    computed from the normal: q2 from the 2nd row of (15) (two branches), then
    Y34 cos q4 - X34 sin q4 = l := a c34 - (p_y - Z12) s34 - Y45 (two branches), q3 = q34 - q4,
    q̄5 = a s34 + (p_y - Z12) c34 - X34 cos q4 - Y34 sin q4. Returns (q, ok) with ok (…) False when
    no branch reaches p (then q is the nearest acos-clipped boundary solution: finite, off by the
    distance of p from the reachable surface).
    """
    px, py, pz = p[..., 0], p[..., 1], p[..., 2]
    dz = pz - q1
    r = _safe_norm(jnp.stack([px, dz], axis=-1))
    arg2 = F.z45 / jnp.where(r > 0, r, 1.0)
    ok2 = (r > 0) & (jnp.abs(arg2) <= 1.0)
    sign = jnp.array([1.0, -1.0])
    q2 = _wrap(_safe_atan2(px, -dz)[..., None] + sign * _safe_acos(arg2)[..., None])  # (…, 2)
    c2, s2 = jnp.cos(q2), jnp.sin(q2)
    c34, s34 = jnp.cos(q34)[..., None], jnp.sin(q34)[..., None]
    a = c2 * px[..., None] + s2 * dz[..., None]
    yy = (py - F.z12)[..., None]
    l = a * c34 - yy * s34 - F.y45
    R = jnp.hypot(F.x34, F.y34)
    beta = jnp.arctan2(F.x34, F.y34)
    ok4 = jnp.abs(l / R) <= 1.0  # (…, 2)
    q4 = _wrap(-beta + sign * _safe_acos(l / R)[..., None])  # (…, 2, 2)
    q3 = _wrap(q34[..., None, None] - q4)
    q5 = (a * s34 + yy * c34)[..., None] - F.x34 * jnp.cos(q4) - F.y34 * jnp.sin(q4) - F.x45
    shp = q4.shape
    q = jnp.stack([jnp.broadcast_to(q2[..., None], shp), q3, q4, q5], axis=-1)  # (…, 2, 2, 4)
    ok = jnp.broadcast_to(ok2[..., None, None] & ok4[..., None], q4.shape)  # (…, 2, 2)
    d = _wrap(q - q_ref[..., None, None, :])
    d = d.at[..., 3].set(q[..., 3] - q_ref[..., None, None, 3])
    # nearest branch, preferring exact ones; out of reach every branch is the acos-clipped boundary
    cost = jnp.sum(d * d, axis=-1) + jnp.where(ok, 0.0, 10.0)
    flat = cost.reshape(cost.shape[:-2] + (4,))
    k = jnp.argmin(flat, axis=-1)
    qf = q.reshape(q.shape[:-3] + (4, 4))
    sel = jnp.take_along_axis(qf, k[..., None, None], axis=-2)[..., 0, :]
    okf = jnp.take_along_axis(ok.reshape(ok.shape[:-2] + (4,)), k[..., None], axis=-1)[..., 0]
    return sel, okf


def _finger_stack(hand: Hand) -> _Finger:
    """All four fingers' constants with a leading axis 4 (for vmap over fingers)."""
    return _Finger(
        hand.z12, hand.x34, hand.y34, hand.x45, hand.y45, hand.z45, hand.pad_sign,
        hand.q_lower, hand.q_upper, hand.q34_max, hand.tau_max, jnp.cos(hand.theta_bar),
    )  # fmt: skip


def _finger_i(hand: Hand, i: int) -> _Finger:
    return jax.tree_util.tree_map(lambda x: x[i], _finger_stack(hand))


def ik_fixed_q34(hand: Hand, i: int, p, q34, q1, q_ref):
    """g(p) of (50): joints q2..q5 (…, 4) that put finger i's pad origin at p with q3 + q4 = q34.

    p : (…, 3) [m] in Σ_i0; q34 : (…) the held bending angle Q34(q2⁰) (the contact's q3 + q4);
    q1 : (…) the fixed prismatic joint; q_ref : (…, 4) joints whose nearest branch is returned.
    Returns (q (…, 4), ok (…) bool: q reaches p exactly). Out of reach (near |(p_x, p_z - q1)| ≈
    |Z45|, the pad almost on the joint-2 axis, as for finger 2 of Example 3) q is the nearest
    boundary solution, so the controller saturates there instead of jumping. Joint limits are not
    checked (the squeeze moves the joints by a few 0.01 rad around a valid grasp).
    """
    _check_index(hand, i)
    p, q_ref = as_jax_float_array("p", p, (3,)), as_jax_float_array("q_ref", q_ref, (4,))
    q34, q1 = as_jax_float_array("q34", q34, ()), as_jax_float_array("q1", q1, ())
    return jax.jit(_ik34)(_finger_i(hand, i), p, q34, q1, q_ref)


# --------------------------------------------------------------------------- simulation


class ControlGains(NamedTuple):
    """Gains of (49)-(50) and the simulation's time base: static configuration (hashable, kept out
    of the traced leaves; a new value recompiles :func:`simulate`)."""

    omega_p: float = 60.0
    """Position-loop bandwidth [rad/s]: K_p = M ω², K_v = 2 ζ M ω, K_i = K_p ω / ki_ratio."""
    zeta: float = 1.0
    """Damping ratio of the position loop."""
    ki_ratio: float = 2.0
    """K_i = K_p ω / ki_ratio."""
    K_fp: float = 1e-4
    """Force-loop proportional gain [m/N]; the matrix of (50) is K_fp · C_f."""
    K_fi: float = 3e-4
    """Force-loop integral gain [m/(N·s)]; the matrix of (50) is K_fi · C_f."""
    k_ref: float = 2e5
    """Stiffness [N/m] that shapes the force gains: K_f = K_f,scalar · (S/k_ref + I)⁻¹, S the
    stiffness the estimate sees when the joints stick (see :func:`force_gain_shape`)."""
    T_f: float = 0.05
    """Time constant [s] of a first-order low-pass on the estimate f̂ (0: none); it keeps the
    inertial part of τ during transients out of the force loop."""
    dt: float = 1e-3
    """Control period [s] (1 kHz)."""
    substeps: int = 2
    """Physics steps per control period."""


class Dither(NamedTuple):
    """The dither of ``simulate(mode="dither")`` (static configuration, like :class:`ControlGains`).

    A zero-mean sinusoid d_j(t) = A_j sin(2π hz t) is added to every joint torque of (49), with
    A_j = min(max(gain · max(τ_fm,j, τ_fp,j), floor · τ_max,j), cap · τ_max,j) (from the trial's
    identified friction bounds, the same Υ the estimator is given). The estimate and the settling
    test are averaged over exactly one dither period (``1/(hz·dt)`` control steps, an integer)."""

    hz: float = 250.0
    """Dither frequency [Hz]: the fastest whose period is a whole number >= 4 of control steps at
    1 kHz, well above the pad's resonance on its contact spring. A real hand would need a torque
    (current) loop well above it: assumed, not checked."""
    gain: float = 4.0
    """A_j = gain · max(τ_fm,j, τ_fp,j): above 1 so that the joint breaks away on every half period."""
    cap: float = 0.6
    """A_j <= cap · τ_max,j (keeps room for the holding torque below the saturation)."""
    floor: float = 0.2
    """A_j >= floor · τ_max,j: at least the largest friction the hand is specified for (20 %), so that
    light friction is dithered hard enough too (0: a joint without friction is not dithered)."""


class Trials(NamedTuple):
    """Per-trial, per-finger random plant parameters, all with leading axes (T, 4)."""

    tau_fm: np.ndarray  #: (T, 4, 4) largest friction in the negative joint direction (>= 0)
    tau_fp: np.ndarray  #: (T, 4, 4) largest friction in the positive joint direction (>= 0)
    k_n: np.ndarray  #: (T, 4) normal contact stiffness [N/m]
    k_t: np.ndarray  #: (T, 4) tangential contact stiffness [N/m]


class SimResult(NamedTuple):
    """Outcome of :func:`simulate` (numpy arrays; T trials, 4 fingers, S control steps).

    In mode "dither" the final forces and errors are averages over the last dither period."""

    settle_s: np.ndarray  #: (T,) time after which ‖f̂ - f_d‖ <= 5 % ‖f_d‖ for all fingers (= duration if never)
    settle_true_s: np.ndarray  #: (T,) the same for the true contact force
    f_hat_tracking_err_rel: (
        np.ndarray
    )  #: (T, 4) final ‖f̂ - f_d‖ / ‖f_d‖: the estimate (the controlled force) against f_d
    f_tracking_err_rel: np.ndarray  #: (T, 4) final ‖f - f_d‖ / ‖f_d‖: the true contact force against f_d
    estimation_err_rel: np.ndarray  #: (T, 4) final ‖f̂ - f‖ / ‖f_d‖: the estimate against the true force
    estimation_bound_rel: (
        np.ndarray
    )  #: (T, 4) ‖|(Jᵀ)⁺| w‖ / ‖f_d‖ at the final pose (a priori bound on estimation_err_rel)
    f_final: np.ndarray  #: (T, 4, 3) final true contact force [N] (Σ_i0)
    f_hat_final: np.ndarray  #: (T, 4, 3) final estimate [N]
    tau_final: np.ndarray  #: (T, 4, 4) final commanded (saturated) torque
    tau_f_final: np.ndarray  #: (T, 4, 4) final friction torque τ_f
    q_final: np.ndarray  #: (T, 4, 4) final q2..q5
    qdot_final: np.ndarray  #: (T, 4, 4) final joint velocities
    saturated_share: np.ndarray  #: (T,) share of steps with some torque at its limit
    t: np.ndarray  #: (S,) time of each control step [s]
    trace_f: np.ndarray  #: (S, 4, 3) true force of trial ``trace_trial`` per step
    trace_f_hat: np.ndarray  #: (S, 4, 3) its estimate per step (the controlled, filtered f̂)
    mode: str = "paper"  #: "paper" or "dither"
    ripple_rel: np.ndarray | None = (
        None  #: (T, 4) ‖max_t f - min_t f‖ / ‖f_d‖ over the last second (componentwise peak-to-peak)
    )
    tau_f_avg_final: np.ndarray | None = (
        None  #: (T, 4, 4) friction τ_f averaged over the last averaging window (one dither period; paper: last step)
    )
    trace_f_avg: np.ndarray | None = None  #: (S, 4, 3) the true force of trial ``trace_trial`` averaged over the window


def joint_inertia(hand: Hand, i: int, q, rotor=I_ROTOR):
    """Diagonal joint inertia (…, 4) of joints 2..5 at q (…, 5): m_tip |J_j|² + I_rot,j (see module doc)."""
    F = _finger_i(hand, i)
    J = _jacobian(F, jnp.asarray(q))[..., 1:]
    m_tip = jnp.sum(hand.link_mass[i])
    return m_tip * jnp.sum(J * J, axis=-2) + jnp.asarray(rotor)


def force_gain_shape(hand: Hand, i: int, q, M, gains: ControlGains) -> jax.Array:
    """C_f (3, 3) = (S/k_ref + I)⁻¹ with S = (Jᵀ)⁺ K_p (dg/dp) at the contact joints q (5,).

    S is the stiffness that the force *estimate* sees when every joint sticks: moving p_d by δp
    moves q_d by (dg/dp) δp, the PID answers with δτ = K_p δq_d and the estimate moves by
    (Jᵀ)⁺ δτ. Where a finger's Jacobian is nearly singular (a small singular value σ of J, e.g.
    finger 2 of Example 3) S grows like K_p/σ² and an unshaped force loop goes unstable as soon
    as a joint sticks; C_f scales the gains down in those directions
    and leaves them alone (C_f ≈ I) where S << k_ref. M : (4,) joint inertia (for K_p).
    """
    F = _finger_i(hand, i)
    q = jnp.asarray(q)
    J = _jacobian(F, q)[:, 1:]
    G = jax.jacfwd(lambda p: _ik34(F, p, q[2] + q[3], q[0], q[1:])[0])(_fk(F, q))  # (4, 3)
    S = _pinv_JT(J) @ (jnp.asarray(M)[:, None] * gains.omega_p**2 * G)
    return jnp.linalg.inv(S / gains.k_ref + jnp.eye(3))


def random_trials(n: int, seed: int = 0, friction_share: float = 0.2, hand: Hand | None = None,
                  k_n_range=(1e4, 1e5), k_t_ratio=(0.5, 1.0)) -> Trials:  # fmt: skip
    """``n`` random plants: friction bounds uniform in [0, friction_share·τ_max] per finger, joint
    and direction; k_n log-uniform in ``k_n_range`` [N/m]; k_t = k_n·U(k_t_ratio)."""
    if n < 1:
        raise ValueError(f"trials: must be >= 1, got {n}")
    if not 0 <= friction_share < 1:
        raise ValueError(f"friction_share: must be in [0, 1), got {friction_share}")
    if hand is None:
        from jaxgrasp.hand import paper_hand

        hand = paper_hand()
    rng = np.random.default_rng(seed)
    tmax = np.asarray(hand.tau_max)[None]
    fm = rng.uniform(0, friction_share, (n, N_FINGERS, 4)) * tmax
    fp = rng.uniform(0, friction_share, (n, N_FINGERS, 4)) * tmax
    k_n = np.exp(rng.uniform(np.log(k_n_range[0]), np.log(k_n_range[1]), (n, N_FINGERS)))
    k_t = k_n * rng.uniform(*k_t_ratio, (n, N_FINGERS))
    return Trials(fm, fp, k_n, k_t)


def _contact(p, p0, n, k_n, k_t, mu):
    d = p - p0
    dn = jnp.dot(d, n)
    fn = k_n * jnp.maximum(dn, 0.0)
    dt_ = d - dn * n
    ft = k_t * dt_
    ftn = _safe_norm(ft)
    cap = mu * fn
    scale = jnp.where(ftn > cap, cap / jnp.where(ftn > 0, ftn, 1.0), 1.0)
    return fn * n + scale * ft


class _Plant(NamedTuple):
    """One finger in one trial: constants of the scan (leading axes (T, 4) when batched)."""

    F: _Finger
    q1: jax.Array  # () fixed prismatic joint
    q0: jax.Array  # (4,) contact joints q2..q5
    p0: jax.Array  # (3,) contact point = FK(q0)
    n: jax.Array  # (3,) inward contact normal
    f_d: jax.Array  # (3,) force reference
    M: jax.Array  # (4,) diagonal joint inertia
    C_f: jax.Array  # (3, 3) direction shaping of the force gains (K_f = K_f,scalar · C_f)
    tau_fm: jax.Array  # (4,)
    tau_fp: jax.Array  # (4,)
    k_n: jax.Array  # ()
    k_t: jax.Array  # ()
    mu: jax.Array  # ()


class _State(NamedTuple):
    q: jax.Array  # (4,) q2..q5
    qd: jax.Array  # (4,)
    tau: jax.Array  # (4,) last commanded (saturated) torque
    e_int: jax.Array  # (4,) ∫(q - q_d) dt of (49)
    ef_int: jax.Array  # (3,) ∫(f̂ - f_d) dt of (50)
    tau_f: jax.Array  # (4,) friction in the last physics step
    f: jax.Array  # (3,) true contact force at the start of the last step
    f_hat: jax.Array  # (3,) estimate at the start of the last step
    bad_e: jax.Array  # () last time ‖f̂ - f_d‖ > tol ‖f_d‖
    bad_t: jax.Array  # () the same for the true force
    n_sat: jax.Array  # () steps with a saturated torque
    buf_fr: jax.Array  # (N, 3) the raw estimate of the last N steps (N: the averaging window; 1 in mode paper)
    buf_f: jax.Array  # (N, 3) the true force of the last N steps
    buf_tf: jax.Array  # (N, 4) the friction of the last N steps (mean over the physics sub-steps)
    f_max: jax.Array  # (3,) componentwise max of the true force over the last second
    f_min: jax.Array  # (3,) componentwise min


def _full(P: _Plant, q):
    return jnp.concatenate([P.q1[None], q])


def _init_state(P: _Plant, n_avg: int = 1) -> _State:
    z3, z4, z = jnp.zeros(3), jnp.zeros(4), jnp.asarray(0.0)
    big = jnp.full(3, jnp.inf)
    return _State(P.q0, z4, z4, z4, z3, z4, z3, z3, z, z, z, jnp.zeros((n_avg, 3)), jnp.zeros((n_avg, 3)),
                  jnp.zeros((n_avg, 4)), -big, big)  # fmt: skip


def dither_amplitude(d: Dither, tau_fm, tau_fp, tau_max):
    """A (…, 4): the dither amplitude per joint, gain · max(τ_fm, τ_fp), at least floor · τ_max and at
    most cap · τ_max; tau_fm, tau_fp, tau_max (…, 4) broadcast (numpy or jax arrays)."""
    xp = jnp if not is_concrete(tau_fm, tau_fp, tau_max) else np
    return xp.minimum(xp.maximum(d.gain * xp.maximum(tau_fm, tau_fp), d.floor * tau_max), d.cap * tau_max)


def _step(P: _Plant, g: ControlGains, s: _State, t, dither: Dither | None = None, t_rip: float = 0.0) -> _State:
    """One control period of (49)-(50) followed by ``g.substeps`` physics steps (one finger).

    ``dither`` None is the paper's controller. With a :class:`Dither` the torque gets the dither
    added before the saturation, and the force loop and the settling test use averages over one
    dither period (N = 1/(hz·dt) steps): f̂ = low-pass(mean of the last N raw estimates), and
    the true force's mean of the last N steps."""
    F = P.F
    Kp = P.M * g.omega_p**2
    Kv = 2 * g.zeta * P.M * g.omega_p
    Ki = Kp * g.omega_p / g.ki_ratio
    h = g.dt / g.substeps
    J = _jacobian(F, _full(P, s.q))[:, 1:]
    f_raw = _estimate(J, s.tau, P.tau_fm, P.tau_fp)  # (47)-(48) with the torque applied last period
    a = g.dt / (g.T_f + g.dt)
    f_true = _contact(_fk(F, _full(P, s.q)), P.p0, P.n, P.k_n, P.k_t, P.mu)
    n_avg = s.buf_fr.shape[0]
    k = jnp.round(t / g.dt).astype(jnp.int32) % n_avg
    buf_fr = jnp.where(t > 0, s.buf_fr.at[k].set(f_raw), jnp.broadcast_to(f_raw, s.buf_fr.shape))
    buf_f = s.buf_f.at[k].set(f_true)
    if dither is None:
        f_in, f_chk = f_raw, f_true
    else:  # the averages over one dither period: the dither and its sliding friction cancel in them
        f_in, f_chk = jnp.mean(buf_fr, axis=0), jnp.mean(buf_f, axis=0)
    f_hat = jnp.where(t > 0, s.f_hat + a * (f_in - s.f_hat), f_in)
    ef = f_hat - P.f_d
    ef_int = s.ef_int + ef * g.dt
    p_d = P.p0 - P.C_f @ (g.K_fp * ef + g.K_fi * ef_int)  # (50)
    q_d, _ = _ik34(F, p_d, P.q0[1] + P.q0[2], P.q1, P.q0)
    e = s.q - q_d
    e = e.at[:3].set(_wrap(e[:3]))
    raw = -Kp * e - Kv * s.qd - Ki * s.e_int  # (49), q̇_d = 0
    if dither is not None:
        raw = raw + dither_amplitude(dither, P.tau_fm, P.tau_fp, F.tau_max) * jnp.sin(2 * jnp.pi * dither.hz * t)
    tau = jnp.clip(raw, -F.tau_max, F.tau_max)
    sat = raw != tau
    # anti-windup: freeze the integral where the torque is saturated and the error pushes it further
    e_int = jnp.where(sat & (jnp.sign(e) == -jnp.sign(raw)), s.e_int, s.e_int + e * g.dt)

    def physics(c, _):
        q, qd, _ = c
        Jq = _jacobian(F, _full(P, q))[:, 1:]
        fc = _contact(_fk(F, _full(P, q)), P.p0, P.n, P.k_n, P.k_t, P.mu)
        u = tau - Jq.T @ fc
        tau_f = jnp.clip(-(u + P.M * qd / h), -P.tau_fm, P.tau_fp)  # implicit Coulomb/stiction in Υ
        qd = qd + h * (u + tau_f) / P.M
        return (q + h * qd, qd, tau_f), tau_f

    (q, qd, tau_f), tfs = jax.lax.scan(physics, (s.q, s.qd, s.tau_f), None, length=g.substeps)
    fdn = _safe_norm(P.f_d)
    bad_e = jnp.where(_safe_norm(ef) > SETTLE_TOL * fdn, t, s.bad_e)
    bad_t = jnp.where(_safe_norm(f_chk - P.f_d) > SETTLE_TOL * fdn, t, s.bad_t)
    rip = t >= t_rip
    f_max = jnp.where(rip, jnp.maximum(s.f_max, f_true), s.f_max)
    f_min = jnp.where(rip, jnp.minimum(s.f_min, f_true), s.f_min)
    return _State(q, qd, tau, e_int, ef_int, tau_f, f_true, f_hat, bad_e, bad_t, s.n_sat + jnp.any(sat).astype(jnp.float64),
                  buf_fr, buf_f, s.buf_tf.at[k].set(jnp.mean(tfs, axis=0)), f_max, f_min)  # fmt: skip


def _n_avg(gains: ControlGains, dither: Dither | None) -> int:
    """Steps per averaging window: one dither period (an integer number of control steps), 1 without dither."""
    if dither is None:
        return 1
    n = 1.0 / (dither.hz * gains.dt)
    if dither.hz <= 0 or abs(n - round(n)) > 1e-9 or round(n) < 4:
        raise ValueError(
            f"dither.hz: the period must be a whole number >= 4 of control steps of {gains.dt} s, got {dither.hz} Hz"
        )
    return round(n)


def _sim_core(P: _Plant, gains: ControlGains, steps: int, trace_trial: int, dither: Dither | None = None):
    """P with leading axes (T, 4): vmap over trials and fingers inside one scan over time."""
    n_avg = _n_avg(gains, dither)
    t_rip = (steps - min(steps, round(1.0 / gains.dt))) * gains.dt - 0.5 * gains.dt  # the last second
    one = lambda P_, g_, s_, t_: _step(P_, g_, s_, t_, dither, t_rip)
    step = jax.vmap(jax.vmap(one, in_axes=(0, None, 0, None)), in_axes=(0, None, 0, None))

    def body(s, t):
        s = step(P, gains, s, t)
        return s, (s.f[trace_trial], s.f_hat[trace_trial], jnp.mean(s.buf_f[trace_trial], axis=-2))

    s0 = jax.vmap(jax.vmap(lambda p: _init_state(p, n_avg)))(P)
    s, (tr_f, tr_fh, tr_fa) = jax.lax.scan(body, s0, jnp.arange(steps, dtype=jnp.float64) * gains.dt)
    # the state after the last step: true force, estimate (with the last torque) and the bound there
    full = jnp.concatenate([P.q1[..., None], s.q], axis=-1)
    J = jax.vmap(jax.vmap(lambda F, q: _jacobian(F, q)[:, 1:]))(P.F, full)
    f_end = jax.vmap(jax.vmap(lambda F, q, p0, n, kn, kt, mu: _contact(_fk(F, q), p0, n, kn, kt, mu)))(
        P.F, full, P.p0, P.n, P.k_n, P.k_t, P.mu
    )
    fh_end = _estimate(J, s.tau, P.tau_fm, P.tau_fp)
    tf_avg = s.tau_f
    if dither is not None:  # the period averages (the buffers hold exactly the last period)
        f_end, tf_avg = jnp.mean(s.buf_f, axis=-2), jnp.mean(s.buf_tf, axis=-2)
        fh_end = jnp.mean(s.buf_fr, axis=-2)
    return {
        "bad_e": s.bad_e, "bad_t": s.bad_t, "n_sat": s.n_sat, "q": s.q, "qd": s.qd, "tau": s.tau, "tau_f": s.tau_f,
        "f_end": f_end, "fh_end": fh_end, "bound": _bound(J, P.tau_fm, P.tau_fp),
        "trace_f": tr_f, "trace_fh": tr_fh, "trace_fa": tr_fa, "f_max": s.f_max, "f_min": s.f_min, "tf_avg": tf_avg,
    }  # fmt: skip


_sim_jit = jax.jit(_sim_core, static_argnames=("gains", "steps", "trace_trial", "dither"))

#: The controllers of :func:`simulate`.
MODES = ("paper", "dither")


def simulate(hand: Hand, joints, f_d_hand, normals_hand, trials: Trials, mu: float = 1.0, duration_s: float = 10.0,
             gains: ControlGains | None = None, trace_trial: int = 0, rotor=I_ROTOR, mode: str = "paper",
             dither: Dither | None = None) -> SimResult:  # fmt: skip
    """Simulate the controller (49)-(50) squeezing a fixed compliant object with all four fingers.

    hand : the hand; joints : (4, 5) the grasp's joints at first contact (q⁰, with the fixed q1);
    f_d_hand : (4, 3) the force references f_d [N] in Σ_h (the grasp's optimal forces);
    normals_hand : (4, 3) inward contact normals n in Σ_h (any length > 0);
    trials : :class:`Trials` with T draws (friction bounds, contact stiffness);
    mu : pad friction (caps the tangential spring); duration_s : simulated time (the paper
    waits 10 s before lifting); gains : :class:`ControlGains` (default ``ControlGains()``; static: a new value recompiles);
    trace_trial : the trial whose forces are recorded at every step;
    mode : "paper" (the paper's controller (49)-(50), the default) or "dither" (the same with a
    torque dither and period averages, see the module docstring); dither : :class:`Dither`
    (default ``Dither()``; only with mode "dither"; static); rotor : (4,) reflected rotor inertia
    of joints 2..5 (:data:`I_ROTOR`).

    All T × 4 finger simulations run in one jitted ``lax.scan`` (vmap over trials and fingers).
    Returns :class:`SimResult`; forces there are in each finger's Σ_i0.
    """
    gains = ControlGains() if gains is None else gains
    if mode not in MODES:
        raise ValueError(f"mode: expected one of {MODES}, got {mode!r}")
    if dither is not None and mode != "dither":
        raise ValueError("dither: only with mode='dither'")
    dither = (Dither() if dither is None else dither) if mode == "dither" else None
    _n_avg(gains, dither)
    joints = as_float_array("joints", joints, (N_FINGERS, 5), batch=False)
    f_d_hand = as_float_array("f_d_hand", f_d_hand, (N_FINGERS, 3), batch=False)
    normals_hand = as_float_array("normals_hand", normals_hand, (N_FINGERS, 3), batch=False)
    check_nonzero("normals_hand", normals_hand, "normal")
    check_nonzero("f_d_hand", f_d_hand, "force reference (every finger needs one)", tol=1e-9)
    if duration_s <= 0 or not np.isfinite(duration_s):
        raise ValueError(f"duration_s: must be > 0, got {duration_s}")
    T = trials.k_n.shape[0]
    if not 0 <= trace_trial < T:
        raise ValueError(f"trace_trial: must be in 0..{T - 1}, got {trace_trial}")
    R = np.asarray(hand.R_h_i0)
    f_d = np.einsum("iba,ib->ia", R, f_d_hand)  # Σ_h -> Σ_i0: R_h_i0ᵀ f
    n = np.einsum("iba,ib->ia", R, normals_hand)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    Fs = _finger_stack(hand)
    q = jnp.asarray(joints)
    p0 = jax.vmap(_fk)(Fs, q)
    M = jnp.stack([joint_inertia(hand, i, q[i], rotor) for i in range(N_FINGERS)])
    C_f = jnp.stack([force_gain_shape(hand, i, joints[i], M[i], gains) for i in range(N_FINGERS)])
    TF = (T, N_FINGERS)
    bc = lambda x: jnp.broadcast_to(jnp.asarray(x), TF + jnp.shape(x)[1:])
    P = _Plant(
        F=jax.tree_util.tree_map(bc, Fs), q1=bc(q[:, 0]), q0=bc(q[:, 1:]), p0=bc(p0), n=bc(n), f_d=bc(f_d), M=bc(M), C_f=bc(C_f),
        tau_fm=jnp.asarray(trials.tau_fm), tau_fp=jnp.asarray(trials.tau_fp), k_n=jnp.asarray(trials.k_n),
        k_t=jnp.asarray(trials.k_t), mu=jnp.full(TF, float(mu)),
    )  # fmt: skip
    steps = round(duration_s / gains.dt)
    o = {
        k: np.asarray(v)
        for k, v in _sim_jit(P, gains=gains, steps=steps, trace_trial=int(trace_trial), dither=dither).items()
    }
    fdn = np.linalg.norm(f_d, axis=-1)[None]
    dt = gains.dt
    return SimResult(
        settle_s=np.max(o["bad_e"], axis=1) + dt,
        settle_true_s=np.max(o["bad_t"], axis=1) + dt,
        f_hat_tracking_err_rel=np.linalg.norm(o["fh_end"] - f_d[None], axis=-1) / fdn,
        f_tracking_err_rel=np.linalg.norm(o["f_end"] - f_d[None], axis=-1) / fdn,
        estimation_err_rel=np.linalg.norm(o["fh_end"] - o["f_end"], axis=-1) / fdn,
        estimation_bound_rel=np.linalg.norm(o["bound"], axis=-1) / fdn,
        f_final=o["f_end"],
        f_hat_final=o["fh_end"],
        tau_final=o["tau"],
        tau_f_final=o["tau_f"],
        q_final=o["q"],
        qdot_final=o["qd"],
        saturated_share=np.max(o["n_sat"], axis=1) / steps,
        t=np.arange(steps) * dt,
        trace_f=o["trace_f"],
        trace_f_hat=o["trace_fh"],
        mode=mode,
        ripple_rel=np.linalg.norm(o["f_max"] - o["f_min"], axis=-1) / fdn,
        tau_f_avg_final=o["tf_avg"],
        trace_f_avg=o["trace_fa"],
    )
