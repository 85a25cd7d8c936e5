"""Multi-model design of the fast compensator (beyond the paper; the gain schedule is in `_schedule.py`).

Multi-model design (`multi_model_design`): one compensator G for several
configurations at once (q2 values and optionally payloads), minimising the sum
or a smooth maximum (T log sum exp(J_i / T)) of the LTR costs J_i of eq. (21),
each with the full-state target K* and the plant of its own configuration, with
the margin required at every one; afterwards its closed loop is checked on a
fine q2 grid with `jflex.batch.sweep`.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..control import FastGain
from ..design import (
    KKT_TOLERANCE,
    RESULTS,
    SpectralConstraints,
    kkt_from_gradients,
    ltr_controller,
    BarrierNewton,
    CompensatorStructure,
    Design,
    certify,
    closed_loop,
    ltr_cost,
    paper_ltr_problem,
    stabilising_start,
)
from ..design.solvers import verdict
from ..design.solvers import Objective, barrier_newton_run, phi_model, sum_models
from ..linalg import spectral_abscissa
from ..model import ArmParams, arm_model, two_time_scale
from ..model import paper as _paper
from ._sweep import (
    check_grid,
    compensator_start,
    scaled_fast_subsystem,
    sweep,
)

#: The solver of the batched and multi-model designs: the single design's interior point
#: (`jflex.design.BarrierNewton`, mu0 relative to J(G0)) with a larger iteration budget, run in a
#: ``lax.while_loop`` inside the batch.
BATCH_SOLVER = BarrierNewton(max_iterations=3000)

#: `BATCH_SOLVER`'s fields, by name (the keyword options of `gain_schedule` and `multi_model_design`).
BATCH_DEFAULTS = {f.name: getattr(BATCH_SOLVER, f.name) for f in dataclasses.fields(BarrierNewton)}


def _batch_solver(solver: BarrierNewton | None, options: dict, default: BarrierNewton = BATCH_SOLVER) -> BarrierNewton:
    """The `BarrierNewton` of a batched design: ``solver``, or ``default`` (`BATCH_SOLVER`; `gain_schedule`
    passes `design_compensator`'s) with the keyword options as fields."""
    if solver is not None:
        if options:
            raise ValueError(f"give solver= or optimiser options {sorted(options)}, not both")
        if not isinstance(solver, BarrierNewton):
            raise ValueError(f"solver must be a jflex.design.BarrierNewton, got {type(solver).__name__}")
        return solver
    unknown = set(options) - set(BATCH_DEFAULTS)
    if unknown:
        raise ValueError(f"unknown optimiser options: {sorted(unknown)} (known: {sorted(BATCH_DEFAULTS)})")
    return dataclasses.replace(default, **options)


def _problem_at(plant, obs_indices, rho):
    # check=False: the eqx.error_if runtime check is replaced by a flag the caller reports per element.
    problem = paper_ltr_problem(plant, obs_indices, rho, check=False)
    return problem, problem.K_full


# --------------------------------------------------------------------------- multi-model design


def _stack(trees):
    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *trees)


def aggregate_model(objs, margin, temperature, aggregate):
    """model(G, mu) -> (value, gradient, Hessian) of the sum or T log sum exp(phi_i / T) of the phi_i of `barrier_objective`.

    A Python loop over the configurations (unrolled), not a vmap: a vmap inside the
    while_loop body deadlocks on CPU with jaxlib 0.10.2 (batched LAPACK, see gain_schedule).
    """
    models = [phi_model(obj, "margin", margin, None) for obj in objs]
    if aggregate == "sum":
        return sum_models(models)

    def model(G, mu):
        values, grads, hessians = (jnp.stack(x) for x in zip(*(m(G, mu) for m in models)))
        grads = grads.reshape(len(models), -1)
        finite = jnp.all(jnp.isfinite(values))
        # T log sum exp(phi_i / T): weights softmax(phi / T), Hessian
        # sum_i w_i H_i + (sum_i w_i g_i g_i^T - g g^T) / T.
        safe = jnp.where(finite, values, 0.0)
        f, w = temperature * jax.nn.logsumexp(safe / temperature), jax.nn.softmax(safe / temperature)
        g = w @ grads
        H = jnp.einsum("i,ijk->jk", w, hessians)
        H = H + (jnp.einsum("i,ij,ik->jk", w, grads, grads) - jnp.outer(g, g)) / temperature
        return jnp.where(finite, f, jnp.inf), g.reshape(G.shape), H

    return model


@eqx.filter_jit
def _multi_model_run(objs, G0, mu0, margin, temperature, aggregate, solver):
    model = aggregate_model(objs, margin, temperature, aggregate)
    return barrier_newton_run(model, G0, mu0, **solver.options())


def multi_model_design(
    params: ArmParams,
    q2_values,
    start: Any = None,
    *,
    payload_masses=None,
    structure: CompensatorStructure | None = None,
    aggregate: str = "sum",
    temperature: float = 0.05,
    rho: float = _paper.COMPENSATOR_RHO,
    margin: float = 0.01,
    tol: float = KKT_TOLERANCE,
    check_grid_q2=None,
    solver: BarrierNewton | None = None,
    **options,
) -> Design:
    """One compensator for several configurations: minimise the sum or a smooth max of their LTR costs.

    Each configuration i (q2_i, and payload_i if given) has its own plant (in the
    nominal design's time scale), its own full-state LQR target K*_i and LTR
    problem; the margin alpha(A_c,i) <= -margin is required at every one (a
    log-barrier per configuration). ``aggregate="smoothmax"`` uses
    T log sum_i exp(J_i / T) with T = temperature * max_i J_i(G0).

    Arguments:
        params: the nominal arm (`ArmParams`); the design's time scale is its mu at q2 = 0.
        q2_values: 1-D array of the design configurations' q2.
        start: a gain stabilising every configuration with the margin (e.g. the q2 = 0
            design), as a design result, a compensator `jflex.FastGain`, or G with ``structure``;
            None: `jflex.stabilising_start` for all the configurations at once, from G = 0,
            with ``structure`` (default (1, 3)).
        payload_masses: optional 1-D array, same length as q2_values (pairs), kg.
        aggregate: "sum" or "smoothmax".
        temperature: relative temperature of the smooth max.
        rho, margin, tol: as in `gain_schedule`.
        check_grid_q2: the fine q2 grid for the check afterwards (default 361 points
            in [-pi, pi]); None checks nothing only if given as an empty list.
        solver: the `jflex.design.BarrierNewton` to run (default `BATCH_SOLVER`).
        **options: instead of ``solver``, fields of `BATCH_SOLVER` to change (`BATCH_DEFAULTS`).

    Returns:
        A `jflex.Design` of the common gain: ``cost`` the aggregate (sum or smooth maximum of the J_i),
        ``kkt`` the relative KKT residual of the aggregate problem (its gradient and the margin constraint of
        every configuration near its bound, `jflex.design.kkt_from_gradients`), ``converged`` by that
        certificate with every J_i confirmed (`jflex.design.certify`); ``stats`` holds ``q2``,
        ``payload_mass``, ``costs`` (the J_i), ``spectral_abscissae``, ``aggregate``, ``temperature``,
        ``check`` (the `SweepResult` on the fine grid, or None) and ``stable_on_check_grid``.

    Raises:
        ValueError: bad grids, mismatched lengths, a start that violates the margin at some
            configuration, unknown aggregate.
    """
    t0 = time.perf_counter()
    if aggregate not in ("sum", "smoothmax"):
        raise ValueError(f"aggregate must be 'sum' or 'smoothmax', got {aggregate!r}")
    if not isinstance(params, ArmParams):
        params = arm_model(params).params
    q2 = check_grid("q2_values", q2_values)
    payload = (np.full(q2.shape, float(params.payload_mass)) if payload_masses is None
               else check_grid("payload_masses", payload_masses, nonnegative=True))
    if payload.shape != q2.shape:
        raise ValueError(f"payload_masses must pair with q2_values: lengths {payload.size} and {q2.size}")
    start, structure = compensator_start(start, structure, "multi_model_design")
    mu_design = two_time_scale(params, 0.0).mu
    problems = []
    for qi, pi in zip(q2, payload):
        plant = scaled_fast_subsystem(params, mu_design, jnp.asarray(qi), jnp.asarray(pi), jnp.asarray(1.0))
        if start is not None:
            start.check_plant(plant)
        problems.append(_problem_at(plant, structure.obs_indices, rho)[0])
    if start is None:
        G0, ok = stabilising_start(problems, target_abscissa=-max(5 * margin, 0.05))
        if not ok:
            raise RuntimeError("stabilising_start found no gain that meets the margin at every design configuration")
        start = FastGain.compensator(G0, structure)
    for problem, qi, pi in zip(problems, q2, payload):
        alpha = float(spectral_abscissa(closed_loop(problem, start.G)))
        if not alpha < -margin:
            raise ValueError(
                f"the start does not meet the margin {margin} at q2 = {qi:.4g}, payload {pi:.4g} "
                f"(spectral abscissa {alpha:.4g}): give a start that stabilises every design configuration, "
                "or start=None"
            )
    objs = [Objective(p, start.G) for p in problems]
    costs0 = np.array([float(ltr_cost(p, start.G, check=False)) for p in problems])
    T = temperature * float(np.max(costs0))
    solver = _batch_solver(solver, options)
    mu0 = jnp.asarray(float(solver.mu0) * float(np.max(costs0)))
    st = _multi_model_run(objs, start.G, mu0, jnp.asarray(float(margin)), jnp.asarray(T), aggregate,
                          solver.compiled())
    G = jnp.asarray(st.G)
    singles = [certify(p, G, margin=float(margin), tol=tol) for p in problems]
    costs = np.array([d.cost for d in singles])
    alphas = np.array([d.spectral_abscissa for d in singles])
    if aggregate == "sum":
        objective, weights = float(np.sum(costs)), np.ones(len(problems))
    else:  # T log sum exp(J_i / T) and its gradient's weights softmax(J / T), shifted by max J
        e = np.exp((costs - costs.max()) / T)
        objective, weights = float(T * np.log(np.sum(e)) + costs.max()), e / np.sum(e)
    feasible = bool(np.all(alphas < -margin * (1 - 1e-9))) and bool(np.all(np.isfinite(costs)))
    trustworthy = all(d.result != RESULTS.untrustworthy_cost for d in singles)
    kkt = dict(kkt=np.inf, stationarity=np.inf, complementarity=np.inf, multipliers={}, active=[])
    if feasible:
        grad, active = np.zeros(G.size), []
        for i, (p, w) in enumerate(zip(problems, weights)):
            grad += w * np.asarray(jax.grad(lambda G, p=p: ltr_cost(p, G, check=False))(G)).ravel()
            active += [(f"{name}[{i}]", gc, value)
                       for name, gc, value in SpectralConstraints(float(margin)).active_gradients(p, G)]
        kkt = kkt_from_gradients(np.asarray(G).ravel(), grad, objective, active)
    converged, result = verdict(feasible, trustworthy, kkt["kkt"], tol)
    fine = np.linspace(-np.pi, np.pi, 361) if check_grid_q2 is None else np.asarray(check_grid_q2, dtype=float)
    check = None
    stable = False
    controller = FastGain.compensator(G, start.structure)
    if fine.size and feasible:
        try:
            check = sweep(params, fine, controller, nominal_q2=float(q2[np.argmin(np.abs(q2))]))
            stable = bool(np.all(check.stable))
        except ValueError:  # not stable at the nominal payload's q2 closest to 0
            check, stable = None, False
    N, P_w = start.structure.split(G)
    return Design(
        cost=objective, h2_norm=float(np.sqrt(objective)), controller=ltr_controller(start.structure, N, P_w),
        theta=np.asarray(G).ravel(), G=np.asarray(G), kkt=float(kkt["kkt"]), stationarity=float(kkt["stationarity"]),
        complementarity=float(kkt["complementarity"]), multipliers=kkt["multipliers"], active=tuple(kkt["active"]),
        converged=bool(converged), result=result, iterations=int(st.iterations), wall_time_s=time.perf_counter() - t0,
        spectral_abscissa=float(np.max(alphas)), max_pole=float(max(d.max_pole for d in singles)),
        margin=float(margin), cost_check={"per_configuration": [d.cost_check for d in singles]},
        rho=float(rho), stats=dict(q2=q2, payload_mass=payload, costs=costs, spectral_abscissae=alphas,
                                   aggregate=aggregate, temperature=T, check=check, stable_on_check_grid=stable,
                                   tol=float(tol), barrier_stationarity=float(st.stationarity)),
        structure=start.structure,
    )
