"""disturbance_ellipsoid against numpy's pinv + SVD (tests/reference.py, eqs. 39-43)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tests import instances as I
from tests import reference as ref

N_ELL = 64
REL = 1e-9


@pytest.fixture(scope="module")
def ell_set():
    inst = I.random_instances(N_ELL, seed=4242)
    rng = np.random.default_rng(4243)
    margin = rng.uniform(-5.0, 20.0, size=N_ELL)
    s_ref = np.zeros((N_ELL, 3))
    U_ref = np.zeros((N_ELL, 3, 3))
    xi_ref = np.zeros(N_ELL)
    for j in range(N_ELL):
        s_ref[j], U_ref[j], xi_ref[j] = ref.numpy_ellipsoid(inst.contacts[j], inst.p_m[j], margin[j])
    return inst.contacts, inst.p_m, margin, s_ref, U_ref, xi_ref


@pytest.fixture(scope="module")
def ell_engine(ell_set):
    from jaxgrasp import disturbance_ellipsoid

    contacts, p_m, margin, *_ = ell_set
    e = disturbance_ellipsoid(contacts, p_m, margin)
    return np.asarray(e.sigma), np.asarray(e.axes), np.asarray(e.xi)


def test_sigma(ell_set, ell_engine):
    s_ref = ell_set[3]
    sigma = ell_engine[0]
    assert sigma.shape == (N_ELL, 3)
    assert (np.diff(sigma, axis=-1) <= 0).all(), "sigma not descending"
    assert np.allclose(sigma, s_ref, rtol=REL, atol=0), np.max(np.abs(sigma / s_ref - 1))


def test_axes_orthonormal_and_match_up_to_sign(ell_set, ell_engine):
    s_ref, U_ref = ell_set[3], ell_set[4]
    U = ell_engine[1]
    assert U.shape == (N_ELL, 3, 3)
    assert np.allclose(np.einsum("nki,nkj->nij", U, U), np.eye(3), atol=1e-12)
    # U diag(s²) Uᵀ = M Mᵀ does not depend on the signs (or on rotations within repeated sigma)
    MMt = np.einsum("nik,nk,njk->nij", U_ref, s_ref**2, U_ref)
    MMt_e = np.einsum("nik,nk,njk->nij", U, ell_engine[0] ** 2, U)
    assert np.allclose(MMt_e, MMt, rtol=0, atol=REL * s_ref[:, :1, None] ** 2 * 10)
    # columns up to sign, where the singular values are well separated
    dots = np.abs(np.einsum("nki,nki->ni", U, U_ref))  # (n, 3)
    gap = np.full((N_ELL, 3), np.inf)
    rel = np.abs(np.diff(s_ref, axis=-1)) / s_ref[:, :1]
    gap[:, :2] = np.minimum(gap[:, :2], rel)
    gap[:, 1:] = np.minimum(gap[:, 1:], rel)
    sep = gap > 1e-3
    assert sep.mean() > 0.7
    assert np.allclose(dots[sep], 1.0, atol=1e-9 / 1e-3)
    assert np.allclose(dots[gap > 1e-1], 1.0, atol=1e-10)


def test_xi(ell_set, ell_engine):
    margin, xi_ref = ell_set[2], ell_set[5]
    xi = ell_engine[2]
    assert xi.shape == (N_ELL,)
    assert np.allclose(xi, xi_ref, rtol=REL, atol=1e-12)
    assert np.allclose(xi, margin * ell_engine[0][:, -1], rtol=1e-14, atol=0)


@settings(max_examples=6, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(shape=st.sampled_from([(), (3,), (2, 5)]), data=st.data())
def test_batch_shapes(ell_set, shape, data):
    from jaxgrasp import disturbance_ellipsoid

    contacts, p_m, margin, s_ref, U_ref, xi_ref = ell_set
    n = int(np.prod(shape))
    idx = np.array(data.draw(st.lists(st.integers(0, N_ELL - 1), min_size=n, max_size=n)), dtype=int)
    e = disturbance_ellipsoid(
        contacts[idx].reshape(shape + (4, 3)), p_m[idx].reshape(shape + (3,)), margin[idx].reshape(shape)
    )
    assert e.sigma.shape == shape + (3,)
    assert e.axes.shape == shape + (3, 3)
    assert e.xi.shape == shape
    assert np.allclose(np.asarray(e.sigma).reshape(n, 3), s_ref[idx], rtol=REL, atol=0)
    assert np.allclose(np.asarray(e.xi).reshape(n), xi_ref[idx], rtol=REL, atol=1e-12)


def test_broadcast_margin(ell_set):
    """A scalar margin broadcasts against a batch of grasps."""
    from jaxgrasp import disturbance_ellipsoid

    contacts, p_m, _, s_ref, _, _ = ell_set
    e = disturbance_ellipsoid(contacts[:3], p_m[:3], np.float64(2.0))
    assert np.allclose(np.asarray(e.xi), 2.0 * s_ref[:3, -1], rtol=REL)


def test_accepts_every_solve_margin_margin(ell_set):
    """solve_margin reports +inf (unbounded) and -inf (degenerate A_e) margins; feeding them on
    must not raise, and xi follows the sign (margin * sigma_min)."""
    from jaxgrasp import disturbance_ellipsoid

    contacts, p_m, _, s_ref, _, _ = ell_set
    e = disturbance_ellipsoid(contacts[:2], p_m[:2], np.array([np.inf, -np.inf]))
    assert np.array_equal(np.asarray(e.xi), [np.inf, -np.inf])
    assert np.allclose(np.asarray(e.sigma), s_ref[:2], rtol=REL)


@pytest.mark.parametrize(
    "case", ["nan_contacts", "inf_p_m", "nan_margin", "contacts_shape", "p_m_shape", "batch_mismatch"]
)
def test_bad_input(ell_set, case):
    from jaxgrasp import disturbance_ellipsoid

    contacts, p_m, margin = (np.array(x[:2]) for x in ell_set[:3])
    if case == "nan_contacts":
        contacts[0, 1, 2] = np.nan
    elif case == "inf_p_m":
        p_m[1, 0] = np.inf
    elif case == "nan_margin":
        margin[0] = np.nan
    elif case == "contacts_shape":
        contacts = contacts[:, :3]
    elif case == "p_m_shape":
        p_m = p_m[:, :2]
    elif case == "batch_mismatch":
        p_m = np.concatenate([p_m, p_m[:1]])
    with pytest.raises(ValueError):
        disturbance_ellipsoid(contacts, p_m, margin)


def test_closed_form_matches_paper_form(ell_set):
    """The closed-form W (Sherman–Morrison) against the paper's form (G^+ A_e by a linear
    solve), also far from the origin, with coplanar or nearly coincident contacts, and with
    lengths in mm (as `graspdb example3` reports them too)."""
    import jax

    from jaxgrasp import ellipsoid as E

    contacts, p_m, margin = (np.array(x) for x in ell_set[:3])
    rng = np.random.default_rng(7)
    far = p_m * 50.0  # |p_m| ~ 10 m: GᵀG badly scaled
    flat = contacts.copy()
    flat[:, :, 2] = 0.1  # all four contacts in one plane
    close = contacts[:, :1] + 1e-4 * rng.normal(size=contacts.shape)  # contacts within 0.1 mm
    cs = np.concatenate([contacts, contacts + far[:, None], flat, close, contacts * 1e3])  # and in mm
    ps = np.concatenate([p_m, p_m + far, p_m, contacts[:, 0], p_m * 1e3])
    ms = np.tile(margin, 5)
    new = jax.vmap(E._ellipsoid_one)(cs, ps, ms)
    old = jax.vmap(E._ellipsoid_one_reference)(cs, ps, ms)
    s_new, s_old = np.asarray(new.sigma), np.asarray(old.sigma)
    assert np.allclose(s_new, s_old, rtol=1e-9, atol=1e-12 * s_old[:, :1]), np.max(np.abs(s_new - s_old) / s_old[:, :1])
    for j in range(len(cs)):  # and against numpy's SVD
        s_ref, _, _ = ref.numpy_ellipsoid(cs[j], ps[j], ms[j])
        assert np.allclose(s_new[j], s_ref, rtol=1e-8, atol=1e-12 * s_ref[0]), (j, s_new[j], s_ref)
