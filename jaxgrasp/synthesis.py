"""Grasp synthesis: the paper's problem (24), solved as (44) and (45) by turns (Sec. 3.4), and past it.

Given an object as a point set 𝒞 in Σ_m (points with inward normals), its mass and friction,
and one or more approach orientations R_hm (Σ_m → Σ_h), find grasps that maximize the
max–min margin V* (34)-(36):

* **(44)** over x = (p_m,x, p_m,z, q11, q21) at fixed contacts: projected-gradient ascent in
  the object area (32) (:mod:`jaxgrasp.reach`). The gradient is the envelope theorem on the
  force LP: with the optimal forces f and the duals z of the normalized rows (Σz = 1),
  ∂V*/∂x = Σ_r z_r ∂/∂x[(b_r(x) - a_r(x)·f)/||a_r(x)||]: the rows' dependence on x (IK →
  Jacobian → joint-torque facets, at the grasp's IK branches) is differentiated by JAX, the
  LP is not. The equalities do not contribute: translating the object leaves the set
  {f : A_e f = b_e} unchanged. The step is projected exactly
  (:func:`jaxgrasp.qp.project_polytope`) onto the product set β of the rectangles that hold
  the current contacts (re-chosen every step, the one with the longest run along the
  gradient), then the exact IK is re-checked and the step is accepted only when V*
  does not decrease (backtracking otherwise): every iterate is feasible and V is monotone.
  Multi-start: a grid of starts is evaluated as one batch; the best few are optimized as a batch.
* **(45)** over the contacts at fixed x: for each finger, up to ``n_single`` points of 𝒞
  within ``r_contact`` of its current contact (the current one included); every combination
  of the first ``n_candidates`` of them, and every move of one finger to any of them, is
  evaluated as one batch of LPs (each with its IK-branch combinations). The current
  combination is in the batch, so V never decreases.
* Rounds of (44) and (45) alternate until V improves by less than ``tol_N``. With several
  approach orientations, their rounds run side by side (each batch holds the starts of every
  orientation still improving); each orientation stops where it would stop alone.
* **Past the paper** (its Sec. 6 names the fixed orientation and height as limitations): the
  starts also range over p_m,y (the height along the approach axis) and a rotation ψ of the
  object about the approach axis Y_h, and the caller passes any number of approach
  orientations (the pipeline passes the part's stable resting poses).

Everything is SI and in the paper's frames; the result records carry what docs/contracts.md's grasp
record needs. The LPs go through :func:`jaxgrasp.solve_margin` (certified simplex); the
ellipsoid and the exact resistance are computed for the returned grasps only.
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxgrasp import _batch, reach
from jaxgrasp import collision as CL
from jaxgrasp._jax import NO_YNN
from jaxgrasp._validate import as_float_array, check_K
from jaxgrasp.ellipsoid import disturbance_ellipsoid
from jaxgrasp.equilibrium import equilibrium_np
from jaxgrasp.grasp import best_combination, branch_combinations, branch_constraints, finger_constraints
from jaxgrasp.hand import Hand
from jaxgrasp.lp import disturbance_resistance, solve_margin
from jaxgrasp.polyhedron import DEFAULT_MODE, check_mode
from jaxgrasp.qp import project_polytope

G_MS2 = 9.81
GRAVITY_H = np.array([0.0, 1.0, 0.0])  #: gravity direction in Σ_h: the fingers point down (+Y_h)


# ----------------------------------------------------------------------------------------
# Inputs and outputs


@dataclasses.dataclass(frozen=True)
class ObjectModel:
    """An object to grasp, in its own frame Σ_m (origin at the centre of mass).

    points  : (P, 3) float, the point set 𝒞 [m], P >= 4
    normals : (P, 3) float, unit inward normals (the finger pushes along +n)
    mass_kg : float > 0;  mu : float > 0 friction between the pads and the part
    name    : label used in error messages
    """

    points: np.ndarray
    normals: np.ndarray
    mass_kg: float
    mu: float
    name: str = "object"

    def __post_init__(self):
        P = as_float_array(f"{self.name}: points", self.points, (3,))
        N = as_float_array(f"{self.name}: normals", self.normals, (3,))
        if P.ndim != 2 or P.shape[0] < 4:
            raise ValueError(f"{self.name}: points: need a point set (P, 3) with P >= 4, got shape {P.shape}")
        if N.shape != P.shape:
            raise ValueError(f"{self.name}: normals: shape {N.shape} does not match points {P.shape}")
        nrm = np.linalg.norm(N, axis=1)
        if (nrm < 1e-6).any():
            raise ValueError(f"{self.name}: normals: zero-length normal at point {int(np.argmax(nrm < 1e-6))}")
        if not (np.isfinite(self.mass_kg) and self.mass_kg > 0):
            raise ValueError(f"{self.name}: mass_kg: must be > 0, got {self.mass_kg!r}")
        if not (np.isfinite(self.mu) and self.mu > 0):
            raise ValueError(f"{self.name}: mu: friction coefficient must be > 0, got {self.mu!r}")
        object.__setattr__(self, "points", P)
        object.__setattr__(self, "normals", N / nrm[:, None])


@dataclasses.dataclass(frozen=True)
class SynthesisOptions:
    """Knobs of :func:`synthesize` (defaults are the ones measured in bench/README.md)."""

    K: int = 8  #: friction-cone edges
    mode: str = DEFAULT_MODE  #: polyhedron (jaxgrasp.polyhedron.MODES): "hull", "printed" or "exact"
    grid_xz: tuple = (-0.015, -0.0075, 0.0, 0.0075, 0.015)  #: start offsets of p_m,x and p_m,z [m]
    grid_qs: tuple = (0.0, 0.02, 0.04, 0.06)  #: start values of q11 and q21 [m]
    grid_y: tuple = (-0.01, 0.0, 0.01)  #: start offsets of p_m,y [m] (past the paper)
    grid_psi: tuple = (-0.1745, 0.0, 0.1745)  #: rotations about Y_h [rad] (past the paper)
    n_starts: int = 6  #: best starts optimized by projected gradient
    pg_iters: int = 25  #: projected-gradient iterations per round
    pg_step_m: float = 0.004  #: first step length [m] in x
    pg_min_step_m: float = 5e-5  #: stop when the step is shorter [m]
    r_contact: float = 0.015  #: search radius r_ci of (33) [m]
    n_candidates: int = 6  #: candidate points per finger whose k⁴ combinations a round of (45) tries
    n_single: int = 40  #: candidate points per finger a round of (45) also tries one finger at a time
    rounds: int = 4  #: at most this many (44)/(45) rounds
    tol_N: float = 1e-3  #: stop the rounds when V improves by less [N]
    n_results: int = 5  #: grasps returned per orientation
    reach_half_width: float = 0.06  #: raster half-width around a contact [m]
    reach_step: float = 0.001  #: raster step [m]

    def __post_init__(self):
        check_K(self.K)
        check_mode(self.mode)
        for name in ("n_starts", "pg_iters", "n_candidates", "n_single", "rounds", "n_results"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name}: must be >= 1, got {getattr(self, name)!r}")


class Grasp(NamedTuple):
    """One synthesized grasp (SI, Σ_h unless named otherwise)."""

    contact_idx: np.ndarray  #: (4,) indices into the object's point set
    contacts_m: np.ndarray  #: (4, 3) contacts in Σ_m [m]
    normals_m: np.ndarray  #: (4, 3) inward normals in Σ_m
    R_hm: np.ndarray  #: (3, 3) object orientation: x_h = R_hm x_m + p_m
    p_m: np.ndarray  #: (3,) object position (centre of mass) in Σ_h [m]
    q_s: np.ndarray  #: (2,) prismatic joints q11, q21 [m]
    joints: np.ndarray  #: (4, 5) every finger's joints from IK [m, rad]
    branches: np.ndarray  #: (4,) IK branch per finger
    forces_h: np.ndarray  #: (4, 3) finger forces in Σ_h [N]
    torques: np.ndarray  #: (4, 4) τ = Jᵀf, joints 2..5 [N·m, N]
    margin: float  #: V* = d_min [N]
    sigma: np.ndarray  #: (3,) singular values of G⁺A_e
    xi: float  #: ξ = d_min·σ_min [N]
    resist_min: float  #: exact disturbance resistance, min over 26 directions [N]
    converged: bool  #: the LP was certified
    status: str  #: "optimal" or the reason it is not
    orientation: int  #: index of the approach orientation it came from
    mg_h: np.ndarray  #: (3,) m·g in Σ_h [N]

    def record(self) -> dict:
        """The grasp in the record form of docs/contracts.md ("The grasp record") (without part_id, stable_pose, rank)."""
        return {
            "quality": {
                "margin_N": self.margin,
                "xi_N": self.xi,
                "sigma": self.sigma.tolist(),
                "resist_min_N": self.resist_min,
            },
            "object_in_hand": {"position_m": self.p_m.tolist(), "rotation": self.R_hm.tolist()},
            "gravity_hand_N": self.mg_h.tolist(),
            "prismatic_m": self.q_s.tolist(),
            "fingers": [
                {
                    "contact_part_m": self.contacts_m[i].tolist(),
                    "normal_part": self.normals_m[i].tolist(),
                    "force_hand_N": self.forces_h[i].tolist(),
                    "joints": self.joints[i].tolist(),
                    "torques_Nm": self.torques[i].tolist(),
                }
                for i in range(4)
            ],
            "solver_status": self.status,
        }


class SynthesisResult(NamedTuple):
    grasps: list  #: ranked :class:`Grasp` (best V first), over all orientations
    reason: str  #: "" or why nothing (or less than asked) came back
    #: grasps evaluated (LPs solved), seconds per stage, mode, K, and the best V after each
    #: stage per orientation ("history", and "history_by_orientation" keyed by orientation), and with a
    #: collision check how the reachable-area raster pairs were decided ("raster_pairs")
    stats: dict


# ----------------------------------------------------------------------------------------
# Batched evaluation of configurations: IK branches → polyhedra → LPs → best branch combination


@functools.cache
def _fc_batch(K: int, mode: str):
    """finger_constraints (every IK branch) over a batch with a per-row μ: the synthesis (one
    μ, repeated) and the robust metric's rows (:func:`jaxgrasp.robust.evaluate_rows`, one μ
    each) share its programs."""
    return jax.jit(
        jax.vmap(
            lambda hand, c, n, qs, mu: _fc_one(hand, c, n, qs, mu, K=K, mode=mode),
            in_axes=(None, 0, 0, 0, 0),
        )
    )


# One configuration, jitted for the batch's vmap: traced once per process and (K, mode), not
# once per slice size (tracing is paid in every process, warm cache or not).
_fc_one = jax.jit(finger_constraints, static_argnames=("K", "mode"))


class _Eval(NamedTuple):
    margin: np.ndarray  # (C,) best V* (-inf: unreachable or no admissible force)
    branches: np.ndarray  # (C, 4)
    forces: np.ndarray  # (C, 4, 3)
    duals: np.ndarray  # (C, 4, R)
    converged: np.ndarray  # (C,)
    joints: np.ndarray  # (C, 4, 5)
    JT: np.ndarray  # (C, 4, 4, 3)
    reachable: np.ndarray  # (C,) every finger has a valid IK branch
    n_lps: int


#: finger_constraints batches: slices of FC_SLICE, padded to FC_MIN or FC_SLICE configurations
#: (two programs per (K, mode); 3,000 candidates are six slices instead of one 4,096 batch).
#: Two sizes, not the ×4 ladder: each size is a program that takes seconds to compile, and
#: few of the batch's calls fall between the two (bench/README.md, "Fewer batch sizes for the
#: cheap kernels").
FC_MIN = 32
FC_SLICE = 512


def _constraints(hand: Hand, contacts_h, normals_h, q_s, mu, K: int, mode: str):
    """finger_constraints of C configurations (contacts_h, normals_h (C, 4, 3), q_s (C, 2),
    mu a scalar or (C,)) as numpy, sliced and bucketed so that shapes repeat."""
    args = [np.asarray(a, float) for a in (contacts_h, normals_h, q_s)]
    mu_rows = np.broadcast_to(np.asarray(mu, float), (len(args[0]),))
    return _batch.sliced(functools.partial(_fc_batch(K, mode), hand), args + [mu_rows], FC_MIN, FC_SLICE, growth=16)


def finger_constraints_batch(hand: Hand, contacts_h, normals_h, q_s, mu, K: int = 8, mode: str = DEFAULT_MODE):
    """:func:`jaxgrasp.finger_constraints` of C configurations (contacts_h, normals_h (C, 4, 3),
    q_s (C, 2), mu a scalar or (C,)), as numpy, with the synthesis's compiled programs (a
    caller evaluating a few configurations compiles nothing of its own)."""
    return _constraints(hand, contacts_h, normals_h, q_s, mu, K, check_mode(mode))


def _collision_free(hand: Hand, fc, R_hm, p_m, collision):
    """The IK mask of ``fc`` narrowed to collision-free branches (a separate call: it is timed)."""
    return CL.narrow_valid(hand, fc, R_hm, p_m, collision)


@functools.cache
def _fc_clear_batch(K: int, mode: str):
    """:func:`_fc_batch` with the IK mask narrowed to collision-free branches in the same
    program (:func:`jaxgrasp.collision.clear_branches`): the part's orientation R_hm and
    position p_m per row, the scene and margin shared."""

    def one(hand, c, n, qs, mu, R_hm, p_m, scene, margin):
        fc = _fc_one(hand, c, n, qs, mu, K=K, mode=mode)
        return fc._replace(valid=CL.clear_branches(hand, fc.q, fc.valid, R_hm, p_m, scene, margin))

    # Without YNN fusions: with them the lookups' gathers are loops of their own, and the
    # check costs as much as the rest of the program (bench/bench_ynn.py).
    return jax.jit(jax.vmap(one, in_axes=(None, 0, 0, 0, 0, 0, 0, None, None)), compiler_options=NO_YNN)


#: Batches of at most this many configurations are narrowed inside their finger_constraints
#: program (:func:`_fc_clear_batch`, one bucket): the projected gradient evaluates a few trial
#: configurations at a time, hundreds of times per pose, and a clearance kernel call of its
#: own per batch cost more in dispatch than the check itself.
FUSED_MAX = 8


def _constraints_clear(hand: Hand, contacts_h, normals_h, q_s, mu, K: int, mode: str, R_hm, p_m, collision):
    """:func:`_constraints` with the IK mask narrowed to collision-free branches (the same
    mask as :func:`_collision_free` of it): in one program for a batch of at most
    :data:`FUSED_MAX` configurations, else the narrowing after it. R_hm (3, 3) or (C, 3, 3),
    p_m (C, 3)."""
    C = len(contacts_h)
    if C > FUSED_MAX:
        return _collision_free(hand, _constraints(hand, contacts_h, normals_h, q_s, mu, K, mode), R_hm, p_m, collision)
    return _fc_clear_small(hand, contacts_h, normals_h, q_s, mu, K, mode, R_hm, p_m, collision)


def _fc_clear_small(hand: Hand, contacts_h, normals_h, q_s, mu, K: int, mode: str, R_hm, p_m, collision):
    """The one-program path of :func:`_constraints_clear` (a separate call: it is timed)."""
    C = len(contacts_h)
    rows = [np.asarray(a, float) for a in (contacts_h, normals_h, q_s)]
    rows += [np.broadcast_to(np.asarray(mu, float), (C,)), np.broadcast_to(np.asarray(R_hm, float), (C, 3, 3)),
             np.asarray(p_m, float)]  # fmt: skip
    scene, margin = collision.scene, np.float64(collision.margin)
    kernel = _fc_clear_batch(K, mode)
    return _batch.sliced(lambda *a: kernel(hand, *a, scene, margin), rows, FUSED_MAX, FUSED_MAX)


def _solve_rows(fc, pick, contacts_h, p_m, mg, branches=None, max_combos: int = 64) -> _Eval:
    """V* of N grasps whose finger i takes its IK branches and polyhedra from configuration
    ``pick[n, i]`` of ``fc`` (so per-finger results are shared between grasps), each at its
    best IK-branch combination; all combinations of all grasps are one LP batch.

    pick (N, 4) int; contacts_h (N, 4, 3), p_m (N, 3), mg (3,) or (N, 3) in Σ_h; branches (N, 4) fixes
    branches (-1: free).
    """
    N = len(pick)
    fing = np.arange(4)[None, :]
    valid = fc.valid[pick, fing]  # (N, 4, 4)
    if branches is not None:
        br = np.asarray(branches)
        fixed = br >= 0
        sel = np.zeros_like(valid)
        ni, fi = np.nonzero(fixed)
        sel[ni, fi, br[ni, fi]] = True
        valid = np.where(fixed[:, :, None], valid & sel, valid)
    reachable = valid.any(axis=2).all(axis=1)
    owners, combos = branch_combinations(valid, max_combos)
    R = fc.A.shape[3]
    out = _Eval(np.full(N, -np.inf), np.zeros((N, 4), int), np.zeros((N, 4, 3)), np.zeros((N, 4, R)), np.zeros(N, bool),
                np.zeros((N, 4, 5)), np.zeros((N, 4, 4, 3)), reachable, len(owners))  # fmt: skip
    if not len(owners):
        return out
    cfg = pick[owners]  # (L, 4)
    A_f = fc.A[cfg, fing, combos]  # (L, 4, R, 3)
    b_f = fc.b[cfg, fing, combos]
    A_e, b_e = equilibrium_np(  # mg: (3,) or per grasp (N, 3) (the robust samples)
        np.asarray(contacts_h)[owners], np.asarray(p_m)[owners], np.broadcast_to(mg, (N, 3))[owners]
    )
    res = solve_margin(np.asarray(A_e), np.asarray(b_e), A_f, b_f)
    V = np.where(res.converged, res.margin, -np.inf)
    n, first = best_combination(V, owners)
    out.margin[n] = V[first]
    out.branches[n] = combos[first]
    out.forces[n] = res.forces[first]
    out.duals[n] = res.duals[first]
    out.converged[n] = res.converged[first]
    out.joints[n] = fc.q[cfg[first], fing, combos[first]]
    out.JT[n] = fc.JT[cfg[first], fing, combos[first]]
    return out


def evaluate(
    hand: Hand,
    contacts_h,
    normals_h,
    q_s,
    p_m,
    mg,
    mu,
    K=8,
    mode=DEFAULT_MODE,
    branches=None,
    max_combos: int = 64,
    collision: CL.Collision | None = None,
    R_hm=None,
    free=None,
) -> _Eval:
    """V* of C grasp configurations, each at its best IK-branch combination (one LP batch;
    :func:`jaxgrasp.grasp.branch_combinations` and :func:`jaxgrasp.grasp.best_combination`).

    contacts_h, normals_h (C, 4, 3), q_s (C, 2), p_m (C, 3), mg (3,) in Σ_h. ``branches``
    (C, 4) fixes the branches (-1 entries: free). Configurations with more than
    ``max_combos`` valid combinations keep the first ones (in order of branch index).
    collision : with the part's orientations R_hm (C, 3, 3) or (3, 3), a branch that does not
    clear the part and its floor (:mod:`jaxgrasp.collision`) is invalid, like an IK failure.
    free : (C, 4, B) bool, the collision-free branches of these configurations when the caller
    has them already (:func:`jaxgrasp.collision.free_branches`, the candidate screen at the
    same placement): the IK mask is narrowed by it instead of by a new clearance check.
    """
    if free is None and collision is not None:
        fc = _constraints_clear(hand, contacts_h, normals_h, q_s, mu, K, mode, R_hm, p_m, collision)
    else:
        fc = _constraints(hand, contacts_h, normals_h, q_s, mu, K, mode)
        if free is not None:
            fc = fc._replace(valid=np.asarray(fc.valid) & np.asarray(free, bool))
    C = len(contacts_h)
    return _solve_rows(fc, np.repeat(np.arange(C)[:, None], 4, axis=1), contacts_h, p_m, mg, branches, max_combos)


# ----------------------------------------------------------------------------------------
# The gradient of V* in x = (p_m,x, p_m,z, q11, q21) by the envelope theorem


def _weighted_distance(hand, x, p_y, c_m, n_m, R_hm, branches, f, z, mu, K: int, mode: str):
    """Σ_r z_r (b_r - a_r·f)/||a_r|| at x with f, z held fixed (one grasp), the polyhedra those
    of the grasp's IK branches (the other branches' rows have no dual weight)."""
    p_m = jnp.stack([x[0], p_y, x[1]])
    contacts = p_m + c_m @ R_hm.T
    normals = n_m @ R_hm.T
    fc = branch_constraints(hand, contacts, normals, x[2:], mu, branches, K=K, mode=mode)
    A, b = fc.A[:, 0], fc.b[:, 0]  # (4, R, 3), (4, R)
    nrm = jnp.sqrt(jnp.sum(A * A, axis=-1))
    live = (nrm > 0) & jnp.isfinite(b)
    d = jnp.where(
        live, (jnp.where(live, b, 0.0) - jnp.sum(A * f[:, None, :], axis=-1)) / jnp.where(live, nrm, 1.0), 0.0
    )
    return jnp.sum(z * d)


#: The envelope gradient's batches: slices of GRAD_SLICE grasps, each padded to GRAD_SLICE (one
#: program per (K, mode)); the projected gradient steps a few starts at a time.
GRAD_SLICE = 16


@functools.cache
def _grad_batch(K: int, mode: str):
    g = jax.grad(_weighted_distance, argnums=1)
    return jax.jit(
        jax.vmap(lambda hand, *a: g(hand, *a, K=K, mode=mode), in_axes=(None, 0, 0, 0, 0, 0, 0, 0, 0, None)),
        compiler_options=NO_YNN,
    )


def margin_gradient(hand, x, p_y, c_m, n_m, R_hm, branches, forces, duals, mu, K=8, mode=DEFAULT_MODE) -> np.ndarray:
    """∂V*/∂x (C, 4) for C grasps by the envelope theorem (see the module docstring).

    x (C, 4), p_y (C,), c_m, n_m (C, 4, 3) contacts/normals in Σ_m, R_hm (C, 3, 3), branches
    (C, 4), forces (C, 4, 3) and duals (C, 4, R) from :func:`jaxgrasp.solve_margin`.
    """
    a = [np.asarray(v) for v in (x, p_y, c_m, n_m, R_hm, branches, forces, duals)]
    kernel = functools.partial(_grad_batch(K, mode), hand)
    mu = np.float64(mu)  # numpy: jnp.float64 is a program
    return _batch.sliced(lambda *b: kernel(*b, mu), a, GRAD_SLICE, GRAD_SLICE)


# ----------------------------------------------------------------------------------------
# One orientation: starts, (44) projected gradient, (45) contact rounds


def rot_y(psi: float) -> np.ndarray:
    """Rotation by psi about Y_h (the approach axis)."""
    c, s = np.cos(psi), np.sin(psi)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


@dataclasses.dataclass
class _Start:
    idx: np.ndarray  # (4,) contact indices
    R: np.ndarray  # (3, 3)
    p_y: float
    x: np.ndarray  # (4,)
    V: float
    branches: np.ndarray
    forces: np.ndarray
    duals: np.ndarray
    areas: list | None = None
    base: bool = True  # at the caller's orientation and height (the paper's scope)


class _Problem:
    """Shared data of one synthesis call (object, hand, options, counters)."""

    def __init__(self, hand: Hand, obj: ObjectModel, opt: SynthesisOptions, collision=None):
        self.hand, self.obj, self.opt = hand, obj, opt
        self.collision = collision
        self.mg = obj.mass_kg * G_MS2 * GRAVITY_H
        self.q_s_max = np.asarray(hand.q_upper)[:2, 0]
        self.n_evals = 0
        self.times: dict[str, float] = {}
        self.area_cache: dict = {}
        self.neighbours: dict = {}  # (point, k) -> _neighbours
        self.raster_stats: dict = {}

    def place(self, idx, R, p_y, x):
        """Contacts/normals in Σ_h, q_s, p_m for batches: idx (C,4), R (C,3,3), p_y (C,), x (C,4)."""
        c_m = self.obj.points[idx]
        n_m = self.obj.normals[idx]
        p_m = np.stack([x[:, 0], p_y, x[:, 1]], axis=1)
        ch = p_m[:, None, :] + np.einsum("cij,ckj->cki", R, c_m)
        nh = np.einsum("cij,ckj->cki", R, n_m)
        return ch, nh, x[:, 2:], p_m

    def evaluate(self, idx, R, p_y, x, branches=None) -> _Eval:
        ch, nh, qs, pm = self.place(idx, R, p_y, x)
        ev = evaluate(self.hand, ch, nh, qs, pm, self.mg, self.obj.mu, self.opt.K, self.opt.mode, branches,
                      collision=self.collision, R_hm=R)  # fmt: skip
        self.n_evals += ev.n_lps
        return ev

    def constraints(self, ch, nh, qs, R, pm):
        """finger_constraints of a batch, its IK mask narrowed to collision-free branches."""
        if self.collision is None:
            return _constraints(self.hand, ch, nh, qs, self.obj.mu, self.opt.K, self.opt.mode)
        return _constraints_clear(self.hand, ch, nh, qs, self.obj.mu, self.opt.K, self.opt.mode, R, pm, self.collision)

    def rasters(self, jobs: list) -> list:
        """Reachable-area rasters (:class:`jaxgrasp.collision.RasterJob`) whose cells are valid
        when the finger also clears the part (its point c_m at the cell, orientation R) and the
        floor (:func:`jaxgrasp.collision.rasters_valid`)."""
        return CL.rasters_valid(self.hand, jobs, self.collision, self.raster_stats)

    def tick(self, stage: str, t0: float) -> float:
        t = time.perf_counter()
        self.times[stage] = self.times.get(stage, 0.0) + t - t0
        return t


def _areas(pb: _Problem, s: _Start) -> list:
    """The four reachable areas (29) of a start's contacts (:func:`_areas_of` of one start)."""
    return _areas_of(pb, [s])[0]


def _areas_of(pb: _Problem, starts: list[_Start]) -> list[list]:
    """The four reachable areas (29) of each start's contacts.

    A finger's area depends on its contact point, the orientation and the height only (the
    object position just places the raster window), so areas are cached per (finger, point,
    R, p_y) and reused while the cached raster still covers the contact: starts share their
    first contacts, and a single-finger move of (45) changes one area of four. The rasters
    the starts need are built together (with the collision check, one
    :func:`jaxgrasp.collision.rasters_valid` call), in rounds that give each start the area
    it would get if the starts were served one after another: a start whose key another start
    of the round is building waits for that area and reuses it if it covers its contact."""
    ch, nh, _, _ = pb.place(np.stack([s.idx for s in starts]), np.stack([s.R for s in starts]),
                            np.array([s.p_y for s in starts]), np.stack([s.x for s in starts]))  # fmt: skip
    off = [_offsets(pb, s) for s in starts]
    out = [[None] * 4 for _ in starts]
    pending = [(k, i) for k in range(len(starts)) for i in range(4)]
    while pending:
        build, wait = {}, []  # key -> (start, finger) building it; the (start, finger) waiting
        for k, i in pending:
            s = starts[k]
            key = (i, int(s.idx[i]), s.R.tobytes(), float(s.p_y))
            if key in build:  # served after it, as it would be one start after another
                wait.append((k, i))
                continue
            area = pb.area_cache.get(key)
            if area is not None and reach.containing(area, i, s.x, off[k][i]).size:
                out[k][i] = area
            else:
                build[key] = (k, i)
        windows = []
        for k, i in build.values():
            s = starts[k]
            q1 = (s.x[2], s.x[3], 0.0, 0.0)[i]
            windows.append(reach.raster_window(pb.hand, i, ch[k, i], nh[k, i], pb.opt.reach_half_width,
                                               pb.opt.reach_step, q1))  # fmt: skip
        if pb.collision is None:
            valids = [reach.ik_valid(pb.hand, w) for w in windows]
        else:
            jobs = [CL.RasterJob(i, w.X, w.Z, w.y_h, w.n_h, starts[k].R, pb.obj.points[starts[k].idx[i]])
                    for (k, i), w in zip(build.values(), windows)]  # fmt: skip
            valids = pb.rasters(jobs)
        for (key, (k, i)), w, v in zip(build.items(), windows, valids):
            pb.area_cache[key] = out[k][i] = reach.area_from_raster(w, v)
        pending = wait
    return out


def _offsets(pb: _Problem, s: _Start) -> np.ndarray:
    off = pb.obj.points[s.idx] @ s.R.T
    return off[:, [0, 2]]


def _polytope(pb: _Problem, s: _Start, g: np.ndarray):
    """The product set β (32) holding the current contacts, pieces chosen along g."""
    off = _offsets(pb, s)
    choice = []
    for i in range(4):
        inside = reach.containing(s.areas[i], i, s.x, off[i])
        if inside.size == 0:
            return None
        run = reach.ray_length(s.areas[i], i, inside, s.x, g, off[i])
        choice.append(int(inside[np.argmax(run)]))
    return reach.object_area(s.areas, off, choice, pb.q_s_max)


def _gradient_ascent(pb: _Problem, starts: list[_Start]) -> None:
    """Problem (44) for a batch of starts, in place: projected gradient with backtracking."""
    opt = pb.opt
    active = [s for s in starts if np.isfinite(s.V)]
    todo = [s for s in active if s.areas is None]
    if todo:
        for s, areas in zip(todo, _areas_of(pb, todo)):
            s.areas = areas
    step = {id(s): opt.pg_step_m for s in active}
    for _ in range(opt.pg_iters):
        active = [s for s in active if step[id(s)] >= opt.pg_min_step_m]
        if not active:
            break
        g = margin_gradient(pb.hand, np.stack([s.x for s in active]), np.array([s.p_y for s in active]),
                            pb.obj.points[np.stack([s.idx for s in active])], pb.obj.normals[np.stack([s.idx for s in active])],
                            np.stack([s.R for s in active]), np.stack([s.branches for s in active]),
                            np.stack([s.forces for s in active]), np.stack([s.duals for s in active]), pb.obj.mu, opt.K, opt.mode)  # fmt: skip
        trial = []
        for s, gs in zip(active, g):
            gn = np.linalg.norm(gs)
            if not np.isfinite(gn) or gn == 0:
                step[id(s)] = 0.0
                continue
            poly = _polytope(pb, s, gs)
            if poly is None:
                step[id(s)] = 0.0
                continue
            y = project_polytope(s.x + step[id(s)] * gs / gn, *poly, x0=s.x)
            if np.linalg.norm(y - s.x) < 1e-9:
                step[id(s)] = 0.0  # a vertex of the object area: stationary
                continue
            trial.append((s, y))
        if not trial:
            break
        ss = [t[0] for t in trial]
        ev = pb.evaluate(
            np.stack([s.idx for s in ss]),
            np.stack([s.R for s in ss]),
            np.array([s.p_y for s in ss]),
            np.stack([t[1] for t in trial]),
        )
        for k, (s, y) in enumerate(trial):
            if ev.margin[k] > s.V:  # feasible (exact IK valid) and better: accept, lengthen
                s.x, s.V = y, float(ev.margin[k])
                s.branches, s.forces, s.duals = ev.branches[k], ev.forces[k], ev.duals[k]
                step[id(s)] *= 1.5
            else:
                step[id(s)] *= 0.5


def _neighbours(pb: _Problem, centre: int, k: int) -> np.ndarray:
    """Up to k points of 𝒞 within r_contact of point ``centre`` (33), spread out (farthest-point
    order from the centre), the centre first. Cached per (centre, k): the starts share
    contacts, and every contact round asks again for the contacts it kept."""
    key = (centre, k)
    if key not in pb.neighbours:
        pb.neighbours[key] = _farthest_points(pb, centre, k)
    return pb.neighbours[key]


def _farthest_points(pb: _Problem, centre: int, k: int) -> np.ndarray:
    P = pb.obj.points
    d = np.linalg.norm(P - P[centre], axis=1)
    near = np.flatnonzero(d <= pb.opt.r_contact)
    chosen = [centre]
    dist = np.linalg.norm(P[near] - P[centre], axis=1)
    for _ in range(min(k, len(near)) - 1):
        j = int(np.argmax(dist))
        if dist[j] <= 0:
            break
        chosen.append(int(near[j]))
        dist = np.minimum(dist, np.linalg.norm(P[near] - P[near[j]], axis=1))
    return np.array(chosen)


def _contact_round(pb: _Problem, starts: list[_Start]) -> bool:
    """Problem (45) for each start, in place, all candidates of all starts in one batch.

    Per finger, up to ``n_single`` points of 𝒞 within r_contact (farthest-point order, so
    they cover the disc at ~r/sqrt(n_single) spacing); the batch holds every combination of
    the first ``n_candidates`` of them (coordinated moves of all four fingers, coarse) and
    every single-finger move to any of them with the other three kept (fine moves: the
    coarse set alone is ~r apart and misses optima a few mm away). Each finger's candidates
    are evaluated once (IK branches, polyhedra); the combinations reuse them and only their
    LPs are solved. Returns True when some start improved."""
    opt = pb.opt
    live = [s for s in starts if np.isfinite(s.V)]
    if not live:
        return False
    k = opt.n_candidates
    M = max(k, opt.n_single)
    cand = []  # per start: (4, M) point indices, padded by repeating the current contact
    for s in live:
        c = [_neighbours(pb, int(s.idx[i]), M) for i in range(4)]
        cand.append(np.stack([np.concatenate([ci, np.full(M - len(ci), ci[0])]) for ci in c]))
    cand = np.stack(cand)  # (S, 4, M)
    S = len(live)
    # Option configurations: slot j of start s puts candidate j on every finger.
    opt_idx = np.swapaxes(cand, 1, 2).reshape(S * M, 4)
    R = np.repeat(np.stack([s.R for s in live]), M, axis=0)
    p_y = np.repeat([s.p_y for s in live], M)
    x = np.repeat(np.stack([s.x for s in live]), M, axis=0)
    ch, nh, qs, pm = pb.place(opt_idx, R, p_y, x)
    fc = pb.constraints(ch, nh, qs, R, pm)
    joint = np.array(list(itertools.product(range(k), repeat=4)))  # (k⁴, 4), slot 0 = current
    single = np.zeros((4 * (M - 1), 4), int)
    single[np.arange(4 * (M - 1)), np.repeat(np.arange(4), M - 1)] = np.tile(np.arange(1, M), 4)
    slots = np.unique(np.concatenate([joint, single]), axis=0)  # the padding repeats slot 0
    owner = np.repeat(np.arange(S), len(slots))
    sl = np.tile(slots, (S, 1))
    pick = owner[:, None] * M + sl  # option configuration per finger
    rows = cand[owner[:, None], np.arange(4)[None, :], sl]  # (S·len(slots), 4) point indices
    contacts = ch[pick, np.arange(4)[None, :]]
    ev = _solve_rows(fc, pick, contacts, pm[owner * M], pb.mg)
    pb.n_evals += ev.n_lps
    improved = False
    for si, s in enumerate(live):
        mine = np.flatnonzero(owner == si)
        j = mine[int(np.argmax(ev.margin[mine]))]
        if ev.margin[j] > s.V + opt.tol_N:
            s.idx, s.V = rows[j].copy(), float(ev.margin[j])
            s.branches, s.forces, s.duals = ev.branches[j], ev.forces[j], ev.duals[j]
            s.areas = None  # new contacts: new reachable areas
            improved = True
    return improved


def _initial_starts_of(pb: _Problem, idx0: np.ndarray, R0: np.ndarray, p_m0: np.ndarray, q_s0) -> list[list[_Start]]:
    """The multi-start grid of each orientation (all in one batch): offsets of p_m,xz, q_s
    values, p_m,y offsets, ψ. idx0 (O, 4), R0 (O, 3, 3), p_m0 (O, 3); one list per orientation."""
    opt = pb.opt
    q0 = np.asarray(q_s0, float)
    combos = list(itertools.product(opt.grid_psi, opt.grid_y, opt.grid_xz, opt.grid_xz, opt.grid_qs, opt.grid_qs))
    # The caller's own start is always one of them (first).
    base = np.concatenate([[True], [c[0] == 0 and c[1] == 0 for c in combos]])
    n = len(combos) + 1
    R, p_y, x = [], [], []
    for Ro, po in zip(R0, p_m0):
        R += [Ro[None], np.stack([rot_y(c[0]) @ Ro for c in combos])]
        p_y += [[po[1]], [po[1] + c[1] for c in combos]]
        x += [[[po[0], po[2], q0[0], q0[1]]], [[po[0] + c[2], po[2] + c[3], c[4], c[5]] for c in combos]]
    R, p_y, x = np.concatenate(R), np.concatenate(p_y), np.concatenate(x)
    x[:, 2:] = np.clip(x[:, 2:], 0.0, pb.q_s_max)
    idx = np.repeat(np.asarray(idx0), n, axis=0)
    ev = pb.evaluate(idx, R, p_y, x)
    return [[_Start(idx[c].copy(), R[c], float(p_y[c]), x[c], float(ev.margin[c]), ev.branches[c], ev.forces[c], ev.duals[c],
                    base=bool(base[c - o * n])) for c in range(o * n, (o + 1) * n)]
            for o in range(len(R0))]  # fmt: skip


def _distinct_best(starts: list[_Start], n: int) -> list[_Start]:
    """The n best finite starts, skipping near-duplicates (same contacts, x within 2 mm)."""
    out: list[_Start] = []
    for s in sorted((s for s in starts if np.isfinite(s.V)), key=lambda s: -s.V):
        if any(
            np.array_equal(s.idx, o.idx)
            and np.allclose(s.R, o.R)
            and abs(s.p_y - o.p_y) < 1e-9
            and np.abs(s.x - o.x).max() < 0.002
            for o in out
        ):
            continue
        out.append(s)
        if len(out) == n:
            break
    return out


def _why_not(pb: _Problem, s: _Start) -> str:
    """Why the caller's own start fails: the fingers that cannot reach their contact, or V* < 0."""
    ch, nh, qs, pm = pb.place(s.idx[None], s.R[None], np.array([s.p_y]), s.x[None])
    fc = pb.constraints(ch, nh, qs, s.R[None], pm)
    bad = [i for i in range(4) if not fc.valid[0, i].any()]
    if bad:
        which = ", ".join(f"finger {i} (point {int(s.idx[i])})" for i in bad)
        how = "" if pb.collision is None else " without a collision"
        return f"at the given start {which} cannot reach its contact{how}; nor at any grid start"
    return "at the given start every finger reaches its contact, but no admissible force holds the object (V* < 0), nor at any grid start"


def _finish(pb: _Problem, s: _Start, orientation: int) -> Grasp:
    """Recompute everything at the final configuration (one evaluation, all branches), plus
    the ellipsoid, the exact resistance and the joint torques."""
    ch, nh, qs, pm = pb.place(s.idx[None], s.R[None], np.array([s.p_y]), s.x[None])
    fc = pb.constraints(ch, nh, qs, s.R[None], pm)
    ev = _solve_rows(fc, np.zeros((1, 4), int), ch, pm, pb.mg)
    pb.n_evals += ev.n_lps
    margin = float(ev.margin[0])
    ell = disturbance_ellipsoid(ch[0], pm[0], margin)
    br = ev.branches[0]
    A_f = fc.A[0, np.arange(4), br]
    b_f = fc.b[0, np.arange(4), br]
    A_e, b_e = equilibrium_np(ch[0], pm[0], pb.mg)
    res = disturbance_resistance(np.asarray(A_e), np.asarray(b_e), A_f, b_f, pm[0])
    torques = np.einsum("ijk,ik->ij", ev.JT[0], ev.forces[0])  # τ = Jᵀ f, joints 2..5
    return Grasp(
        contact_idx=s.idx.copy(), contacts_m=pb.obj.points[s.idx], normals_m=pb.obj.normals[s.idx], R_hm=s.R.copy(), p_m=pm[0], q_s=qs[0].copy(),
        joints=ev.joints[0], branches=br, forces_h=ev.forces[0], torques=torques, margin=margin, sigma=np.asarray(ell.sigma),
        xi=float(ell.xi), resist_min=float(res.resist_min), converged=bool(ev.converged[0]),
        status="optimal" if ev.converged[0] else "not certified", orientation=orientation, mg_h=pb.mg.copy(),
    )  # fmt: skip


def synthesize(
    hand: Hand,
    obj: ObjectModel,
    orientations,
    contacts,
    p_m0,
    q_s0=(0.0, 0.0),
    options: SynthesisOptions | None = None,
    collision: CL.Collision | None = None,
) -> SynthesisResult:
    """Optimize grasps of ``obj`` for each approach orientation (problems (44)/(45) by turns).

    hand : the hand model;  obj : :class:`ObjectModel`
    orientations : (O, 3, 3) or (3, 3) rotations Σ_m → Σ_h (e.g. the part's stable poses)
    contacts : (4,) or (O, 4) int, initial contact indices into obj.points (finger i touches
               contacts[i]); p_m0 : (3,) or (O, 3) initial object position in Σ_h [m]
    q_s0 : (2,) initial prismatic joints [m]
    collision : the part's distance field and floor with a margin (:mod:`jaxgrasp.collision`):
               a configuration whose hand comes closer is invalid everywhere (starts, the
               reachable-area rasters of (44), the contact combinations of (45), the finish).
    Returns :class:`SynthesisResult` with the grasps ranked by V* (best first) and, when
    nothing is graspable, the reason. Raises ValueError for malformed input.
    """
    opt = options or SynthesisOptions()
    R_all = as_float_array("orientations", orientations, (3, 3)).reshape(-1, 3, 3)
    dets = np.linalg.det(R_all)
    if np.abs(R_all @ np.swapaxes(R_all, 1, 2) - np.eye(3)).max() > 1e-6 or (dets < 0).any():
        raise ValueError("orientations: every entry must be a rotation matrix (orthonormal, det +1)")
    O = len(R_all)
    idx_all = np.asarray(contacts)
    if idx_all.dtype.kind not in "iu":
        raise ValueError(f"contacts: expected integer indices into {obj.name}'s points, got dtype {idx_all.dtype}")
    if idx_all.shape not in ((4,), (O, 4)):
        raise ValueError(f"contacts: expected shape (4,) or ({O}, 4), got {idx_all.shape}")
    idx_all = np.broadcast_to(idx_all, (O, 4))
    if (idx_all < 0).any() or (idx_all >= len(obj.points)).any():
        raise ValueError(f"contacts: index out of range for {obj.name}'s {len(obj.points)} points")
    p_all = np.broadcast_to(as_float_array("p_m0", p_m0, (3,)), (O, 3))
    pb = _Problem(hand, obj, opt, collision)
    t_all = time.perf_counter()
    t0 = time.perf_counter()
    grid = _initial_starts_of(pb, idx_all, R_all, p_all, q_s0)
    t0 = pb.tick("grid", t0)
    reasons: list[str] = []
    best_of: dict[int, list[_Start]] = {}  # orientation -> its optimized starts
    for o, starts in enumerate(grid):
        # Half the optimized starts come from the caller's orientation and height (the
        # paper's scope), so the extended search never ends below the paper-scope one.
        # When the extended grid is empty (paper scope) or short, the base starts fill up.
        n_base = -(-opt.n_starts // 2)
        best = _distinct_best([s for s in starts if s.base], n_base)
        best += _distinct_best([s for s in starts if not s.base], opt.n_starts - len(best))
        if len(best) < opt.n_starts:
            more = _distinct_best([s for s in starts if s.base], opt.n_starts - len(best) + n_base)[n_base:]
            best += more[: opt.n_starts - len(best)]
        if not best:
            reasons.append(
                f"orientation {o}: no start reaches all four contacts with an admissible force ({_why_not(pb, starts[0])})"
            )
            continue
        best_of[o] = best
    # The orientations' rounds run side by side, every batch holding the starts of all the
    # orientations still improving: a start's steps depend on itself only (its own rasters,
    # keyed by orientation, its own LP rows), so each orientation follows the rounds it would
    # follow alone, with one batch per step instead of one per orientation.
    by_orientation = {o: [("grid", max(s.V for s in b))] for o, b in best_of.items()}
    V_prev = {o: h[0][1] for o, h in by_orientation.items()}
    live = list(best_of)
    for _ in range(opt.rounds):
        if not live:
            break
        starts = [s for o in live for s in best_of[o]]
        _gradient_ascent(pb, starts)
        t0 = pb.tick("gradient (44)", t0)
        for o in live:
            by_orientation[o].append(("gradient (44)", max(s.V for s in best_of[o])))
        _contact_round(pb, starts)
        t0 = pb.tick("contacts (45)", t0)
        still = []
        for o in live:
            V_now = max(s.V for s in best_of[o])
            by_orientation[o].append(("contacts (45)", V_now))
            if V_now - V_prev[o] >= opt.tol_N:
                still.append(o)
            V_prev[o] = V_now
        live = still
    grasps: list[Grasp] = []
    for o, best in best_of.items():
        for s in _distinct_best(best, opt.n_results):
            grasps.append(_finish(pb, s, o))
    pb.tick("finish", t0)
    histories = list(by_orientation.values())
    grasps.sort(key=lambda g: -g.margin)
    stats = {"grasps_evaluated": pb.n_evals, "seconds": dict(pb.times), "total_s": time.perf_counter() - t_all,
             "mode": opt.mode, "K": opt.K, "history": histories, "history_by_orientation": by_orientation,
             "raster_pairs": dict(pb.raster_stats)}  # fmt: skip
    return SynthesisResult(grasps, "; ".join(reasons), stats)
