"""Finger kinematics (jaxgrasp.kinematics) against independent numpy references and the paper's examples.

References written here, without jaxgrasp: the FK of errata item 1, central finite differences
of it, and Theorems 1-2 transcribed literally (with errata items 2-4 and the q5 formula from the
FK). Jitted functions are shared at module level so each finger/shape compiles once.
"""

from __future__ import annotations

import dataclasses
import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from jaxgrasp import kinematics
from jaxgrasp.hand import paper_hand
from pipeline.examples import EXAMPLE_P_M_XZ, example_contacts_in_hand, example_p_m
from tests.conftest import examples_json_path

HAND = paper_hand()
N_POSES = 2048

fk = jax.jit(kinematics.finger_fk, static_argnums=1)
frames = jax.jit(kinematics.finger_frames, static_argnums=1)
jac = jax.jit(kinematics.finger_jacobian, static_argnums=1)
ik = jax.jit(kinematics.finger_ik, static_argnums=1)
torques = jax.jit(kinematics.finger_torques, static_argnums=1)
fmax = jax.jit(kinematics.f_max_along, static_argnums=1)


# --------------------------------------------------------------------------- numpy references


def finger_params(i):
    h = HAND
    return {k: float(getattr(h, k)[i]) for k in ("z12", "x34", "y34", "x45", "y45", "z45", "pad_sign")}


def np_fk(P, q):
    """Eq. (1), errata item 1 form, for one q (5,)."""
    q1, q2, q3, q4, q5 = q
    c2, s2, c3, s3 = math.cos(q2), math.sin(q2), math.cos(q3), math.sin(q3)
    c34, s34 = math.cos(q3 + q4), math.sin(q3 + q4)
    qb5 = P["x45"] + q5
    a = P["y45"] * c34 + qb5 * s34 + P["x34"] * s3 + P["y34"] * c3
    return np.array(
        [
            c2 * a + s2 * P["z45"],
            qb5 * c34 - P["y45"] * s34 + P["x34"] * c3 - P["y34"] * s3 + P["z12"],
            q1 + s2 * a - c2 * P["z45"],
        ]
    )


def np_ik_paper(P, p, n, q1):
    """Theorems 1-2 as printed, with errata items 2-4: list of the (up to 4) solutions q (5,)."""
    px, py, pz = p
    n = n / np.linalg.norm(n)
    out = []
    r = math.hypot(px, pz - q1)
    if abs(P["z45"] / r) > 1:
        return out
    psi2 = math.atan2(px, q1 - pz)
    for s2sign in (1, -1):
        q2 = psi2 + s2sign * math.acos(P["z45"] / r)  # eq. (11), both branches (errata 4)
        c2, s2 = math.cos(q2), math.sin(q2)
        phi34 = math.atan2(n[1], n[0] * c2 + n[2] * s2)
        if P["pad_sign"] < 0:  # fingers 0, 2: errata item 2
            Q34 = math.copysign(math.pi, phi34) - phi34
        else:
            Q34 = -phi34
        c34, s34, t34 = math.cos(Q34), math.sin(Q34), math.tan(Q34)
        # corrected l3 (errata item 3)
        l3 = px * c2 + (pz - q1) * s2 - P["y45"] * c34 - t34 * (py + P["y45"] * s34 - P["z12"])
        A, B = P["x34"] + P["y34"] * t34, P["y34"] - P["x34"] * t34
        rho = math.hypot(A, B)
        if abs(l3 / rho) > 1:
            continue
        psi3 = math.atan2(A, B)
        for s3sign in (1, -1):
            q3 = psi3 + s3sign * math.acos(l3 / rho)  # eq. (12), both branches
            q4 = Q34 - q3  # eq. (13)
            # eq. (14) with the FK's X34 c3, Y34 s3 (the text prints c34, s34 there)
            q5 = (py + P["y45"] * s34 - P["x34"] * math.cos(q3) + P["y34"] * math.sin(q3) - P["z12"]) / c34 - P["x45"]
            out.append(np.array([q1, q2, q3, q4, q5]))
    return out


def wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


def ang_diff(qa, qb):
    """Max joint difference, angles (q2..q4) compared modulo 2 pi."""
    d = np.abs(qa - qb)
    d[..., 1:4] = np.abs(wrap(qa[..., 1:4] - qb[..., 1:4]))
    return d.max(axis=-1)


def sample_q(i, n, rng, shrink=0.0):
    """n joint vectors inside finger i's limits with |q3 + q4| <= q34_max (rejection sampling)."""
    lo, hi = np.asarray(HAND.q_lower[i]), np.asarray(HAND.q_upper[i])
    mid, half = (lo + hi) / 2, (hi - lo) / 2 * (1 - shrink)
    out = np.empty((0, 5))
    while len(out) < n:
        q = mid + half * rng.uniform(-1, 1, size=(4 * n, 5))
        ok = np.abs(q[:, 2] + q[:, 3]) <= float(HAND.q34_max[i]) * (1 - shrink)
        out = np.concatenate([out, q[ok]])
    return out[:n]


def touching_normals(i, q, rng, frac=0.95):
    """Normals the pad touches at q: Z5 tilted about X5 by < frac * theta_bar."""
    x5, z5 = (np.asarray(v) for v in frames(HAND, i, q))
    y5 = np.cross(z5, x5)
    tb = float(HAND.theta_bar[i])
    a = rng.uniform(-frac * tb, frac * tb, size=q.shape[:-1])[..., None]
    return np.cos(a) * z5 + np.sin(a) * y5


# --------------------------------------------------------------------------- FK / IK


@pytest.fixture(scope="module", params=range(4), ids=lambda i: f"finger{i}")
def roundtrip(request):
    i = request.param
    rng = np.random.default_rng(100 + i)
    q = sample_q(i, N_POSES, rng)
    p = np.asarray(fk(HAND, i, q))
    n = touching_normals(i, q, rng)
    sol = ik(HAND, i, p, n, q[:, 0])
    return i, q, p, n, np.asarray(sol.q), np.asarray(sol.valid)


def test_fk_matches_numpy_reference():
    rng = np.random.default_rng(1)
    for i in range(4):
        q = sample_q(i, 64, rng)
        ref = np.stack([np_fk(finger_params(i), qq) for qq in q])
        np.testing.assert_allclose(np.asarray(fk(HAND, i, q)), ref, atol=1e-14)


def test_fk_ik_roundtrip(roundtrip):
    """FK(IK(p)) = p to 1e-9 m; the pose that generated p is among the valid branches."""
    i, q, p, n, qs, valid = roundtrip
    assert valid.any(axis=-1).all(), f"finger {i}: {np.sum(~valid.any(-1))} reachable poses got no valid branch"
    assert np.isfinite(qs).all()
    p_back = np.asarray(fk(HAND, i, qs))  # (N, 4, 3)
    err = np.linalg.norm(p_back - p[:, None, :], axis=-1)
    assert err[valid].max() <= 1e-9
    d = np.where(valid, ang_diff(qs, q[:, None, :]), np.inf).min(axis=-1)
    assert d.max() <= 1e-8


def test_ik_solutions_satisfy_constraint_2_and_limits(roundtrip):
    i, q, p, n, qs, valid = roundtrip
    x5, z5 = (np.asarray(v) for v in frames(HAND, i, qs))
    nn = n / np.linalg.norm(n, axis=-1, keepdims=True)
    x5n = np.einsum("bkj,bj->bk", x5, nn)
    z5n = np.einsum("bkj,bj->bk", z5, nn)
    assert np.abs(x5n[valid]).max() <= 1e-9
    assert z5n[valid].min() >= math.cos(float(HAND.theta_bar[i])) - 1e-12
    lo, hi = np.asarray(HAND.q_lower[i]), np.asarray(HAND.q_upper[i])
    qv = qs[valid]
    assert (qv >= lo - 1e-9).all() and (qv <= hi + 1e-9).all()
    assert (np.abs(qv[:, 2] + qv[:, 3]) <= math.pi / 2 + 1e-9).all()


def test_ik_matches_paper_formulas():
    """The division-free fast path gives the same solutions as Theorems 1-2 transcribed literally."""
    rng = np.random.default_rng(7)
    for i in range(4):
        P = finger_params(i)
        q = sample_q(i, 64, rng, shrink=0.02)
        p = np.asarray(fk(HAND, i, q))
        n = touching_normals(i, q, rng)
        sol = ik(HAND, i, p, n, q[:, 0])
        for b in range(len(q)):
            ref = np_ik_paper(P, p[b], n[b], q[b, 0])
            ref_valid = [r for r in ref if np.linalg.norm(np_fk(P, r) - p[b]) < 1e-9]
            fast = np.asarray(sol.q[b])[np.asarray(sol.valid[b])]
            # every valid fast branch is a paper solution, and the generating pose is in both
            for f in fast:
                assert min(ang_diff(f, r) for r in ref) <= 1e-8
            assert min(ang_diff(q[b], r) for r in ref_valid) <= 1e-8


def test_ik_unreachable_is_invalid_and_finite():
    rng = np.random.default_rng(3)
    p = rng.uniform(-2, 2, size=(N_POSES, 3))  # mostly far outside the workspace
    p[:8] = 0.0  # on the q2 axis: r = 0
    n = rng.normal(size=(N_POSES, 3))
    n[8:16] = [0.0, 0.0, 1.0]  # along Y5 for q2 = 0: no pad orientation
    sol = ik(HAND, 0, p, n, 0.0)
    assert np.isfinite(np.asarray(sol.q)).all()
    assert not np.asarray(sol.valid)[:16].any()
    assert np.asarray(sol.valid).mean() < 0.05


def test_ik_cos_sin_are_those_of_its_angles():
    """The IK's checks use cos/sin built from its quotients and square roots (angle-sum
    identities), not from its angles: on every branch, valid or not, they must be the cos/sin
    of the angles it returns (numpy's), and its Z5·n that of :func:`finger_frames`."""
    rng = np.random.default_rng(11)
    for i in range(4):
        q = sample_q(i, 400, rng)
        p = np.array(fk(HAND, i, q))
        n = touching_normals(i, q, rng)
        p[:100] += rng.normal(0.0, 0.05, (100, 3))  # unreachable and degenerate ones too
        p[100:110] = 0.0
        F = kinematics._finger(HAND, i)
        out = jax.jit(kinematics._ik_branches)(F, p, n, q[:, 0])
        qq, z5n, nn, t = np.asarray(out[0]), np.asarray(out[2]), np.asarray(out[3]), out[5]
        q2, q3, q34 = qq[..., 1], qq[..., 2], qq[..., 2] + qq[..., 3]
        for got, ref in ((t.c2, np.cos(q2)), (t.s2, np.sin(q2)), (t.c3, np.cos(q3)), (t.s3, np.sin(q3)),
                         (t.c34, np.cos(q34)), (t.s34, np.sin(q34))):  # fmt: skip
            np.testing.assert_allclose(np.asarray(got), ref, rtol=0, atol=1e-12)
        _, z5 = kinematics.finger_frames(HAND, i, qq)
        np.testing.assert_allclose(z5n, np.sum(np.asarray(z5) * nn[:, None, :], axis=-1), rtol=0, atol=1e-12)


def test_ik_gradients_are_nan_free():
    rng = np.random.default_rng(4)
    q = sample_q(2, 64, rng)
    p = np.array(fk(HAND, 2, q))
    n = touching_normals(2, q, rng)
    p[:16] = rng.uniform(-1, 1, size=(16, 3))  # unreachable ones too
    p[16:20] = 0.0

    def loss(pp, nn):
        s = kinematics.finger_ik(HAND, 2, pp, nn, 0.0)
        return jnp.sum(jnp.where(s.valid[..., None], s.q, 0.0) ** 2)

    gp, gn = jax.jit(jax.grad(loss, argnums=(0, 1)))(jnp.asarray(p), jnp.asarray(n))
    assert np.isfinite(np.asarray(gp)).all() and np.isfinite(np.asarray(gn)).all()
    assert np.abs(np.asarray(gp)[20:]).max() > 0  # valid branches do carry gradient


# --------------------------------------------------------------------------- Jacobian, statics


def test_jacobian_matches_central_differences():
    rng = np.random.default_rng(5)
    h = 1e-6
    for i in range(4):
        P = finger_params(i)
        q = sample_q(i, 32, rng)
        J = np.asarray(jac(HAND, i, q))
        for b in range(len(q)):
            fd = np.stack([(np_fk(P, q[b] + h * e) - np_fk(P, q[b] - h * e)) / (2 * h) for e in np.eye(5)], axis=-1)
            np.testing.assert_allclose(J[b], fd, atol=1e-6)


def test_torques_are_jacobian_transpose():
    rng = np.random.default_rng(6)
    q = sample_q(1, 16, rng)
    f = rng.normal(size=(16, 3))
    J = np.asarray(jac(HAND, 1, q))
    np.testing.assert_allclose(np.asarray(torques(HAND, 1, q, f)), np.einsum("bij,bi->bj", J[:, :, 1:], f), atol=1e-14)


@pytest.mark.parametrize("i", range(4))
def test_theorem3_f_max(i):
    """At f_max along n_f the most loaded joint is exactly at its limit; 1 % more exceeds it."""
    rng = np.random.default_rng(10 + i)
    q = sample_q(i, 512, rng)
    n_f = rng.normal(size=(512, 3))
    n_f /= np.linalg.norm(n_f, axis=-1, keepdims=True)
    fm = np.asarray(fmax(HAND, i, q, n_f))
    tau_max = np.asarray(HAND.tau_max[i])
    assert np.isfinite(fm).all() and (fm > 0).all()
    load = np.abs(np.asarray(torques(HAND, i, q, fm[:, None] * n_f))) / tau_max
    np.testing.assert_allclose(load.max(axis=-1), 1.0, atol=1e-9)
    load2 = np.abs(np.asarray(torques(HAND, i, q, 1.01 * fm[:, None] * n_f))) / tau_max
    assert (load2.max(axis=-1) > 1.0).all()


def test_f_max_ignores_unloaded_joint_and_has_finite_gradient():
    # Along Z5 (normal to X5 = dp/dq5) joint 5 carries no load: u5 = 0 does not bound f_max.
    rng = np.random.default_rng(11)
    q = sample_q(0, 8, rng)
    _, z5 = frames(HAND, 0, q)
    u = np.abs(np.asarray(torques(HAND, 0, q, z5)))
    expect = (np.asarray(HAND.tau_max[0])[:3] / u[:, :3]).min(axis=-1)
    np.testing.assert_allclose(np.asarray(fmax(HAND, 0, q, z5)), expect, rtol=1e-12)
    g = jax.grad(lambda qq: jnp.sum(kinematics.f_max_along(HAND, 0, qq, jnp.asarray(z5))))(jnp.asarray(q))
    assert np.isfinite(np.asarray(g)).all()


# --------------------------------------------------------------------------- batching (hypothesis)

SHAPES = st.sampled_from([(), (3,), (2, 4)])


@settings(max_examples=12, deadline=None)
@given(shape=SHAPES, seed=st.integers(0, 2**31 - 1))
def test_batched_equals_per_element(shape, seed):
    i = 1
    rng = np.random.default_rng(seed)
    size = int(np.prod(shape))
    q = sample_q(i, max(size, 1), rng)[: max(size, 1)].reshape(shape + (5,))
    n_f = rng.normal(size=shape + (3,))
    p = np.asarray(fk(HAND, i, q))
    n = touching_normals(i, q, rng)
    out = {
        "fk": np.asarray(fk(HAND, i, q)),
        "jac": np.asarray(jac(HAND, i, q)),
        "fmax": np.asarray(fmax(HAND, i, q, n_f)),
    }
    sol = ik(HAND, i, p, n, q[..., 0])
    assert out["fk"].shape == shape + (3,) and out["jac"].shape == shape + (3, 5) and out["fmax"].shape == shape
    assert sol.q.shape == shape + (4, 5) and sol.valid.shape == shape + (4,)
    for idx in np.ndindex(*shape):
        np.testing.assert_allclose(out["fk"][idx], np.asarray(fk(HAND, i, q[idx])), rtol=0, atol=1e-15)
        np.testing.assert_allclose(out["jac"][idx], np.asarray(jac(HAND, i, q[idx])), rtol=0, atol=1e-15)
        np.testing.assert_allclose(out["fmax"][idx], np.asarray(fmax(HAND, i, q[idx], n_f[idx])), rtol=1e-15)
        s1 = ik(HAND, i, p[idx], n[idx], q[idx][0])
        np.testing.assert_array_equal(np.asarray(sol.valid)[idx], np.asarray(s1.valid))
        np.testing.assert_allclose(np.asarray(sol.q)[idx], np.asarray(s1.q), rtol=0, atol=1e-12)


def test_ik_broadcasts_scalar_q1_and_single_normal():
    q = sample_q(0, 6, np.random.default_rng(12)).reshape(2, 3, 5)
    q[..., 0] = 0.02
    p = np.asarray(fk(HAND, 0, q))
    _, z5 = frames(HAND, 0, q[0, 0])
    sol = kinematics.finger_ik(HAND, 0, p, np.asarray(z5), 0.02)
    assert sol.q.shape == (2, 3, 4, 5)
    assert np.asarray(sol.valid)[0, 0].any()


# --------------------------------------------------------------------------- frames and layout


def test_hand_frame_helpers_round_trip():
    rng = np.random.default_rng(13)
    pts = rng.normal(size=(5, 3))
    for i in range(4):
        back = kinematics.point_finger_to_hand(HAND, i, kinematics.point_hand_to_finger(HAND, i, pts))
        np.testing.assert_allclose(np.asarray(back), pts, atol=1e-15)
        vb = kinematics.dir_finger_to_hand(HAND, i, kinematics.dir_hand_to_finger(HAND, i, pts))
        np.testing.assert_allclose(np.asarray(vb), pts, atol=1e-15)
        q = sample_q(i, 5, rng)
        p = np.asarray(fk(HAND, i, q))
        n = touching_normals(i, q, rng)
        ph = kinematics.point_finger_to_hand(HAND, i, p)
        nh = kinematics.dir_finger_to_hand(HAND, i, n)
        np.testing.assert_allclose(np.asarray(kinematics.finger_fk_hand(HAND, i, q)), np.asarray(ph), atol=1e-15)
        s_h = kinematics.finger_ik_hand(HAND, i, ph, nh, q[:, 0])
        s_0 = ik(HAND, i, p, n, q[:, 0])
        np.testing.assert_array_equal(np.asarray(s_h.valid), np.asarray(s_0.valid))
        np.testing.assert_allclose(np.asarray(s_h.q), np.asarray(s_0.q), atol=1e-9)


def test_layout_reading():
    """Fingers point along +Y_h; pads of 0/3 push +Z_h and of 1/2 push -Z_h; q1 moves 0/1 along +X_h."""
    q0 = np.zeros(5)
    reach = float(HAND.x45[0] + HAND.x34[0] + HAND.z12[0])
    push = []
    for i in range(4):
        p = np.asarray(kinematics.finger_fk(HAND, i, q0))
        np.testing.assert_allclose(p[1], reach, atol=1e-15)
        _, z5 = kinematics.finger_frames(HAND, i, q0)
        push.append(np.asarray(kinematics.dir_finger_to_hand(HAND, i, z5)))
    np.testing.assert_allclose(np.array(push), [[0, 0, 1], [0, 0, -1], [0, 0, -1], [0, 0, 1]], atol=1e-15)
    axis = lambda i, q1: np.asarray(kinematics.point_finger_to_hand(HAND, i, [0.0, 0.0, q1]))  # q2 axis at y_b = 0
    for q1 in (0.0, 0.05, 0.110):
        d03 = axis(0, q1) - axis(3, 0.0)
        d12 = axis(1, q1) - axis(2, 0.0)
        np.testing.assert_allclose(d03, [float(HAND.l2_min) + q1, 0, 0], atol=1e-15)
        np.testing.assert_allclose(d12, [float(HAND.l2_min) + q1, 0, 0], atol=1e-15)
        np.testing.assert_allclose(axis(1, q1) - axis(0, q1), [0, 0, float(HAND.l1)], atol=1e-15)
    np.testing.assert_allclose(axis(0, 0.110)[0] - axis(3, 0.0)[0], float(HAND.l2_max), atol=1e-15)


def test_errata_q34_form_equals_atan2_form():
    """Q34 = sgn(phi34) pi - phi34 (fingers 0, 2) and -phi34 (1, 3), errata item 2, mod 2 pi."""
    rng = np.random.default_rng(14)
    for i in range(4):
        q = sample_q(i, 64, rng)
        n = touching_normals(i, q, rng)
        p = np.asarray(fk(HAND, i, q))
        s = ik(HAND, i, p, n, q[:, 0])
        qs, v = np.asarray(s.q), np.asarray(s.valid)
        c2, s2 = np.cos(qs[..., 1]), np.sin(qs[..., 1])
        phi = np.arctan2(n[:, None, 1], n[:, None, 0] * c2 + n[:, None, 2] * s2)
        Q34 = np.sign(phi) * np.pi - phi if HAND.pad_sign[i] < 0 else -phi
        assert np.abs(wrap(qs[..., 2] + qs[..., 3] - Q34))[v].max() < 1e-12


# --------------------------------------------------------------------------- paper examples


@pytest.fixture(scope="module")
def examples():
    return json.loads(examples_json_path().read_text())


def _example_ik(examples, key, ex_key, hand=HAND, q_s=(0.0, 0.0)):
    e = examples[ex_key]
    c = np.array([e["contacts_m_mm"][k] for k in "ABCD"], float) / 1000.0
    n = np.array([e["normals_m"][k] for k in "ABCD"], float)
    ch, nh = example_contacts_in_hand(c, n, example_p_m(key))
    q1 = (q_s[0], q_s[1], 0.0, 0.0)
    return [kinematics.finger_ik_hand(hand, i, ch[i], nh[i], q1[i]) for i in range(4)]


@pytest.mark.parametrize(
    "key, ex_key", [("example_1", "example_1"), ("example_3_initial", "example_3")], ids=["ex1", "ex3_initial"]
)
def test_example_contacts_reachable(examples, key, ex_key):
    """All four contacts of Example 1 (q11 = q21 = 0) and of Example 3's initial pose (q_s = 0)."""
    if ex_key == "example_1":
        assert tuple(examples["example_1"]["q11_q21_mm"]) == (0, 0)
    else:
        assert tuple(examples["example_3"]["initial"]["q_s_mm"]) == (0, 0)
        assert tuple(np.array(EXAMPLE_P_M_XZ[key]) * 1000) == tuple(examples["example_3"]["initial"]["p_m_xz_mm"])
    sols = _example_ik(examples, key, ex_key)
    assert all(bool(np.asarray(s.valid).any()) for s in sols), [np.asarray(s.valid).tolist() for s in sols]
    # margin: still reachable with theta_bar 3 deg smaller and all ranges shrunk by 1 deg / 1 mm
    lo, hi = np.array(HAND.q_lower), np.array(HAND.q_upper)
    shrink = np.array([0.0, math.radians(1), math.radians(1), math.radians(1), 0.001])
    tight = dataclasses.replace(
        HAND,
        theta_bar=HAND.theta_bar - math.radians(3),
        q_lower=jnp.asarray(np.where(lo < hi, lo + shrink, lo)),
        q_upper=jnp.asarray(np.where(lo < hi, hi - shrink, hi)),
        q34_max=HAND.q34_max - math.radians(1),
    )
    assert all(bool(np.asarray(s.valid).any()) for s in _example_ik(examples, key, ex_key, tight))


def test_example_normals_face_the_pads(examples):
    """Contact i is pushed by finger i: the normals have a positive component along the pad at q = 0."""
    for key, ex_key in (("example_1", "example_1"), ("example_3_initial", "example_3")):
        e = examples[ex_key]
        c = np.array([e["contacts_m_mm"][k] for k in "ABCD"], float) / 1000.0
        n = np.array([e["normals_m"][k] for k in "ABCD"], float)
        _, nh = example_contacts_in_hand(c, n, example_p_m(key))
        for i in range(4):
            _, z5 = kinematics.finger_frames(HAND, i, np.zeros(5))
            assert float(np.asarray(kinematics.dir_finger_to_hand(HAND, i, z5)) @ nh[i]) > 0.4


# --------------------------------------------------------------------------- input validation


@pytest.mark.parametrize(
    "call, match",
    [
        (lambda: kinematics.finger_fk(HAND, 0, np.zeros(4)), r"q: expected shape \(\.\.\., 5\)"),
        (lambda: kinematics.finger_fk(HAND, 0, [0, 0, np.nan, 0, 0]), "q: contains NaN or inf"),
        (lambda: kinematics.finger_fk(HAND, 4, np.zeros(5)), "finger index"),
        (lambda: kinematics.finger_fk(HAND, True, np.zeros(5)), "finger index"),
        (lambda: kinematics.finger_fk(None, 0, np.zeros(5)), "hand: expected a jaxgrasp Hand"),
        (lambda: kinematics.finger_jacobian(HAND, 0, np.full(5, np.inf)), "q: contains NaN or inf"),
        (lambda: kinematics.finger_ik(HAND, 0, [0.0, 0.3, 0.0], [0.0, 0.0, 0.0]), "n: zero-length"),
        (lambda: kinematics.finger_ik(HAND, 0, [0.0, 0.3], [1.0, 0.0, 0.0]), r"p: expected shape \(\.\.\., 3\)"),
        (lambda: kinematics.finger_ik(HAND, 0, [0.0, 0.3, 0.0], [1.0, 0.0, 0.0], np.nan), "q1: contains NaN"),
        (lambda: kinematics.finger_ik(HAND, 0, np.zeros((2, 3)), np.ones((3, 3))), "mismatched batch shapes"),
        (lambda: kinematics.finger_ik_hand(HAND, 0, [0.0, 0.3, 0.0], [0.0, 0.0, 0.0]), "n_h: zero-length"),
        (lambda: kinematics.f_max_along(HAND, 0, np.zeros(5), np.zeros(3)), "n_f: zero-length"),
        (lambda: kinematics.finger_torques(HAND, 0, np.zeros(5), [1.0, np.inf, 0.0]), "f: contains NaN or inf"),
        (lambda: example_p_m("example_2"), "unknown example"),
    ],
)
def test_bad_input_raises(call, match):
    with pytest.raises(ValueError, match=match):
        call()


def test_no_recompile_on_second_call():
    q = sample_q(3, 7, np.random.default_rng(15))
    fk(HAND, 3, q)
    n0 = fk._cache_size()
    fk(HAND, 3, q + 1e-3)
    assert fk._cache_size() == n0
