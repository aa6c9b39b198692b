"""jaxgrasp.grasp (configuration -> IK branches -> polyhedra -> LPs) on the paper's Example 3.

The configuration is Example 3's initial one (contacts A-D, q_s = 0, p_m,xz = (10, 63) mm, our
reading of the frames in jaxgrasp.kinematics). Checks, per finger and valid IK branch: the FK in
Σ_h lands on the contact, JT is the transpose of a central finite-difference Jacobian of the FK
w.r.t. joints 2..5, and the polyhedron rows are :func:`jaxgrasp.hull_polyhedron` called
directly. :func:`branch_combinations` is checked against a brute force over all 4**4 tuples
and a naive loop (order, truncation, batches), :func:`best_combination` against a naive loop.
"""

from __future__ import annotations

import itertools

import jax
import numpy as np
import pytest

import jaxgrasp as jg
from jaxgrasp.grasp import best_combination, branch_combinations, branch_problems, finger_constraints
from jaxgrasp.kinematics import finger_fk_hand
from pipeline.examples import G_MS2, example3_contacts_m, example_contacts_in_hand, example_p_m, paper_examples

HAND = jg.paper_hand()
K = 8
constraints = jax.jit(finger_constraints, static_argnames=("K", "mode"))


@pytest.fixture(scope="module")
def config():
    ex = paper_examples()["example_3"]
    c_m, n_m = example3_contacts_m()
    p_m = example_p_m("example_3_initial")
    contacts_h, normals_h = example_contacts_in_hand(c_m, n_m, p_m)
    mu = np.float64(paper_examples()["hand_sec_2_1"]["friction_mu_urethane_mirror"])
    q_s = np.asarray(ex["initial"]["q_s_mm"], float) * 1e-3
    mg = 2.32 * G_MS2 * np.array([0.0, 1.0, 0.0])
    return {"contacts_h": contacts_h, "normals_h": normals_h, "p_m": p_m, "mu": mu, "q_s": q_s, "mg": mg}


def _fc(cfg, contacts_h=None):
    c = cfg["contacts_h"] if contacts_h is None else contacts_h
    fc = constraints(HAND, c, cfg["normals_h"], cfg["q_s"], cfg["mu"], K=K, mode="hull")
    return jax.tree_util.tree_map(np.asarray, fc)


@pytest.fixture(scope="module")
def fc(config):
    return _fc(config)


def test_shapes_and_every_finger_reaches(fc):
    R = 2 * K - 2
    assert fc.q.shape == (4, 4, 5) and fc.valid.shape == (4, 4) and fc.valid.dtype == bool
    assert fc.JT.shape == (4, 4, 4, 3) and fc.A.shape == (4, 4, R, 3) and fc.b.shape == (4, 4, R)
    # Example 3's initial contacts are all reachable (the paper grasps with them).
    assert fc.valid.any(axis=1).all(), fc.valid
    assert np.isfinite(fc.q).all() and np.isfinite(fc.JT).all()


def test_valid_branches_reach_the_contact(config, fc):
    n_checked = 0
    for i in range(4):
        for k in np.flatnonzero(fc.valid[i]):
            q = fc.q[i, k]
            p = np.asarray(finger_fk_hand(HAND, i, q))
            np.testing.assert_allclose(p, config["contacts_h"][i], rtol=0, atol=1e-9, err_msg=f"finger {i} branch {k}")
            # The prismatic joint is the configuration's q_s (fingers 0, 1) or 0 (fingers 2, 3).
            assert q[0] == pytest.approx(config["q_s"][i] if i < 2 else 0.0, abs=1e-12)
            lo, hi = np.asarray(HAND.q_lower[i]), np.asarray(HAND.q_upper[i])
            assert np.all(q >= lo - 1e-9) and np.all(q <= hi + 1e-9), (i, k, q)
            n_checked += 1
    assert n_checked >= 4


def test_JT_is_finite_difference_jacobian(fc):
    h = 1e-6
    for i in range(4):
        ks = np.flatnonzero(fc.valid[i])
        q0 = fc.q[i, ks]  # (V, 5)
        dq = np.zeros((4, 5))
        dq[np.arange(4), np.arange(1, 5)] = h  # joints 2..5
        qp = q0[:, None, :] + dq[None]
        qm = q0[:, None, :] - dq[None]
        fd = (np.asarray(finger_fk_hand(HAND, i, qp)) - np.asarray(finger_fk_hand(HAND, i, qm))) / (2 * h)  # (V, 4, 3)
        np.testing.assert_allclose(fc.JT[i, ks], fd, rtol=0, atol=1e-6, err_msg=f"finger {i}")
        # Not trivially zero: each joint moves the pad.
        assert np.all(np.linalg.norm(fd, axis=-1) > 1e-3)


def test_polyhedron_rows_are_hull_polyhedron(config, fc):
    idx = [(i, k) for i in range(4) for k in np.flatnonzero(fc.valid[i])]
    fi = np.array([i for i, _ in idx])
    fk = np.array([k for _, k in idx])
    A, b = jg.hull_polyhedron(
        config["normals_h"][fi], np.full(len(idx), config["mu"]), K, fc.JT[fi, fk], np.asarray(HAND.tau_max)[fi]
    )
    A, b = np.asarray(A), np.asarray(b)
    np.testing.assert_allclose(fc.A[fi, fk], A, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(fc.b[fi, fk], b, rtol=1e-9, atol=1e-9)  # +inf padding must match too
    # The cone rows (b = 0) are there and the cap bounds the force: some finite b > 0.
    assert np.all(b[:, :K] == 0) and np.all(np.isfinite(b[:, K:]).any(axis=-1))


def _brute_force(valid):
    return {t for t in itertools.product(range(4), repeat=4) if all(valid[f, t[f]] for f in range(4))}


@pytest.mark.parametrize(
    "valid",
    [
        np.ones((4, 4), bool),
        np.array([[1, 0, 1, 0], [0, 1, 0, 0], [1, 1, 1, 1], [0, 0, 0, 1]], bool),
        np.array([[0, 0, 0, 1], [1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 1]], bool),
    ],
)
def test_branch_combinations_is_product_of_valid(valid):
    owners, c = branch_combinations(valid[None])
    assert c.shape == (int(np.prod(valid.sum(axis=1))), 4)
    assert np.issubdtype(c.dtype, np.integer) and np.all(owners == 0)
    rows = {tuple(int(x) for x in r) for r in c}
    assert len(rows) == len(c)  # no duplicates
    assert rows == _brute_force(valid)


def _naive_combinations(valid, max_combos=None):
    """The loop the enumerator replaces: per configuration, itertools.product of each finger's
    valid branches, the first max_combos of them."""
    owners, combos = [], []
    for n in range(len(valid)):
        choices = [np.flatnonzero(valid[n, i]) for i in range(4)]
        for k, combo in enumerate(itertools.product(*choices)):
            if max_combos is not None and k >= max_combos:
                break
            owners.append(n)
            combos.append(combo)
    return np.array(owners, int), np.array(combos, int).reshape(-1, 4)


@pytest.mark.parametrize("max_combos", [None, 1, 5, 64])
@pytest.mark.parametrize("B", [4, 2, 1])  # fewer branches: callers that keep some (jaxgrasp.robust)
def test_branch_combinations_batched_order_and_truncation(max_combos, B):
    valid = np.random.default_rng(3).uniform(size=(40, 4, B)) < 0.7
    valid[5, 2] = False  # one configuration with an unreachable finger
    valid[6] = True  # one with all 256 combinations
    owners, combos = branch_combinations(valid, max_combos)
    o_ref, c_ref = _naive_combinations(valid, max_combos)
    np.testing.assert_array_equal(owners, o_ref)
    np.testing.assert_array_equal(combos, c_ref)
    assert 5 not in owners


def test_best_combination_is_the_first_best_per_configuration():
    rng = np.random.default_rng(4)
    owners = np.sort(rng.integers(0, 12, size=200))
    V = np.round(rng.normal(size=200), 1)  # ties on purpose
    V[rng.uniform(size=200) < 0.2] = -np.inf  # not certified
    confs, rows = best_combination(V, owners)
    np.testing.assert_array_equal(confs, np.unique(owners))
    for n, r in zip(confs, rows):
        mine = np.flatnonzero(owners == n)
        assert r == mine[int(np.argmax(V[mine]))]  # argmax: the first of the best
    assert [len(x) for x in best_combination(np.zeros(0), np.zeros(0, int))] == [0, 0]


@pytest.mark.parametrize("finger", range(4))
def test_branch_combinations_empty_when_a_finger_has_none(finger):
    valid = np.ones((4, 4), bool)
    valid[finger] = False
    owners, c = branch_combinations(valid[None])
    assert c.shape == (0, 4) and owners.shape == (0,)


def test_branch_combinations_of_example3(fc):
    _, c = branch_combinations(fc.valid[None])
    assert len(c) == int(np.prod(fc.valid.sum(axis=1))) >= 1
    assert {tuple(int(x) for x in r) for r in c} == _brute_force(fc.valid)


def test_branch_problems(config, fc):
    _, combos = branch_combinations(fc.valid[None])
    A_e, b_e, A_f, b_f = (
        np.asarray(x) for x in branch_problems(fc, combos, config["contacts_h"], config["p_m"], config["mg"])
    )
    C, R = len(combos), 2 * K - 2
    assert A_e.shape == (C, 6, 12) and b_e.shape == (C, 6) and A_f.shape == (C, 4, R, 3) and b_f.shape == (C, 4, R)
    for c, combo in enumerate(combos):
        for f in range(4):
            np.testing.assert_array_equal(A_f[c, f], fc.A[f, combo[f]])
            np.testing.assert_array_equal(b_f[c, f], fc.b[f, combo[f]])
    # A_e f = sum_i (f_i; p_i x f_i), b_e = -(mg; p_m x mg), rebuilt with numpy.
    rng = np.random.default_rng(0)
    f = rng.normal(size=(4, 3))
    p = config["contacts_h"]
    wrench = np.concatenate([f.sum(0), np.cross(p, f).sum(0)])
    mg, p_m = config["mg"], config["p_m"]
    for c in range(C):
        np.testing.assert_allclose(A_e[c] @ f.reshape(12), wrench, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(b_e[c], -np.concatenate([mg, np.cross(p_m, mg)]), rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("finger", range(4))
def test_unreachable_contact_has_no_branch(config, fc, finger):
    c = config["contacts_h"].copy()
    c[finger] += np.array([0.0, 0.5, 0.0])  # 0.5 m further out along the fingers (+Y_h)
    moved = _fc(config, c)
    assert not moved.valid[finger].any(), moved.valid[finger]
    others = [i for i in range(4) if i != finger]
    np.testing.assert_array_equal(moved.valid[others], fc.valid[others])
    assert branch_combinations(moved.valid[None])[1].shape == (0, 4)
    assert np.isfinite(moved.q).all()  # invalid branches hold finite filler, never NaN


def test_bad_K_is_a_value_error(config):
    """K < 3 is rejected at the boundary (as hull_polyhedron does), not an IndexError deep inside."""
    with pytest.raises(ValueError, match="K"):
        finger_constraints(HAND, config["contacts_h"], config["normals_h"], config["q_s"], config["mu"], K=2)


def test_equilibrium_np_matches_jax_and_reference():
    """The host-side numpy equilibrium (used by the synthesis glue) equals the JAX one and an
    independent construction from the cross products, for single grasps and batches."""
    from jaxgrasp.equilibrium import equilibrium, equilibrium_np

    rng = np.random.default_rng(12)
    for lead in [(), (5,), (2, 3)]:
        c = rng.normal(size=lead + (4, 3))
        pm = rng.normal(size=lead + (3,))
        mg = rng.normal(size=lead + (3,)) * 20
        A, b = equilibrium_np(c, pm, mg)
        Aj, bj = (np.asarray(x) for x in equilibrium(c, pm, mg))
        assert A.shape == lead + (6, 12) and b.shape == lead + (6,)
        assert np.array_equal(A, Aj)
        assert np.allclose(b, bj, rtol=0, atol=1e-13)
        # independent: A_e f = (Σ f_i, Σ p_i × f_i), b_e = -(mg, p_m × mg)
        f = rng.normal(size=lead + (12,))
        fi = f.reshape(lead + (4, 3))
        want = np.concatenate([fi.sum(-2), np.cross(c, fi).sum(-2)], axis=-1)
        assert np.allclose(np.einsum("...ij,...j->...i", A, f), want, atol=1e-12)
        assert np.allclose(b, -np.concatenate([mg, np.cross(pm, mg)], axis=-1), atol=1e-13)
