"""Two-time-scale model (jflex.model) and the fast subsystem of eq. (14, 16)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jflex


@pytest.fixture(scope="module")
def ts0(stated_model):
    return jflex.two_time_scale(stated_model, 0.0)


def test_mu_is_inverse_smallest_stiffness(ts0, stated_model):
    k = np.asarray(stated_model.modes.stiffness).ravel()
    np.testing.assert_allclose(ts0.mu, 1.0 / k.min(), rtol=1e-14)
    np.testing.assert_allclose(np.diag(ts0.K_tilde), k / k.min(), rtol=1e-14)
    # Issue 2's independent check with these conventions: mu about 2.10.
    np.testing.assert_allclose(ts0.mu, 2.10, rtol=5e-3)


def test_primed_matrices_definition(ts0, stated_model):
    # H = M^-1 at d = 0 (eq. 2); H'22 = K_tilde H22, H'21 = K_tilde H21 (eq. 5b).
    H = np.linalg.inv(np.asarray(jflex.mass_matrix(stated_model, jnp.zeros(6))))
    Kt = np.asarray(ts0.K_tilde)
    np.testing.assert_allclose(ts0.H22p, Kt @ H[2:, 2:], rtol=1e-10)
    np.testing.assert_allclose(ts0.H21p, Kt @ H[2:, :2], rtol=1e-10)


@pytest.mark.parametrize("q2", [0.0, 0.9, -2.5])
def test_equivalent_rigid_arm_identity(stated_model, q2):
    # eq. (9): H11 - H12 H'22^-1 H'21 = M11s^-1 (block inverse), to 1e-10 relative.
    ts = jflex.two_time_scale(stated_model, q2)
    lhs = ts.H11 - ts.H12 @ jnp.linalg.solve(ts.H22p, ts.H21p)
    rhs = jnp.linalg.inv(ts.M11s)
    assert float(jnp.max(jnp.abs(lhs - rhs)) / jnp.max(jnp.abs(rhs))) < 1e-10


def test_fast_subsystem_structure_and_eigenvalues(ts0, stated_model):
    # A = [[0, I], [-H'22, 0]] has eigenvalues +-j sqrt(eig(H'22)); B = [0; H'21]; C = [I 0].
    A, B, C = jflex.fast_subsystem(stated_model, 0.0)
    lam = np.linalg.eigvals(np.asarray(A))
    np.testing.assert_allclose(lam.real, 0.0, atol=1e-9)
    w = np.sqrt(np.sort(np.linalg.eigvals(np.asarray(ts0.H22p)).real))
    np.testing.assert_allclose(np.sort(np.abs(lam.imag))[::2], w, rtol=1e-9)
    np.testing.assert_allclose(B[4:], ts0.H21p)
    np.testing.assert_allclose(B[:4], 0.0)
    np.testing.assert_allclose(C, np.hstack([np.eye(4), np.zeros((4, 4))]))
    # Issue 2's independent check: fast open-loop frequencies about 8.63, 11.7, 55.4, 70.5 (tau scale).
    np.testing.assert_allclose(w, [8.63, 11.7, 55.4, 70.5], rtol=3e-3)


def test_sign_pattern_of_printed_H22p(ts0):
    # With the documented sign convention (positive root curvature) the signs of H'22s match the paper's.
    np.testing.assert_array_equal(np.sign(np.asarray(ts0.H22p)), np.sign(jflex.paper.H22P))


def test_stiffness_scaling_leaves_primed_matrices(stated_model, paper_mu_model):
    # Scaling EI by c scales mu by 1/c and leaves K_tilde, H'22s, H'21s unchanged (NOTES.md).
    a = jflex.two_time_scale(stated_model, 0.3)
    b = jflex.two_time_scale(paper_mu_model, 0.3)
    np.testing.assert_allclose(b.mu, jflex.paper.MU, rtol=1e-10)
    np.testing.assert_allclose(b.H22p, a.H22p, rtol=1e-9)
    np.testing.assert_allclose(b.H21p, a.H21p, rtol=1e-9)
    np.testing.assert_allclose(b.K_tilde, a.K_tilde, rtol=1e-9)
    # NOTES.md: the paper's mu with the stated masses means EI of about 41.7 N m^2.
    EI = np.asarray(paper_mu_model.params.flexural_rigidities)
    np.testing.assert_allclose(EI, 41.7, rtol=2e-3)


def test_quasi_steady_state_solves_eq6(stated_model):
    # z_s of eq. (7) makes the right-hand side of eq. (6) vanish.
    q, qd, us = jnp.array([0.2, -0.7]), jnp.array([0.4, 0.9]), jnp.array([0.3, -0.1])
    zs = jflex.quasi_steady_elastic_forces(stated_model, q, qd, us)
    t = jflex.dynamics_terms(stated_model, jnp.concatenate([q, jnp.zeros(4)]), jnp.concatenate([qd, jnp.zeros(4)]))
    ts = jflex.two_time_scale(stated_model, q[1])
    residual = -ts.H21p @ t.f1 - ts.H22p @ t.f2 - ts.H22p @ zs + ts.H21p @ us
    assert float(jnp.max(jnp.abs(residual))) < 1e-10 * float(jnp.max(jnp.abs(ts.H21p @ us)))


def test_quasi_steady_state_is_equilibrium_of_full_model(stated_model):
    # From rest, with d = K^-1 z_s the full model's deflections do not accelerate (d_ddot = 0 up to
    # second order in d), while with d = 0 they do: z_s is the quasi-steady elastic force.
    q, us = jnp.array([0.0, 0.4]), jnp.array([0.02, -0.01])
    zs = jflex.quasi_steady_elastic_forces(stated_model, q, jnp.zeros(2), us)
    d = jnp.linalg.solve(stated_model.stiffness_matrix, zs)
    rest = jnp.zeros(6)
    dd_qs = jflex.accelerations(stated_model, jnp.concatenate([q, d]), rest, us)[2:]
    dd_0 = jflex.accelerations(stated_model, jnp.concatenate([q, jnp.zeros(4)]), rest, us)[2:]
    assert float(jnp.linalg.norm(dd_qs)) < 1e-3 * float(jnp.linalg.norm(dd_0))


def test_vmap_over_q2_and_grad(stated_model):
    q2s = jnp.linspace(-np.pi, np.pi, 7)
    batched = jax.vmap(lambda q: jflex.fast_subsystem(stated_model, q).A)(q2s)
    for i, q in enumerate(q2s):
        np.testing.assert_allclose(batched[i], jflex.fast_subsystem(stated_model, q).A, rtol=1e-12)
    f = lambda q: jnp.trace(jflex.two_time_scale(stated_model, q).H22p)
    h = 1e-5
    np.testing.assert_allclose(jax.grad(f)(0.4), (f(0.4 + h) - f(0.4 - h)) / (2 * h), rtol=1e-6)


def test_paper_fast_subsystem_from_printed_matrices():
    A, B, C = jflex.paper_fast_subsystem()
    np.testing.assert_allclose(A[4:, :4], -jflex.paper.H22P)
    np.testing.assert_allclose(B[4:], jflex.paper.H21P)
    # NOTES.md: sqrt(eig(H'22s)) of the printed matrix = 10.34, 13.64, 67.33, 85.33 (paper: 10.3, 13.6, 67.4, 85.3).
    w = np.sort(np.abs(np.linalg.eigvals(np.asarray(A)).imag))[::2]
    np.testing.assert_allclose(w, [10.34, 13.64, 67.33, 85.33], atol=0.01)


def test_bad_q2(stated_model):
    with pytest.raises(ValueError, match="q2 must be a scalar"):
        jflex.two_time_scale(stated_model, jnp.zeros(2))
    with pytest.raises(ValueError, match="H21p must have 4 rows"):
        jflex.fast_subsystem_from_primed(jnp.eye(4), jnp.zeros((3, 2)))


def _printed_rounding_bound(x):
    """Half a unit in the last of the three printed significant digits."""
    x = np.abs(np.asarray(x))
    return 0.5 * 10.0 ** (np.floor(np.log10(x)) - 2)


def test_paper_implied_arm_reproduces_printed_matrices():
    # docs/model_vs_paper.md: a 1 kg hub mass at joint 2 (and the printed link inertia 0.066) reproduces
    # every printed entry of H'22s and H'21s to within 2 rounding units of its three printed digits
    # (measured: at most 1.51 units; the paper's own inputs, e.g. 0.066, are rounded too), while the stated
    # data miss by hundreds of units.
    ts = jflex.two_time_scale(jflex.ArmParams.paper_implied(), 0.0)
    for ours, printed in ((ts.H22p, jflex.paper.H22P), (ts.H21p, jflex.paper.H21P)):
        ours = np.asarray(ours)
        np.testing.assert_array_equal(np.sign(ours), np.sign(printed))
        assert np.all(np.abs(ours - printed) <= 2.0 * _printed_rounding_bound(printed))
    np.testing.assert_allclose(ts.mu, jflex.paper.MU, rtol=1e-10)
    # whereas the stated data miss some entries by factors of up to 4
    stated = jflex.two_time_scale(jflex.ArmParams(), 0.0)
    assert np.max(np.abs(np.log(np.abs(np.asarray(stated.H21p) / jflex.paper.H21P)))) > np.log(3.0)
