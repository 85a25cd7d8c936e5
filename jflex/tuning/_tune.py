"""Tuning the composite controller's fast part through the simulation of the nonlinear sampled-data loop.

The paper designs the fast control on the linear fast subsystem (eq. 14b) and
checks it in simulation (Section 4). `tune` closes that loop: it adjusts the
fast gains, the full-state K_f = [K_Pf K_Df] of eq. (15) or the compensator's
G = [N P_w] of eq. (17), directly on costs of `jflex.simulate`'s nonlinear
sampled-data closed loop (zero-order hold at h), differentiated through diffrax
(discretise-then-optimise: the gradient of the discrete simulation, exact up to
round-off), vmapped over the scenarios.

The cost of one scenario s (a `Scenario`: q_d from q_start to q_end in T s, run
to t_final) is

    J_s = V_s + torque_weight * mean_t |u_f(t)|^2,

with the residual vibration V_s over [T, t_final] one of

- ``"tip_error"`` (default): mean (y_tip - y*)^2, y* the rigid tip's y at
  q_d(T); its square root is the report's ``tip_y_residual_rms``;
- ``"tip_vibration"``: mean (y_tip - y_rigid)^2, the elastic part of the tip's
  y (``tip_y_elastic_rms`` squared);
- ``"elastic_energy"``: mean elastic energy of the deflections, J.

The optimiser minimises F = mean_s log J_s + stability penalty (the log makes
every scenario count by its relative improvement, whatever its size). The
stability constraint: the loop linearised at rest at ``path_points``
configurations along each scenario's path (`jflex.sim.loop_matrices`, the
sampled-data ZOH loop at h) must have every eigenvalue z with
log|z| / h <= -stability_margin (a continuous-time decay rate, 1/s); a
violation v adds stability_weight * v^2 to F (a quadratic penalty, zero while
the constraint holds).

A gain scheduled in q2 (`jflex.ScheduledGain`) is tuned at every node of its
grid at once: gain0 is the stack of node values, and the simulation interpolates
it at the measured q2 of every sample, so the gradient reaches every node the
manoeuvres pass by (a node no manoeuvre's q2 comes near keeps a zero gradient).

The gains are parametrised relative to the start: gain = gain0 + scale * delta,
scale = |gain0| + 0.01 max|gain0| entrywise, delta = 0 at the start, so that one
unit of delta is a change of the entry's own size.

The simulation inside the cost uses the Runge-Kutta-Merson method with one
fixed step per control interval (``diffrax.ConstantStepSize``, h = 1 ms in the
paper), so that the cost is a smooth function of the gains and its gradient
costs a fixed amount; `jflex.simulate`'s default (adaptive, rtol 1e-9) is the
reference the report checks the tuned controller with.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import diffrax as dfx
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
from jaxtyping import Array, Bool, Float

from ..control import (
    AbstractController,
    CompositeFullStateControl,
    CompositeOutputControl,
    FastGain,
    ReferenceTrajectory,
    fast_design,
    paper_controllers,
)
from ..design import OptaxMinimiser, iterative_solve
from ..model import (
    ArmParams,
    arm_model,
    elastic_energy,
    fast_subsystem,
    rigid_tip_position,
)
from ..model import paper as _paper
from ..sim import Merson, loop_matrices, simulate
from ..validation import check_option, is_concrete
from ._scenario import Scenario, stack_scenarios

OBJECTIVES = ("tip_error", "tip_vibration", "elastic_energy")
OPTIMISERS = ("lbfgs", "adam")


class TuningResult(eqx.Module):
    """What `tune` returns.

    Attributes:
        controller: the tuned controller (same type as the start, usable in
            `jflex.simulate`; its reference is the start's).
        controller0: the start.
        cost_before, cost_after: (n,) J_s of each tuning scenario at the start and
            for the tuned controller.
        held_out_before, held_out_after: (m,) the same on the held-out scenarios,
            which the optimiser never sees.
        converged: whether the gradient norm of F with respect to delta fell to
            ``gtol`` within the iteration budget (False: the budget was spent).
        message: what happened, in words.
        iterations: iterations run.
        objective_history: (iterations + 1,) F at the start and after each iteration.
        grad_norm: |dF/d delta| at the returned controller.
        delta: the relative change of the gains (gain = gain0 + scale * delta).
        stability_before, stability_after: (n,) the largest log|z| / h of the
            sampled-data loop linearised along each tuning scenario's path, 1/s
            (negative: stable with that decay rate).
        stable: whether every tuning scenario's path meets the stability margin
            after tuning.
        evaluations: cost-and-gradient evaluations (line-search trials included).
    """

    controller: AbstractController
    controller0: AbstractController
    cost_before: Float[Array, " n"]
    cost_after: Float[Array, " n"]
    held_out_before: Float[Array, " m"]
    held_out_after: Float[Array, " m"]
    converged: bool = eqx.field(static=True)
    message: str = eqx.field(static=True)
    iterations: int = eqx.field(static=True)
    objective_history: Float[Array, " k"]
    grad_norm: float = eqx.field(static=True)
    delta: Float[Array, "a b"]
    stability_before: Float[Array, " n"]
    stability_after: Float[Array, " n"]
    stable: Bool[Array, ""]
    evaluations: int = eqx.field(static=True)


class CostSettings(eqx.Module):
    """The static settings of the simulation cost (see the module docstring).

    Attributes:
        objective: "tip_error", "tip_vibration" or "elastic_energy".
        torque_weight: weight of mean |u_f|^2, (unit of V) / (N m)^2.
        dt_control: sampling period h, s.
        stability_margin: the required decay rate of the linearised loop, 1/s.
        stability_weight: weight of the squared violation in F.
        path_points: configurations along each path where the loop is linearised.
    """

    objective: str = eqx.field(static=True, default="tip_error")
    torque_weight: float = eqx.field(static=True, default=0.0)
    dt_control: float = eqx.field(static=True, default=_paper.CONTROL_PERIOD)
    stability_margin: float = eqx.field(static=True, default=0.01)
    stability_weight: float = eqx.field(static=True, default=1e4)
    path_points: int = eqx.field(static=True, default=3)

    def __check_init__(self):
        if self.objective not in OBJECTIVES:
            raise ValueError(f"objective must be one of {OBJECTIVES}, got {self.objective!r}")
        check_option("torque_weight", self.torque_weight, lower=0.0)
        check_option("dt_control", self.dt_control, lower=0.0, strict_lower=True)
        check_option("stability_margin", self.stability_margin, lower=0.0)
        check_option("stability_weight", self.stability_weight, lower=0.0)
        check_option("path_points", self.path_points, lower=1, integer=True)


def _with_reference(controller, reference):
    return eqx.tree_at(lambda c: c.slow.reference, controller, reference)


def _with_gain(controller, gain):
    return eqx.tree_at(lambda c: c.fast.gain, controller, gain)


def scenario_cost(params: ArmParams, controller: AbstractController, q_start, q_end, T, t_final: float,
                  settings: CostSettings | None = None):
    """J_s of one manoeuvre (module docstring) and its parts, differentiable in the controller's gains.

    Arguments:
        params: the arm of the scenario.
        controller: a composite controller (its reference is replaced by the manoeuvre's).
        q_start, q_end: (2,) the manoeuvre's end points, rad; T: its duration, s.
        t_final: end of the run, s (static).
        settings: the `CostSettings`.

    Returns:
        (J_s, parts): parts is a dict with ``vibration`` (V_s), ``torque``
        (mean |u_f|^2, (N m)^2), ``tip_y_residual_rms`` and ``tip_y_elastic_rms``
        over [T, t_final] (m) and ``success`` (the solver's). Pure; jit, vmap and
        grad compatible (t_final and settings static).
    """
    settings = CostSettings() if settings is None else settings
    ctrl = _with_reference(controller, ReferenceTrajectory(q_start, q_end, T))
    theta0 = jnp.concatenate([jnp.asarray(q_start, dtype=jnp.float64), jnp.zeros(4)])
    r = simulate(params, ctrl, t_final=t_final, dt_control=settings.dt_control, solver=Merson(),
                 stepsize_controller=dfx.ConstantStepSize(), max_steps_per_interval=1, theta0=theta0)
    after = r.ts >= T - 1e-12
    n_after = jnp.maximum(jnp.sum(after), 1)

    def mean_after(x):
        return jnp.sum(jnp.where(after, x, 0.0)) / n_after

    target_y = rigid_tip_position(r.model, jnp.asarray(q_end, dtype=jnp.float64))[1]
    err2 = mean_after((r.tip[:, 1] - target_y) ** 2)
    el2 = mean_after((r.tip[:, 1] - r.rigid_tip[:, 1]) ** 2)
    if settings.objective == "tip_error":
        vibration = err2
    elif settings.objective == "tip_vibration":
        vibration = el2
    else:
        vibration = mean_after(jax.vmap(lambda th, thd: elastic_energy(r.model, th, thd))(r.theta, r.theta_dot))
    torque = jnp.mean(jnp.sum(r.u_f**2, axis=1))
    cost = vibration + settings.torque_weight * torque
    parts = {"vibration": vibration, "torque": torque, "tip_y_residual_rms": jnp.sqrt(err2),
             "tip_y_elastic_rms": jnp.sqrt(el2), "success": r.success}
    return cost, parts


def path_decay_rates(params: ArmParams, controller: AbstractController, q_start, q_end,
                     settings: CostSettings | None = None):
    """log|z| / h of every eigenvalue z of the sampled-data loop linearised at rest along the path, 1/s.

    The configurations are q_start + s (q_end - q_start) for ``settings.path_points``
    values of s in [0, 1] (d = 0, the controller's reference at rest there).

    Returns:
        (path_points, n_states) array (negative: decaying). Pure; jit, vmap and
        grad compatible (the eigenvalues' derivatives are finite where they are simple).
    """
    settings = CostSettings() if settings is None else settings
    h = settings.dt_control
    q_start = jnp.asarray(q_start, dtype=jnp.float64)
    q_end = jnp.asarray(q_end, dtype=jnp.float64)

    def at(s):
        q = q_start + s * (q_end - q_start)
        ctrl = _with_reference(controller, ReferenceTrajectory(q, q, 1.0))
        _, sampled, _ = loop_matrices(params, ctrl, h, 2.0, jnp.concatenate([q, jnp.zeros(4)]))
        return jnp.log(jnp.abs(jnp.linalg.eigvals(sampled))) / h

    s = jnp.linspace(0.0, 1.0, settings.path_points) if settings.path_points > 1 else jnp.ones(1)
    return jax.vmap(at)(s)


def _group_costs(gain, controller, group, settings, stability):
    t_final, _, (q_start, q_end, T, params) = group
    ctrl = _with_gain(controller, gain)

    def one(qs, qe, T_, p):
        cost, parts = scenario_cost(p, ctrl, qs, qe, T_, t_final, settings)
        worst = jnp.max(path_decay_rates(p, ctrl, qs, qe, settings)) if stability else jnp.nan
        return cost, parts, worst

    return jax.vmap(one)(q_start, q_end, T, params)


def _all_costs(gain, controller, groups, n, settings, stability=True):
    """(costs (n,), parts, worst decay rate (n,), NaN without ``stability``) in the scenarios' order."""
    costs = jnp.zeros(n)
    worst = jnp.zeros(n)
    parts = None
    for group in groups:
        c, p, w = _group_costs(gain, controller, group, settings, stability)
        idx = jnp.asarray(group[1])
        costs = costs.at[idx].set(c)
        worst = worst.at[idx].set(w)
        if parts is None:
            parts = jax.tree.map(lambda x: jnp.zeros((n,) + x.shape[1:], x.dtype), p)
        parts = jax.tree.map(lambda a, b, idx=idx: a.at[idx].set(b), parts, p)
    return costs, parts, worst


class TuningProblem(eqx.Module):
    """The optimiser's objective F(delta) on a fixed set of scenarios (module docstring); build with `tuning_problem`.

    Calling it with delta (the shape of the gain) returns (F, (J_s (n,), worst
    log|z| / h per scenario (n,))). Its arrays are pytree leaves: jitted
    functions of a problem compile once per problem structure (number of
    scenarios per t_final, the settings, the controller type), not per value.

    Attributes:
        controller0: the start (its gain is gain0).
        scale: the relative scale of delta (gain = gain0 + scale * delta).
        groups: the scenarios grouped by t_final and stacked.
        n: the number of scenarios.
        settings: the `CostSettings`.
    """

    controller0: AbstractController
    scale: Float[Array, "a b"]
    groups: list
    n: int = eqx.field(static=True)
    settings: CostSettings

    def gain(self, delta):
        """The gain at delta: gain0 + scale * delta."""
        return self.controller0.fast.gain + self.scale * delta

    def controller(self, delta) -> AbstractController:
        """The controller with the gain at delta."""
        return _with_gain(self.controller0, self.gain(delta))

    def __call__(self, delta):
        costs, _, worst = _all_costs(self.gain(delta), self.controller0, self.groups, self.n, self.settings)
        violation = jnp.maximum(worst + self.settings.stability_margin, 0.0)
        F = jnp.mean(jnp.log(costs)) + self.settings.stability_weight * jnp.sum(violation**2)
        return F, (costs, worst)


def tuning_problem(params: ArmParams, controller0: AbstractController, scenarios: Sequence[Scenario],
                   settings: CostSettings | None = None) -> TuningProblem:
    """The `TuningProblem` of `tune` (F, the scenarios stacked, the relative parametrisation).

    Arguments:
        params: the arm of the scenarios without their own.
        controller0: a `CompositeFullStateControl` or `CompositeOutputControl`.
        scenarios: the `Scenario`s (at least one).
        settings: the `CostSettings`.

    Raises:
        ValueError: no scenarios, an item that is not a `Scenario`, a controller
            that is not composite, params not an `ArmParams`.
    """
    settings = CostSettings() if settings is None else settings
    if not isinstance(params, ArmParams):
        raise ValueError(f"params must be a jflex.ArmParams, got {type(params).__name__}")
    if not isinstance(controller0, (CompositeFullStateControl, CompositeOutputControl)):
        raise ValueError("controller0 must be a CompositeFullStateControl or CompositeOutputControl (or None), "
                         f"got {type(controller0).__name__}")
    scenarios = _check_scenarios("scenarios", scenarios)
    if not scenarios:
        raise ValueError("tune needs at least one scenario")
    gain0 = controller0.fast.gain
    scale = jnp.abs(gain0) + 0.01 * jnp.max(jnp.abs(gain0))
    return TuningProblem(controller0, scale, stack_scenarios(scenarios, params), len(scenarios), settings)


@eqx.filter_jit
def objective_value_and_grad(problem: TuningProblem, delta):
    """((F, (J_s, worst rates)), dF/d delta) of a `TuningProblem`, jitted (one compile per problem structure)."""
    return jax.value_and_grad(problem, has_aux=True)(delta)


@eqx.filter_jit
def _costs_only(gain, controller, groups, n, settings):
    return _all_costs(gain, controller, groups, n, settings, stability=False)


@eqx.filter_jit
def _costs_and_stability(gain, controller, groups, n, settings):
    return _all_costs(gain, controller, groups, n, settings, stability=True)


def evaluate_scenarios(params: ArmParams, controller: AbstractController, scenarios: Sequence[Scenario],
                       settings: CostSettings | None = None, stability: bool = True):
    """J_s, its parts and the worst linearised decay rate for each scenario (vmapped per t_final).

    Arguments:
        params: the arm of the scenarios without their own.
        controller: a composite controller.
        scenarios: the `Scenario`s.
        settings: the `CostSettings`.
        stability: also linearise the loop along each path (False: NaN there; a
            smaller program to compile).

    Returns:
        (costs (n,), parts (dict of (n,) arrays, see `scenario_cost`), worst (n,)
        max log|z| / h along each path, 1/s). Empty arrays for no scenarios.
    """
    settings = CostSettings() if settings is None else settings
    scenarios = _check_scenarios("scenarios", scenarios)
    if not scenarios:
        return jnp.zeros(0), {}, jnp.zeros(0)
    groups = stack_scenarios(scenarios, params)
    fn = _costs_and_stability if stability else _costs_only
    return fn(controller.fast.gain, controller, groups, len(scenarios), settings)


def _tuning_solver(optimiser, iterations, learning_rate, gtol, callback) -> OptaxMinimiser:
    """The `jflex.design.OptaxMinimiser` that `tune`'s ``optimiser`` names (a preset name, a transformation or
    the solver itself)."""
    if isinstance(optimiser, OptaxMinimiser):
        return optimiser
    if isinstance(optimiser, optax.GradientTransformation):
        return OptaxMinimiser(optimiser, max_iterations=iterations, gtol=gtol, callback=callback)
    if optimiser == "lbfgs":
        return OptaxMinimiser.lbfgs(max_iterations=iterations, gtol=gtol, callback=callback)
    if optimiser == "adam":
        return OptaxMinimiser.adam(learning_rate, max_iterations=iterations, gtol=gtol, callback=callback)
    raise ValueError(f"optimiser must be one of {OPTIMISERS}, an optax.GradientTransformation or a "
                     f"jflex.design.OptaxMinimiser, got {optimiser!r}")


def ltr_controller(params: ArmParams, **design_options) -> CompositeOutputControl:
    """The composite output-feedback controller of the LTR design on the arm (the start of `tune`).

    The compensator of `jflex.fast_design` on the model's fast subsystem at q2 = 0
    (options `jflex.control.SIMULATION_COMPENSATOR`, ``design_options`` passed on),
    with the paper's slow control and manoeuvre, as `jflex reproduce` simulates it.
    """
    model = arm_model(params)
    gains = fast_design(fast_subsystem(model, 0.0), **design_options)
    return paper_controllers(params, design=gains)["composite_output"]


def _check_scenarios(name, scenarios):
    scenarios = tuple(scenarios)
    for s in scenarios:
        if not isinstance(s, Scenario):
            raise ValueError(f"{name} must hold jflex.Scenario objects, got {type(s).__name__}")
    return scenarios


def tune(
    params: ArmParams,
    controller0: AbstractController | None,
    scenarios: Sequence[Scenario],
    *,
    held_out: Sequence[Scenario] = (),
    objective: str = "tip_error",
    torque_weight: float = 0.0,
    dt_control: float = _paper.CONTROL_PERIOD,
    stability_margin: float = 0.01,
    stability_weight: float = 1e4,
    path_points: int = 3,
    optimiser: Any = "lbfgs",
    iterations: int = 20,
    learning_rate: float = 0.02,
    gtol: float = 1e-3,
    design_options: dict | None = None,
    callback: Callable[[int, float, float], None] | None = None,
) -> TuningResult:
    """Tune the fast gains of a composite controller on the nonlinear sampled-data loop (module docstring).

    Arguments:
        params: the arm (`jflex.ArmParams`) of the scenarios without their own.
        controller0: the start, a `CompositeFullStateControl` (its K_f is tuned)
            or a `CompositeOutputControl` (its G = [N P_w] is tuned; the
            structure H0, P0 stays); a `jflex.FastGain` (the composite controller
            of `jflex.paper_controllers` with it); None: the LTR design
            (`ltr_controller`). A gain scheduled in q2 (`jflex.ScheduledGain`) is
            tuned at every node (gain0 is the (n_q2, ...) stack of node values; the
            grid stays), the interpolation at the measured q2 inside the simulation.
        scenarios: the `Scenario`s of the cost (vmapped, grouped by t_final).
        held_out: scenarios evaluated before and after, never seen by the optimiser.
        objective: "tip_error", "tip_vibration" or "elastic_energy" (V_s).
        torque_weight: weight of the fast torque's mean square in J_s.
        dt_control: sampling period h, s.
        stability_margin, stability_weight, path_points: the stability constraint
            (module docstring).
        optimiser: "lbfgs" (`optax.lbfgs` with its zoom line search), "adam"
            (`optax.adam` with ``learning_rate``; a step into a non-finite cost
            returns to the best iterate with a quarter of the step), any
            `optax.GradientTransformation`, or a `jflex.design.OptaxMinimiser`
            (run as it is: its fields replace iterations, learning_rate, gtol
            and callback). The solver runs on the design solvers' driver
            (`jflex.design.iterative_solve`); the best iterate is returned.
        iterations: the iteration budget.
        learning_rate: Adam's step in delta (relative units).
        gtol: converged when |dF/d delta| <= gtol.
        design_options: options of `jflex.fast_design` when controller0 is None.
        callback: called after every iteration with (iteration, F, |dF/d delta|)
            (a progress bar).

    Returns:
        A `TuningResult`.

    Raises:
        ValueError: an unknown objective or optimiser, a bad option, no scenarios,
            a controller that is not composite, an item that is not a `Scenario`.

    Not jit-compatible as a whole: a Python loop over the iterations (each one
    jitted) that checks convergence and calls ``callback``.
    """
    settings = CostSettings(objective, float(torque_weight), float(dt_control), float(stability_margin),
                            float(stability_weight), int(path_points))
    iterations = check_option("iterations", iterations, lower=0, integer=True)
    learning_rate = check_option("learning_rate", learning_rate, lower=0.0, strict_lower=True)
    gtol = check_option("gtol", gtol, lower=0.0)
    solver = _tuning_solver(optimiser, iterations, learning_rate, gtol, callback)
    if not isinstance(params, ArmParams):
        raise ValueError(f"params must be a jflex.ArmParams, got {type(params).__name__}")
    scenarios = _check_scenarios("scenarios", scenarios)
    held_out = _check_scenarios("held_out", held_out)
    if not scenarios:
        raise ValueError("tune needs at least one scenario")
    for i, s in enumerate(scenarios):
        if is_concrete(s.q_start) and np.array_equal(np.asarray(s.q_start), np.asarray(s.q_end)):
            raise ValueError(f"scenarios[{i}] holds still (q_start = q_end = {np.asarray(s.q_start).tolist()}): its "
                             "cost is zero for every gain and F takes its log; tune on manoeuvres that move")
    if controller0 is None:
        controller0 = ltr_controller(params, **(design_options or {}))
    elif isinstance(controller0, FastGain):
        name = "composite_output" if controller0.is_compensator else "composite_full_state"
        controller0 = paper_controllers(params, controller0)[name]

    problem = tuning_problem(params, controller0, scenarios, settings)
    delta0 = jnp.zeros_like(controller0.fast.gain)
    out = iterative_solve(solver, problem, delta0)
    rec = out.history
    delta, it, shrinks, g = out.G, out.iterations, rec["shrinks"], rec["best_grad_norm"]
    converged = out.result == "successful"
    message = ""
    if out.result == "nonfinite":
        message = f"iteration {it}: non-finite cost or gradient; stopped at the best iterate"
    if shrinks and not message:
        message = f"Adam step shrunk {shrinks}x by 4 after non-finite costs; "
    if converged:
        message += f"converged: |dF/d delta| = {g:.2e} <= gtol = {solver.gtol:g} after {it} iterations"
    elif not message or shrinks:
        message += (f"iteration budget ({solver.max_iterations}) spent, |dF/d delta| = {g:.2e} > "
                    f"gtol = {solver.gtol:g} at the best iterate")
    cost_before, stab_before = rec["aux_start"]
    controller = problem.controller(delta)
    (_, (cost_after, stab_after)), _ = objective_value_and_grad(problem, delta)
    held_before, _, _ = evaluate_scenarios(params, controller0, held_out, settings, stability=False)
    held_after, _, _ = evaluate_scenarios(params, controller, held_out, settings, stability=False)
    return TuningResult(
        controller=controller,
        controller0=controller0,
        cost_before=cost_before,
        cost_after=cost_after,
        held_out_before=held_before,
        held_out_after=held_after,
        converged=bool(converged),
        message=message,
        iterations=it,
        objective_history=jnp.asarray(rec["values"]),
        grad_norm=g,
        delta=delta,
        stability_before=stab_before,
        stability_after=stab_after,
        stable=jnp.all(stab_after <= -settings.stability_margin),
        evaluations=rec["evaluations"],
    )
