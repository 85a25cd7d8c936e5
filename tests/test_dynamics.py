"""Arm dynamics (jflex.model): inertia matrix, velocity terms, energy, rigid limit."""

import diffrax
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jflex


def _random_states(rng, n, deflection=0.05):
    q = rng.uniform(-np.pi, np.pi, size=(n, 2))
    d = rng.normal(scale=deflection, size=(n, 4))
    return jnp.asarray(np.concatenate([q, d], axis=1))


def _rigid_inertia(p, q2):
    """Closed-form inertia matrix of the equivalent rigid two-link arm (independent of jflex)."""
    l1, l2 = p["l"]
    m1, m2 = p["m"]
    J2 = p["Jh2"] + p["Jp"] + m2 * l2**2 / 3 + p["mp"] * l2**2
    h = (m2 * l2 / 2 + p["mp"] * l2) * l1
    M11 = p["Jh1"] + m1 * l1**2 / 3 + (p["mh2"] + m2 + p["mp"]) * l1**2 + J2 + 2 * h * np.cos(q2)
    M12 = J2 + h * np.cos(q2)
    return np.array([[M11, M12], [M12, J2]]), h


@pytest.fixture(scope="module")
def rigid_data(stated_params):
    p = stated_params
    return dict(
        l=np.asarray(p.link_lengths),
        m=np.asarray(p.link_masses),
        Jh1=float(p.hub_inertias[0]),
        Jh2=float(p.hub_inertias[1]),
        mh2=float(p.hub2_mass),
        mp=float(p.payload_mass),
        Jp=float(p.payload_inertia),
    )


def test_mass_matrix_symmetric_positive_definite(stated_model, rng):
    # M is the Hessian of a positive kinetic energy: symmetric PD at 1000 random configurations.
    thetas = _random_states(rng, 1000)
    Ms = jax.vmap(lambda th: jflex.mass_matrix(stated_model, th))(thetas)
    np.testing.assert_allclose(Ms, jnp.swapaxes(Ms, 1, 2), atol=1e-14)
    assert float(jnp.min(jnp.linalg.eigvalsh(Ms))) > 0


def test_rigid_block_matches_closed_form(stated_model, rigid_data):
    # At d = 0 the joint block M11 is the rigid two-link arm's inertia matrix (closed form).
    for q2 in (0.0, 0.7, -2.0, np.pi):
        M = jflex.mass_matrix(stated_model, jnp.array([0.3, q2, 0, 0, 0, 0]))
        np.testing.assert_allclose(M[:2, :2], _rigid_inertia(rigid_data, q2)[0], rtol=1e-12)


def test_deflection_blocks_equal_link_mass(stated_model, stated_params):
    # Clamped-mass normalisation: link 2's modal block is m2 I at any q2; link 1's is m1 I where
    # link 2 is perpendicular to link 1 (q2 = +-pi/2: no first-moment cross term), both at d = 0.
    m1, m2 = np.asarray(stated_params.link_masses)
    for q2 in (np.pi / 2, -np.pi / 2):
        M = jflex.mass_matrix(stated_model, jnp.array([0.1, q2, 0, 0, 0, 0]))
        np.testing.assert_allclose(M[2:4, 2:4], m1 * np.eye(2), atol=1e-12)
    for q2 in (0.0, 1.0):
        M = jflex.mass_matrix(stated_model, jnp.array([0.1, q2, 0, 0, 0, 0]))
        np.testing.assert_allclose(M[4:6, 4:6], m2 * np.eye(2), atol=1e-12)


@pytest.fixture(scope="module")
def gravity_model(paper_mu_params):
    return jflex.arm_model(paper_mu_params.replace(gravity=9.81))


@pytest.mark.parametrize("arm", ["stated_model", "paper_mu_model", "gravity_model"])
def test_closed_form_matches_autodiff_kinematics(arm, request, rng):
    # Identity: the closed-form M (modal integrals), h (term-by-term Lagrange) and gravity forces
    # use the same kinematics as the reference, which differentiates the positions of every mass
    # element (`_points`) automatically. They agree to rounding (1e-12 relative) at 64 random
    # states with large deflections (0.2), on both arms and with gravity on.
    import jflex.model._dynamics as _dynamics  # the module's private closed forms and their autodiff references

    model = request.getfixturevalue(arm)
    thetas = _random_states(rng, 64, deflection=0.2)
    rates = jnp.asarray(rng.normal(size=(64, 6)))
    u = jnp.asarray(rng.normal(size=(64, 2)))

    @jax.jit
    @jax.vmap
    def both(th, thd, uu):
        fast = (
            _dynamics._mass_matrix(model, th),
            _dynamics._nonlinear_forces(model, th, thd),
            _dynamics._accelerations(model, th, thd, uu),
            _dynamics._gravity_potential(model, th),
        )
        reference = (
            _dynamics._mass_matrix_autodiff(model, th),
            _dynamics._nonlinear_forces_autodiff(model, th, thd),
            jflex.model.accelerations_autodiff(model, th, thd, uu),
            _dynamics._gravity_potential_points(model, th),
        )
        return fast, reference

    fast, reference = both(thetas, rates, u)
    for name, a, b in zip(["M", "h", "theta_ddot", "V_g"], fast, reference):
        a, b = np.asarray(a).reshape(64, -1), np.asarray(b).reshape(64, -1)
        scale = np.maximum(np.abs(b).max(axis=1), 1e-300)
        assert np.all(np.abs(a - b).max(axis=1) <= 1e-12 * scale), name
    assert np.abs(np.asarray(reference[1])).max() > 1.0  # the velocity terms are exercised


def test_mass_matrix_independent_of_q1(stated_model):
    # The paper's footnote: the dynamics does not depend on q1.
    th = jnp.array([0.0, 0.4, 0.01, -0.02, 0.03, 0.0])
    np.testing.assert_allclose(
        jflex.mass_matrix(stated_model, th), jflex.mass_matrix(stated_model, th.at[0].set(1.3)), atol=1e-14
    )


def test_rigid_velocity_terms_match_closed_form(stated_model, rigid_data):
    # f1 at d = 0 is the rigid arm's Coriolis/centrifugal vector: h sin q2 (-(2 q1' q2' + q2'^2), q1'^2).
    q2, qd = 0.8, np.array([0.7, -1.1])
    terms = jflex.dynamics_terms(stated_model, jnp.array([0.2, q2, 0, 0, 0, 0]), jnp.array([*qd, 0, 0, 0, 0]))
    h = _rigid_inertia(rigid_data, q2)[1]
    expected = h * np.sin(q2) * np.array([-(2 * qd[0] * qd[1] + qd[1] ** 2), qd[0] ** 2])
    np.testing.assert_allclose(terms.f1, expected, rtol=1e-12)


def test_g_vanishes_without_deflection(stated_model, rng):
    # g1 = g2 = 0 at d = d_dot = 0 (the paper's split of eq. 1), while f2 (centrifugal) does not.
    terms = jflex.dynamics_terms(stated_model, jnp.array([0.1, 0.5, 0, 0, 0, 0]), jnp.array([1.0, -0.5, 0, 0, 0, 0]))
    assert np.abs(np.asarray(terms.g1)).max() < 1e-14
    assert np.abs(np.asarray(terms.g2)).max() < 1e-14
    assert np.abs(np.asarray(terms.f2)).max() > 1e-3
    # With deflections, g does not vanish and f is unchanged.
    th = jnp.array([0.1, 0.5, 0.02, 0.01, -0.03, 0.01])
    thd = jnp.array([1.0, -0.5, 0.3, 0.1, -0.2, 0.4])
    terms_d = jflex.dynamics_terms(stated_model, th, thd)
    np.testing.assert_allclose(terms_d.f1, terms.f1, rtol=1e-12)
    assert np.abs(np.asarray(terms_d.g1)).max() > 1e-4


def test_velocity_terms_are_christoffel_form(stated_model):
    # theta_dot^T (Mdot - 2 C) theta_dot = 0: the power of the velocity forces equals 1/2 theta_dot^T Mdot theta_dot.
    th = jnp.array([0.1, 0.5, 0.02, 0.01, -0.03, 0.01])
    thd = jnp.array([1.0, -0.5, 0.3, 0.1, -0.2, 0.4])
    t = jflex.dynamics_terms(stated_model, th, thd)
    h = jnp.concatenate([t.f1 + t.g1, t.f2 + t.g2])
    _, Mdot = jax.jvp(lambda x: jflex.mass_matrix(stated_model, x), (th,), (thd,))
    np.testing.assert_allclose(thd @ h, 0.5 * thd @ Mdot @ thd, rtol=1e-12)


def _integrate(model, y0, t1, u=jnp.zeros(2), rtol=1e-11, atol=1e-13, ts=None):
    def rhs(t, y, args):
        th, thd = y[:6], y[6:]
        return jnp.concatenate([thd, jflex.accelerations(model, th, thd, u)])

    sol = diffrax.diffeqsolve(
        diffrax.ODETerm(rhs),
        diffrax.Dopri8(),
        0.0,
        t1,
        1e-3,
        y0,
        saveat=diffrax.SaveAt(ts=ts) if ts is not None else diffrax.SaveAt(t1=True),
        stepsize_controller=diffrax.PIDController(rtol=rtol, atol=atol),
        max_steps=200_000,
    )
    return sol.ys


def test_energy_conserved_unforced(stated_model):
    # u = 0, no gravity: T + V is a first integral. Over 10 s from a deflected, moving state: drift < 1e-7.
    y0 = jnp.array([0.0, -1.0, 0.03, -0.005, 0.04, 0.002, 0.5, -0.8, 0.1, 0.3, -0.2, 0.5])
    yT = jax.jit(lambda y: _integrate(stated_model, y, 10.0))(y0)[-1]
    E0 = sum(jflex.energy(stated_model, y0[:6], y0[6:]))
    E1 = sum(jflex.energy(stated_model, yT[:6], yT[6:]))
    assert abs(float(E1 - E0)) < 1e-7 * float(E0)


def test_rigid_limit(stated_params, rigid_data):
    # EI scaled up 1e4: under constant torques the joints follow the rigid two-link arm within 1e-3 rad over 2 s.
    stiff = jflex.arm_model(stated_params.scale_stiffness(1e4))
    u = jnp.array([0.05, -0.02])
    ts = jnp.linspace(0.0, 2.0, 21)
    y0 = jnp.zeros(12).at[1].set(-0.5)
    ys = jax.jit(lambda y: _integrate(stiff, y, 2.0, u=u, rtol=1e-9, atol=1e-11, ts=ts))(y0)

    def rigid_rhs(t, y, args):
        q, qd = y[:2], y[2:]
        l1 = rigid_data["l"][0]
        m2, mp, l2 = rigid_data["m"][1], rigid_data["mp"], rigid_data["l"][1]
        h = (m2 * l2 / 2 + mp * l2) * l1
        J2 = rigid_data["Jh2"] + rigid_data["Jp"] + m2 * l2**2 / 3 + mp * l2**2
        M11 = (
            rigid_data["Jh1"] + rigid_data["m"][0] * l1**2 / 3 + (rigid_data["mh2"] + m2 + mp) * l1**2
            + J2 + 2 * h * jnp.cos(q[1])
        )
        M12 = J2 + h * jnp.cos(q[1])
        M = jnp.array([[M11, M12], [M12, J2]])
        c = h * jnp.sin(q[1]) * jnp.array([-(2 * qd[0] * qd[1] + qd[1] ** 2), qd[0] ** 2])
        return jnp.concatenate([qd, jnp.linalg.solve(M, u - c)])

    rigid = diffrax.diffeqsolve(
        diffrax.ODETerm(rigid_rhs), diffrax.Dopri8(), 0.0, 2.0, 1e-3, jnp.array([0.0, -0.5, 0.0, 0.0]),
        saveat=diffrax.SaveAt(ts=ts), stepsize_controller=diffrax.PIDController(rtol=1e-10, atol=1e-12),
    ).ys
    assert float(jnp.max(jnp.abs(rigid[:, 1] - (-0.5)))) > 0.05  # the arm really moves
    assert float(jnp.max(jnp.abs(ys[:, :2] - rigid[:, :2]))) < 1e-3


def test_accelerations_jit_vmap(stated_model, rng):
    thetas = _random_states(rng, 5)
    rates = jnp.asarray(rng.normal(size=(5, 6)))
    u = jnp.asarray(rng.normal(size=(5, 2)))
    batched = jax.jit(jax.vmap(lambda a, b, c: jflex.accelerations(stated_model, a, b, c)))(thetas, rates, u)
    for i in range(5):
        np.testing.assert_allclose(batched[i], jflex.accelerations(stated_model, thetas[i], rates[i], u[i]), rtol=1e-10)
    # eq. (1) holds: M theta_ddot + h + (0, K d) = (u, 0)
    th, thd = thetas[0], rates[0]
    t = jflex.dynamics_terms(stated_model, th, thd)
    lhs = jflex.mass_matrix(stated_model, th) @ batched[0] + jnp.concatenate(
        [t.f1 + t.g1, t.f2 + t.g2 + t.K @ th[2:]]
    )
    np.testing.assert_allclose(lhs, jnp.concatenate([u[0], jnp.zeros(4)]), atol=1e-12)


def test_tip_kinematics(stated_model, stated_params):
    # Rigid arm: tip at l1 (cos q1, sin q1) + l2 (cos(q1+q2), sin(q1+q2)); a deflection moves it.
    q = jnp.array([0.3, -0.9])
    np.testing.assert_allclose(
        jflex.rigid_tip_position(stated_model, q),
        [np.cos(0.3) + np.cos(-0.6), np.sin(0.3) + np.sin(-0.6)],
        rtol=1e-13,
    )
    # At q = 0 a link-2 deflection d21 moves the tip along y by phi_21(l2) d21.
    th = jnp.array([0.0, 0.0, 0.0, 0.0, 0.01, 0.0])
    modes = stated_model.modes
    np.testing.assert_allclose(jflex.tip_position(stated_model, th), [2.0, 0.01 * modes.phi_e[1, 0]], rtol=1e-12)
    np.testing.assert_allclose(jflex.joint2_position(stated_model, th), [1.0, 0.0], atol=1e-15)


def test_gravity_adds_potential(stated_params):
    # With g > 0 the static joint torque needed at q = 0 (arm horizontal) is g * (first moment).
    heavy = jflex.arm_model(stated_params.replace(gravity=9.81))
    t = jflex.dynamics_terms(heavy, jnp.zeros(6), jnp.zeros(6))
    p = stated_params
    moment1 = 9.81 * (0.2 * 0.5 + (0.2 + 0.2 + 0.1) * 1.0 + 0.2 * 0.5 + 0.1 * 1.0)
    moment2 = 9.81 * (0.2 * 0.5 + 0.1 * 1.0)
    np.testing.assert_allclose(t.f1, [moment1, moment2], rtol=1e-12)
    assert float(p.gravity) == 0.0


@pytest.mark.parametrize(
    "field, value, match",
    [
        ("link_masses", (0.2, 0.0), "link_masses must be positive"),
        ("flexural_rigidities", (1.0, -1.0), "flexural_rigidities must be positive"),
        ("link_lengths", (1.0, float("nan")), "link_lengths must be finite"),
        ("hub_inertias", (0.1,), "hub_inertias must be a pair"),
        ("payload_mass", -0.1, "payload_mass must be >= 0"),
        ("hub2_mass", 0.0, "hub2_mass must be positive"),
    ],
)
def test_bad_parameters(field, value, match):
    with pytest.raises(ValueError, match=match):
        jflex.ArmParams(**{field: value})


def test_bad_shapes(stated_model):
    with pytest.raises(ValueError, match="theta must have shape"):
        jflex.mass_matrix(stated_model, jnp.zeros(5))
    with pytest.raises(ValueError, match="u must have shape"):
        jflex.accelerations(stated_model, jnp.zeros(6), jnp.zeros(6), jnp.zeros(3))
    with pytest.raises(TypeError, match="ArmParams"):
        jflex.mass_matrix({"a": 1}, jnp.zeros(6))
