"""Closed-loop simulation of the nonlinear arm under a sampled-data controller (paper Section 4).

The plant is the full nonlinear model of eq. (1) (`jflex.accelerations`); the
controller is digital: at t_k = k h (h = 1 ms in the paper) it samples the state,
computes the torque and holds it until t_{k+1} (zero-order hold). The loop is a
``lax.scan`` over the sampling intervals with one ``diffrax.diffeqsolve`` per
interval, so no solver stage ever sees the next interval's torque; the whole run
is one jitted computation, vmappable over parameters, initial states and
controller gains and differentiable with respect to them (reverse mode through
``diffrax.RecursiveCheckpointAdjoint`` and the scan).

The integrated state is (theta, theta_dot, W) with W the work of the torques,
dW/dt = u . q_dot (the torques act on the joint equations only), so that the
energy balance E(t) - E(0) = W(t) is a check of the integration.

`linearised_loop` linearises the closed loop at the final configuration, in
continuous time (the damping of the flexible modes) and as the sampled-data loop
at the sampling period (its discrete-time eigenvalues), and `simulation_metrics`
computes the numbers of the report.
"""

from __future__ import annotations

from typing import NamedTuple

import diffrax as dfx
import equinox as eqx
import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from ..control import AbstractController
from ..validation import check_finite, check_option
from ..model import (
    N_COORDINATES,
    N_JOINTS,
    ArmModel,
    ArmParams,
    accelerations,
    arm_model,
    elastic_energy,
    energy,
    tip_position,
)
from ..model import paper as _paper
from ._merson import Merson

_STATE = 2 * N_COORDINATES

#: The most samples `simulate` saves in one run (memory: about 50 floats per sample).
MAX_SAVED_SAMPLES = 10_000_000


class SimulationResult(eqx.Module):
    """Time series of a closed-loop run, saved every ``save_every`` control samples.

    Attributes:
        ts: (n,) save times, s (0, save_every h, ..., t_final).
        theta: (n, 6) coordinates (q1, q2, d11, d12, d21, d22).
        theta_dot: (n, 6) their rates.
        u: (n, 2) the torque held from each save time on, N m (at t_final, the
            torque the controller would apply next).
        u_s, u_f: (n, 2) its slow and fast parts.
        z_f: (n, 4) fast variables z - z_s, N m.
        z_s: (n, 4) quasi-steady elastic forces, N m.
        q_d: (n, 2) the reference joint angles (zeros when the controller has none).
        tip: (n, 2) tip position, deflections included, m.
        rigid_tip: (n, 2) tip of the rigid arm at the same joint angles, m.
        work: (n,) work of the torques since t = 0, J.
        steps: total solver steps (accepted and rejected) over the run.
        rejected_steps: rejected solver steps.
        success: whether every interval's solve succeeded with a finite state (False:
            some interval hit max_steps, failed, or produced NaN/inf; the series after
            it are not to be trusted).
        model: the plant `ArmModel` (for energies and metrics).
    """

    ts: Float[Array, " n"]
    theta: Float[Array, "n 6"]
    theta_dot: Float[Array, "n 6"]
    u: Float[Array, "n 2"]
    u_s: Float[Array, "n 2"]
    u_f: Float[Array, "n 2"]
    z_f: Float[Array, "n 4"]
    z_s: Float[Array, "n 4"]
    q_d: Float[Array, "n 2"]
    tip: Float[Array, "n 2"]
    rigid_tip: Float[Array, "n 2"]
    work: Float[Array, " n"]
    steps: Int[Array, ""]
    rejected_steps: Int[Array, ""]
    success: Bool[Array, ""]
    model: ArmModel

    @property
    def q(self):
        """(n, 2) joint angles."""
        return self.theta[..., :N_JOINTS]

    @property
    def d(self):
        """(n, 4) modal deflections."""
        return self.theta[..., N_JOINTS:]

    def energy(self) -> Float[Array, " n"]:
        """Total energy T + V at the save times, J."""
        T, V = jax.vmap(lambda th, thd: energy(self.model, th, thd))(self.theta, self.theta_dot)
        return T + V

    def elastic_energy(self) -> Float[Array, " n"]:
        """Elastic energy of the deflections (potential plus kinetic) at the save times, J."""
        return jax.vmap(lambda th, thd: elastic_energy(self.model, th, thd))(self.theta, self.theta_dot)


def _vector_field(t, y, args):
    model, u = args
    theta, theta_dot = y[:N_COORDINATES], y[N_COORDINATES:_STATE]
    acc = accelerations(model, theta, theta_dot, u)
    return jnp.concatenate([theta_dot, acc, (u @ theta_dot[:N_JOINTS])[None]])


SOLVERS = {"merson": Merson, "tsit5": dfx.Tsit5, "kvaerno5": dfx.Kvaerno5, "dopri5": dfx.Dopri5}


def _solver(solver):
    if solver is None:
        return Merson()
    if isinstance(solver, str):
        if solver.lower() not in SOLVERS:
            raise ValueError(f"solver must be one of {sorted(SOLVERS)} or a diffrax solver, got {solver!r}")
        return SOLVERS[solver.lower()]()
    if not isinstance(solver, dfx.AbstractSolver):
        raise ValueError(f"solver must be a diffrax solver or a name, got {type(solver).__name__}")
    return solver


def _initial_state(controller, theta0, theta_dot0):
    if theta0 is None:
        reference = getattr(getattr(controller, "slow", controller), "reference", None)
        q0 = jnp.asarray(_paper.MANOEUVRE_Q0) if reference is None else reference.q0
        theta0 = jnp.concatenate([jnp.asarray(q0, dtype=jnp.float64), jnp.zeros(4)])
    theta0 = jnp.asarray(theta0, dtype=jnp.float64)
    theta_dot0 = jnp.zeros(N_COORDINATES) if theta_dot0 is None else jnp.asarray(theta_dot0, dtype=jnp.float64)
    for name, value in (("theta0", theta0), ("theta_dot0", theta_dot0)):
        if value.shape != (N_COORDINATES,):
            raise ValueError(f"{name} must have shape (6,) = (q1, q2, d11, d12, d21, d22), got {value.shape}")
    return theta0, theta_dot0


def _reference_q(controller, t):
    reference = getattr(getattr(controller, "slow", controller), "reference", None)
    if reference is None:
        return jnp.zeros(2)
    return reference(t)[0]


def simulate(
    params: ArmParams | ArmModel,
    controller: AbstractController,
    t_final: float = 8.0,
    dt_control: float = _paper.CONTROL_PERIOD,
    *,
    solver=None,
    rtol: float = 1e-9,
    atol: float = 1e-11,
    stepsize_controller: dfx.AbstractStepSizeController | None = None,
    max_steps_per_interval: int = 256,
    save_every: int = 1,
    theta0=None,
    theta_dot0=None,
    adjoint: dfx.AbstractAdjoint | None = None,
) -> SimulationResult:
    """Simulate the nonlinear arm under a digital controller with zero-order hold.

    Arguments:
        params: the plant (`ArmParams` or `ArmModel`).
        controller: an `AbstractController` (see `jflex.paper_controllers`).
        t_final: end time, s (a whole number of sampling periods).
        dt_control: sampling period h, s (paper: 1 ms).
        solver: a diffrax solver or one of "merson" (default, the paper's
            method), "tsit5", "kvaerno5", "dopri5".
        rtol, atol: tolerances of the default `diffrax.PIDController`.
        stepsize_controller: a diffrax step-size controller instead of the default
            (e.g. ``diffrax.ConstantStepSize()``: one step of size h per
            interval). Each interval's first trial step is h divided by the number
            of steps the previous interval accepted.
        max_steps_per_interval: step budget of each interval's solve.
        save_every: save every this many samples (must divide t_final / h).
        theta0, theta_dot0: (6,) initial state; default at rest at q_d(0), d = 0.
        adjoint: diffrax adjoint (default `RecursiveCheckpointAdjoint`).

    Raises:
        ValueError: t_final, dt_control, rtol or atol not positive and finite,
            t_final not a whole number of periods, more than `MAX_SAVED_SAMPLES`
            samples to save, a non-finite initial state.

    Returns:
        A `SimulationResult`. Pure and jit/vmap/grad-compatible in params,
        controller leaves and initial state (t_final, dt_control, save_every and
        the solver settings are static).
    """
    dt_control = check_option("dt_control", dt_control, lower=0.0, strict_lower=True)
    t_final = check_option("t_final", t_final, lower=0.0, strict_lower=True)
    if stepsize_controller is None:
        rtol = check_option("rtol", rtol, lower=0.0, strict_lower=True)
        atol = check_option("atol", atol, lower=0.0, strict_lower=True)
    max_steps_per_interval = check_option("max_steps_per_interval", max_steps_per_interval, lower=1, integer=True)
    n_float = t_final / dt_control
    if n_float > MAX_SAVED_SAMPLES * (save_every if isinstance(save_every, int) and save_every > 0 else 1):
        raise ValueError(f"t_final / dt_control = {n_float:.3g} samples to save (save_every = {save_every}) exceeds "
                         f"MAX_SAVED_SAMPLES = {MAX_SAVED_SAMPLES:g}: shorten t_final or save less often")
    n_intervals = int(round(n_float))
    if n_intervals < 1 or abs(n_float - n_intervals) > 1e-9 * max(1.0, n_float):
        raise ValueError(f"t_final = {t_final} must be a positive whole number of sampling periods {dt_control}")
    if not isinstance(save_every, int) or save_every < 1 or n_intervals % save_every:
        raise ValueError(f"save_every = {save_every} must be a positive integer dividing {n_intervals} intervals")
    if not isinstance(controller, AbstractController):
        raise ValueError(f"controller must be an AbstractController, got {type(controller).__name__}")
    if not isinstance(params, (ArmParams, ArmModel)):
        raise ValueError(f"params must be ArmParams or ArmModel, got {type(params).__name__}")
    theta0, theta_dot0 = _initial_state(controller, theta0, theta_dot0)
    theta0, theta_dot0 = check_finite("theta0", theta0), check_finite("theta_dot0", theta_dot0)
    solver = _solver(solver)
    if stepsize_controller is None:
        stepsize_controller = dfx.PIDController(rtol=rtol, atol=atol)
    adjoint = dfx.RecursiveCheckpointAdjoint() if adjoint is None else adjoint
    return _simulate(
        params,
        controller,
        theta0,
        theta_dot0,
        float(dt_control),
        n_intervals,
        save_every,
        solver,
        stepsize_controller,
        int(max_steps_per_interval),
        adjoint,
    )


@eqx.filter_jit
def _simulate(params, controller, theta0, theta_dot0, dt, n_intervals, save_every, solver, stepsize_controller, max_steps, adjoint):
    model = arm_model(params)
    law = controller.discretise(model, dt)
    term = dfx.ODETerm(_vector_field)
    saveat = dfx.SaveAt(t1=True)

    def interval(carry, k):
        y, cstate, steps, rejected, ok, accepted_prev = carry
        t = k * dt
        signals, cstate_next = law.sample(model, t, y[:N_COORDINATES], y[N_COORDINATES:_STATE], cstate)
        sol = dfx.diffeqsolve(
            term,
            solver,
            t,
            t + dt,
            dt / jnp.maximum(accepted_prev, 1),
            y,
            args=(model, signals.u),
            saveat=saveat,
            stepsize_controller=stepsize_controller,
            max_steps=max_steps,
            adjoint=adjoint,
            throw=False,
        )
        carry = (
            sol.ys[-1],
            cstate_next,
            steps + sol.stats["num_steps"],
            rejected + sol.stats["num_rejected_steps"],
            # A solve that "succeeded" into NaN/inf (a fixed step size on an unstable loop) is a failure.
            ok & (sol.result == dfx.RESULTS.successful) & jnp.all(jnp.isfinite(sol.ys[-1])),
            sol.stats["num_accepted_steps"],
        )
        return carry, (t, y, signals)

    def block(carry, k0):
        carry, record = interval(carry, k0)
        if save_every > 1:
            carry, _ = jax.lax.scan(lambda c, k: (interval(c, k)[0], None), carry, k0 + jnp.arange(1, save_every))
        return carry, record

    y0 = jnp.concatenate([theta0, theta_dot0, jnp.zeros(1)])
    carry0 = (y0, law.init_state(model), jnp.array(0), jnp.array(0), jnp.array(True), jnp.array(1))
    starts = jnp.arange(0, n_intervals, save_every)
    (y_end, cstate_end, steps, rejected, ok, _), (ts, ys, signals) = jax.lax.scan(block, carry0, starts)
    t_end = n_intervals * dt
    last = law.output(model, t_end, y_end[:N_COORDINATES], y_end[N_COORDINATES:_STATE], cstate_end)
    ts = jnp.concatenate([ts, jnp.array([t_end])])
    ys = jnp.concatenate([ys, y_end[None]])
    signals = jax.tree.map(lambda a, b: jnp.concatenate([a, b[None]]), signals, last)
    theta, theta_dot = ys[:, :N_COORDINATES], ys[:, N_COORDINATES:_STATE]
    tip = jax.vmap(lambda th: tip_position(model, th))(theta)
    rigid_tip = jax.vmap(lambda th: tip_position(model, th.at[N_JOINTS:].set(0.0)))(theta)
    q_d = jax.vmap(lambda t: _reference_q(controller, t))(ts)
    return SimulationResult(
        ts=ts,
        theta=theta,
        theta_dot=theta_dot,
        u=signals.u,
        u_s=signals.u_s,
        u_f=signals.u_f,
        z_f=signals.z_f,
        z_s=signals.z_s,
        q_d=q_d,
        tip=tip,
        rigid_tip=rigid_tip,
        work=ys[:, -1],
        steps=steps,
        rejected_steps=rejected,
        success=ok,
        model=model,
    )


# --------------------------------------------------------------------------- linearised loop


class LinearisedLoop(NamedTuple):
    """The closed loop linearised at an equilibrium (`linearised_loop`).

    Attributes:
        A_closed: continuous-time closed-loop matrix, state (theta, theta_dot, w).
        eigenvalues: its eigenvalues (complex).
        flexible_damping: (4,) damping ratios of the four flexible modes, by frequency.
        flexible_frequencies: (4,) their natural frequencies, rad/s.
        flexible_participation: (4,) elastic participation of each flexible mode (see
            `linearised_loop`).
        spectral_abscissa: max Re(eigenvalues), 1/s.
        sampled_matrix: the discrete-time matrix of the sampled-data loop (ZOH, period dt).
        sampled_eigenvalues: its eigenvalues.
        sampled_spectral_radius: max |sampled eigenvalue| (< 1: the sampled loop is stable).
        equilibrium_residual: |closed-loop vector field| at the linearisation point
            (zero for an equilibrium).
    """

    A_closed: np.ndarray
    eigenvalues: np.ndarray
    flexible_damping: np.ndarray
    flexible_frequencies: np.ndarray
    flexible_participation: np.ndarray
    spectral_abscissa: float
    sampled_matrix: np.ndarray
    sampled_eigenvalues: np.ndarray
    sampled_spectral_radius: float
    equilibrium_residual: float


@eqx.filter_jit
def _loop_matrices(model, law, t, x, w, dt):
    def plant(x, u):
        theta, theta_dot = x[:N_COORDINATES], x[N_COORDINATES:]
        return jnp.concatenate([theta_dot, accelerations(model, theta, theta_dot, u)])

    def control(x, w):
        return law.output(model, t, x[:N_COORDINATES], x[N_COORDINATES:], w).u

    def closed(x, w):
        rate = law.rate(model, t, x[:N_COORDINATES], x[N_COORDINATES:], w)
        return jnp.concatenate([plant(x, control(x, w)), rate])

    def update(x, w):
        theta, theta_dot = x[:N_COORDINATES], x[N_COORDINATES:]
        signals = law.output(model, t, theta, theta_dot, w)
        return law.update(model, t, theta, theta_dot, w, signals)

    xw = jnp.concatenate([x, w])
    nx = x.shape[0]
    split = lambda f: (lambda v: f(v[:nx], v[nx:]))  # noqa: E731
    A_closed = jax.jacfwd(split(closed))(xw)
    residual = jnp.linalg.norm(split(closed)(xw))
    u0 = control(x, w)
    A_p = jax.jacfwd(plant, argnums=0)(x, u0)
    B_p = jax.jacfwd(plant, argnums=1)(x, u0)
    m = B_p.shape[1]
    E = jsl.expm(jnp.zeros((nx + m, nx + m)).at[:nx, :nx].set(A_p).at[:nx, nx:].set(B_p) * dt)
    Phi, Gamma = E[:nx, :nx], E[:nx, nx:]
    U = jax.jacfwd(split(control))(xw)
    W = jax.jacfwd(split(update))(xw) if w.shape[0] else jnp.zeros((0, nx))
    top = jnp.concatenate([Phi, jnp.zeros((nx, w.shape[0]))], axis=1) + Gamma @ U
    sampled = jnp.concatenate([top, W], axis=0)
    return A_closed, sampled, residual


def loop_matrices(
    params: ArmParams | ArmModel,
    controller: AbstractController,
    dt_control: float,
    t,
    theta,
):
    """The closed loop linearised at rest at ``theta`` (continuous time and sampled at dt), traceable.

    The matrices of `linearised_loop` as JAX arrays: the state (theta,
    theta_dot, w) at rest at the configuration ``theta``, compensator state 0,
    at time t; usable under jit, vmap and grad (e.g. for a stability
    constraint on the controller's gains, `jflex.tune`).

    Arguments:
        params: the plant.
        controller: the controller.
        dt_control: sampling period h of the sampled-data loop, s (static).
        t: time of the linearisation, s.
        theta: (6,) the configuration.

    Returns:
        (A_closed, sampled, residual): the continuous closed-loop matrix, the
        sampled-data (ZOH) loop matrix, and |closed-loop vector field| at the
        point (zero for an equilibrium).
    """
    model = arm_model(params)
    law = controller.discretise(model, dt_control)
    x = jnp.concatenate([jnp.asarray(theta, dtype=jnp.float64), jnp.zeros(N_COORDINATES)])
    return _loop_matrices(model, law, jnp.asarray(t, dtype=jnp.float64), x, law.init_state(model), float(dt_control))


def linearised_loop(
    params: ArmParams | ArmModel,
    controller: AbstractController,
    dt_control: float = _paper.CONTROL_PERIOD,
    t: float | None = None,
    theta=None,
) -> LinearisedLoop:
    """Linearise the closed loop at the final configuration (continuous time and sampled at dt).

    The linearisation point is the rest state at the reference's final angles,
    d = 0, compensator state 0 (an equilibrium of the loop for the horizontal arm;
    the residual says how far from one it is), at a time t after the manoeuvre.
    The flexible modes are picked by participation factors (unit-free): for
    eigenvalue i with right and left eigenvectors r_i, l_i, p_ki = |l_ik r_ki|
    and its elastic participation is the share of sum_k p_ki carried by the
    deflection states (d, d_dot). The eight eigenvalues (four modes) with the
    largest elastic participation are the flexible modes (conjugate pairs kept
    together); the joints' slow modes and the compensator's own modes
    participate little in the deflections. A flexible mode can be overdamped
    (two real eigenvalues, e.g. by the joint-rate feedback of the slow control);
    its damping ratio is then -(l1 + l2) / (2 sqrt(l1 l2)) >= 1 with natural
    frequency sqrt(l1 l2).

    Arguments:
        params: the plant.
        controller: the controller.
        dt_control: sampling period of the sampled-data loop, s.
        t: the time of the linearisation (default: after the manoeuvre, 2 T).
        theta: (6,) the configuration (default: (q_d(T), 0)).

    Returns:
        A `LinearisedLoop` (numpy arrays, not traceable).
    """
    model = arm_model(params)
    law = controller.discretise(model, dt_control)
    reference = getattr(getattr(controller, "slow", controller), "reference", None)
    if t is None:
        t = 2.0 * float(reference.duration) if reference is not None else 0.0
    if theta is None:
        qf = jnp.zeros(2) if reference is None else reference.qf
        theta = jnp.concatenate([qf, jnp.zeros(4)])
    x = jnp.concatenate([jnp.asarray(theta, dtype=jnp.float64), jnp.zeros(N_COORDINATES)])
    w = law.init_state(model)
    A_closed, sampled, residual = (
        np.asarray(a) for a in _loop_matrices(model, law, jnp.asarray(t, dtype=jnp.float64), x, w, float(dt_control))
    )
    eigenvalues = np.linalg.eigvals(A_closed)
    zeta, omega, participation = _flexible_modes(A_closed)
    order = np.argsort(omega)
    if np.all(np.isfinite(sampled)):
        sampled_eigenvalues = np.linalg.eigvals(sampled)
    else:  # the matrix exponential overflowed: modes far beyond the sampling rate
        sampled_eigenvalues = np.full(sampled.shape[0], np.inf + 0j)
    return LinearisedLoop(
        A_closed=A_closed,
        eigenvalues=eigenvalues,
        flexible_damping=zeta[order],
        flexible_frequencies=omega[order],
        flexible_participation=participation[order],
        spectral_abscissa=float(np.max(eigenvalues.real)),
        sampled_matrix=sampled,
        sampled_eigenvalues=sampled_eigenvalues,
        sampled_spectral_radius=float(np.max(np.abs(sampled_eigenvalues))),
        equilibrium_residual=float(residual),
    )


_DEFLECTION_STATES = np.r_[N_JOINTS:N_COORDINATES, N_COORDINATES + N_JOINTS : 2 * N_COORDINATES]


def _flexible_modes(A_closed, n_modes: int = 4):
    """Damping, natural frequency and elastic participation of the flexible modes (unsorted)."""
    eigenvalues, right = np.linalg.eig(A_closed)
    left = np.linalg.inv(right)
    participation = np.abs(left.T * right)
    elastic = participation[_DEFLECTION_STATES].sum(axis=0) / participation.sum(axis=0)
    scale = max(1.0, float(np.max(np.abs(eigenvalues))))
    is_real = np.abs(eigenvalues.imag) <= 1e-9 * scale
    candidates = [i for i in range(eigenvalues.size) if is_real[i] or eigenvalues[i].imag > 0]
    candidates.sort(key=lambda i: -elastic[i])
    chosen_complex, chosen_real, count = [], [], 0
    for i in candidates:
        width = 1 if is_real[i] else 2
        if count + width > 2 * n_modes:
            continue
        (chosen_real if is_real[i] else chosen_complex).append(i)
        count += width
    if count != 2 * n_modes or len(chosen_real) % 2:
        raise ValueError(f"could not identify {n_modes} flexible modes in the spectrum {eigenvalues}")
    zeta, omega, share = [], [], []
    for i in chosen_complex:
        omega.append(abs(eigenvalues[i]))
        zeta.append(-eigenvalues[i].real / abs(eigenvalues[i]))
        share.append(elastic[i])
    reals = sorted(chosen_real, key=lambda i: abs(eigenvalues[i]))
    for a, b in zip(reals[::2], reals[1::2]):
        l1, l2 = eigenvalues[a].real, eigenvalues[b].real
        w = np.sqrt(abs(l1 * l2))
        omega.append(w)
        zeta.append(-(l1 + l2) / (2 * w) if l1 * l2 > 0 else -np.sign(l1 + l2) * np.inf)
        share.append(0.5 * (elastic[a] + elastic[b]))
    return np.asarray(zeta), np.asarray(omega), np.asarray(share)


# --------------------------------------------------------------------------- metrics


def _rms(x, axis=0):
    return np.sqrt(np.mean(np.square(x), axis=axis))


def simulation_metrics(result: SimulationResult, manoeuvre_time: float = _paper.MANOEUVRE_T, target=None) -> dict:
    """The report's numbers for one run (paper Section 4; issue's report keys).

    Arguments:
        result: an unbatched `SimulationResult`.
        manoeuvre_time: T, s; "after T" means over [T, t_final].
        target: (2,) the tip target (default: the rigid tip at the final reference angles).

    Returns:
        dict with ``tip_y_residual_rms`` (RMS of tip y minus target y over
        [T, t_final], m), ``tip_y_elastic_rms`` (RMS over [T, t_final] of tip y
        minus the rigid arm's tip y at the same joint angles, m),
        ``elastic_energy_ratio`` (elastic energy at t_final over its value at T),
        ``tip_y_peak_after_T`` (max |tip y - target y| over [T, t_final], m),
        ``joint_rms_error`` ((2,) RMS of q - q_d over the run, rad),
        ``joint_rms_error_deg``, ``max_torque`` ((2,) max |u|, N m), ``steps``,
        ``rejected_steps``, ``success``, ``energy_balance_error`` (max |E - E0 - W|
        over max(|W|, |E - E0|), the integration check).
    """
    ts = np.asarray(result.ts)
    if ts.ndim != 1:
        raise ValueError("simulation_metrics takes one run (unbatched result); index a batched result first")
    after = ts >= manoeuvre_time - 1e-12
    if not np.any(after):
        raise ValueError(f"the run ends at {ts[-1]} s, before the manoeuvre time {manoeuvre_time} s")
    q_d = np.asarray(result.q_d)
    if target is None:
        from ..model import rigid_tip_position

        target = np.asarray(rigid_tip_position(result.model, jnp.asarray(q_d[-1])))
    tip_y = np.asarray(result.tip)[:, 1]
    rigid_y = np.asarray(result.rigid_tip)[:, 1]
    err = tip_y - target[1]
    e_el = np.asarray(result.elastic_energy())
    i_T = int(np.argmax(after))
    E = np.asarray(result.energy())
    W = np.asarray(result.work)
    scale = max(np.max(np.abs(W)), np.max(np.abs(E - E[0])), 1e-300)
    joint_err = np.asarray(result.q) - q_d
    return {
        "tip_y_residual_rms": float(_rms(err[after])),
        "tip_y_elastic_rms": float(_rms((tip_y - rigid_y)[after])),
        "elastic_energy_ratio": float(e_el[-1] / e_el[i_T]),
        "tip_y_peak_after_T": float(np.max(np.abs(err[after]))),
        "joint_rms_error": _rms(joint_err),
        "joint_rms_error_deg": np.degrees(_rms(joint_err)),
        "max_torque": np.max(np.abs(np.asarray(result.u)), axis=0),
        "steps": int(result.steps),
        "rejected_steps": int(result.rejected_steps),
        "success": bool(result.success),
        "energy_balance_error": float(np.max(np.abs(E - E[0] - W)) / scale),
    }
