"""The engine's polyhedron builders against numpy/scipy references (tests/reference.py).

- friction_cone: edges on the circular cone |t·f| = mu n·f, equally spaced, facets through
  adjacent edges; equal (as sets) to the numpy construction started at the engine's first edge.
- exact_polyhedron: cone rows then ±JT[j]·f <= tau_max[j].
- hull_polyhedron (28): its feasible set is conv{0, t_1..t_K} (scipy ConvexHull), checked by
  vertices and by sampled points; it lies inside the exact polyhedron.
- Example 2 of the paper: all joints 0, n = (0, 0, -1), mu = 2.86, on the paper hand.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import ConvexHull

from tests import reference as ref

KS = (3, 4, 6, 8, 12)
N_POLY = 16


def _draw(K: int, seed: int, n: int = N_POLY):
    rng = np.random.default_rng(seed)
    normals = rng.normal(size=(n, 3)) * rng.uniform(0.3, 3.0, size=(n, 1))  # not unit on purpose
    mu = rng.uniform(0.2, 3.0, size=n)
    JT = rng.uniform(0.05, 0.3, size=(n, 4, 3)) * rng.choice([-1.0, 1.0], size=(n, 4, 3))
    tau = rng.uniform(0.5, 15.0, size=(n, 4))
    return normals, mu, JT, tau


def _unit_rows(A, b):
    nrm = np.linalg.norm(A, axis=-1)
    return A / nrm[..., None], b / nrm


def _same_row_sets(A1, b1, A2, b2, tol=1e-9):
    """Rows (a, b) of two half-space lists describe the same set of planes (after normalizing)."""
    A1, b1 = _unit_rows(A1, b1)
    A2, b2 = _unit_rows(A2, b2)
    X1, X2 = np.hstack([A1, b1[:, None]]), np.hstack([A2, b2[:, None]])
    scale = max(1.0, np.max(np.abs(X1[:, 3])))
    for X, Y in ((X1, X2), (X2, X1)):
        d = np.linalg.norm((X[:, None, :] - Y[None, :, :]) / np.array([1, 1, 1, scale]), axis=-1)
        if not (d.min(axis=1) <= tol).all():
            return False
    return True


@pytest.fixture(scope="module", params=KS)
def built(request):
    from jaxgrasp import exact_polyhedron, friction_cone, hull_polyhedron

    K = request.param
    normals, mu, JT, tau = _draw(K, seed=100 + K)
    cone = friction_cone(normals, mu, K)
    exact = exact_polyhedron(normals, mu, K, JT, tau)
    hull = hull_polyhedron(normals, mu, K, JT, tau)
    to_np = lambda t: tuple(np.asarray(x) for x in t)
    return K, (normals, mu, JT, tau), to_np(cone), to_np(exact), to_np(hull)


def _t1(normal, edge0):
    n = normal / np.linalg.norm(normal)
    return edge0 - (edge0 @ n) * n


# --------------------------------------------------------------------------- cone


def test_cone_geometry(built):
    K, (normals, mu, _, _), (A, b, edges), _, _ = built
    assert A.shape == (N_POLY, K, 3) and b.shape == (N_POLY, K) and edges.shape == (N_POLY, K, 3)
    n = normals / np.linalg.norm(normals, axis=-1, keepdims=True)
    assert np.allclose(np.linalg.norm(edges, axis=-1), 1.0, atol=1e-14)
    # edges on the circular cone: n·v = cos(atan mu), tangential part = mu n·v
    nv = np.einsum("nk,nik->ni", n, edges)
    assert np.allclose(nv, 1.0 / np.sqrt(1.0 + mu[:, None] ** 2), atol=1e-13)
    tang = np.linalg.norm(edges - nv[..., None] * n[:, None, :], axis=-1)
    assert np.allclose(tang, mu[:, None] * nv, atol=1e-13)
    # equally spaced around n, in one rotational sense
    cosang = np.einsum("nik,nik->ni", edges, np.roll(edges, -1, axis=1))
    assert np.allclose(cosang, cosang[:, :1], atol=1e-13)
    # facet k passes through edges k and k+1, the cone lies on its a·f <= 0 side, b = 0
    assert np.allclose(b, 0.0)
    assert np.allclose(np.einsum("nik,nik->ni", A, edges), 0.0, atol=1e-13)
    assert np.allclose(np.einsum("nik,nik->ni", A, np.roll(edges, -1, axis=1)), 0.0, atol=1e-13)
    assert (np.einsum("nik,njk->nij", A, edges) <= 1e-13).all()
    assert (np.einsum("nik,nk->ni", A, n) < 0).all()


def test_cone_equals_reference(built):
    K, (normals, mu, _, _), (A, b, edges), _, _ = built
    for j in range(N_POLY):
        Ar, br, er = ref.np_friction_cone(normals[j], mu[j], K, t1=_t1(normals[j], edges[j, 0]))
        d = np.linalg.norm(edges[j][:, None] - er[None], axis=-1)
        assert (d.min(axis=1) <= 1e-12).all() and (d.min(axis=0) <= 1e-12).all()
        assert _same_row_sets(A[j], b[j] + 0.0, Ar, br)


def test_cone_is_inscribed(built):
    """Conic combinations of the edges satisfy the circular friction cone |t·f| <= mu n·f."""
    K, (normals, mu, _, _), (_, _, edges), _, _ = built
    rng = np.random.default_rng(K)
    n = normals / np.linalg.norm(normals, axis=-1, keepdims=True)
    w = rng.exponential(size=(N_POLY, 200, K))
    f = np.einsum("nsk,nkd->nsd", w, edges)
    nf = np.einsum("nsd,nd->ns", f, n)
    tf = np.linalg.norm(f - nf[..., None] * n[:, None, :], axis=-1)
    assert (tf <= mu[:, None] * nf * (1 + 1e-12)).all()


# --------------------------------------------------------------------------- exact


def test_exact_equals_reference(built):
    K, (normals, mu, JT, tau), (_, _, edges), (A, b), _ = built
    assert A.shape == (N_POLY, K + 8, 3) and b.shape == (N_POLY, K + 8)
    for j in range(N_POLY):
        Ar, br = ref.np_exact_polyhedron(normals[j], mu[j], K, JT[j], tau[j], t1=_t1(normals[j], edges[j, 0]))
        assert _same_row_sets(A[j], b[j], Ar, br)
        # raw torque rows, as the contract says (the resistance LP uses them unnormalized)
        assert _same_row_sets(A[j, K:], b[j, K:], Ar[K:], br[K:])
        assert np.allclose(np.sort(b[j, K:]), np.sort(br[K:]), rtol=1e-14)


# --------------------------------------------------------------------------- hull


def _tips(JT, tau, edges):
    return ref.theorem3_fmax(JT, tau, edges)[:, None] * edges


def test_hull_shape_and_padding(built):
    K, _, (Ac, bc, _), _, (A, b) = built
    assert A.shape == (N_POLY, 2 * K - 2, 3) and b.shape == (N_POLY, 2 * K - 2)
    assert np.allclose(A[:, :K], Ac, atol=1e-14) and np.allclose(b[:, :K], 0.0)
    cap_A, cap_b = A[:, K:], b[:, K:]
    pad = np.all(cap_A == 0, axis=-1)
    assert (np.isinf(cap_b) & (cap_b > 0))[pad].all()
    assert (np.isfinite(cap_b) & (cap_b > 0))[~pad].all()
    assert (~pad).sum(axis=1).min() >= 1


def test_hull_vertices(built):
    """0 and every tip t_k = f_max,k v_k satisfy all rows; every tip is on the cap; every real
    cap plane is a face (>= 3 tips on it)."""
    K, (_, _, JT, tau), (_, _, edges), _, (A, b) = built
    for j in range(N_POLY):
        tips = _tips(JT[j], tau[j], edges[j])
        scale = np.max(np.linalg.norm(tips, axis=1))
        real = ref.real_rows(A[j], b[j])
        Aj, bj = _unit_rows(A[j][real], b[j][real])
        slack = bj[None, :] - tips @ Aj.T  # (K, rows)
        assert (slack >= -1e-9 * scale).all()
        assert (bj >= 0).all()
        cap = slack[:, K:]
        assert (np.abs(cap).min(axis=1) <= 1e-9 * scale).all(), "a tip is not on the cap"
        assert ((np.abs(cap) <= 1e-9 * scale).sum(axis=0) >= 3).all(), "a cap row is not a face"


def test_hull_feasible_set_equals_the_convex_hull(built):
    """Sampled points: inside the engine's polyhedron <=> inside ConvexHull({0} ∪ tips)."""
    K, (normals, mu, JT, tau), (_, _, edges), _, (A, b) = built
    rng = np.random.default_rng(7 * K)
    for j in range(N_POLY):
        tips = _tips(JT[j], tau[j], edges[j])
        hull = ConvexHull(np.vstack([np.zeros(3), tips]))
        lo, hi = hull.min_bound, hull.max_bound
        span = hi - lo
        verts = np.vstack([np.zeros(3), tips])
        w = rng.dirichlet(np.full(K + 1, 0.3), size=2000)
        near = w @ verts + rng.normal(size=(2000, 3)) * 0.05 * span  # around the boundary
        pts = np.vstack([rng.uniform(lo - 0.2 * span, hi + 0.2 * span, size=(2000, 3)), near])
        # reference membership from the hull's own equations
        h_ref = pts @ hull.equations[:, :3].T + hull.equations[:, 3]
        real = ref.real_rows(A[j], b[j])
        Aj, bj = _unit_rows(A[j][real], b[j][real])
        h_eng = pts @ Aj.T - bj
        margin_ref, margin_eng = h_ref.max(axis=1), h_eng.max(axis=1)
        clear = np.abs(margin_ref) > 1e-7 * np.max(span)
        assert clear.mean() > 0.9
        assert ((margin_ref <= 0) == (margin_eng <= 0))[clear].all()
        assert ((margin_ref <= 0) & clear).sum() > 200  # the test saw the inside
        # and against the numpy reference builder started at the engine's first edge
        Ar, br = ref.np_hull_polyhedron(normals[j], mu[j], K, JT[j], tau[j], t1=_t1(normals[j], edges[j, 0]))
        rr = ref.real_rows(Ar, br)
        Ar, br = _unit_rows(Ar[rr], br[rr])
        h_np = (pts @ Ar.T - br).max(axis=1)
        assert ((h_np <= 0) == (margin_eng <= 0))[clear].all()


def test_exact_contains_hull(built):
    """conv{0, tips} ⊆ exact polyhedron: each tip meets the exact rows, one joint tight."""
    K, (_, _, JT, tau), (_, _, edges), (A, b), (Ap, bp) = built
    for j in range(N_POLY):
        tips = _tips(JT[j], tau[j], edges[j])
        scale = np.max(np.linalg.norm(tips, axis=1))
        assert (tips @ A[j].T - b[j] <= 1e-9 * np.maximum(1.0, b[j])).all()
        load = np.abs(tips @ JT[j].T) / tau[j]  # (K, 4)
        assert np.allclose(load.max(axis=1), 1.0, atol=1e-12)
        # vertices of the engine's hull polyhedron, from the engine's own rows
        real = ref.real_rows(Ap[j], bp[j])
        from scipy.spatial import HalfspaceIntersection

        hs = np.hstack([Ap[j][real], -bp[j][real][:, None]])
        interior = tips.mean(axis=0) * 0.5
        verts = HalfspaceIntersection(hs, interior).intersections
        assert (verts @ A[j].T - b[j] <= 1e-8 * max(1.0, scale)).all()
        # the vertex set is {0} ∪ tips
        want = np.vstack([np.zeros(3), tips])
        dist = np.linalg.norm(verts[:, None] - want[None], axis=-1)
        assert (dist.min(axis=1) <= 1e-7 * scale).all()
        assert (dist.min(axis=0) <= 1e-7 * scale).all()


def test_builders_batch_shapes():
    from jaxgrasp import exact_polyhedron, friction_cone, hull_polyhedron

    normals, mu, JT, tau = _draw(6, seed=1, n=10)
    flat = [np.asarray(x) for x in hull_polyhedron(normals, mu, 6, JT, tau)]
    for shape in [(), (2, 5)]:
        n = int(np.prod(shape))
        args = (
            normals[:n].reshape(shape + (3,)),
            mu[:n].reshape(shape),
            JT[:n].reshape(shape + (4, 3)),
            tau[:n].reshape(shape + (4,)),
        )
        A, b = hull_polyhedron(args[0], args[1], 6, args[2], args[3])
        assert A.shape == shape + (10, 3) and b.shape == shape + (10,)
        assert np.array_equal(np.asarray(A).reshape(n, 10, 3), flat[0][:n])
        A, b = exact_polyhedron(args[0], args[1], 6, args[2], args[3])
        assert A.shape == shape + (14, 3)
        c = friction_cone(args[0], args[1], 6)
        assert c.edges.shape == shape + (6, 3)
    # a scalar mu broadcasts against a batch of normals
    c = friction_cone(normals, np.float64(0.5), 4)
    assert c.A.shape == (10, 4, 3)


@pytest.mark.parametrize(
    "case",
    [
        "zero_normal",
        "nan_normal",
        "mu_zero",
        "mu_negative",
        "K_2",
        "K_float",
        "JT_shape",
        "tau_shape",
        "tau_nonpos",
        "batch_mismatch",
        "inf_JT",
    ],
)
def test_builders_bad_input(case):
    from jaxgrasp import exact_polyhedron, friction_cone, hull_polyhedron

    normals, mu, JT, tau = _draw(6, seed=2, n=3)
    K = 6
    if case == "zero_normal":
        normals[1] = 0.0
    elif case == "nan_normal":
        normals[0, 2] = np.nan
    elif case == "mu_zero":
        mu[2] = 0.0
    elif case == "mu_negative":
        mu[0] = -0.5
    elif case == "K_2":
        K = 2
    elif case == "K_float":
        K = 6.0
    elif case == "JT_shape":
        JT = JT[:, :, :2]
    elif case == "tau_shape":
        tau = tau[:, :3]
    elif case == "tau_nonpos":
        tau[0, 0] = 0.0
    elif case == "batch_mismatch":
        mu = mu[:2]
    elif case == "inf_JT":
        JT[1, 1, 1] = np.inf
    builders = [exact_polyhedron, hull_polyhedron]
    if case not in ("JT_shape", "tau_shape", "tau_nonpos", "inf_JT"):
        with pytest.raises(ValueError):
            friction_cone(normals, mu, K)
    for build in builders:
        with pytest.raises(ValueError):
            build(normals, mu, K, JT, tau)


# --------------------------------------------------------------------------- Example 2


@pytest.mark.parametrize("finger", [0, 3])
def test_example2_paper_hand(finger):
    """Example 2: all joints 0, n = (0, 0, -1) (Σ_h), mu = 2.86, on the paper hand.

    Fingers 0 and 3 push toward -Z_h (ERRATA, hand layout). The paper's Fig. 12 (missing)
    only shows that the cone becomes a closed polyhedron. We check that every tip f_max,k is
    finite and positive and equals Theorem 3 (both numpy on the hand's Jacobian and the
    kinematics module's ``f_max_along``), that the polyhedron is conv{0, tips} (against
    ConvexHull), and that it lies inside the exact polyhedron.
    """
    import json
    from pathlib import Path

    import jaxgrasp
    from jaxgrasp import exact_polyhedron, hull_polyhedron
    from jaxgrasp.kinematics import dir_hand_to_finger, f_max_along

    ex2 = json.loads((Path("/work/shared/seed/examples.json")).read_text())["example_2"]
    hand = jaxgrasp.paper_hand()
    q = np.zeros(5)
    n = np.asarray(ex2["normal"], dtype=np.float64)
    mu = np.float64(ex2["mu"])
    K = 8
    J = np.asarray(jaxgrasp.finger_jacobian(hand, finger, q))  # (3, 5), dp/dq in Σ_i0
    R = np.asarray(hand.R_h_i0[finger])
    JT = J[:, 1:].T @ R.T  # tau = J[:, 1:]ᵀ f_i0 with f_i0 = Rᵀ f_h
    tau = np.asarray(hand.tau_max[finger])
    A, b = (np.asarray(x) for x in hull_polyhedron(n, mu, K, JT, tau))
    Ax, bx = (np.asarray(x) for x in exact_polyhedron(n, mu, K, JT, tau))
    edges = np.asarray(jaxgrasp.friction_cone(n, mu, K).edges)
    fmax = ref.theorem3_fmax(JT, tau, edges)
    assert np.isfinite(fmax).all() and (fmax > 0).all() and (fmax < 1e5).all(), fmax
    fmax_kin = np.asarray(f_max_along(hand, finger, q, dir_hand_to_finger(hand, finger, edges)))
    assert np.allclose(fmax, fmax_kin, rtol=1e-12)
    tips = fmax[:, None] * edges
    real = ref.real_rows(A, b)
    assert real[K:].any(), "no cap: the cone was not closed"
    Au, bu = _unit_rows(A[real], b[real])
    scale = np.max(np.linalg.norm(tips, axis=1))
    assert (bu[None] - tips @ Au.T >= -1e-9 * scale).all()
    Ar, br = ref.np_hull_polyhedron(n, mu, K, JT, tau, t1=_t1(n, edges[0]))
    rng = np.random.default_rng(2)
    pts = rng.uniform(-1.2 * scale, 1.2 * scale, size=(20000, 3))
    rr = ref.real_rows(Ar, br)
    Aru, bru = _unit_rows(Ar[rr], br[rr])
    h_e = (pts @ Au.T - bu).max(axis=1)
    h_r = (pts @ Aru.T - bru).max(axis=1)
    clear = np.abs(h_r) > 1e-7 * scale
    assert (h_r <= 0).sum() > 100
    assert ((h_e <= 0) == (h_r <= 0))[clear].all()
    assert (tips @ Ax.T - bx <= 1e-9 * np.maximum(1.0, bx)).all()


# --------------------------------------------------------------------------- eq. (28) as printed


@pytest.mark.parametrize("K", (4, 6, 8))
def test_printed_equals_reference_and_lies_inside_the_hull(K):
    """printed_polyhedron: K + C(K,3) rows; its real rows are the numpy reference's planes
    through every triple of tips (as a set), and its feasible set is inside the hull cap's
    (every triple plane keeps the origin; a plane that is not a hull face cuts into it)."""
    from math import comb

    from jaxgrasp import hull_polyhedron, printed_polyhedron

    normals, mu, JT, tau = _draw(K, seed=300 + K, n=8)
    A, b = (np.asarray(x) for x in printed_polyhedron(normals, mu, K, JT, tau))
    Ah, bh = (np.asarray(x) for x in hull_polyhedron(normals, mu, K, JT, tau))
    assert A.shape == (8, K + comb(K, 3), 3) and b.shape == (8, K + comb(K, 3))
    rng = np.random.default_rng(K)
    cut = 0
    for j in range(8):
        real = ref.real_rows(A[j], b[j])
        assert np.all(b[j][real][K:] > 0)
        Ar, br = ref.np_printed_polyhedron(normals[j], mu[j], K, JT[j], tau[j])
        assert real.sum() == len(br)
        assert _same_row_sets(A[j][real], b[j][real], Ar, br)
        # the hull's cap faces are among the triple planes
        rh = ref.real_rows(Ah[j], bh[j])
        Ahu, bhu = _unit_rows(Ah[j][rh], bh[j][rh])
        Au, bu = _unit_rows(A[j][real], b[j][real])
        X, Y = np.hstack([Ahu[K:], bhu[K:, None]]), np.hstack([Au[K:], bu[K:, None]])
        scale = np.max(bhu[K:])
        assert (np.linalg.norm((X[:, None] - Y[None]) / np.array([1, 1, 1, scale]), axis=-1).min(axis=1) <= 1e-9).all()
        # points of the hull (and around it): inside the printed set => inside the hull
        _, _, edges = ref.np_friction_cone(normals[j], mu[j], K)
        verts = np.vstack([np.zeros(3), ref.edge_tips(normals[j], mu[j], K, JT[j], tau[j])])
        w = rng.dirichlet(np.full(K + 1, 0.5), size=4000)
        # shrunk toward the origin (the printed set is the hull cut down, around 0), plus noise
        pts = (w @ verts) * rng.uniform(0.0, 1.2, size=(4000, 1)) + rng.normal(size=(4000, 3)) * 0.02 * scale
        inside_t = (pts @ Au.T - bu).max(axis=1) <= -1e-9 * scale
        inside_h = (pts @ Ahu.T - bhu).max(axis=1) <= 1e-9 * scale
        assert inside_t.sum() > 200
        assert np.all(inside_h[inside_t])  # printed ⊆ hull
        cut += int((inside_h & ~inside_t).sum())
    assert cut > 0  # and strictly smaller somewhere, so the two modes differ


# --------------------------------------------------------------------------- mode names


def test_mode_names_and_dispatch():
    """The modes are named for what they are; a former name is refused with its new name, an
    unknown one with the list; constraint_polyhedron returns the named builder's rows."""
    from jaxgrasp import exact_polyhedron, hull_polyhedron, printed_polyhedron
    from jaxgrasp import polyhedron as P

    assert P.MODES == ("hull", "printed", "exact") and P.DEFAULT_MODE in P.MODES
    for old, new in (("paper", "hull"), ("triples", "printed")):
        with pytest.raises(ValueError, match=f"'{old}' was renamed to '{new}'"):
            P.check_mode(old)
    with pytest.raises(ValueError, match="expected one of 'hull', 'printed', 'exact', got 'tight'"):
        P.check_mode("tight")
    normals, mu, JT, tau = _draw(6, 11, n=3)
    for mode, build in (("hull", hull_polyhedron), ("printed", printed_polyhedron), ("exact", exact_polyhedron)):
        for x, y in zip(P.constraint_polyhedron(normals, mu, 6, JT, tau, mode), build(normals, mu, 6, JT, tau)):
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
