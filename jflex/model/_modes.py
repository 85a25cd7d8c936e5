"""Clamped-mass assumed modes of each link (paper Section 2; De Luca and Siciliano).

Each link i is a uniform Euler-Bernoulli beam (density rho_i = m_i / l_i, rigidity
EI_i) clamped at its joint and loaded at its tip by a mass M_L and a rotary inertia
J_L (`ArmParams.tip_loads`). Its deflection is w_i(x, t) = sum_j phi_ij(x) d_ij(t)
with two modes per link. A mode solves EI phi'''' = rho omega^2 phi with

    phi(0) = phi'(0) = 0                           (clamped at the joint)
    EI phi''(l)  =  J_L omega^2 phi'(l)            (moment of the tip inertia)
    EI phi'''(l) = -M_L omega^2 phi(l)             (shear of the tip mass)

so that, with beta^4 = rho omega^2 / EI and b = beta l,

    phi(x) = c1 (sin beta x - sinh beta x) + c2 (cos beta x - cosh beta x)

and b solves det F(b) = 0, F the 2x2 matrix of the tip conditions (rotary inertia
included). Without tip load this is 1 + cos b cosh b = 0 (b = 1.8751, 4.6941, ...).

Conventions (documented choices):
- Normalisation to the link mass, tip terms included (orthonormality of the
  clamped-mass problem):
  integral(rho phi_j phi_k) + M_L phi_j(l) phi_k(l) + J_L phi_j'(l) phi_k'(l) = m_i delta_jk,
  so that the modal stiffness is k_ij = omega_ij^2 m_i = EI integral(phi_ij''^2).
- Sign: every mode has a positive root curvature, phi_ij''(0) > 0, i.e. a positive
  bending strain at the clamp, the quantity strain gauges at the joint measure.
  (For the case study this is also the sign that makes every first moment
  integral(rho x phi) positive, and it reproduces the sign pattern of the printed
  H'22s; a positive tip deflection would flip the second mode of link 2.)

Integrals are evaluated by Gauss-Legendre quadrature (exact to rounding for these
smooth integrands); the roots by bisection on a bracketing grid, refined with one
Newton step whose derivative is taken implicitly, so that the modal data are
differentiable with respect to the parameters.
"""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ._params import ArmParams

N_MODES = 2
"""Assumed modes per link (the paper's choice)."""

QUADRATURE_ORDER = 40
_GL_NODES, _GL_WEIGHTS = np.polynomial.legendre.leggauss(QUADRATURE_ORDER)
_B_GRID = np.linspace(1e-3, 16.0, 1601)
_BISECTION_STEPS = 60


def _tip_condition_matrix(b, alpha, gamma):
    """F(b) of the tip conditions; F @ (c1, c2) = 0 for a mode.

    alpha = M_L / m and gamma = J_L / (m l^2) are the dimensionless tip loads.
    Row 1 is the moment condition divided by EI beta^2, row 2 the shear condition
    divided by EI beta^3.
    """
    s, c, sh, ch = jnp.sin(b), jnp.cos(b), jnp.sinh(b), jnp.cosh(b)
    gb3 = gamma * b**3
    ab = alpha * b
    row1 = jnp.stack([-(s + sh) - gb3 * (c - ch), -(c + ch) + gb3 * (s + sh)])
    row2 = jnp.stack([-(c + ch) + ab * (s - sh), (s - sh) + ab * (c - ch)])
    return jnp.stack([row1, row2])


def characteristic_function(b, alpha, gamma):
    """det F(b), scaled by exp(-b) to keep it of order one: zero at the modal b = beta l.

    Arguments:
        b: dimensionless wavenumber beta l.
        alpha: M_L / m (tip mass over link mass).
        gamma: J_L / (m l^2) (tip inertia over m l^2).

    Returns:
        The scaled determinant of the tip-condition matrix.
    """
    F = _tip_condition_matrix(b, alpha, gamma)
    return (F[0, 0] * F[1, 1] - F[0, 1] * F[1, 0]) * jnp.exp(-b)


@functools.partial(jax.jit, static_argnames="n_roots")
def characteristic_roots(alpha, gamma, n_roots: int = N_MODES):
    """The first roots b = beta l of the clamped-mass characteristic equation.

    Found by bracketing on a grid of b in (0, 16] and bisection; the result is
    differentiable in (alpha, gamma) by the implicit function theorem.

    Arguments:
        alpha: M_L / m.
        gamma: J_L / (m l^2).
        n_roots: how many roots (at most 5 lie in the bracketing grid).

    Returns:
        (n_roots,) increasing roots.
    """
    alpha_c = jax.lax.stop_gradient(alpha)
    gamma_c = jax.lax.stop_gradient(gamma)
    grid = jnp.asarray(_B_GRID)
    values = jax.vmap(lambda b: characteristic_function(b, alpha_c, gamma_c))(grid)
    changes = jnp.sign(values[:-1]) * jnp.sign(values[1:]) <= 0
    (idx,) = jnp.nonzero(changes, size=n_roots, fill_value=len(_B_GRID) - 2)
    lo, hi = grid[idx], grid[idx + 1]
    f_lo = jax.vmap(lambda b: characteristic_function(b, alpha_c, gamma_c))(lo)

    def bisect(_, state):
        lo, hi, f_lo = state
        mid = 0.5 * (lo + hi)
        f_mid = jax.vmap(lambda b: characteristic_function(b, alpha_c, gamma_c))(mid)
        same = jnp.sign(f_mid) == jnp.sign(f_lo)
        return jnp.where(same, mid, lo), jnp.where(same, hi, mid), jnp.where(same, f_mid, f_lo)

    lo, hi, _ = jax.lax.fori_loop(0, _BISECTION_STEPS, bisect, (lo, hi, f_lo))
    b0 = jax.lax.stop_gradient(0.5 * (lo + hi))

    # One Newton step at the converged root: its value is b0 to rounding, its
    # derivative with respect to (alpha, gamma) is the implicit-function one.
    def newton(b):
        f = characteristic_function(b, alpha, gamma)
        df = jax.grad(characteristic_function)(b, alpha_c, gamma_c)
        return b - f / jax.lax.stop_gradient(df)

    return jax.vmap(newton)(b0)


class ClampedModes(eqx.Module):
    """Clamped-mass modal data of both links, arrays of shape (2, 2) [link, mode].

    Attributes:
        beta: wavenumbers beta_ij, 1/m (beta_ij l_i solves the characteristic equation).
        omega: clamped-mass natural frequencies omega_ij, rad/s.
        stiffness: k_ij = omega_ij^2 m_i = EI_i integral(phi_ij''^2), N m (the diagonal of K, eq. 1).
        phi_e: tip values phi_ij(l_i).
        dphi_e: tip slopes phi_ij'(l_i), 1/m.
        v: integral(rho_i phi_ij dx), kg.
        w: integral(rho_i x phi_ij dx), kg m.
        coefficients: (2, 2, 2) [link, mode, (c1, c2)] of phi = c1 (sin - sinh) + c2 (cos - cosh).
        link_lengths: (2,) copied from the parameters, for evaluating the shapes.
    """

    beta: Float[Array, "2 2"]
    omega: Float[Array, "2 2"]
    stiffness: Float[Array, "2 2"]
    phi_e: Float[Array, "2 2"]
    dphi_e: Float[Array, "2 2"]
    v: Float[Array, "2 2"]
    w: Float[Array, "2 2"]
    coefficients: Float[Array, "2 2 2"]
    link_lengths: Float[Array, "2"]

    @property
    def frequencies_hz(self) -> Float[Array, "2 2"]:
        """omega / (2 pi), Hz."""
        return self.omega / (2.0 * jnp.pi)

    def shape(self, link: int, x, derivative: int = 0):
        """Mode shapes of one link (both modes) at positions x along it.

        Arguments:
            link: 0 for link 1, 1 for link 2.
            x: positions in [0, l], any shape.
            derivative: 0 to 3, the order of the x-derivative.

        Returns:
            Array of shape x.shape + (2,) [.., mode].
        """
        if derivative not in (0, 1, 2, 3):
            raise ValueError(f"derivative must be 0, 1, 2 or 3, got {derivative}")
        x = jnp.asarray(x, dtype=jnp.float64)[..., None]
        beta = self.beta[link]
        c1, c2 = self.coefficients[link, :, 0], self.coefficients[link, :, 1]
        return _shape(beta, c1, c2, x, derivative)

    def sample(self, n: int = 101):
        """Mode shapes on a uniform grid.

        Arguments:
            n: number of grid points per link.

        Returns:
            (x, phi): x of shape (2, n) [link, point] and phi of shape (2, n, 2) [link, point, mode].
        """
        xs = jnp.stack([jnp.linspace(0.0, self.link_lengths[i], n) for i in range(2)])
        return xs, jnp.stack([self.shape(i, xs[i]) for i in range(2)])


def _shape(beta, c1, c2, x, derivative):
    bx = beta * x
    s, c, sh, ch = jnp.sin(bx), jnp.cos(bx), jnp.sinh(bx), jnp.cosh(bx)
    # d/dx of (sin - sinh, cos - cosh) cycles through these pairs, times beta^k.
    pairs = [
        (s - sh, c - ch),
        (c - ch, -s - sh),
        (-s - sh, -c - ch),
        (-c - ch, s - sh),
    ]
    p, q = pairs[derivative]
    return beta**derivative * (c1 * p + c2 * q)


def link_modes(length, mass, EI, ML, JL) -> dict:
    """The clamped-mass modes of one link with a tip mass and tip rotary inertia (Section 2).

    The link is a uniform Euler-Bernoulli beam clamped at its hub, carrying ML and JL
    at its tip; its modes are normalised to the link mass with the tip terms
    (sum of rho phi^2 dx + ML phi_e^2 + JL phi_e'^2 = mass), root curvature positive.
    `clamped_modes` calls this for both links with the tip loads of `ArmParams.tip_loads`;
    it is public to study other tip loads and conventions.

    Arguments:
        length, mass, EI: the link's length (m), mass (kg) and flexural rigidity (N m^2).
        ML, JL: the tip mass (kg) and rotary inertia (kg m^2).

    Returns:
        dict with, per mode: ``beta`` (wavenumber, 1/m), ``omega`` (rad/s),
        ``stiffness`` (omega^2 mass), ``phi_e``, ``dphi_e`` (tip deflection and slope),
        ``v``, ``w`` (modal integrals of rho phi and rho x phi), ``coefficients``.
    """
    rho = mass / length
    alpha = ML / mass
    gamma = JL / (mass * length**2)
    b = characteristic_roots(alpha, gamma)
    beta = b / length

    def coefficients(bj):
        F = _tip_condition_matrix(bj, alpha, gamma)
        # Null vector of F from the row of larger norm.
        use_first = jnp.linalg.norm(F[0]) >= jnp.linalg.norm(F[1])
        row = jnp.where(use_first, F[0], F[1])
        vec = jnp.stack([row[1], -row[0]])
        return vec / jnp.linalg.norm(vec)

    coef = jax.vmap(coefficients)(b)  # (mode, 2)
    c1, c2 = coef[:, 0], coef[:, 1]
    x = 0.5 * length * (jnp.asarray(_GL_NODES) + 1.0)[:, None]
    wq = 0.5 * length * jnp.asarray(_GL_WEIGHTS)[:, None]
    phi = _shape(beta, c1, c2, x, 0)
    tip = _shape(beta, c1, c2, length, 0)
    dtip = _shape(beta, c1, c2, length, 1)
    norm2 = jnp.sum(wq * rho * phi**2, axis=0) + ML * tip**2 + JL * dtip**2
    root_curvature = -2.0 * beta**2 * c2
    scale = jnp.sqrt(mass / norm2) * jnp.sign(root_curvature)
    c1, c2 = c1 * scale, c2 * scale
    phi = phi * scale
    omega = beta**2 * jnp.sqrt(EI / rho)
    return dict(
        beta=beta,
        omega=omega,
        stiffness=omega**2 * mass,
        phi_e=tip * scale,
        dphi_e=dtip * scale,
        v=jnp.sum(wq * rho * phi, axis=0),
        w=jnp.sum(wq * rho * x * phi, axis=0),
        coefficients=jnp.stack([c1, c2], axis=-1),
    )


@jax.jit
def clamped_modes(params: ArmParams) -> ClampedModes:
    """Solve the clamped-mass eigenproblem of both links (two modes each).

    Arguments:
        params: the arm's `ArmParams`.

    Returns:
        A `ClampedModes` with arrays of shape (2, 2) [link, mode]; differentiable
        with respect to the parameters, jit- and vmap-compatible.
    """
    ML, JL = params.tip_loads()
    per_link = [
        link_modes(
            params.link_lengths[i],
            params.link_masses[i],
            params.flexural_rigidities[i],
            ML[i],
            JL[i],
        )
        for i in range(2)
    ]
    stacked = {k: jnp.stack([per_link[0][k], per_link[1][k]]) for k in per_link[0]}
    return ClampedModes(link_lengths=params.link_lengths, **stacked)


def quadrature(length, n: int = QUADRATURE_ORDER):
    """Gauss-Legendre nodes and weights on [0, length].

    Arguments:
        length: the interval's length.
        n: number of nodes (QUADRATURE_ORDER by default, where the nodes are cached).

    Returns:
        (x, weights), each of shape (n,).
    """
    if n == QUADRATURE_ORDER:
        nodes, weights = _GL_NODES, _GL_WEIGHTS
    else:
        nodes, weights = np.polynomial.legendre.leggauss(n)
    return 0.5 * length * (jnp.asarray(nodes) + 1.0), 0.5 * length * jnp.asarray(weights)
