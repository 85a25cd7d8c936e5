"""Two-time-scale form of the arm model (paper eq. 4-10, 14, 16).

With H = M^-1 partitioned as in eq. (2), mu = 1 / min(k_ij) (eq. 4; the paper's
"k11" is the smallest stiffness), K = K_tilde / mu and the elastic forces
z = K d, eq. (5b) reads

    mu z_ddot = -H'21 f1 - H'22 f2 - H'21 g1 - H'22 g2 - H'22 z + H'21 u,

primes denoting premultiplication by K_tilde. The slow ("s") quantities are
evaluated at d = 0 (mu -> 0), where they depend on q2 only (the arm does not
depend on q1). Setting mu = 0 gives the quasi-steady state (eq. 7, with the
inverse that the scan lost, see NOTES.md)

    z_s = H'22s^-1 H'21s (u_s - f1s) - f2s,

and the fast subsystem (eq. 10) d^2 z_f / dtau^2 = -H'22s z_f + H'21s u_f in the
fast time scale tau = t / sqrt(mu).
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

from ..validation import as_real_array, check_finite
from ._dynamics import N_JOINTS, ArmModel, _mass_matrix, arm_model, dynamics_terms
from ._fast import FastSubsystem, fast_subsystem_from_primed
from ._params import ArmParams


class TwoTimeScale(eqx.Module):
    """The two-time-scale quantities of eq. (4-9) at a configuration q2 (d = 0).

    Attributes:
        q2: the joint-2 angle, rad.
        mu: the perturbation parameter 1 / min(k_ij) (eq. 4), 1/(N m).
        K_tilde: mu K (eq. 4), dimensionless, smallest entry 1.
        H11, H12, H21, H22: the blocks of H = M^-1 at d = 0 (eq. 2).
        H21p: H'21s = K_tilde H21 (eq. 5b), (4, 2).
        H22p: H'22s = K_tilde H22 (eq. 5b), (4, 4).
        M11s: the (2, 2) inertia matrix of the equivalent rigid arm (eq. 9).
    """

    q2: Float[Array, ""]
    mu: Float[Array, ""]
    K_tilde: Float[Array, "4 4"]
    H11: Float[Array, "2 2"]
    H12: Float[Array, "2 4"]
    H21: Float[Array, "4 2"]
    H22: Float[Array, "4 4"]
    H21p: Float[Array, "4 2"]
    H22p: Float[Array, "4 4"]
    M11s: Float[Array, "2 2"]

    def z_s(self, f1s, f2s, u_s) -> Float[Array, "4"]:
        """The quasi-steady elastic forces of eq. (7), z_s = H'22s^-1 H'21s (u_s - f1s) - f2s.

        Arguments:
            f1s, f2s: f1 and f2 (eq. 1) at the slow state (q, q_dot), d = 0.
            u_s: (2,) the slow control.

        Returns:
            (4,) z_s in N m (the elastic forces K d on the slow manifold).
        """
        return jnp.linalg.solve(self.H22p, self.H21p @ (u_s - f1s)) - f2s

    @property
    def fast_time_scale(self) -> Float[Array, ""]:
        """sqrt(mu): t = sqrt(mu) tau, so dz/dtau = sqrt(mu) dz/dt."""
        return jnp.sqrt(self.mu)


def two_time_scale(params: ArmParams | ArmModel, q2) -> TwoTimeScale:
    """The two-time-scale model of eq. (4-9) at joint-2 angle q2.

    Arguments:
        params: `ArmParams` or `ArmModel`.
        q2: joint-2 angle, rad (scalar).

    Returns:
        A `TwoTimeScale`. jit-, vmap- (over q2 or params) and grad-compatible.
    """
    model = arm_model(params)
    q2 = as_real_array("q2", q2)
    if q2.shape != ():
        raise ValueError(f"q2 must be a scalar angle, got shape {q2.shape}")
    q2 = check_finite("q2", q2, traced=False)
    theta = jnp.zeros(6).at[1].set(q2)
    M = _mass_matrix(model, theta)
    H = jnp.linalg.inv(M)
    k = model.modes.stiffness.reshape(-1)
    mu = 1.0 / jnp.min(k)
    K_tilde = jnp.diag(mu * k)
    n = N_JOINTS
    H11, H12, H21, H22 = H[:n, :n], H[:n, n:], H[n:, :n], H[n:, n:]
    return TwoTimeScale(
        q2=q2,
        mu=mu,
        K_tilde=K_tilde,
        H11=H11,
        H12=H12,
        H21=H21,
        H22=H22,
        H21p=K_tilde @ H21,
        H22p=K_tilde @ H22,
        M11s=M[:n, :n],
    )


def quasi_steady_elastic_forces(params: ArmParams | ArmModel, q, q_dot, u_s) -> Float[Array, "4"]:
    """z_s of eq. (7) at the slow state (q, q_dot) under the slow control u_s.

    Arguments:
        params: `ArmParams` or `ArmModel`.
        q: (2,) joint angles.
        q_dot: (2,) joint rates.
        u_s: (2,) slow control torques.

    Returns:
        (4,) the quasi-steady elastic forces z_s (N m).
    """
    model = arm_model(params)
    q = jnp.asarray(q, dtype=jnp.float64)
    q_dot = jnp.asarray(q_dot, dtype=jnp.float64)
    zeros = jnp.zeros(4)
    terms = dynamics_terms(model, jnp.concatenate([q, zeros]), jnp.concatenate([q_dot, zeros]))
    return two_time_scale(model, q[1]).z_s(terms.f1, terms.f2, jnp.asarray(u_s, dtype=jnp.float64))


def fast_subsystem(params: ArmParams | ArmModel, q2) -> FastSubsystem:
    """The fast subsystem (A, B, C) of eq. (14b, 16b) of the model at q2, time scale tau.

    Arguments:
        params: `ArmParams` or `ArmModel`.
        q2: joint-2 angle, rad.

    Returns:
        `FastSubsystem` with A = [[0, I], [-H'22s, 0]], B = [[0], [H'21s]], C = [I, 0].
    """
    ts = two_time_scale(params, q2)
    return fast_subsystem_from_primed(ts.H22p, ts.H21p)
