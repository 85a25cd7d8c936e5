"""Replay of recorded joint torques (open loop), for output-error identification.

An experiment records the torques u_k applied at the sample times t_k = t_0 + k h
and held over [t_k, t_{k+1}) by the drive's zero-order hold. `TorqueReplay` is the
`AbstractController` that applies those torques again, whatever the state: with
`jflex.simulate` at the same sampling period h it reproduces the experiment's
input exactly, so the simulated response can be compared with the measured one.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ..validation import as_real_array, check_finite, check_option
from ._controllers import AbstractController, ControlSignals


class TorqueReplay(AbstractController):
    """Open-loop replay of sampled joint torques under zero-order hold.

    At the sample t = k h (time measured from the record's start) the torque is
    u[k], held until t + h; after the last sample the last torque is held.

    Attributes:
        u: (n, 2) the recorded torques, N m, one row per sample.
        dt: the sampling period h, s (static).
    """

    u: Float[Array, "n 2"]
    dt: float = eqx.field(static=True)

    def __init__(self, u, dt):
        u = as_real_array("TorqueReplay.u", u)
        if u.ndim != 2 or u.shape[1] != 2 or u.shape[0] < 1:
            raise ValueError(f"TorqueReplay.u must have shape (n, 2) with n >= 1, got {u.shape}")
        self.u = check_finite("TorqueReplay.u", u)
        self.dt = check_option("TorqueReplay.dt", dt, lower=0.0, strict_lower=True)

    def output(self, model, t, theta, theta_dot, state):
        del model, theta, theta_dot, state
        k = jnp.clip(jnp.round(jnp.asarray(t) / self.dt).astype(jnp.int32), 0, self.u.shape[0] - 1)
        u = self.u[k]
        zeros2, zeros4 = jnp.zeros(2), jnp.zeros(4)
        return ControlSignals(u=u, u_s=u, u_f=zeros2, z_f=zeros4, z_s=zeros4)

    @property
    def duration(self) -> float:
        """(n - 1) h: the record's length, s (the simulation's t_final)."""
        return float(np.asarray(self.u.shape[0] - 1) * self.dt)
