"""Slow, independent numpy/scipy references for the engine's fast paths (no jaxgrasp imports).

Everything here works on ONE instance (no batching) and is written to be obviously right
rather than fast:

- ``np_equilibrium``       eq. (26): A_e = [G(p_0) … G(p_3)], b_e = -G(p_m) m g.
- ``np_friction_cone``     the K-gon cone inscribed in |t·f| <= mu n·f (eq. 27).
- ``np_exact_polyhedron``  cone facets, then the 8 torque half-spaces ±JT[j]·f <= tau_max[j].
- ``np_hull_polyhedron``   eq. (28) read tightly: cone facets, then the cap = the facets of
                           conv{0, t_1..t_K} (scipy ConvexHull) that do not pass through 0,
                           t_k = f_max,k v_k, f_max,k from Theorem 3 (eq. 19).
- ``np_printed_polyhedron`` eq. (28) as printed: cone facets, then the plane through every
                           triple of tips.
- ``highs_margin``         V* of eqs. (34)-(36) by ``scipy.optimize.linprog(method="highs")``.
- ``highs_resistance``     max t s.t. A_e f = b_e - G(p_m) u t, A_f f <= b_f, by HiGHS.
- ``numpy_ellipsoid``      SVD of G(p_m)^+ A_e (eqs. 39-43) by np.linalg.pinv / np.linalg.svd.

Conventions (the engine's contract): SI units, float64; the contact normal n points into the
object (the finger force pushes along +n); a padding row of a polyhedron has a = 0, b = +inf.
"""

from __future__ import annotations

import itertools

import numpy as np
from scipy.optimize import linprog
from scipy.spatial import ConvexHull

# HiGHS defaults are 1e-7 feasibility tolerances, too loose for a 1e-6 comparison on V in N.
HIGHS_OPTIONS = {
    "primal_feasibility_tolerance": 1e-10,
    "dual_feasibility_tolerance": 1e-10,
    "presolve": True,
}

# linprog status -> our names
_LINPROG_STATUS = {0: "optimal", 1: "iteration_limit", 2: "infeasible", 3: "unbounded", 4: "numerical"}


# --------------------------------------------------------------------------- equilibrium


def np_skew(x: np.ndarray) -> np.ndarray:
    """S(x) (3, 3) with S(x) y = x × y, built column by column from np.cross."""
    x = np.asarray(x, dtype=np.float64)
    return np.stack([np.cross(x, e) for e in np.eye(3)], axis=1)


def np_grasp_map(x: np.ndarray) -> np.ndarray:
    """G(x) = [I_3; S(x)] (6, 3)."""
    return np.vstack([np.eye(3), np_skew(x)])


def np_equilibrium(contacts: np.ndarray, p_m: np.ndarray, mg: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """contacts (4, 3), p_m (3,), mg (3,) -> A_e (6, 12), b_e (6,)."""
    A_e = np.hstack([np_grasp_map(p) for p in np.asarray(contacts, dtype=np.float64)])
    b_e = -np_grasp_map(p_m) @ np.asarray(mg, dtype=np.float64)
    return A_e, b_e


# --------------------------------------------------------------------------- polyhedra


def tangent_basis(n: np.ndarray, t1: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unit n and an orthonormal right-handed (t1, t2, n). t1 defaults to n × (least aligned axis)."""
    n = np.asarray(n, dtype=np.float64)
    n = n / np.linalg.norm(n)
    if t1 is None:
        e = np.eye(3)[np.argmin(np.abs(n))]
        t1 = np.cross(n, e)
    t1 = np.asarray(t1, dtype=np.float64)
    t1 = t1 - (t1 @ n) * n
    t1 = t1 / np.linalg.norm(t1)
    t2 = np.cross(n, t1)
    return n, t1, t2


def np_friction_cone(
    n: np.ndarray, mu: float, K: int, t1: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The K-gon cone inscribed in the friction cone |t·f| <= mu n·f.

    Edges v_k = cos(g) n + sin(g) (cos(th_k) t1 + sin(th_k) t2), g = atan(mu), th_k = 2 pi k / K
    (unit vectors on the circular cone). Facet k is the plane through 0, v_k, v_{k+1}, with unit
    normal a_k oriented so that a_k·n < 0 (the cone is a_k·f <= 0).
    Returns A (K, 3) unit rows, b (K,) zeros, edges (K, 3).
    """
    n, t1, t2 = tangent_basis(n, t1)
    g = np.arctan(mu)
    th = 2.0 * np.pi * np.arange(K) / K
    edges = np.cos(g) * n[None, :] + np.sin(g) * (np.cos(th)[:, None] * t1 + np.sin(th)[:, None] * t2)
    A = np.cross(edges, np.roll(edges, -1, axis=0))
    A /= np.linalg.norm(A, axis=1, keepdims=True)
    A *= -np.sign(A @ n)[:, None]
    return A, np.zeros(K), edges


def theorem3_fmax(JT: np.ndarray, tau_max: np.ndarray, directions: np.ndarray) -> np.ndarray:
    """f_max along each unit direction (D, 3): min_j tau_max[j] / |(JT v)_j| (eq. 19)."""
    u = np.abs(np.asarray(directions) @ np.asarray(JT).T)  # (D, 4)
    with np.errstate(divide="ignore"):
        return np.min(np.asarray(tau_max)[None, :] / u, axis=1)


def np_exact_polyhedron(
    n: np.ndarray, mu: float, K: int, JT: np.ndarray, tau_max: np.ndarray, t1: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Cone facets, then +JT[j]·f <= tau_max[j] (j = 0..3), then -JT[j]·f <= tau_max[j].

    Returns A (K+8, 3), b (K+8,). The torque rows are raw (not normalized).
    """
    A_c, b_c, _ = np_friction_cone(n, mu, K, t1)
    JT = np.asarray(JT, dtype=np.float64)
    tau = np.asarray(tau_max, dtype=np.float64)
    return np.vstack([A_c, JT, -JT]), np.concatenate([b_c, tau, tau])


def edge_tips(n, mu, K, JT, tau_max, t1=None) -> np.ndarray:
    """t_k = f_max,k v_k (K, 3), the polyhedron's vertices besides 0 (Theorem 3)."""
    _, _, edges = np_friction_cone(n, mu, K, t1)
    return theorem3_fmax(JT, tau_max, edges)[:, None] * edges


def np_hull_polyhedron(
    n: np.ndarray, mu: float, K: int, JT: np.ndarray, tau_max: np.ndarray, t1: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Eq. (28), hull cap: cone facets (K), then the cap facets of conv{0, t_1..t_K} not through 0.

    The cap comes from scipy's ConvexHull (Qhull, triangulated): a triangulated cap over K
    extreme points has K-2 triangles; coplanar triangles repeat the same plane, which is
    harmless. Cap rows are unit (a, b) with b > 0. Rows are padded to 2K-2 with (0, +inf).
    Returns A (2K-2, 3), b (2K-2,).
    """
    A_c, b_c, _ = np_friction_cone(n, mu, K, t1)
    tips = edge_tips(n, mu, K, JT, tau_max, t1)
    pts = np.vstack([np.zeros(3), tips])
    hull = ConvexHull(pts)
    eq = hull.equations  # a·x + c <= 0 inside, |a| = 1
    scale = np.max(np.linalg.norm(tips, axis=1))
    cap = eq[-eq[:, 3] > 1e-9 * scale]
    if len(cap) > K - 2:
        raise RuntimeError(f"cap has {len(cap)} facets, more than K-2 = {K - 2}")
    A = np.zeros((2 * K - 2, 3))
    b = np.full(2 * K - 2, np.inf)
    A[:K], b[:K] = A_c, b_c
    A[K : K + len(cap)] = cap[:, :3]
    b[K : K + len(cap)] = -cap[:, 3]
    return A, b


def np_printed_polyhedron(
    n: np.ndarray, mu: float, K: int, JT: np.ndarray, tau_max: np.ndarray, t1: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Eq. (28) as printed: cone facets (K), then for every triple of tips (K choose 3) the
    plane through the three, as a unit row oriented so that the origin is inside (b > 0).
    Triples of collinear tips or with the plane through the origin are left out (no row).
    Returns A (K + T, 3), b (K + T,) with T <= C(K, 3), in no particular order.
    """
    A_c, b_c, _ = np_friction_cone(n, mu, K, t1)
    tips = edge_tips(n, mu, K, JT, tau_max, t1)
    scale = np.max(np.linalg.norm(tips, axis=1))
    rows, rhs = [], []
    for i, j, k in itertools.combinations(range(K), 3):
        w = np.cross(tips[j] - tips[i], tips[k] - tips[i])
        if np.linalg.norm(w) <= 1e-12 * scale * scale:
            continue
        w /= np.linalg.norm(w)
        d = w @ tips[i]
        if abs(d) <= 1e-12 * scale:
            continue
        rows.append(np.sign(d) * w)
        rhs.append(abs(d))
    return np.vstack([A_c, np.array(rows).reshape(-1, 3)]), np.concatenate([b_c, rhs])


def pad_rows(A: np.ndarray, b: np.ndarray, R: int) -> tuple[np.ndarray, np.ndarray]:
    """Pad (r, 3), (r,) to (R, 3), (R,) with padding rows a = 0, b = +inf."""
    r = A.shape[0]
    if r > R:
        raise ValueError(f"{r} rows do not fit in R = {R}")
    Ap = np.zeros((R, 3))
    bp = np.full(R, np.inf)
    Ap[:r], bp[:r] = A, b
    return Ap, bp


def real_rows(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Mask (…,R) of the rows that are not padding (a != 0 or b finite)."""
    return (np.linalg.norm(A, axis=-1) > 0) | np.isfinite(b)


def normalized_distances(A_f: np.ndarray, b_f: np.ndarray, forces: np.ndarray) -> np.ndarray:
    """(b_il - a_il·f_i)/||a_il|| (…, 4, R) with +inf for padding rows (eqs. 34-35)."""
    A_f = np.asarray(A_f)
    b_f = np.asarray(b_f)
    nrm = np.linalg.norm(A_f, axis=-1)
    real = nrm > 0
    with np.errstate(invalid="ignore", divide="ignore"):
        d = (b_f - np.einsum("...ij,...j->...i", A_f, np.asarray(forces))) / np.where(real, nrm, 1.0)
    return np.where(real, d, np.inf)


# --------------------------------------------------------------------------- LPs


def _highs_max_t(rows, rhs, A_eq, b_eq) -> tuple[float, np.ndarray, str]:
    """HiGHS on max x[12] s.t. rows·x <= rhs, A_eq x = b_eq, x ∈ R^13 free; (t, f (4, 3), status)."""
    c = np.zeros(13)
    c[12] = -1.0
    res = linprog(
        c, A_ub=np.array(rows), b_ub=np.array(rhs), A_eq=A_eq, b_eq=b_eq,
        bounds=[(None, None)] * 13, method="highs", options=HIGHS_OPTIONS,
    )  # fmt: skip
    status = _LINPROG_STATUS.get(res.status, "error")
    if status != "optimal":
        return float("nan"), np.full((4, 3), np.nan), status
    return float(res.x[12]), res.x[:12].reshape(4, 3), status


def highs_margin(A_e: np.ndarray, b_e: np.ndarray, A_f: np.ndarray, b_f: np.ndarray) -> tuple[float, np.ndarray, str]:
    """V* = max_{f, V} V  s.t.  A_e f = b_e,  a_il·f/||a_il|| + V <= b_il/||a_il||.

    A_e (6, 12), b_e (6,), A_f (4, R, 3), b_f (4, R); padding rows (a = 0) are dropped.
    Returns (V, f (4, 3), status) with status in {"optimal", "unbounded", "infeasible", ...};
    V and f are NaN unless optimal.
    """
    A_e = np.asarray(A_e, dtype=np.float64)
    b_e = np.asarray(b_e, dtype=np.float64)
    rows, rhs = [], []
    for i in range(4):
        for a, b in zip(np.asarray(A_f[i], dtype=np.float64), np.asarray(b_f[i], dtype=np.float64)):
            nrm = np.linalg.norm(a)
            if nrm == 0.0:
                continue
            r = np.zeros(13)
            r[3 * i : 3 * i + 3] = a / nrm
            r[12] = 1.0
            rows.append(r)
            rhs.append(b / nrm)
    return _highs_max_t(rows, rhs, np.hstack([A_e, np.zeros((6, 1))]), b_e)


def highs_resistance(
    A_e: np.ndarray, b_e: np.ndarray, A_f: np.ndarray, b_f: np.ndarray, p_m: np.ndarray, u: np.ndarray
) -> tuple[float, np.ndarray, str]:
    """max_{f, t} t  s.t.  A_e f + G(p_m) u t = b_e,  A_f f <= b_f (raw rows, padding dropped).

    t is free (negative when even t = 0 is not admissible). Returns (t, f (4, 3), status).
    """
    A_e = np.asarray(A_e, dtype=np.float64)
    rows, rhs = [], []
    for i in range(4):
        for a, b in zip(np.asarray(A_f[i], dtype=np.float64), np.asarray(b_f[i], dtype=np.float64)):
            if np.linalg.norm(a) == 0.0:
                continue
            r = np.zeros(13)
            r[3 * i : 3 * i + 3] = a
            rows.append(r)
            rhs.append(b)
    w = np_grasp_map(p_m) @ np.asarray(u, dtype=np.float64)
    return _highs_max_t(rows, rhs, np.hstack([A_e, w[:, None]]), np.asarray(b_e, dtype=np.float64))


# --------------------------------------------------------------------------- ellipsoid


def numpy_ellipsoid(contacts: np.ndarray, p_m: np.ndarray, margin: float) -> tuple[np.ndarray, np.ndarray, float]:
    """SVD of M = G(p_m)^+ A_e (3, 12) (eqs. 39-43).

    Returns sigma (3,) descending, U (3, 3) left singular vectors as columns, xi = margin·sigma_3.
    """
    A_e, _ = np_equilibrium(contacts, p_m, np.zeros(3))
    M = np.linalg.pinv(np_grasp_map(p_m)) @ A_e
    U, s, _ = np.linalg.svd(M)
    return s, U, float(margin) * float(s[-1])


def robust_order_key(g: dict) -> tuple:
    """The served order of grasp records within a stable pose (docs/contracts.md): P(hold)
    descending, then ξ_q05 descending, then ξ descending; records without a robust field last."""
    r = g.get("robust")
    if r is None:
        return (1, 0.0, 0.0, -g["quality"]["xi_N"])
    return (0, -r["p_hold"], -r["xi_q05_N"], -g["quality"]["xi_N"])
