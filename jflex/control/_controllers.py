"""The controllers of Sections 3 and 4 as pytrees: slow computed torque and the composite laws.

Every controller is an ``equinox.Module`` whose gains are array leaves, so that
`jflex.simulate` can vmap and differentiate through them. The controller is
digital: `jflex.simulate` calls `sample` at t_k = k h (h = 1 ms in the paper) and
holds the returned torque until t_{k+1} (zero-order hold).

Laws (eq. numbers of the paper):

- slow control (eq. 12-13), computed torque on the equivalent rigid arm with
  perfect compensation: u_s = M11s(q) v + f1s(q, q_dot),
  v = q_ddot_d + K_D (q_dot_d - q_dot) + K_P (q_d - q); M11s and f1s are the rigid
  arm's inertia matrix and velocity forces (the model at d = d_dot = 0).
- composite control (eq. 11): u = u_s + u_f, with the fast variables
  z_f = z - z_s, z = K d the elastic forces and z_s the quasi-steady elastic
  forces of eq. (7) at the current slow state under the current u_s.
- full-state fast feedback (eq. 15): u_f = -K_f x, x = (z_f, dz_f/dtau), gains of
  the LQR design in the fast time scale tau = t / sqrt(mu), so
  dz_f/dtau = sqrt(mu) dz_f/dt. The rate is formed as dz_f/dt = K d_dot - dz_s/dt,
  with dz_s/dt the derivative of z_s(t, q, q_dot) along the slow model's motion
  (tangent (1, q_dot, v): with perfect compensation the slow subsystem (8)
  accelerates the joints by exactly v). This keeps u_f = 0 on the slow manifold,
  as eq. (11) requires; ``zs_rate="neglect"`` uses K d_dot alone (the rate of z_s
  is O(sqrt(mu)) in the tau scale).
- output fast feedback (eq. 17), the fixed-order compensator fed with y = z_f only:
  u_f = u_t = -H0 w, dw/dtau = P0 w + P_w u_t - N y, i.e. in t-time
  dw/dt = (1/sqrt(mu)) [(P0 - P_w H0) w - N z_f]. It runs in the controller as its
  exact zero-order-hold discretisation at the sampling period h (z_f held over
  each interval): w_{k+1} = Ad w_k + Bd z_f(t_k), (Ad, Bd) from the matrix
  exponential of the augmented matrix. The compensator is strictly proper, so
  u_f(t_k) = -H0 w_k uses the measurements up to t_{k-1}.

The controller's model (``SlowControl.model``) is the controller's knowledge of the
arm; None means the plant itself (perfect compensation, the paper's assumption).
mu, K, M11s, f1s and z_s are taken from that model.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl
import numpy as np
from jaxtyping import Array, Float

from ..model import (
    N_JOINTS,
    ArmModel,
    ArmParams,
    FastSubsystem,
    arm_model,
    fast_subsystem,
    nonlinear_forces,
    paper_fast_subsystem,
    two_time_scale,
)
from ..model import paper as _paper
from ._fast_gain import COMPENSATOR, FULL_STATE, FastGain, fast_gain
from ._trajectory import ReferenceTrajectory


class ControlSignals(NamedTuple):
    """What a controller computed at one sample (all in SI units).

    Attributes:
        u: (2,) the torque applied over the next interval, N m.
        u_s: (2,) the slow part (eq. 12).
        u_f: (2,) the fast part (zero for the slow control).
        z_f: (4,) the fast variables z - z_s (eq. 10), N m.
        z_s: (4,) the quasi-steady elastic forces (eq. 7), N m.
    """

    u: Float[Array, "2"]
    u_s: Float[Array, "2"]
    u_f: Float[Array, "2"]
    z_f: Float[Array, "4"]
    z_s: Float[Array, "4"]


def _as_gain(value, shape, name):
    arr = jnp.asarray(value, dtype=jnp.float64)
    if arr.ndim == 0 and len(shape) == 2 and shape[0] == shape[1]:
        arr = arr * jnp.eye(shape[0])
    if arr.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {arr.shape}")
    return arr


class AbstractController(eqx.Module):
    """A sampled-data controller (the interface `jflex.simulate` uses).

    Subclasses implement `output` (the torque at a sample from the state and the
    controller's internal state) and, if they have internal dynamics, `rate`
    (continuous time, used for the linearised loop) and `update` (the discrete
    update between samples, valid after `discretise`).
    """

    def init_state(self, model: ArmModel) -> Float[Array, " p"]:
        """The controller's internal state at t = 0 (empty for a static law)."""
        del model
        return jnp.zeros(0)

    def discretise(self, model: ArmModel, dt: float) -> "AbstractController":
        """The controller prepared for sampling period dt (a static law is returned as is)."""
        del model, dt
        return self

    def output(self, model: ArmModel, t, theta, theta_dot, state) -> ControlSignals:
        """The control signals at time t (to be held over the next interval)."""
        raise NotImplementedError

    def rate(self, model: ArmModel, t, theta, theta_dot, state) -> Float[Array, " p"]:
        """d(state)/dt of the continuous-time law (empty for a static law)."""
        del model, t, theta, theta_dot
        return jnp.zeros_like(state)

    def update(self, model: ArmModel, t, theta, theta_dot, state, signals: ControlSignals):
        """The internal state at the next sample (discrete-time law)."""
        del model, t, theta, theta_dot, signals
        return state

    def sample(self, model: ArmModel, t, theta, theta_dot, state):
        """One sample: (signals, next internal state)."""
        signals = self.output(model, t, theta, theta_dot, state)
        return signals, self.update(model, t, theta, theta_dot, state, signals)


class SlowControl(AbstractController):
    """Computed-torque slow control with perfect compensation (paper eq. 12-13).

    u_s = M11s(q) v + f1s(q, q_dot), v = q_ddot_d + K_D e_dot + K_P e, e = q_d - q.
    Section 4: K_P = 2.25 I, K_D = 3 I (double pole at -1.5 rad/s).

    Attributes:
        K_P: (2, 2) position gain (a scalar is taken as a multiple of I).
        K_D: (2, 2) rate gain.
        reference: the `ReferenceTrajectory` q_d(t).
        model: the controller's `ArmModel` (its estimates of M11s and f1s); None
            uses the plant's (perfect compensation).
    """

    K_P: Float[Array, "2 2"]
    K_D: Float[Array, "2 2"]
    reference: ReferenceTrajectory
    model: ArmModel | None

    def __init__(self, K_P=_paper.SLOW_KP, K_D=_paper.SLOW_KD, reference=None, model=None):
        self.K_P = _as_gain(K_P, (2, 2), "K_P")
        self.K_D = _as_gain(K_D, (2, 2), "K_D")
        self.reference = ReferenceTrajectory() if reference is None else reference
        self.model = None if model is None else arm_model(model)

    def controller_model(self, plant: ArmModel) -> ArmModel:
        """The model the controller computes with (its own, or the plant's)."""
        return plant if self.model is None else self.model

    def commanded_acceleration(self, t, q, q_dot) -> Float[Array, "2"]:
        """v = q_ddot_d + K_D (q_dot_d - q_dot) + K_P (q_d - q) of eq. (13a)."""
        q_d, q_dot_d, q_ddot_d = self.reference(t)
        return q_ddot_d + self.K_D @ (q_dot_d - q_dot) + self.K_P @ (q_d - q)

    def slow_law(self, model: ArmModel, t, q, q_dot):
        """u_s, v and z_s at time t for the slow state (q, q_dot).

        Arguments:
            model: the controller's model (see `controller_model`).
            t: time, s; q, q_dot: (2,) joint angles and rates.

        Returns:
            (u_s, v, z_s, mu): slow torque (eq. 12), commanded acceleration v
            (eq. 13a), quasi-steady elastic forces z_s (eq. 7), perturbation
            parameter mu.
        """
        v = self.commanded_acceleration(t, q, q_dot)
        zeros = jnp.zeros(4)
        forces = nonlinear_forces(model, jnp.concatenate([q, zeros]), jnp.concatenate([q_dot, zeros]))
        f1s, f2s = forces[:N_JOINTS], forces[N_JOINTS:]
        ts = two_time_scale(model, q[1])
        u_s = ts.M11s @ v + f1s
        return u_s, v, ts.z_s(f1s, f2s, u_s), ts.mu

    def fast_variables(self, model: ArmModel, t, theta, theta_dot, zs_rate: str = "neglect"):
        """The slow torque and the fast variables at a sample, with the controller's model.

        Arguments:
            model: the plant (the controller computes with `controller_model` of it).
            t: time, s; theta, theta_dot: (6,) coordinates and rates.
            zs_rate: "slow_model": dz_f/dt = K d_dot - dz_s/dt, the rate of z_s
                along the slow model's motion (module docstring); "neglect":
                dz_f/dt = K d_dot.

        Returns:
            (u_s, z_s, z_f, z_f_dot, mu): slow torque (eq. 12), quasi-steady elastic
            forces (eq. 7), fast variables z_f = K d - z_s (eq. 10), their rate
            dz_f/dt, perturbation parameter mu.
        """
        cm = self.controller_model(model)
        q, q_dot = theta[:N_JOINTS], theta_dot[:N_JOINTS]
        K = cm.stiffness_matrix
        if zs_rate == "slow_model":
            v = self.commanded_acceleration(t, q, q_dot)

            def z_s_of(t_, q_, q_dot_):
                u_s_, _, z_s_, mu_ = self.slow_law(cm, t_, q_, q_dot_)
                return z_s_, (u_s_, mu_)

            z_s, dz_s, (u_s, mu) = jax.jvp(z_s_of, (t, q, q_dot), (jnp.ones_like(t), q_dot, v), has_aux=True)
        else:
            u_s, _, z_s, mu = self.slow_law(cm, t, q, q_dot)
            dz_s = jnp.zeros(4)
        z_f = K @ theta[N_JOINTS:] - z_s
        z_f_dot = K @ theta_dot[N_JOINTS:] - dz_s
        return u_s, z_s, z_f, z_f_dot, mu

    def output(self, model, t, theta, theta_dot, state):
        del state
        u_s, z_s, z_f, _, _ = self.fast_variables(model, t, theta, theta_dot)
        return ControlSignals(u_s, u_s, jnp.zeros(2), z_f, z_s)


_ZS_RATES = ("slow_model", "neglect")


class CompositeFullStateControl(AbstractController):
    """Composite control with full-state fast feedback (paper eq. 11, 15).

    u = u_s + u_f, u_f = -K_f (z_f, sqrt(mu) dz_f/dt) (the fast state in the tau
    scale). See the module docstring for how dz_f/dt is formed.

    Attributes:
        slow: the `SlowControl` (eq. 12-13).
        fast: the full-state `FastGain` K_f = [K_Pf K_Df] (2, 8) of the LQR design
            (u_f = -K_f x), fixed or scheduled in q2 (then K_f(q2) at the measured q2
            of each sample); a (2, 8) array or a `FullStateDesign` is converted with
            `fast_gain`.
        zs_rate: "slow_model" (default: subtract the rate of z_s along the slow
            model's motion) or "neglect" (dz_f/dt = K d_dot). Static.
    """

    slow: SlowControl
    fast: FastGain = eqx.field(converter=fast_gain)
    zs_rate: str = eqx.field(static=True, default="slow_model")

    def __check_init__(self):
        if self.zs_rate not in _ZS_RATES:
            raise ValueError(f"zs_rate must be one of {_ZS_RATES}, got {self.zs_rate!r}")
        if self.fast.is_compensator:
            raise ValueError("CompositeFullStateControl needs a full-state gain K_f, got a compensator")
        if self.fast.K.shape[-2:] != (2, 8):
            raise ValueError(f"K_f must have shape (2, 8), got {self.fast.K.shape[-2:]}")

    def output(self, model, t, theta, theta_dot, state):
        del state
        u_s, z_s, z_f, z_f_dot, mu = self.slow.fast_variables(model, t, theta, theta_dot, self.zs_rate)
        x = jnp.concatenate([z_f, jnp.sqrt(mu) * z_f_dot])
        u_f = -self.fast.at(theta[1]).K @ x
        return ControlSignals(u_s + u_f, u_s, u_f, z_f, z_s)


class CompositeOutputControl(AbstractController):
    """Composite control with the fixed-order output-feedback compensator (paper eq. 11, 17).

    u = u_s + u_t, u_t = -H0 w, dw/dtau = P0 w + P_w u_t - N z_f: only the fast
    variables z_f are fed back, never their rates. In the sampled loop the
    compensator runs as its exact ZOH discretisation (`discretise`).

    Attributes:
        slow: the `SlowControl`.
        fast: the compensator `FastGain` (G = [N P_w] with N (p, 4), P_w (p, 2), and
            its `CompensatorStructure` giving H0, P0 of eq. 18-19), fixed or
            scheduled in q2; a `jflex.Design` is converted with `fast_gain`. A
            scheduled compensator runs G(q2(t_k)) at the measured q2 of each sample:
            its ZOH discretisation is recomputed at every sample for that G (q2 held
            over the interval), in the fixed coordinates of the observer canonical
            form (jflex/control/_scheduled_gain.py says why that is safe).
        Ad, Bd: the discretised compensator w_{k+1} = Ad w_k + Bd z_f,k (None until
            `discretise` is called; `jflex.simulate` calls it; None for a scheduled gain).
        dt: the sampling period Ad and Bd were computed for (static; None before).
    """

    slow: SlowControl
    fast: FastGain = eqx.field(converter=fast_gain)
    Ad: Float[Array, "p p"] | None = None
    Bd: Float[Array, "p 4"] | None = None
    dt: float | None = eqx.field(static=True, default=None)

    def __check_init__(self):
        if not self.fast.is_compensator:
            raise ValueError("CompositeOutputControl needs a compensator gain (G and its CompensatorStructure)")
        p = self.order
        for name, shape in {"N": (p, 4), "P_w": (p, 2)}.items():
            if getattr(self.fast, name).shape[-2:] != shape:
                raise ValueError(f"{name} must have shape {shape} (p = {p}), got {getattr(self.fast, name).shape[-2:]}")

    @property
    def order(self) -> int:
        """The compensator order p."""
        return self.fast.order

    def tau_matrices(self, q2=None):
        """(F, G): dw/dtau = F w + G y with F = P0 - P_w H0, G = -N (eq. 17 closed on u_t); a scheduled
        compensator's at q2 (required then)."""
        if self.fast.is_scheduled and q2 is None:
            raise ValueError("a scheduled compensator's matrices depend on q2: pass q2")
        return _tau(self.fast.at(q2) if self.fast.is_scheduled else self.fast)

    def init_state(self, model):
        del model
        return jnp.zeros(self.order)

    def _mu(self, model):
        """The controller model's perturbation parameter mu (at q2 = 0), the tau = t / sqrt(mu) of the design."""
        return two_time_scale(self.slow.controller_model(model), 0.0).mu

    def _zoh(self, fast: FastGain, mu, dt):
        """(Ad, Bd) of the exact ZOH discretisation at period dt of the fixed compensator ``fast`` (t-time)."""
        F, G = _tau(fast)
        p = self.order
        scale = 1.0 / jnp.sqrt(mu)
        augmented = jnp.zeros((p + 4, p + 4)).at[:p, :p].set(F * scale).at[:p, p:].set(G * scale)
        E = jsl.expm(augmented * dt)
        return E[:p, :p], E[:p, p:]

    def discretise(self, model, dt):
        if self.fast.is_scheduled:  # discretised at every sample, for the gain at that sample's q2 (update)
            return dataclasses.replace(self, Ad=None, Bd=None, dt=float(dt))
        Ad, Bd = self._zoh(self.fast, self._mu(model), dt)
        return dataclasses.replace(self, Ad=Ad, Bd=Bd, dt=float(dt))

    def output(self, model, t, theta, theta_dot, state):
        u_s, z_s, z_f, _, _ = self.slow.fast_variables(model, t, theta, theta_dot)
        u_f = -self.fast.structure.H0() @ state
        return ControlSignals(u_s + u_f, u_s, u_f, z_f, z_s)

    def rate(self, model, t, theta, theta_dot, state):
        signals = self.output(model, t, theta, theta_dot, state)
        mu = self._mu(model)
        F, G = self.tau_matrices(theta[1] if self.fast.is_scheduled else None)
        return (F @ state + G @ signals.z_f) / jnp.sqrt(mu)

    def update(self, model, t, theta, theta_dot, state, signals):
        if self.dt is None or (self.Ad is None and not self.fast.is_scheduled):
            raise ValueError("CompositeOutputControl.update needs discretise(model, dt) first")
        if self.fast.is_scheduled:
            Ad, Bd = self._zoh(self.fast.at(theta[1]), self._mu(model), self.dt)
        else:
            Ad, Bd = self.Ad, self.Bd
        return Ad @ state + Bd @ signals.z_f


def _tau(fast: FastGain):
    """(F, G) of a fixed compensator gain (see `CompositeOutputControl.tau_matrices`)."""
    F, N_in, _ = fast.compensator_matrices()
    return F, N_in


# --------------------------------------------------------------------------- fast designs


#: Compensator options of the simulations: obs_indices (1, 3), rho = 1e-2 (not the paper's 1e-6),
#: margin 0.01 and every closed-loop pole of the fast design within |lambda| <= 1000 (tau scale;
#: near the Nyquist frequency pi sqrt(mu) / h of the sampling period h); one start, one run (no
#: multi-start, no polish, no active-set phase). Why: the rho = 1e-6 designs (and rho = 1e-4, 1e-3)
#: make the full nonlinear arm's closed loop unstable somewhere on the manoeuvre (the O(sqrt(mu))
#: coupling with the slow control, which the fast subsystem neglects, exceeds their margin), and the
#: active-set phase's end point on the margin and the bound is less robust along the manoeuvre than
#: the interior end point; less loop-transfer recovery, more robustness. The README and the report's
#: ``compensator_choice`` give the numbers.
SIMULATION_COMPENSATOR = dict(obs_indices=(1, 3), rho=1e-2, max_pole_magnitude=1000.0, rho_continuation=False,
                              starts=1, polish=False, active_set=False)


def fast_design(system: FastSubsystem, compensator: bool = True, **compensator_options) -> dict[str, FastGain]:
    """The paper's fast design on a fast subsystem: LQR (eq. 15) and the LTR compensator (eq. 17-27).

    Arguments:
        system: the `FastSubsystem` (A, B, C), tau scale.
        compensator: also design the fixed-order compensator (with
            `jflex.design_compensator` on the paper's LTR problem of eq. 24-27,
            options `SIMULATION_COMPENSATOR` unless overridden).
        **compensator_options: ``obs_indices`` and ``rho`` for the LTR problem,
            the rest for `design_compensator` (e.g. ``max_pole_magnitude``,
            iteration budgets); `SIMULATION_COMPENSATOR` supplies obs_indices, rho
            and max_pole_magnitude unless given (see there why).

    Returns:
        {"full_state": FastGain, "compensator": FastGain} (no "compensator" entry
        when ``compensator`` is False), the argument ``design`` of `paper_controllers`.

    Raises:
        RuntimeError: the compensator design did not converge to a stabilising gain.
    """
    from ..design import full_state_design

    gains = {FULL_STATE: FastGain.full_state(full_state_design(system).K)}
    if compensator:
        gains[COMPENSATOR] = _design_compensator(system, gains[FULL_STATE].K,
                                                 **{**SIMULATION_COMPENSATOR, **compensator_options})
    return gains


def _design_compensator(system: FastSubsystem, K, obs_indices=None, rho=None, **design_options) -> FastGain:
    """The compensator of the LTR design (`jflex.design.paper_ltr_problem`, `jflex.design_compensator`).

    Raises ``RuntimeError`` if the design did not converge to a stabilising gain.
    """
    from ..design import design_compensator, paper_ltr_problem

    problem_options = {}
    if obs_indices is not None:
        problem_options["obs_indices"] = tuple(obs_indices)
    problem_options["rho"] = _paper.COMPENSATOR_RHO if rho is None else rho
    problem = paper_ltr_problem(system, K_full=K, **problem_options)
    result = design_compensator(problem, **design_options)
    if not np.isfinite(result.cost) or not result.spectral_abscissa < 0:
        raise RuntimeError(f"the compensator design failed: {result.message}")
    return fast_gain(result)


def paper_controllers(
    params: ArmParams | ArmModel,
    design: Mapping[str, FastGain] | FastGain | str | None = None,
    reference: ReferenceTrajectory | None = None,
    zs_rate: str = "slow_model",
) -> dict[str, AbstractController]:
    """The three controllers of Section 4 with the paper's gains.

    Arguments:
        params: the arm (`ArmParams` or `ArmModel`); it is also the controllers'
            model (perfect compensation).
        design: the fast gains: None or "model" designs them on the model's own
            fast subsystem at q2 = 0 (`fast_design`); "paper" designs them on the
            printed H'22s, H'21s (`paper_fast_subsystem`; applied to the jflex
            model this is a mismatch, the model does not reproduce the printed
            matrices); or what `fast_design` returns, {"full_state": FastGain,
            "compensator": FastGain} (either may be left out), or one `FastGain`;
            each fixed or scheduled in q2 (`jflex.ScheduledGain`).
        reference: the reference trajectory (default: the Section-4 manoeuvre).
        zs_rate: how the full-state law forms dz_f/dt (see
            `CompositeFullStateControl`).

    Returns:
        dict with key ``slow``, ``composite_full_state`` for a full-state gain and
        ``composite_output`` for a compensator.
    """
    model = arm_model(params)
    if design is None or isinstance(design, str):
        name = "model" if design is None else design
        if name == "model":
            system = fast_subsystem(model, 0.0)
        elif name == "paper":
            system = paper_fast_subsystem()
        else:
            raise ValueError(f"design must be None, 'model', 'paper', a FastGain or a dict of them, got {design!r}")
        design = fast_design(system)
    gains = {design.kind: design} if isinstance(design, FastGain) else dict(design) if isinstance(design, Mapping) else None
    if gains is None or any(not isinstance(g, FastGain) or g.kind != k for k, g in gains.items()):
        raise ValueError("design must be None, 'model', 'paper', a FastGain or a dict {kind: FastGain} as "
                         f"fast_design returns, got {design!r}")
    slow = SlowControl(reference=reference)
    controllers: dict[str, AbstractController] = {"slow": slow}
    if FULL_STATE in gains:
        controllers["composite_full_state"] = CompositeFullStateControl(slow, gains[FULL_STATE], zs_rate=zs_rate)
    if COMPENSATOR in gains:
        controllers["composite_output"] = CompositeOutputControl(slow, gains[COMPENSATOR])
    return controllers
