"""Lagrangian dynamics of the two-link flexible arm (paper eq. 1-3).

Generalised coordinates theta = (q1, q2, d11, d12, d21, d22): joint angles and the
modal amplitudes of the clamped-mass modes (`jflex.model`).

Kinematics (planar, base frame at joint 1, R(a) the rotation by a):
- a point at abscissa x of link 1:  p1(x) = R(q1) (x, w1(x)),  w1 = phi_11 d11 + phi_12 d12;
- joint 2 (hub 2): p_e1 = p1(l1);
- link 2's base is turned by q2 *and* by the tip slope of link 1,
  a2 = q1 + w1'(l1) + q2, and p2(x) = p_e1 + R(a2) (x, w2(x));
- the tip (payload): p2(l2), turned by a2 + w2'(l2).

Kinetic energy T = 1/2 theta_dot^T M(theta) theta_dot with
    M = sum over the links' mass elements of rho J_p^T J_p (Gauss-Legendre in x)
        + m_h2 J_e1^T J_e1 + m_p J_tip^T J_tip
        + J_h1 e1 e1^T + J_h2 a2' a2'^T + J_p a_tip' a_tip'^T,
J_p = d p / d theta obtained by automatic differentiation (the velocities are
linear in theta_dot), and the rotary terms from the absolute angles of hub 1 (q1),
hub 2 (a2) and the payload. That autodiff form is kept as the reference
(`_mass_matrix_autodiff`, `_nonlinear_forces_autodiff`); the library evaluates
the same kinematics in closed form from modal integrals precomputed once in
`ArmModel.inertia` (`InertiaIntegrals`), so that M costs a sine, a cosine and a few
small products and h is written out term by term (the tests check the two forms
agree to rounding). Potential energy: 1/2 d^T K d with
K = diag(k11, k12, k21, k22) (the clamped-mass stiffnesses), plus gravity
g * sum(m y) when `ArmParams.gravity` > 0.

Equations of motion (eq. 1): M theta_ddot + h(theta, theta_dot) + (0, K d) = (u, 0),
h = Mdot theta_dot - 1/2 d/dtheta (theta_dot^T M theta_dot) + dV_g/dtheta; the
paper splits h into f(q, q_dot) (h at d = d_dot = 0) and g = h - f (which
vanishes at d = d_dot = 0). Torques act on the joint equations only.
"""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ..validation import as_real_array, check_finite
from ._modes import ClampedModes, clamped_modes, quadrature
from ._params import ArmParams

N_JOINTS = 2
N_DEFLECTIONS = 4
N_COORDINATES = N_JOINTS + N_DEFLECTIONS


class InertiaIntegrals(eqx.Module):
    """Modal integrals of each link's mass distribution, point masses included.

    Link 1 carries, at its tip x = l1, everything beyond joint 2 (hub 2, link 2 and
    the payload: the point mass m_h2 + m2 + m_p); link 2 carries the payload m_p at
    x = l2. With rho_i the link density and phi_i the clamped-mass modes (over the
    same Gauss-Legendre nodes as the autodiff reference, so the two agree to rounding):

    Attributes:
        first: (2,) S_i = integral(rho_i x) + m_tip l_i, kg m.
        second: (2,) I_i = integral(rho_i x^2) + m_tip l_i^2, kg m^2.
        modal: (2, 2) V_ij = integral(rho_i phi_ij) + m_tip phi_ij(l_i), kg.
        modal_first: (2, 2) W_ij = integral(rho_i x phi_ij) + m_tip l_i phi_ij(l_i), kg m.
        modal_gram: (2, 2, 2) Phi_i = integral(rho_i phi_i phi_i^T) + m_tip phi_i(l_i) phi_i(l_i)^T, kg.
    """

    first: Float[Array, "2"]
    second: Float[Array, "2"]
    modal: Float[Array, "2 2"]
    modal_first: Float[Array, "2 2"]
    modal_gram: Float[Array, "2 2 2"]


def _inertia_integrals(params: ArmParams, modes: ClampedModes, nodes, weights, phi_nodes) -> InertiaIntegrals:
    lengths = params.link_lengths
    tip_masses = jnp.stack([params.hub2_mass + jnp.sum(weights[1]) + params.payload_mass, params.payload_mass])
    first = jnp.sum(weights * nodes, axis=1) + tip_masses * lengths
    second = jnp.sum(weights * nodes**2, axis=1) + tip_masses * lengths**2
    modal = jnp.einsum("in,inj->ij", weights, phi_nodes) + tip_masses[:, None] * modes.phi_e
    modal_first = jnp.einsum("in,inj->ij", weights * nodes, phi_nodes) + (tip_masses * lengths)[:, None] * modes.phi_e
    modal_gram = jnp.einsum("in,inj,ink->ijk", weights, phi_nodes, phi_nodes) + tip_masses[:, None, None] * (
        modes.phi_e[:, :, None] * modes.phi_e[:, None, :]
    )
    return InertiaIntegrals(first, second, modal, modal_first, modal_gram)


class ArmModel(eqx.Module):
    """The parameters with their modal data, quadrature and inertia integrals precomputed.

    Every model function accepts either `ArmParams` (the modes are then solved on
    each call) or an `ArmModel` from `arm_model(params)` (solved once).

    Attributes:
        params: the `ArmParams`.
        modes: the `ClampedModes` of both links.
        nodes: (2, n) quadrature abscissae along each link.
        weights: (2, n) quadrature weights times the link density (mass elements).
        phi_nodes: (2, n, 2) mode shapes at the nodes [link, node, mode].
        inertia: the `InertiaIntegrals` of the closed-form inertia matrix (computed
            from the other fields when not given).
    """

    params: ArmParams
    modes: ClampedModes
    nodes: Float[Array, "2 n"]
    weights: Float[Array, "2 n"]
    phi_nodes: Float[Array, "2 n 2"]
    inertia: InertiaIntegrals

    def __init__(self, params, modes, nodes, weights, phi_nodes, inertia=None):
        self.params = params
        self.modes = modes
        self.nodes = nodes
        self.weights = weights
        self.phi_nodes = phi_nodes
        self.inertia = _inertia_integrals(params, modes, nodes, weights, phi_nodes) if inertia is None else inertia

    @property
    def stiffness_matrix(self) -> Float[Array, "4 4"]:
        """K = diag(k11, k12, k21, k22) of eq. (1), N m."""
        return jnp.diag(self.modes.stiffness.reshape(-1))


def arm_model(params: ArmParams | ArmModel) -> ArmModel:
    """Precompute the modes and quadrature of an arm (idempotent on an `ArmModel`).

    Arguments:
        params: `ArmParams` (or an `ArmModel`, returned unchanged).

    Returns:
        The `ArmModel`.
    """
    if isinstance(params, ArmModel):
        return params
    if not isinstance(params, ArmParams):
        raise TypeError(f"expected ArmParams or ArmModel, got {type(params).__name__}")
    return _build_model(params)


@jax.jit
def _build_model(params: ArmParams) -> ArmModel:
    modes = clamped_modes(params)
    nodes, weights, phis = [], [], []
    for i in range(2):
        x, wq = quadrature(params.link_lengths[i])
        nodes.append(x)
        weights.append(wq * params.link_densities[i])
        phis.append(modes.shape(i, x))
    return ArmModel(params, modes, jnp.stack(nodes), jnp.stack(weights), jnp.stack(phis))


def _check_theta(theta, name="theta"):
    # Concrete values only (traced=False): the simulation calls these functions at every stage.
    theta = as_real_array(name, theta)
    if theta.shape != (N_COORDINATES,):
        raise ValueError(
            f"{name} must have shape (6,) = (q1, q2, d11, d12, d21, d22), got {theta.shape}"
        )
    return check_finite(name, theta, traced=False)


def _rot(a):
    c, s = jnp.cos(a), jnp.sin(a)
    return jnp.array([[c, -s], [s, c]])


@jax.jit
def _points(model: ArmModel, theta):
    """Positions of every mass element, joint 2 and the tip, and the absolute angles.

    Returns:
        (link1 (n, 2), link2 (n, 2), joint2 (2,), tip (2,), angles (3,)) with angles
        (hub 1, hub 2 / base of link 2, payload).
    """
    q1, q2 = theta[0], theta[1]
    d1, d2 = theta[2:4], theta[4:6]
    modes = model.modes
    l1, l2 = model.params.link_lengths[0], model.params.link_lengths[1]
    R1 = _rot(q1)
    local1 = jnp.stack([model.nodes[0], model.phi_nodes[0] @ d1], axis=-1)
    link1 = local1 @ R1.T
    joint2 = R1 @ jnp.stack([l1, modes.phi_e[0] @ d1])
    a2 = q1 + modes.dphi_e[0] @ d1 + q2
    R2 = _rot(a2)
    local2 = jnp.stack([model.nodes[1], model.phi_nodes[1] @ d2], axis=-1)
    link2 = joint2 + local2 @ R2.T
    tip = joint2 + R2 @ jnp.stack([l2, modes.phi_e[1] @ d2])
    angles = jnp.stack([q1, a2, a2 + modes.dphi_e[1] @ d2])
    return link1, link2, joint2, tip, angles


def _point_masses(model: ArmModel):
    p = model.params
    return jnp.concatenate([model.weights[0], model.weights[1], jnp.stack([p.hub2_mass, p.payload_mass])])


def _stacked_points(model: ArmModel, theta):
    link1, link2, joint2, tip, angles = _points(model, theta)
    return jnp.concatenate([link1, link2, joint2[None], tip[None]]), angles


@jax.jit
def _mass_matrix_autodiff(model: ArmModel, theta):
    """M by automatic differentiation of the kinematics over the mass elements (the reference)."""
    jac_pos, jac_ang = jax.jacfwd(_stacked_points, argnums=1)(model, theta)
    masses = _point_masses(model)
    p = model.params
    rotary = jnp.stack([p.hub_inertias[0], p.hub_inertias[1], p.payload_inertia])
    M = jnp.einsum("n,nai,naj->ij", masses, jac_pos, jac_pos)
    return M + jnp.einsum("k,ki,kj->ij", rotary, jac_ang, jac_ang)


_SELECT_LINK1 = np.eye(N_COORDINATES)[[0, 2, 3]]
"""(q1, d11, d12) = _SELECT_LINK1 @ theta."""
_E_Q1_Q1 = np.eye(N_COORDINATES)[:, :1] * np.eye(N_COORDINATES)[:1]


@jax.jit
def _mass_matrix(model: ArmModel, theta):
    """M(theta) in closed form from the `InertiaIntegrals` (the same kinematics as `_points`).

    With beta = q2 + phi_1'(l1) d1 (link 2's angle relative to link 1's frame),
    a2_dot = q1_dot + q2_dot + phi_1'(l1) d1_dot, e1 = phi_1(l1) d1 and
    v_e = (-e1 q1_dot, l1 q1_dot + phi_1(l1) d1_dot) the velocity of joint 2 in link 1's frame,
        2 T = q1_dot^2 (I1 + d1^T Phi1 d1) + 2 q1_dot W1 d1_dot + d1_dot^T Phi1 d1_dot     (link 1 and all at joint 2)
            + a2_dot^2 (I2 + d2^T Phi2 d2) + 2 a2_dot W2 d2_dot + d2_dot^T Phi2 d2_dot     (link 2 and payload about joint 2)
            + 2 v_e . R(beta) (-a2_dot V2 d2, a2_dot S2 + V2 d2_dot)                      (coupling)
            + J_h1 q1_dot^2 + J_h2 a2_dot^2 + J_p (a2_dot + phi_2'(l2) d2_dot)^2.
    """
    p, modes, ii = model.params, model.modes, model.inertia
    d1, d2 = theta[2:4], theta[4:6]
    slope1, slope2 = modes.dphi_e[0], modes.dphi_e[1]
    beta = theta[1] + slope1 @ d1
    J_p = p.payload_inertia
    zeros2 = jnp.zeros(2)
    one, zero = jnp.ones(()), jnp.zeros(())
    # link 1 over (q1, d1)
    M1 = jnp.block([[(ii.second[0] + d1 @ ii.modal_gram[0] @ d1)[None, None], ii.modal_first[0][None, :]],
                    [ii.modal_first[0][:, None], ii.modal_gram[0]]])
    # link 2 (and hub 2, payload rotary) over (a2, d2)
    W2 = ii.modal_first[1] + J_p * slope2
    M2 = jnp.block([[(ii.second[1] + d2 @ ii.modal_gram[1] @ d2 + p.hub_inertias[1] + J_p)[None, None], W2[None, :]],
                    [W2[:, None], ii.modal_gram[1] + J_p * jnp.outer(slope2, slope2)]])
    A = jnp.stack([
        jnp.concatenate([jnp.stack([one, one]), slope1, zeros2]),
        jnp.array([0.0, 0.0, 0.0, 0.0, 1.0, 0.0]),
        jnp.array([0.0, 0.0, 0.0, 0.0, 0.0, 1.0]),
    ])
    E = jnp.stack([
        jnp.concatenate([jnp.stack([-(modes.phi_e[0] @ d1), zero]), zeros2, zeros2]),
        jnp.concatenate([jnp.stack([p.link_lengths[0], zero]), modes.phi_e[0], zeros2]),
    ])
    G = jnp.stack([
        jnp.concatenate([-(ii.modal[1] @ d2)[None], zeros2]),
        jnp.concatenate([ii.first[1][None], ii.modal[1]]),
    ])
    R = _rot(beta)
    C = E.T @ (R @ G) @ A
    M = _SELECT_LINK1.T @ M1 @ _SELECT_LINK1 + A.T @ M2 @ A + C + C.T
    return M + p.hub_inertias[0] * _E_Q1_Q1


def mass_matrix(params: ArmParams | ArmModel, theta) -> Float[Array, "6 6"]:
    """The inertia matrix M(q, d) of eq. (1).

    Arguments:
        params: `ArmParams` or `ArmModel`.
        theta: (6,) = (q1, q2, d11, d12, d21, d22).

    Returns:
        The symmetric positive-definite (6, 6) matrix, ordered like theta.
    """
    theta = _check_theta(theta)
    return _mass_matrix(arm_model(params), theta)


def _gravity_potential_points(model: ArmModel, theta):
    """g sum(m y) over the mass elements (the reference)."""
    points, _ = _stacked_points(model, theta)
    return model.params.gravity * jnp.sum(_point_masses(model) * points[:, 1])


@jax.jit
def _gravity_potential(model: ArmModel, theta):
    """V_g = g (S1 sin q1 + V1 d1 cos q1 + S2 sin a2 + V2 d2 cos a2), a2 = q1 + q2 + phi_1'(l1) d1."""
    ii = model.inertia
    q1, d1, d2 = theta[0], theta[2:4], theta[4:6]
    a2 = q1 + theta[1] + model.modes.dphi_e[0] @ d1
    y = (
        ii.first[0] * jnp.sin(q1)
        + (ii.modal[0] @ d1) * jnp.cos(q1)
        + ii.first[1] * jnp.sin(a2)
        + (ii.modal[1] @ d2) * jnp.cos(a2)
    )
    return model.params.gravity * y


@jax.jit
def _nonlinear_forces_autodiff(model: ArmModel, theta, theta_dot):
    """h by autodiff of the autodiff mass matrix and point gravity (the reference)."""
    _, Mdot = jax.jvp(lambda th: _mass_matrix_autodiff(model, th), (theta,), (theta_dot,))
    dT_dtheta = jax.grad(lambda th: 0.5 * theta_dot @ _mass_matrix_autodiff(model, th) @ theta_dot)(theta)
    return Mdot @ theta_dot - dT_dtheta + jax.grad(_gravity_potential_points, argnums=1)(model, theta)


@jax.jit
def _nonlinear_forces(model: ArmModel, theta, theta_dot):
    """h(theta, theta_dot): Coriolis, centrifugal and gravity generalised forces, in closed form.

    Lagrange's h = d/dt(dT/dtheta_dot) (at theta_ddot = 0) - dT/dtheta + dV_g/dtheta
    applied term by term to the kinetic energy of `_mass_matrix`: the link-1 and
    link-2 terms give h_q1 = 2 q1_dot (Phi1 d1).d1_dot, h_d1 = -q1_dot^2 Phi1 d1 and
    h += a 2 a2_dot (Phi2 d2).d2_dot, h_d2 = -a2_dot^2 Phi2 d2 (a = d a2_dot/d theta_dot);
    the coupling v_e . R(beta) g (g = (-nu a2_dot, S2 a2_dot + V2 d2_dot), nu = V2 d2)
    gives the rest, with dR/dt = beta_dot R J (J the rotation by pi/2).
    """
    p, modes, ii = model.params, model.modes, model.inertia
    d1, d2 = theta[2:4], theta[4:6]
    q1_dot, q2_dot, d1_dot, d2_dot = theta_dot[0], theta_dot[1], theta_dot[2:4], theta_dot[4:6]
    slope1, tip1 = modes.dphi_e[0], modes.phi_e[0]
    V2, S2, l1 = ii.modal[1], ii.first[1], p.link_lengths[0]
    zero, zeros2 = jnp.zeros(()), jnp.zeros(2)
    a = jnp.concatenate([jnp.ones(2), slope1, zeros2])
    a2_dot = q1_dot + q2_dot + slope1 @ d1_dot
    beta = theta[1] + slope1 @ d1
    beta_dot = a2_dot - q1_dot
    R = _rot(beta)
    rot90 = lambda v: jnp.stack([-v[1], v[0]])  # noqa: E731  (J v)

    Phi1_d1 = ii.modal_gram[0] @ d1
    Phi2_d2 = ii.modal_gram[1] @ d2
    h_links = jnp.concatenate([
        jnp.stack([2.0 * q1_dot * (Phi1_d1 @ d1_dot), zero]), -(q1_dot**2) * Phi1_d1, -(a2_dot**2) * Phi2_d2,
    ]) + a * (2.0 * a2_dot * (Phi2_d2 @ d2_dot))

    e1, e1_dot = tip1 @ d1, tip1 @ d1_dot
    nu, nu_dot = V2 @ d2, V2 @ d2_dot
    v_e = jnp.stack([-e1 * q1_dot, l1 * q1_dot + e1_dot])
    g = jnp.stack([-nu * a2_dot, S2 * a2_dot + V2 @ d2_dot])
    Rg, RTv = R @ g, R.T @ v_e
    dRg = R @ (beta_dot * rot90(g) + jnp.stack([-nu_dot * a2_dot, zero]))
    dRTv = -beta_dot * rot90(RTv) + R.T @ jnp.stack([-e1_dot * q1_dot, zero])

    def E_T(x):  # (d v_e / d theta_dot)^T x
        return jnp.concatenate([jnp.stack([-e1 * x[0] + l1 * x[1], zero]), tip1 * x[1], zeros2])

    def GA_T(y):  # (d g / d theta_dot)^T y
        z0 = -nu * y[0] + S2 * y[1]
        return a * z0 + jnp.concatenate([jnp.zeros(4), V2 * y[1]])

    d_momentum = (
        jnp.concatenate([jnp.stack([-e1_dot * Rg[0], zero]), jnp.zeros(4)])
        + E_T(dRg)
        - a * (nu_dot * RTv[0])
        + GA_T(dRTv)
    )
    torque_beta = v_e @ (R @ rot90(g))
    dT_dtheta = jnp.concatenate([
        jnp.stack([zero, torque_beta]),
        -q1_dot * Rg[0] * tip1 + slope1 * torque_beta,
        -a2_dot * RTv[0] * V2,
    ])
    return h_links + d_momentum - dT_dtheta + _gravity_forces(model, theta)


def _gravity_forces(model: ArmModel, theta):
    """dV_g/dtheta of `_gravity_potential`."""
    ii, grav = model.inertia, model.params.gravity
    q1, d1, d2 = theta[0], theta[2:4], theta[4:6]
    slope1 = model.modes.dphi_e[0]
    a2 = q1 + theta[1] + slope1 @ d1
    c1, s1, c2, s2 = jnp.cos(q1), jnp.sin(q1), jnp.cos(a2), jnp.sin(a2)
    link2 = ii.first[1] * c2 - (ii.modal[1] @ d2) * s2
    return grav * jnp.concatenate([
        jnp.stack([ii.first[0] * c1 - (ii.modal[0] @ d1) * s1 + link2, link2]),
        ii.modal[0] * c1 + slope1 * link2,
        ii.modal[1] * c2,
    ])


def nonlinear_forces(params: ArmParams | ArmModel, theta, theta_dot) -> Float[Array, "6"]:
    """h(theta, theta_dot) of eq. (1): gravity, Coriolis and centrifugal forces, N m.

    Arguments:
        params: `ArmParams` or `ArmModel`.
        theta: (6,) coordinates (q, d).
        theta_dot: (6,) their rates.

    Returns:
        (6,) forces h, so that M theta_ddot + h + (0, K d) = (u, 0).
    """
    return _nonlinear_forces(arm_model(params), _check_theta(theta), _check_theta(theta_dot, "theta_dot"))


class DynamicsTerms(NamedTuple):
    """The split of eq. (1): M theta_ddot + (f1, f2) + (g1, g2) + (0, K d) = (u, 0).

    Attributes:
        f1: (2,) gravity, Coriolis and centrifugal forces on the joints at d = d_dot = 0.
        f2: (4,) the same on the deflection equations.
        g1: (2,) the joint forces due to deflections and their rates (zero at d = d_dot = 0).
        g2: (4,) the same on the deflection equations.
        K: (4, 4) diag(k11, k12, k21, k22).
    """

    f1: Float[Array, "2"]
    f2: Float[Array, "4"]
    g1: Float[Array, "2"]
    g2: Float[Array, "4"]
    K: Float[Array, "4 4"]


def dynamics_terms(params: ArmParams | ArmModel, theta, theta_dot) -> DynamicsTerms:
    """The terms f1, f2, g1, g2 and K of eq. (1).

    Arguments:
        params: `ArmParams` or `ArmModel`.
        theta: (6,) coordinates (q, d).
        theta_dot: (6,) their rates.

    Returns:
        A `DynamicsTerms`; f depends on (q, q_dot) only and g = h - f.
    """
    model = arm_model(params)
    theta = _check_theta(theta)
    theta_dot = _check_theta(theta_dot, "theta_dot")
    h = _nonlinear_forces(model, theta, theta_dot)
    rigid = jnp.zeros(N_COORDINATES).at[:N_JOINTS].set(1.0)
    f = _nonlinear_forces(model, theta * rigid, theta_dot * rigid)
    g = h - f
    return DynamicsTerms(f[:N_JOINTS], f[N_JOINTS:], g[:N_JOINTS], g[N_JOINTS:], model.stiffness_matrix)


def _solve_spd(M, b):
    """M^-1 b for a small symmetric positive-definite M by an unrolled Cholesky factorisation.

    Scalar operations that XLA fuses into one kernel (a LAPACK call per 6 x 6 solve
    costs more than the whole right-hand side, and more still under vmap).
    """
    n = M.shape[0]
    L = [[None] * n for _ in range(n)]
    for j in range(n):
        L[j][j] = jnp.sqrt(M[j, j] - sum(L[j][k] ** 2 for k in range(j)))
        inv = 1.0 / L[j][j]
        for i in range(j + 1, n):
            L[i][j] = (M[i, j] - sum(L[i][k] * L[j][k] for k in range(j))) * inv
    z = [None] * n
    for i in range(n):
        z[i] = (b[i] - sum(L[i][k] * z[k] for k in range(i))) / L[i][i]
    x = [None] * n
    for i in reversed(range(n)):
        x[i] = (z[i] - sum(L[k][i] * x[k] for k in range(i + 1, n))) / L[i][i]
    return jnp.stack(x)


def _accelerations_from(M, h, model: ArmModel, theta, u, solve=_solve_spd):
    elastic = jnp.concatenate([jnp.zeros(N_JOINTS), model.stiffness_matrix @ theta[N_JOINTS:]])
    forces = jnp.concatenate([u, jnp.zeros(N_DEFLECTIONS)])
    return solve(M, forces - h - elastic)


@jax.jit
def _accelerations(model: ArmModel, theta, theta_dot, u):
    M = _mass_matrix(model, theta)
    h = _nonlinear_forces(model, theta, theta_dot)
    return _accelerations_from(M, h, model, theta, u)


@jax.jit
def accelerations_autodiff(model: ArmModel, theta, theta_dot, u) -> Float[Array, "6"]:
    """theta_ddot of eq. (3) from the autodiff reference: M and h by automatic differentiation of the kinetic
    energy of the kinematics (eq. 1, 2), not the closed form of `accelerations`; a cross-check and its timing
    reference (benchmarks/bench_simulate.py).

    Arguments:
        model: the `ArmModel`.
        theta: (6,) coordinates.
        theta_dot: (6,) rates.
        u: (2,) joint torques, N m.

    Returns:
        theta_ddot, (6,).
    """
    M = _mass_matrix_autodiff(model, theta)
    h = _nonlinear_forces_autodiff(model, theta, theta_dot)
    return _accelerations_from(M, h, model, theta, u, solve=jnp.linalg.solve)


def accelerations(params: ArmParams | ArmModel, theta, theta_dot, u) -> Float[Array, "6"]:
    """theta_ddot = (q_ddot, d_ddot) of eq. (3), from M^-1 applied to eq. (1).

    Arguments:
        params: `ArmParams` or `ArmModel`.
        theta: (6,) coordinates.
        theta_dot: (6,) rates.
        u: (2,) joint torques, N m.

    Returns:
        (6,) accelerations. jit-, vmap- and grad-compatible.
    """
    theta = _check_theta(theta)
    theta_dot = _check_theta(theta_dot, "theta_dot")
    u = as_real_array("u", u)
    if u.shape != (N_JOINTS,):
        raise ValueError(f"u must have shape (2,) (joint torques), got {u.shape}")
    u = check_finite("u", u, traced=False)
    return _accelerations(arm_model(params), theta, theta_dot, u)


def energy(params: ArmParams | ArmModel, theta, theta_dot) -> tuple[Array, Array]:
    """Kinetic and potential energy (elastic plus gravity), J.

    Arguments:
        params: `ArmParams` or `ArmModel`.
        theta: (6,) coordinates.
        theta_dot: (6,) rates.

    Returns:
        (T, V) with T = 1/2 theta_dot^T M theta_dot and V = 1/2 d^T K d + V_gravity.
    """
    model = arm_model(params)
    theta = _check_theta(theta)
    theta_dot = _check_theta(theta_dot, "theta_dot")
    T = 0.5 * theta_dot @ _mass_matrix(model, theta) @ theta_dot
    d = theta[N_JOINTS:]
    V = 0.5 * d @ model.stiffness_matrix @ d + _gravity_potential(model, theta)
    return T, V


def elastic_energy(params: ArmParams | ArmModel, theta, theta_dot) -> Array:
    """Energy of the deflections alone: 1/2 d^T K d + 1/2 d_dot^T M22 d_dot, J.

    The kinetic part is the deflection-rate block M22 of the inertia matrix (the
    kinetic energy the deflections would have with the joints at rest).

    Arguments:
        params: `ArmParams` or `ArmModel`.
        theta: (6,) coordinates.
        theta_dot: (6,) rates.

    Returns:
        The scalar elastic energy.
    """
    model = arm_model(params)
    theta = _check_theta(theta)
    theta_dot = _check_theta(theta_dot, "theta_dot")
    d, d_dot = theta[N_JOINTS:], theta_dot[N_JOINTS:]
    M22 = _mass_matrix(model, theta)[N_JOINTS:, N_JOINTS:]
    return 0.5 * d @ model.stiffness_matrix @ d + 0.5 * d_dot @ M22 @ d_dot


def tip_position(params: ArmParams | ArmModel, theta) -> Float[Array, "2"]:
    """Tip (payload) position (x, y) in the base frame, deflections included, m.

    Arguments:
        params: `ArmParams` or `ArmModel`.
        theta: (6,) coordinates.

    Returns:
        (2,) tip position.
    """
    return _points(arm_model(params), _check_theta(theta))[3]


def joint2_position(params: ArmParams | ArmModel, theta) -> Float[Array, "2"]:
    """Position (x, y) of joint 2 (the tip of link 1), deflection included, m.

    Arguments:
        params: `ArmParams` or `ArmModel`.
        theta: (6,) coordinates.

    Returns:
        (2,) joint-2 position.
    """
    return _points(arm_model(params), _check_theta(theta))[2]


def rigid_tip_position(params: ArmParams | ArmModel, q) -> Float[Array, "2"]:
    """Tip position of the equivalent rigid arm (d = 0) at joint angles q, m.

    Arguments:
        params: `ArmParams` or `ArmModel`.
        q: (2,) joint angles.

    Returns:
        (2,) tip position l1 (cos q1, sin q1) + l2 (cos(q1+q2), sin(q1+q2)).
    """
    q = jnp.asarray(q, dtype=jnp.float64)
    if q.shape != (N_JOINTS,):
        raise ValueError(f"q must have shape (2,), got {q.shape}")
    return tip_position(params, jnp.concatenate([q, jnp.zeros(N_DEFLECTIONS)]))
