"""The controllers (`jflex.control`) and the reference trajectory (`jflex.control`).

Independent references: numerical quadrature and finite differences of the
trajectory, the model's public functions (mass_matrix, dynamics_terms,
quasi_steady_elastic_forces) for the slow law, scipy's ZOH discretisation for the
compensator, finite differences for the rate of z_s.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.integrate
import scipy.signal

import jflex
from jflex import paper as _paper
from jflex.control import (
    CompositeFullStateControl,
    CompositeOutputControl,
    FastGain,
    ReferenceTrajectory,
    SlowControl,
    paper_controllers,
    reference_trajectory,
)

# --------------------------------------------------------------------------- trajectory


def test_reference_endpoints_and_motion():
    """q_d(0) = (0, -pi/2), q_d(T) = (0, 0) (Section 4), held afterwards; the velocity
    integrates (scipy quad) to the commanded pi/2, and is zero at both ends."""
    T = _paper.MANOEUVRE_T
    q0, qd0, _ = reference_trajectory(0.0)
    qT, qdT, _ = reference_trajectory(T)
    np.testing.assert_allclose(q0, [0.0, -np.pi / 2], atol=1e-15)
    np.testing.assert_allclose(qT, [0.0, 0.0], atol=1e-15)
    np.testing.assert_allclose(qd0, 0.0, atol=1e-15)
    np.testing.assert_allclose(qdT, 0.0, atol=1e-15)
    moved, _ = scipy.integrate.quad(lambda t: float(reference_trajectory(t)[1][1]), 0.0, T)
    assert abs(moved - np.pi / 2) < 1e-10
    q_late, qd_late, qdd_late = reference_trajectory(6.0)
    np.testing.assert_allclose(q_late, [0.0, 0.0], atol=1e-15)
    assert np.all(np.asarray(qd_late) == 0) and np.all(np.asarray(qdd_late) == 0)


def test_printed_profile_would_move_two_pi():
    """The printed q_dot_d2 = (pi/2)[1 + sin(2 pi t/T - pi/2)] integrates to 2 pi over [0, 4 s],
    four times the commanded pi/2: the reason jflex scales it by 1/T (NOTES.md)."""
    T = _paper.MANOEUVRE_T
    printed, _ = scipy.integrate.quad(lambda t: (np.pi / 2) * (1 + np.sin(2 * np.pi * t / T - np.pi / 2)), 0, T)
    assert abs(printed - 2 * np.pi) < 1e-10
    # jflex's profile has the printed shape with amplitude pi/(2T)
    ts = np.linspace(0, T, 9)
    ours = np.array([float(reference_trajectory(t)[1][1]) for t in ts])
    np.testing.assert_allclose(ours, np.pi / (2 * T) * (1 + np.sin(2 * np.pi * ts / T - np.pi / 2)), atol=1e-14)


def test_reference_derivatives_consistent():
    """q_dot_d and q_ddot_d are the derivatives of q_d (central differences, h = 1e-5: error ~1e-9)."""
    ref = ReferenceTrajectory(q0=(0.3, -1.0), qf=(-0.2, 0.5), duration=2.5)
    h = 1e-5
    for t in (0.1, 0.9, 1.7, 2.4):
        qp, qdp, _ = ref(t + h)
        qm, qdm, _ = ref(t - h)
        _, qd, qdd = ref(t)
        np.testing.assert_allclose((np.asarray(qp) - qm) / (2 * h), qd, atol=1e-8)
        np.testing.assert_allclose((np.asarray(qdp) - qdm) / (2 * h), qdd, atol=1e-8)


def test_reference_bad_input():
    with pytest.raises(ValueError, match="duration"):
        ReferenceTrajectory(duration=-1.0)
    with pytest.raises(ValueError, match="shape"):
        ReferenceTrajectory(q0=(0.0, 1.0, 2.0))


# --------------------------------------------------------------------------- slow law


@pytest.fixture(scope="module")
def state(rng):
    theta = jnp.array([0.2, -0.9, 1e-3, -4e-4, 2e-3, 5e-4])
    theta_dot = jnp.array([0.3, 0.5, 1e-2, -3e-3, 2e-2, 1e-3])
    return theta, theta_dot


def test_slow_law_is_computed_torque(paper_mu_model, state):
    """u_s = M11s v + f1s (eq. 12-13) with M11s, f1s from the public model at d = d_dot = 0."""
    theta, theta_dot = state
    slow = SlowControl()
    t = 1.3
    sig = slow.output(paper_mu_model, t, theta, theta_dot, slow.init_state(paper_mu_model))
    q, qd = theta[:2], theta_dot[:2]
    rigid = jnp.concatenate([q, jnp.zeros(4)])
    rigid_dot = jnp.concatenate([qd, jnp.zeros(4)])
    M11s = np.asarray(jflex.mass_matrix(paper_mu_model, rigid))[:2, :2]
    f1s = np.asarray(jflex.dynamics_terms(paper_mu_model, rigid, rigid_dot).f1)
    q_d, qd_d, qdd_d = (np.asarray(a) for a in reference_trajectory(t))
    v = qdd_d + 3.0 * (qd_d - np.asarray(qd)) + 2.25 * (q_d - np.asarray(q))
    np.testing.assert_allclose(sig.u_s, M11s @ v + f1s, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(sig.u, sig.u_s, atol=0)
    z_s = np.asarray(jflex.quasi_steady_elastic_forces(paper_mu_model, q, qd, sig.u_s))
    np.testing.assert_allclose(sig.z_s, z_s, rtol=1e-10, atol=1e-14)
    K = np.asarray(paper_mu_model.stiffness_matrix)
    np.testing.assert_allclose(sig.z_f, K @ np.asarray(theta[2:]) - z_s, rtol=1e-10, atol=1e-12)


@pytest.fixture(scope="module")
def full_state_gain():
    """A full-state gain with the shape of the design (the paper's corrected printed gains)."""
    return jnp.asarray(np.hstack([_paper.K_PF_CORRECTED, _paper.K_DF_CORRECTED]))


def test_full_state_law_vanishes_on_slow_manifold(paper_mu_model, state, full_state_gain):
    """u_f(0, 0) = 0 (eq. 11): with d = K^-1 z_s and d_dot = K^-1 dz_s/dt the fast control is zero;
    dz_s/dt is checked against a central difference of z_s along (1, q_dot, v)."""
    theta, theta_dot = state
    slow = SlowControl()
    ctrl = CompositeFullStateControl(slow, full_state_gain)
    t, h = 1.3, 1e-6
    q, qd = theta[:2], theta_dot[:2]
    v = slow.commanded_acceleration(t, q, qd)

    def z_s_at(tt, qq, qqd):
        return np.asarray(slow.slow_law(paper_mu_model, tt, qq, qqd)[2])

    dz_s = (z_s_at(t + h, q + h * qd, qd + h * v) - z_s_at(t - h, q - h * qd, qd - h * v)) / (2 * h)
    K = np.asarray(paper_mu_model.stiffness_matrix)
    z_s = z_s_at(t, q, qd)
    on_manifold = jnp.concatenate([q, jnp.asarray(np.linalg.solve(K, z_s))])
    on_manifold_dot = jnp.concatenate([qd, jnp.asarray(np.linalg.solve(K, dz_s))])
    sig = ctrl.output(paper_mu_model, jnp.asarray(t), on_manifold, on_manifold_dot, jnp.zeros(0))
    # the FD error of dz_s (~1e-7 relative) times sqrt(mu) K_Df sets the scale
    assert np.max(np.abs(sig.u_f)) < 1e-7 * np.max(np.abs(sig.u_s)), sig.u_f
    np.testing.assert_allclose(sig.z_f, 0.0, atol=1e-10 * np.max(np.abs(z_s)))
    # off the manifold the law is -K_f (z_f, sqrt(mu) dz_f/dt)
    sig2 = ctrl.output(paper_mu_model, jnp.asarray(t), theta, theta_dot, jnp.zeros(0))
    mu = float(jflex.two_time_scale(paper_mu_model, 0.0).mu)
    x = np.concatenate([K @ np.asarray(theta[2:]) - z_s, np.sqrt(mu) * (K @ np.asarray(theta_dot[2:]) - dz_s)])
    np.testing.assert_allclose(sig2.u_f, -np.asarray(full_state_gain) @ x, rtol=1e-6, atol=1e-12)
    # "neglect" drops the rate of z_s
    ctrl_n = CompositeFullStateControl(slow, full_state_gain, zs_rate="neglect")
    sig3 = ctrl_n.output(paper_mu_model, jnp.asarray(t), theta, theta_dot, jnp.zeros(0))
    x_n = np.concatenate([K @ np.asarray(theta[2:]) - z_s, np.sqrt(mu) * (K @ np.asarray(theta_dot[2:]))])
    np.testing.assert_allclose(sig3.u_f, -np.asarray(full_state_gain) @ x_n, rtol=1e-10, atol=1e-14)


def _structure(l1, l2):
    """H0 and P0 of eq. (18-19) written out by hand (the reference for `jflex.CompensatorStructure`)."""
    p = l1 + l2
    H0 = np.zeros((2, p))
    P0 = np.zeros((p, p))
    H0[0, l1 - 1] = H0[1, p - 1] = 1.0
    for off, li in ((0, l1), (l1, l2)):
        for j in range(1, li):
            P0[off + j, off + j - 1] = 1.0
    return H0, P0


def test_compensator_zoh_matches_scipy(paper_mu_model, rng):
    """Ad, Bd of the compensator equal scipy.signal.cont2discrete (ZOH) of
    dw/dt = (1/sqrt(mu)) [(P0 - P_w H0) w - N z_f] at h = 1 ms."""
    H0, P0 = _structure(2, 2)
    N = rng.normal(size=(4, 4)) * 30
    P_w = rng.normal(size=(4, 2)) * 30
    ctrl = CompositeOutputControl(SlowControl(), FastGain.compensator((N, P_w), jflex.CompensatorStructure((2, 2))))
    disc = ctrl.discretise(paper_mu_model, 1e-3)
    mu = float(jflex.two_time_scale(paper_mu_model, 0.0).mu)
    F = (P0 - P_w @ H0) / np.sqrt(mu)
    G = -N / np.sqrt(mu)
    Ad, Bd, *_ = scipy.signal.cont2discrete((F, G, np.eye(4), np.zeros((4, 4))), 1e-3, method="zoh")
    np.testing.assert_allclose(disc.Ad, Ad, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(disc.Bd, Bd, rtol=1e-10, atol=1e-12)
    # output: u_f = -H0 w, update: w+ = Ad w + Bd z_f
    theta = jnp.array([0.1, -0.5, 1e-3, 0.0, -1e-3, 2e-4])
    w = jnp.asarray(rng.normal(size=4))
    sig, w_next = disc.sample(paper_mu_model, jnp.asarray(0.5), theta, jnp.zeros(6), w)
    np.testing.assert_allclose(sig.u_f, -H0 @ np.asarray(w), atol=1e-15)
    np.testing.assert_allclose(w_next, Ad @ np.asarray(w) + Bd @ np.asarray(sig.z_f), rtol=1e-10, atol=1e-14)
    with pytest.raises(ValueError, match="discretise"):
        ctrl.update(paper_mu_model, 0.0, theta, jnp.zeros(6), w, sig)


def test_controllers_are_pytrees(paper_mu_model, state, full_state_gain):
    """Gains are leaves: vmap over K_P and grad of the torque w.r.t. K_f pass through
    (d u_f / d K_f = -x, checked entrywise)."""
    theta, theta_dot = state
    ctrl = CompositeFullStateControl(SlowControl(), full_state_gain, zs_rate="neglect")
    K = np.asarray(paper_mu_model.stiffness_matrix)

    def u0(K_f):
        c = CompositeFullStateControl(SlowControl(), K_f, zs_rate="neglect")
        return c.output(paper_mu_model, jnp.asarray(1.0), theta, theta_dot, jnp.zeros(0)).u[0]

    grad = jax.grad(u0)(full_state_gain)
    sig = ctrl.output(paper_mu_model, jnp.asarray(1.0), theta, theta_dot, jnp.zeros(0))
    mu = float(jflex.two_time_scale(paper_mu_model, 0.0).mu)
    x = np.concatenate([np.asarray(sig.z_f), np.sqrt(mu) * K @ np.asarray(theta_dot[2:])])
    np.testing.assert_allclose(grad[0], -x, rtol=1e-10, atol=1e-14)
    np.testing.assert_allclose(grad[1], 0.0, atol=0)

    def u_s(kp):
        return SlowControl(K_P=kp).output(paper_mu_model, jnp.asarray(1.0), theta, theta_dot, jnp.zeros(0)).u

    batch = jax.vmap(u_s)(jnp.array([1.0, 2.25, 4.0]))
    for i, kp in enumerate([1.0, 2.25, 4.0]):
        np.testing.assert_allclose(batch[i], u_s(kp), rtol=1e-13)


def test_paper_controllers_and_bad_input(paper_mu_model, full_state_gain):
    """paper_controllers returns the three keys; K_P, K_D are the paper's 2.25 I and 3 I."""
    structure = jflex.CompensatorStructure((1, 3))
    design = {"full_state": FastGain.full_state(full_state_gain),
              "compensator": FastGain.compensator((jnp.ones((4, 4)), jnp.ones((4, 2))), structure)}
    ctrls = paper_controllers(paper_mu_model, design=design)
    assert set(ctrls) == {"slow", "composite_full_state", "composite_output"}
    np.testing.assert_allclose(ctrls["slow"].K_P, 2.25 * np.eye(2))
    np.testing.assert_allclose(ctrls["slow"].K_D, 3.0 * np.eye(2))
    no_comp = paper_controllers(paper_mu_model, design=FastGain.full_state(full_state_gain))
    assert set(no_comp) == {"slow", "composite_full_state"}
    with pytest.raises(ValueError, match="design"):  # a dict keyed by the wrong kind
        paper_controllers(paper_mu_model, design={"compensator": FastGain.full_state(full_state_gain)})
    with pytest.raises(ValueError, match="K_f"):
        CompositeFullStateControl(SlowControl(), jnp.ones((2, 4)))
    with pytest.raises(ValueError, match="zs_rate"):
        CompositeFullStateControl(SlowControl(), full_state_gain, zs_rate="guess")
    with pytest.raises(ValueError, match="K_P"):
        SlowControl(K_P=jnp.ones(3))
    with pytest.raises(ValueError, match="N must have shape"):
        CompositeOutputControl(SlowControl(), FastGain.compensator((jnp.ones((4, 3)), jnp.ones((4, 2))), structure))
    with pytest.raises(ValueError, match="compensator"):
        CompositeOutputControl(SlowControl(), full_state_gain)
    with pytest.raises(ValueError, match="full-state"):
        CompositeFullStateControl(SlowControl(), design["compensator"])
    with pytest.raises(ValueError, match="design"):
        paper_controllers(paper_mu_model, design="guess")
