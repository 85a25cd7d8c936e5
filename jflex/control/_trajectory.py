"""The reference joint trajectory of the case study (paper Section 4).

The paper commands q_d from (0, -pi/2) to (0, 0) rad in T = 4 s with the printed
velocity profile q_dot_d2(t) = (pi/2)[1 + sin(2 pi t/T - pi/2)] rad/s. That
profile integrates to 2 pi over [0, T], not to the commanded pi/2 (see
``shared/paper/NOTES.md``): the printed amplitude lacks the factor 1/T. jflex uses
the profile that performs the commanded motion,

    q_dot_d(t) = (Delta / T) (1 - cos(2 pi t / T)),    Delta = q_d(T) - q_d(0),

(for joint 2, (pi/(2T))[1 + sin(2 pi t/T - pi/2)], the printed shape with the
right amplitude) so that

    q_d(t)      = q_d(0) + Delta (t/T - sin(2 pi t/T) / (2 pi)),
    q_ddot_d(t) = (Delta / T) (2 pi / T) sin(2 pi t / T),

for 0 <= t <= T, and q_d = q_d(T), q_dot_d = q_ddot_d = 0 afterwards (before 0,
q_d = q_d(0)). Velocity and acceleration are continuous; the jerk jumps at 0 and T.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from ..model import paper as _paper


def _concrete(x) -> bool:
    try:
        np.asarray(x)
        return True
    except Exception:  # a tracer
        return False


class ReferenceTrajectory(eqx.Module):
    """A rest-to-rest joint motion with the (1 - cos) velocity profile of Section 4.

    A pytree: ``q0``, ``qf`` and ``duration`` are array leaves (vmap over them to
    sweep manoeuvres). Call it at a time t to get (q_d, q_dot_d, q_ddot_d).

    Attributes:
        q0: (2,) initial joint angles q_d(0), rad.
        qf: (2,) final joint angles q_d(T), rad.
        duration: T, s.
    """

    q0: Float[Array, "2"]
    qf: Float[Array, "2"]
    duration: Float[Array, ""]

    def __init__(self, q0=_paper.MANOEUVRE_Q0, qf=_paper.MANOEUVRE_QF, duration=_paper.MANOEUVRE_T):
        self.q0 = jnp.asarray(q0, dtype=jnp.float64)
        self.qf = jnp.asarray(qf, dtype=jnp.float64)
        self.duration = jnp.asarray(duration, dtype=jnp.float64)

    def __check_init__(self):
        if self.q0.shape != (2,) or self.qf.shape != (2,):
            raise ValueError(f"q0 and qf must have shape (2,), got {self.q0.shape} and {self.qf.shape}")
        if self.duration.shape != ():
            raise ValueError(f"duration must be a scalar, got shape {self.duration.shape}")
        if _concrete(self.duration) and not float(self.duration) > 0:
            raise ValueError(f"duration must be positive, got {float(self.duration)}")

    def __call__(self, t) -> tuple[Float[Array, "2"], Float[Array, "2"], Float[Array, "2"]]:
        """The reference at time t.

        Arguments:
            t: time, s (scalar).

        Returns:
            (q_d, q_dot_d, q_ddot_d), each of shape (2,).
        """
        T = self.duration
        delta = self.qf - self.q0
        s = jnp.clip(jnp.asarray(t, dtype=jnp.float64), 0.0, T)
        moving = (t >= 0) & (t <= T)
        phase = 2 * jnp.pi * s / T
        q = self.q0 + delta * (s / T - jnp.sin(phase) / (2 * jnp.pi))
        q_dot = jnp.where(moving, delta / T * (1 - jnp.cos(phase)), 0.0)
        q_ddot = jnp.where(moving, delta / T * (2 * jnp.pi / T) * jnp.sin(phase), 0.0)
        return q, q_dot, q_ddot


def reference_trajectory(
    t: Float[ArrayLike, ""],
    duration: float = _paper.MANOEUVRE_T,
    q0=_paper.MANOEUVRE_Q0,
    qf=_paper.MANOEUVRE_QF,
) -> tuple[Float[Array, "2"], Float[Array, "2"], Float[Array, "2"]]:
    """The Section-4 reference (q_d, q_dot_d, q_ddot_d) at time t.

    The velocity profile is (Delta/T)(1 - cos(2 pi t/T)); the printed
    (pi/2)[1 + sin(2 pi t/T - pi/2)] would move joint 2 by 2 pi instead of pi/2
    (a missing 1/T, see the module docstring).

    Arguments:
        t: time, s.
        duration: T, s (paper: 4 s).
        q0: q_d(0), rad (paper: (0, -pi/2)).
        qf: q_d(T), rad (paper: (0, 0)).

    Returns:
        (q_d, q_dot_d, q_ddot_d), each (2,).
    """
    return ReferenceTrajectory(q0, qf, duration)(t)
