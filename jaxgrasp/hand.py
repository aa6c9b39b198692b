"""The four-fingered hand model of Nakashima et al. (Sec. 2.1) as a JAX pytree, and its YAML loader.

A :class:`Hand` holds, per finger (leading axis 4, finger order 0..3), the link parameters of
eq. (1) (errata item 1 form), the joint limits, the joint-side torque/force limits used by
Theorem 3, the pad tolerance angle θ̄ of constraint (2), the base pose of Σ_i0 in the hand frame
Σ_h, and the link masses and centres of mass. Everything is SI (m, rad, kg, N·m, N).

The kinematics, statics and control all read these parameters; keeping them as data lets the
same code serve another hand of this design. They live in YAML: :func:`paper_hand` loads the
bundled ``data/paper_hand.yaml`` (the paper's hand, with every inferred value commented there),
:func:`load_hand` loads a user file (:func:`jaxgrasp._validate.load_yaml_mapping`) and checks
it, raising ``ValueError`` naming the file and the field (or the YAML line) on any problem.

Frames: a point ``p_i0`` in the base frame Σ_i0 of finger i maps to Σ_h as
``p_h = p_h_i0[i] + R_h_i0[i] @ p_i0``. Joints are ``q = (q1, q2, q3, q4, q5)``: q1, q5
prismatic (m), q2..q4 revolute (rad); fingers 2 and 3 have no q1 (its range is [0, 0]).
"""

from __future__ import annotations

import dataclasses
import importlib.resources
import math
import os
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from jaxgrasp import _jax  # noqa: F401  (float64)
from jaxgrasp._validate import as_float_array, load_yaml_mapping, parse_yaml_mapping

N_FINGERS = 4
N_JOINTS = 5

__all__ = ["Hand", "paper_hand", "load_hand", "hand_from_dict", "N_FINGERS", "N_JOINTS"]


@dataclasses.dataclass(frozen=True)
class Hand:
    """Parameters of a four-fingered hand with the paper's finger kinematics (a JAX pytree).

    All array fields are float64 leaves; ``name`` is static metadata (not traced).
    """

    z12: jax.Array
    """(4,) Z12 [m]: offset of the joint-3 axis from the base along y_b (eq. 1)."""
    x34: jax.Array
    """(4,) X34 [m]: link-3 length along X3."""
    y34: jax.Array
    """(4,) Y34 [m]: link-3 offset along Y3 (+0.024 fingers 0, 2; -0.024 fingers 1, 3)."""
    x45: jax.Array
    """(4,) X45 [m]: link-5 length at q5 = 0 (q̄5 = X45 + q5)."""
    y45: jax.Array
    """(4,) Y45 [m]: pad offset along Y4 (-0.024 fingers 0, 2; +0.024 fingers 1, 3)."""
    z45: jax.Array
    """(4,) Z45 [m]: pad offset across the bending plane."""
    pad_sign: jax.Array
    """(4,) ±1: Z5 = pad_sign * (c2 c34, -s34, s2 c34); -1 for fingers 0, 2 and +1 for 1, 3."""
    q_lower: jax.Array
    """(4, 5) joint lower bounds (q1..q5) [m, rad, rad, rad, m]."""
    q_upper: jax.Array
    """(4, 5) joint upper bounds (q1..q5)."""
    q34_max: jax.Array
    """(4,) bound on |q3 + q4| [rad] (pi/2 in the paper)."""
    tau_max: jax.Array
    """(4, 4) joint-side limits of joints 2..5: (τ2, τ3, τ4 [N·m], f5 [N])."""
    theta_bar: jax.Array
    """(4,) θ̄ [rad] of constraint (2): the pad normal Z5 may be off the contact normal by <= θ̄."""
    R_h_i0: jax.Array
    """(4, 3, 3) rotation of Σ_i0 in Σ_h (columns are x_b, y_b, z_b expressed in Σ_h)."""
    p_h_i0: jax.Array
    """(4, 3) origin of Σ_i0 in Σ_h [m]."""
    link_mass: jax.Array
    """(4, 3) masses of links 3, 4, 5 [kg]."""
    link_com: jax.Array
    """(4, 3, 3) centres of mass of links 3, 4, 5 in their own link frames [m]."""
    q_nominal: jax.Array
    """(4, 5) nominal grasp posture (q1..q5): its pad points define the hand's working point
    (:func:`jaxgrasp.kinematics.working_point`)."""
    l1: jax.Array
    """() L1 [m]: distance between fingers 0 and 1 (across Z_h)."""
    l2_min: jax.Array
    """() L2min [m]: minimum distance between fingers 0 and 3 (along X_h)."""
    l2_max: jax.Array
    """() L2max [m]: maximum distance between fingers 0 and 3."""
    link_radius: jax.Array
    """(4, 4) capsule radii [m] of link 2, link 3, links 4-5 and the pad holder (collision)."""
    pad_radius: jax.Array
    """(4,) radius of the pad disc at the contact [m] (collision, drawing)."""
    pad_patch: jax.Array
    """(4,) distance from the contact within which the hand may touch the part [m]."""
    base_box: jax.Array
    """(4, 2, 3) the finger base as a box in Σ_i0 at q1 = 0: centre, half sizes [m] (moves with q1)."""
    palm: jax.Array
    """(2, 3) the palm as a box in Σ_h: centre, half sizes [m]."""
    name: str = "hand"
    """Static: a label for the hand model (stored with grasps as ``hand_model``)."""


_ARRAY_FIELDS = tuple(f.name for f in dataclasses.fields(Hand) if f.name != "name")
jax.tree_util.register_dataclass(Hand, data_fields=list(_ARRAY_FIELDS), meta_fields=["name"])


# --------------------------------------------------------------------------- YAML schema

# per-finger field -> (Hand field, shape)
_FINGER_FIELDS: dict[str, tuple[str, tuple[int, ...]]] = {
    "Z12": ("z12", ()),
    "X34": ("x34", ()),
    "Y34": ("y34", ()),
    "X45": ("x45", ()),
    "Y45": ("y45", ()),
    "Z45": ("z45", ()),
    "pad_sign": ("pad_sign", ()),
    "q_lower": ("q_lower", (N_JOINTS,)),
    "q_upper": ("q_upper", (N_JOINTS,)),
    "q34_max": ("q34_max", ()),
    "tau_max": ("tau_max", (4,)),
    "theta_bar": ("theta_bar", ()),
    "base_rotation": ("R_h_i0", (3, 3)),
    "base_origin": ("p_h_i0", (3,)),
    "link_mass": ("link_mass", (3,)),
    "link_com": ("link_com", (3, 3)),
    "link_radius": ("link_radius", (4,)),
    "pad_radius": ("pad_radius", ()),
    "pad_patch": ("pad_patch", ()),
    "base_box": ("base_box", (2, 3)),
    "nominal_joints": ("q_nominal", (N_JOINTS,)),
}
_LAYOUT_FIELDS = {"L1": "l1", "L2_min": "l2_min", "L2_max": "l2_max"}
_TOP_REQUIRED = {"name", "layout", "fingers", "palm"}
_TOP_OPTIONAL = {"units", "drives", "description"}
_DRIVE_FIELDS = {
    "motor_torque_joints_1_to_4": (),
    "motor_torque_joint_5": (),
    "motors_joints_2_to_4": (3,),
    "reduction_joints_2_to_4": (3,),
    "reduction_joint_5": (),
    "pinion_radius_joint_5": (),
    "ball_screw_pitch_joint_1": (),
}


def _fail(source: str, field: str, msg: str):
    raise ValueError(f"{source}: {field}: {msg}")


def _number_array(source: str, field: str, value: Any, shape: tuple[int, ...]) -> np.ndarray:
    if isinstance(value, bool) or value is None:
        _fail(source, field, f"expected a number array of shape {shape}, got {value!r}")
    return as_float_array(f"{source}: {field}", value, shape, batch=False)


def _check_keys(source: str, where: str, data: Any, required: set[str], optional: set[str] = frozenset()):
    if not isinstance(data, dict):
        _fail(source, where or "<top>", f"expected a mapping, got {type(data).__name__}")
    prefix = f"{where}." if where else ""
    missing = sorted(required - set(data))
    if missing:
        _fail(source, prefix + missing[0], "missing required field")
    unknown = sorted(set(data) - required - set(optional), key=str)
    if unknown:
        _fail(
            source, prefix + str(unknown[0]), f"unknown field (allowed: {', '.join(sorted(required | set(optional)))})"
        )


def hand_from_dict(data: Any, source: str = "<dict>") -> Hand:
    """Build and check a :class:`Hand` from the parsed YAML mapping (see ``data/paper_hand.yaml``).

    source : a label (the file name) used in error messages.
    Raises ValueError naming ``source`` and the offending field on a missing, unknown,
    non-finite, wrongly shaped or physically meaningless value.
    """
    _check_keys(source, "", data, _TOP_REQUIRED, _TOP_OPTIONAL)
    name = data["name"]
    if not isinstance(name, str) or not name:
        _fail(source, "name", f"expected a non-empty string, got {name!r}")
    if "units" in data and data["units"] != "SI":
        _fail(source, "units", f"only 'SI' (m, rad, kg, N·m, N) is supported, got {data['units']!r}")

    _check_keys(source, "layout", data["layout"], set(_LAYOUT_FIELDS))
    layout = {k: _number_array(source, f"layout.{k}", data["layout"][k], ()) for k in _LAYOUT_FIELDS}
    for k, v in layout.items():
        if v <= 0:
            _fail(source, f"layout.{k}", f"must be > 0, got {float(v)}")
    if layout["L2_min"] > layout["L2_max"]:
        _fail(source, "layout.L2_min", "must be <= layout.L2_max")

    fingers = data["fingers"]
    if not isinstance(fingers, list) or len(fingers) != N_FINGERS:
        _fail(source, "fingers", f"expected a list of {N_FINGERS} finger mappings, got {fingers!r:.80}")
    per: dict[str, list[np.ndarray]] = {hf: [] for hf, _ in _FINGER_FIELDS.values()}
    for i, fd in enumerate(fingers):
        where = f"fingers[{i}]"
        _check_keys(source, where, fd, set(_FINGER_FIELDS))
        vals = {k: _number_array(source, f"{where}.{k}", fd[k], shp) for k, (_, shp) in _FINGER_FIELDS.items()}
        _check_finger(source, where, vals)
        for k, (hf, _) in _FINGER_FIELDS.items():
            per[hf].append(vals[k])
    arrays = {hf: np.stack(v) for hf, v in per.items()}

    palm = _number_array(source, "palm", data["palm"], (2, 3))
    if np.any(palm[1] <= 0):
        _fail(source, "palm", f"half sizes must be > 0, got {palm[1].tolist()}")

    if "drives" in data:
        _check_drives(source, data["drives"], arrays["tau_max"])

    return Hand(
        **{hf: jnp.asarray(v, dtype=jnp.float64) for hf, v in arrays.items()},
        **{hf: jnp.asarray(layout[k], dtype=jnp.float64) for k, hf in _LAYOUT_FIELDS.items()},
        palm=jnp.asarray(palm, dtype=jnp.float64),
        name=name,
    )


def _check_finger(source: str, where: str, v: dict[str, np.ndarray]) -> None:
    if float(v["pad_sign"]) not in (-1.0, 1.0):
        _fail(source, f"{where}.pad_sign", f"must be -1 or +1, got {float(v['pad_sign'])}")
    bad = np.nonzero(v["q_lower"] > v["q_upper"])[0]
    if bad.size:
        _fail(source, f"{where}.q_lower", f"q_lower[{bad[0]}] > q_upper[{bad[0]}]")
    out = np.nonzero((v["nominal_joints"] < v["q_lower"]) | (v["nominal_joints"] > v["q_upper"]))[0]
    if out.size:
        _fail(source, f"{where}.nominal_joints", f"joint {out[0] + 1} is outside [q_lower, q_upper]")
    if not 0.0 < float(v["q34_max"]) <= math.pi / 2 + 1e-12:
        _fail(source, f"{where}.q34_max", f"must be in (0, pi/2], got {float(v['q34_max'])}")
    if not 0.0 < float(v["theta_bar"]) < math.pi / 2:
        _fail(source, f"{where}.theta_bar", f"must be in (0, pi/2) rad, got {float(v['theta_bar'])}")
    if np.any(v["tau_max"] <= 0):
        _fail(source, f"{where}.tau_max", f"limits must be > 0, got {v['tau_max'].tolist()}")
    if np.any(v["link_mass"] < 0):
        _fail(source, f"{where}.link_mass", "masses must be >= 0")
    R = v["base_rotation"]
    if not np.allclose(R.T @ R, np.eye(3), atol=1e-9) or np.linalg.det(R) < 0:
        _fail(source, f"{where}.base_rotation", "must be a proper rotation matrix (orthonormal, det +1)")
    if v["X45"] <= 0:
        _fail(source, f"{where}.X45", "must be > 0")
    _check_geometry(source, where, v)


def _check_geometry(source: str, where: str, v: dict[str, np.ndarray]) -> None:
    """The collision geometry: capsules need a positive radius and a segment of non-zero length."""
    names = ("link 2", "link 3", "links 4-5", "the pad holder")
    for k, r in enumerate(v["link_radius"]):
        if r <= 0:
            _fail(source, f"{where}.link_radius", f"the radius of {names[k]} (entry {k}) must be > 0 m, got {float(r)}")
    lengths = {  # segment lengths of jaxgrasp.finger_links; links 4-5 at its shortest (q5 = q5_min)
        "Z12": (abs(float(v["Z12"])), "link 2"),
        "X34": (float(np.hypot(v["X34"], v["Y34"])), "link 3 (X34, Y34)"),
        "q_lower": (float(v["X45"] + v["q_lower"][4]), "links 4-5 (X45 + q5 at q_lower[4])"),
        "Y45": (float(np.hypot(v["Y45"], v["Z45"])), "the pad holder (Y45, Z45)"),
    }
    for field, (length, what) in lengths.items():
        if length < 1e-6:
            _fail(source, f"{where}.{field}", f"{what} has zero length ({length:g} m): its capsule needs a segment")
    for k in ("pad_radius", "pad_patch"):
        if v[k] <= 0:
            _fail(source, f"{where}.{k}", f"must be > 0 m, got {float(v[k])}")
    if np.any(v["base_box"][1] <= 0):
        _fail(source, f"{where}.base_box", f"half sizes (second row) must be > 0, got {v['base_box'][1].tolist()}")


def _check_drives(source: str, drives: Any, tau_max: np.ndarray) -> None:
    """The optional ``drives`` block documents where tau_max comes from; it must agree with it."""
    _check_keys(source, "drives", drives, set(_DRIVE_FIELDS))
    d = {k: _number_array(source, f"drives.{k}", drives[k], shp) for k, shp in _DRIVE_FIELDS.items()}
    for k, v in d.items():
        if np.any(v <= 0):
            _fail(source, f"drives.{k}", "must be > 0")
    derived = np.concatenate(
        [
            d["motor_torque_joints_1_to_4"] * d["motors_joints_2_to_4"] * d["reduction_joints_2_to_4"],
            [d["motor_torque_joint_5"] * d["reduction_joint_5"] / d["pinion_radius_joint_5"]],
        ]
    )
    for i in range(N_FINGERS):
        if not np.allclose(tau_max[i], derived, rtol=1e-9, atol=0):
            _fail(
                source,
                f"fingers[{i}].tau_max",
                f"{tau_max[i].tolist()} disagrees with the drives block ({derived.tolist()})",
            )


def load_hand(path: str | os.PathLike) -> Hand:
    """Load a hand YAML file (schema: ``jaxgrasp/data/paper_hand.yaml``) and check it.

    Raises ValueError naming the file (and the field or YAML line) for a missing or unreadable
    file, invalid YAML, or a missing, unknown, non-finite or wrongly shaped field.
    """
    source = os.fspath(path)
    return hand_from_dict(load_yaml_mapping(source, what="hand file"), source)


_PAPER_HAND: Hand | None = None


def paper_hand() -> Hand:
    """The paper's hand (Sec. 2.1) from the bundled ``jaxgrasp/data/paper_hand.yaml`` (cached)."""
    global _PAPER_HAND
    if _PAPER_HAND is None:
        res = importlib.resources.files("jaxgrasp").joinpath("data").joinpath("paper_hand.yaml")
        source = "jaxgrasp/data/paper_hand.yaml"
        _PAPER_HAND = hand_from_dict(parse_yaml_mapping(res.read_text(encoding="utf-8"), source), source)
    return _PAPER_HAND
