"""jaxgrasp: the numerical core of graspdb (pure functions, no I/O).

The paper's grasp mathematics (Nakashima et al., *Synthesis of Stable Grasp by Four-Fingered
Robot Hand for Pick-and-Place of Assembling Parts*), batched in JAX:

* hand model and kinematics (§2): :func:`paper_hand`, :func:`finger_fk`, :func:`finger_ik`,
  :func:`finger_jacobian`; the hand's body and its clearance to the part and the floor
  (issue 18): :func:`finger_links`, :func:`finger_capsules` (:mod:`jaxgrasp.collision`);
* equilibrium (25)-(26): :func:`equilibrium`;
* constraint polyhedra (27)-(28): :func:`friction_cone`, :func:`hull_polyhedron`,
  :func:`printed_polyhedron`, :func:`exact_polyhedron`;
* the max–min force problem (34)-(36): :func:`solve_margin`;
* disturbance resistance (39)-(43): :func:`disturbance_ellipsoid`, and the exact
  per-direction LP :func:`disturbance_resistance`;
* force control (§4, (46)-(50)): :func:`estimate_force`, :func:`estimate_error_bound`,
  :func:`ik_fixed_q34` and the batched simulation :func:`simulate_control` (:mod:`jaxgrasp.control`);
* grasp synthesis (Sec. 3.2-3.4): :func:`synthesize` over an :class:`ObjectModel`
  (:mod:`jaxgrasp.reach` for the reachable/object areas, :mod:`jaxgrasp.qp` for the projection).

Importing the package turns on float64 in JAX (see :mod:`jaxgrasp._jax`).
"""

from jaxgrasp import _jax  # noqa: F401  (float64 before anything else)
from jaxgrasp._jax import enable_compilation_cache
from jaxgrasp.collision import finger_capsules, finger_links
from jaxgrasp.control import (
    ControlGains,
    estimate_error_bound,
    estimate_force,
    ik_fixed_q34,
)
from jaxgrasp.control import simulate as simulate_control
from jaxgrasp.ellipsoid import (
    Ellipsoid,
    disturbance_ellipsoid,
)
from jaxgrasp.equilibrium import (
    equilibrium,
    grasp_map,
    skew,
)
from jaxgrasp.hand import (
    Hand,
    load_hand,
    paper_hand,
)
from jaxgrasp.kinematics import (
    finger_fk,
    finger_ik,
    finger_jacobian,
)
from jaxgrasp.lp import (
    MarginResult,
    Resistance,
    bucket_size,
    default_directions,
    disturbance_resistance,
    solve_margin,
)
from jaxgrasp.polyhedron import (
    Cone,
    exact_polyhedron,
    friction_cone,
    hull_polyhedron,
    printed_polyhedron,
)
from jaxgrasp.synthesis import (
    Grasp,
    ObjectModel,
    SynthesisOptions,
    SynthesisResult,
    synthesize,
)

__all__ = [
    "Cone",
    "ControlGains",
    "Ellipsoid",
    "Grasp",
    "Hand",
    "MarginResult",
    "ObjectModel",
    "Resistance",
    "SynthesisOptions",
    "SynthesisResult",
    "bucket_size",
    "default_directions",
    "disturbance_ellipsoid",
    "disturbance_resistance",
    "enable_compilation_cache",
    "equilibrium",
    "estimate_error_bound",
    "estimate_force",
    "exact_polyhedron",
    "finger_capsules",
    "finger_fk",
    "finger_ik",
    "finger_jacobian",
    "finger_links",
    "friction_cone",
    "grasp_map",
    "hull_polyhedron",
    "ik_fixed_q34",
    "load_hand",
    "paper_hand",
    "printed_polyhedron",
    "simulate_control",
    "skew",
    "solve_margin",
    "synthesize",
]
