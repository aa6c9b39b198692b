"""Seeded random grasp instances for the LP, ellipsoid and resistance tests and the benchmarks.

Built with numpy only (the polyhedra come from ``tests.reference``, not from the engine), so
the engine is always compared against an independent construction.

A grasp instance (all in Σ_h, SI):
- contacts (4, 3): spread 0.05-0.2 m around a random centre within 0.4 m of the origin;
- normals (4, 3): inward, mostly "opposing" (pointing at the object's centre, with noise),
  some "random-ish" (large noise);
- mu in [0.2, 3]; K in {4, 6, 8, 12} (hull mode only with 2K-2 <= R);
- mass 0.05-5 kg, gravity 9.81 m/s² along a random direction, p_m near the centre;
- per finger a random JT (4, 3) with entries of magnitude 0.05-0.3 m and random signs, and
  torque caps tau_max (4,) in [0.5, 15] N·m;
- A_f built by the exact mode (cone + 8 torque rows) or the hull mode (cone + hull cap),
  padded with (a = 0, b = +inf) rows to a common R.

A share (about 15 %) is built to be infeasible (V* < 0): tiny torque caps, a very heavy
object, or all normals on one side with the gravity pushing the same way. Many of the others
turn out infeasible too: in all about 40 % of a set have V* < 0. The truth is always
HiGHS's answer, the ``kind`` label is only how the instance was drawn.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

from tests import reference as ref

KINDS = ("opposing", "random_normals", "tiny_torque", "heavy", "same_side")
_KIND_P = (0.65, 0.20, 0.05, 0.05, 0.05)


@dataclass
class Instances:
    """A batch of n grasp LPs with the data they were drawn from."""

    A_e: np.ndarray  # (n, 6, 12)
    b_e: np.ndarray  # (n, 6)
    A_f: np.ndarray  # (n, 4, R, 3)
    b_f: np.ndarray  # (n, 4, R)
    contacts: np.ndarray  # (n, 4, 3)
    normals: np.ndarray  # (n, 4, 3)
    p_m: np.ndarray  # (n, 3)
    mg: np.ndarray  # (n, 3)
    mu: np.ndarray  # (n,)
    K: np.ndarray  # (n,) int
    JT: np.ndarray  # (n, 4, 4, 3)
    tau_max: np.ndarray  # (n, 4, 4)
    mode: np.ndarray  # (n,) str: "exact" | "hull"
    kind: np.ndarray  # (n,) str, one of KINDS

    def __len__(self) -> int:
        return self.A_e.shape[0]

    def take(self, idx) -> Instances:
        return Instances(**{f.name: getattr(self, f.name)[idx] for f in fields(self)})

    @staticmethod
    def concat(parts: list[Instances]) -> Instances:
        return Instances(**{f.name: np.concatenate([getattr(p, f.name) for p in parts]) for f in fields(Instances)})


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _random_unit(rng: np.random.Generator, shape=()) -> np.ndarray:
    return _unit(rng.normal(size=tuple(shape) + (3,)))


def _draw_one(rng: np.random.Generator, R: int, kind: str, mode: str | None = None):
    centre = _random_unit(rng) * 0.4 * rng.uniform() ** (1 / 3)
    spread = rng.uniform(0.05, 0.2)
    # Like the hand: fingers 0 and 3 on one side of the object, 1 and 2 on the other, along a
    # random grasp axis, with a random offset across it.
    axis = _random_unit(rng)
    side = np.array([1.0, -1.0, -1.0, 1.0])[:, None]
    across = rng.normal(size=(4, 3))
    across -= (across @ axis)[:, None] * axis
    contacts = centre + spread * (side * axis + 0.6 * across) * rng.uniform(0.6, 1.0, size=(4, 1))
    p_m = centre + spread * 0.3 * rng.uniform(-1, 1, size=3)
    mass = np.exp(rng.uniform(np.log(0.05), np.log(5.0)))  # log-uniform 0.05-5 kg
    gdir = _random_unit(rng)
    mu = rng.uniform(0.2, 3.0)
    JT = rng.uniform(0.05, 0.3, size=(4, 4, 3)) * rng.choice([-1.0, 1.0], size=(4, 4, 3))
    tau = rng.uniform(0.5, 15.0, size=(4, 4))

    if kind == "opposing":
        normals = _unit(centre - contacts + 0.3 * spread * rng.normal(size=(4, 3)))
    elif kind == "random_normals":
        normals = _unit(centre - contacts + 1.5 * spread * rng.normal(size=(4, 3)))
    elif kind == "tiny_torque":
        normals = _unit(centre - contacts + 0.3 * spread * rng.normal(size=(4, 3)))
        tau = tau * 1e-3
        mass = rng.uniform(1.0, 5.0)
    elif kind == "heavy":
        normals = _unit(centre - contacts + 0.3 * spread * rng.normal(size=(4, 3)))
        mass = rng.uniform(200.0, 2000.0)
    elif kind == "same_side":
        # Every normal (and so every cone, mu <= 0.5 keeps them in the open half-space
        # d·f > 0) points along d, and gravity pushes along d too: sum f = -mg impossible.
        d = _random_unit(rng)
        normals = _unit(d + 0.2 * rng.normal(size=(4, 3)))
        normals = np.where((normals @ d)[:, None] > 0.9, normals, d)
        mu = rng.uniform(0.2, 0.4)
        gdir = d
    else:
        raise ValueError(kind)

    mg = mass * 9.81 * gdir
    A_e, b_e = ref.np_equilibrium(contacts, p_m, mg)

    Ks = [k for k in (4, 6, 8, 12) if k + 8 <= R]
    if mode is None:
        mode = "exact" if rng.uniform() < 0.5 else "hull"
    if mode == "hull":
        Ks = [k for k in Ks if 2 * k - 2 <= R]
    K = int(rng.choice(Ks))
    A_f = np.zeros((4, R, 3))
    b_f = np.zeros((4, R))
    for i in range(4):
        if mode == "exact":
            A, b = ref.np_exact_polyhedron(normals[i], mu, K, JT[i], tau[i])
        else:
            A, b = ref.np_hull_polyhedron(normals[i], mu, K, JT[i], tau[i])
        A_f[i], b_f[i] = ref.pad_rows(A, b, R)
    return dict(
        A_e=A_e,
        b_e=b_e,
        A_f=A_f,
        b_f=b_f,
        contacts=contacts,
        normals=normals,
        p_m=p_m,
        mg=mg,
        mu=np.float64(mu),
        K=K,
        JT=JT,
        tau_max=tau,
        mode=mode,
        kind=kind,
    )


def _stack(rows: list[dict]) -> Instances:
    out = {}
    for f in fields(Instances):
        vals = [r[f.name] for r in rows]
        if f.name in ("mode", "kind"):
            out[f.name] = np.array(vals, dtype=object).astype(str)
        elif f.name == "K":
            out[f.name] = np.array(vals, dtype=np.int64)
        else:
            out[f.name] = np.array(vals, dtype=np.float64)
    return Instances(**out)


def random_instances(n: int, seed: int, R: int = 20, kinds=None, mode: str | None = None) -> Instances:
    """n seeded random grasp LPs (see the module docstring). Deterministic in (n, seed, R).

    kinds : optional sequence of kind names to draw from (uniformly); default the mix above.
    mode  : force "exact" or "hull"; default half and half.
    """
    rng = np.random.default_rng(seed)
    if kinds is None:
        ks = rng.choice(len(KINDS), size=n, p=_KIND_P)
        kind_names = [KINDS[k] for k in ks]
    else:
        kind_names = [kinds[k] for k in rng.integers(0, len(kinds), size=n)]
    return _stack([_draw_one(rng, R, k, mode) for k in kind_names])


def cone_only_instances(n: int, seed: int, R: int = 20) -> Instances:
    """Instances whose polyhedra are bare friction cones (no torque rows): V* is unbounded
    whenever an equilibrium strictly inside the cones exists (internal forces grow freely)."""
    base = random_instances(n, seed, R, kinds=("opposing",), mode="exact")
    A_f = base.A_f.copy()
    b_f = base.b_f.copy()
    for j in range(n):
        K = base.K[j]
        A_f[j, :, K:] = 0.0
        b_f[j, :, K:] = np.inf
    base.A_f, base.b_f = A_f, b_f
    base.mu = np.full(n, 3.0)
    return base


def collinear_instances(n: int, seed: int, R: int = 20) -> Instances:
    """Instances with all four contacts on one line: A_e has rank 5 (degenerate)."""
    base = random_instances(n, seed, R, kinds=("opposing",), mode="exact")
    rng = np.random.default_rng(seed + 1)
    contacts = base.contacts.copy()
    for j in range(n):
        c0 = contacts[j, 0]
        d = _random_unit(rng)
        contacts[j] = c0 + np.outer(rng.uniform(-0.2, 0.2, size=4), d)
        base.A_e[j], base.b_e[j] = ref.np_equilibrium(contacts[j], base.p_m[j], base.mg[j])
    base.contacts = contacts
    return base


def directions(D: int = 14) -> np.ndarray:
    """Unit disturbance directions: the 6 ± axes, then the 8 cube diagonals (D <= 14)."""
    axes = np.vstack([np.eye(3), -np.eye(3)])
    diag = np.array([[a, b, c] for a in (1, -1) for b in (1, -1) for c in (1, -1)], dtype=np.float64)
    return np.vstack([axes, diag / np.sqrt(3.0)])[:D]


def highs_reference(inst: Instances) -> dict:
    """HiGHS V*, forces and status for every instance (one linprog each: the slow part of a test run)."""
    n = len(inst)
    V = np.full(n, np.nan)
    F = np.full((n, 4, 3), np.nan)
    status = np.empty(n, dtype=object)
    for j in range(n):
        V[j], F[j], status[j] = ref.highs_margin(inst.A_e[j], inst.b_e[j], inst.A_f[j], inst.b_f[j])
    return dict(V=V, forces=F, status=status.astype(str))
