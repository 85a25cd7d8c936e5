"""Clamped-mass modes (jflex.model): textbook roots, boundary conditions, orthogonality."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jflex
from jflex.model import characteristic_function, characteristic_roots, quadrature


def test_cantilever_roots_without_tip_load():
    # Textbook cantilever (no tip load): 1 + cos b cosh b = 0 at b = 1.8751, 4.6941, 7.8548.
    roots = characteristic_roots(0.0, 0.0, n_roots=3)
    np.testing.assert_allclose(roots, [1.87510407, 4.69409113, 7.85475744], atol=1e-7)


def test_characteristic_function_reduces_to_cantilever():
    # With alpha = gamma = 0, det F = -2 (1 + cos b cosh b) (expanding the 2x2 determinant).
    b = jnp.linspace(0.1, 8.0, 50)
    det = jax.vmap(lambda x: characteristic_function(x, 0.0, 0.0))(b) * jnp.exp(b)
    np.testing.assert_allclose(det, -2.0 * (1.0 + jnp.cos(b) * jnp.cosh(b)), rtol=1e-12, atol=1e-9)


@pytest.fixture(scope="module")
def modes(stated_params):
    return jflex.clamped_modes(stated_params)


def _inner_products(params, modes, n=80):
    """Mass and stiffness inner products on an independent, finer quadrature."""
    ML, JL = params.tip_loads()
    mass, stiff = [], []
    for i in range(2):
        x, wq = quadrature(params.link_lengths[i], n)
        rho = params.link_densities[i]
        phi = modes.shape(i, x)
        ddphi = modes.shape(i, x, 2)
        tip = modes.shape(i, params.link_lengths[i])
        dtip = modes.shape(i, params.link_lengths[i], 1)
        mass.append(
            jnp.einsum("n,nj,nk->jk", wq * rho, phi, phi)
            + ML[i] * jnp.outer(tip, tip)
            + JL[i] * jnp.outer(dtip, dtip)
        )
        stiff.append(params.flexural_rigidities[i] * jnp.einsum("n,nj,nk->jk", wq, ddphi, ddphi))
    return np.asarray(mass), np.asarray(stiff)


def test_mass_normalisation_and_orthogonality(stated_params, modes):
    # Convention: integral(rho phi_j phi_k) + M_L phi phi + J_L phi' phi' = m_i delta_jk.
    mass, _ = _inner_products(stated_params, modes)
    for i in range(2):
        m_i = float(stated_params.link_masses[i])
        np.testing.assert_allclose(mass[i] / m_i, np.eye(2), atol=1e-10)


def test_stiffness_orthogonality_and_k_equals_omega2_m(stated_params, modes):
    # k_ij = omega_ij^2 m_i = EI integral(phi_ij''^2), and the off-diagonal stiffness products vanish.
    _, stiff = _inner_products(stated_params, modes)
    for i in range(2):
        k = np.asarray(modes.stiffness[i])
        np.testing.assert_allclose(np.diag(stiff[i]), k, rtol=1e-8)
        assert abs(stiff[i][0, 1]) < 1e-10 * k.max()
        m_i = float(stated_params.link_masses[i])
        np.testing.assert_allclose(k, np.asarray(modes.omega[i]) ** 2 * m_i, rtol=1e-12)


def test_boundary_conditions(stated_params, modes):
    # Clamped at the joint; moment EI phi'' = J_L w^2 phi' and shear EI phi''' = -M_L w^2 phi at the tip.
    ML, JL = stated_params.tip_loads()
    for i in range(2):
        l = stated_params.link_lengths[i]
        EI = stated_params.flexural_rigidities[i]
        w2 = modes.omega[i] ** 2
        np.testing.assert_allclose(modes.shape(i, 0.0), 0.0, atol=1e-14)
        np.testing.assert_allclose(modes.shape(i, 0.0, 1), 0.0, atol=1e-13)
        moment = EI * modes.shape(i, l, 2) - JL[i] * w2 * modes.shape(i, l, 1)
        shear = EI * modes.shape(i, l, 3) + ML[i] * w2 * modes.shape(i, l, 0)
        scale = EI * np.abs(np.asarray(modes.shape(i, l, 3))).max()
        assert np.abs(np.asarray(moment)).max() < 1e-9 * scale
        assert np.abs(np.asarray(shear)).max() < 1e-9 * scale


def test_sign_convention_positive_root_curvature(modes):
    # Documented convention: phi_ij''(0) > 0 for every mode.
    for i in range(2):
        assert np.all(np.asarray(modes.shape(i, 0.0, 2)) > 0)


def test_tip_values_and_modal_integrals_consistent(stated_params, modes):
    # phi_e, dphi_e, v, w are the tip values and integrals of the shapes themselves.
    for i in range(2):
        l = stated_params.link_lengths[i]
        np.testing.assert_allclose(modes.phi_e[i], modes.shape(i, l), rtol=1e-12)
        np.testing.assert_allclose(modes.dphi_e[i], modes.shape(i, l, 1), rtol=1e-12)
        x, wq = quadrature(l, 80)
        rho = stated_params.link_densities[i]
        np.testing.assert_allclose(modes.v[i], jnp.einsum("n,nj->j", wq * rho, modes.shape(i, x)), rtol=1e-10)
        np.testing.assert_allclose(modes.w[i], jnp.einsum("n,nj->j", wq * rho * x, modes.shape(i, x)), rtol=1e-10)


def test_clamped_frequencies_match_independent_check(modes):
    # Issue 2: an independent check with these conventions gave 0.246, 0.908 Hz (link 1), 0.715, 5.67 Hz (link 2).
    np.testing.assert_allclose(modes.frequencies_hz, [[0.246, 0.908], [0.715, 5.67]], rtol=3e-3)


def test_modes_differentiable_in_payload(stated_params):
    # d omega / d m_p by autodiff (implicit root derivative) equals a central difference.
    def omega(mp):
        return jflex.clamped_modes(stated_params.replace(payload_mass=mp)).omega

    g = jax.jacfwd(omega)(0.1)
    h = 1e-6
    fd = (omega(0.1 + h) - omega(0.1 - h)) / (2 * h)
    np.testing.assert_allclose(g, fd, rtol=1e-6)
    assert np.all(np.asarray(g) < 0)  # heavier payload, lower frequencies


def test_modes_vmap_over_payload(stated_params):
    masses = jnp.array([0.05, 0.1, 0.3])
    batched = jax.vmap(lambda mp: jflex.clamped_modes(stated_params.replace(payload_mass=mp)).omega)(masses)
    for j, mp in enumerate(masses):
        np.testing.assert_allclose(batched[j], jflex.clamped_modes(stated_params.replace(payload_mass=mp)).omega, rtol=1e-12)


def test_mode_shape_bad_derivative(modes):
    with pytest.raises(ValueError, match="derivative"):
        modes.shape(0, 0.5, derivative=4)
