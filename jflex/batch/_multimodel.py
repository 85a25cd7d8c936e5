"""Batched (gain-scheduled) and multi-model design of the fast compensator (beyond the paper).

Gain scheduling (`gain_schedule`): at every q2 of a grid, the full-state LQR of
eq. (15) is redone for the fast subsystem at that q2 (K*(q2)), and the LTR
compensator of eq. (17-27) for it, all in one vmapped call, warm-started from
one gain (normally the q2 = 0 design). The optimiser is the interior-point /
trust-region Newton loop of `jflex.design` (its ``lax.while_loop`` core, which
vmaps over problems), with the canonical formulation: minimise J(G) subject to
a spectral abscissa of A~ - B~ G C~ of at most -margin. Every element says
whether it converged; nothing is averaged.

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
import warnings
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..control import FastGain, fast_gain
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
    stack_designs,
    closed_loop,
    ltr_cost,
    paper_ltr_problem,
    stabilising_start,
)
from ..design.solvers import verdict
from ..design.solvers import Objective, barrier_newton_run, is_feasible, phi_model, sum_models
from ..linalg import spectral_abscissa
from ..model import ArmModel, ArmParams, arm_model, fast_subsystem, two_time_scale
from ..model import paper as _paper
from ._sharding import batch_map
from ._sweep import (
    check_grid,
    scaled_fast_subsystem,
    sweep,
)

#: The solver of the batched and multi-model designs: the single design's interior point
#: (`jflex.design.BarrierNewton`, mu0 relative to J(G0)) with a larger iteration budget, run in a
#: ``lax.while_loop`` inside the batch.
BATCH_SOLVER = BarrierNewton(max_iterations=3000)

#: `BATCH_SOLVER`'s fields, by name (the keyword options of `gain_schedule` and `multi_model_design`).
BATCH_DEFAULTS = {f.name: getattr(BATCH_SOLVER, f.name) for f in dataclasses.fields(BarrierNewton)}


def _batch_solver(solver: BarrierNewton | None, options: dict) -> BarrierNewton:
    """The `BarrierNewton` of a batched design: ``solver``, or `BATCH_SOLVER` with the keyword options as fields."""
    if solver is not None:
        if options:
            raise ValueError(f"give solver= or optimiser options {sorted(options)}, not both")
        if not isinstance(solver, BarrierNewton):
            raise ValueError(f"solver must be a jflex.design.BarrierNewton, got {type(solver).__name__}")
        return solver
    unknown = set(options) - set(BATCH_DEFAULTS)
    if unknown:
        raise ValueError(f"unknown optimiser options: {sorted(unknown)} (known: {sorted(BATCH_DEFAULTS)})")
    return dataclasses.replace(BATCH_SOLVER, **options)


def _problem_at(plant, obs_indices, rho):
    # check=False: the eqx.error_if runtime check is replaced by a flag the caller reports per element.
    problem = paper_ltr_problem(plant, obs_indices, rho, check=False)
    return problem, problem.K_full


# --------------------------------------------------------------------------- gain schedule


def _schedule_kernel(q2, static):
    model, start, margin, rho, solver = static
    plant = fast_subsystem(model, q2)
    problem, K_full = _problem_at(plant, start.structure.obs_indices, rho)
    G0 = start.G
    obj = Objective(problem, G0)
    ok0 = is_feasible(obj, G0, margin, None)
    model = phi_model(obj, "margin", margin, None)
    mu0 = solver.mu0 * ltr_cost(problem, jnp.where(ok0, G0, 0.0), check=False)
    st = barrier_newton_run(model, G0, jnp.where(ok0, mu0, 1.0), **solver.options())
    G = st.G
    lqr_ok = spectral_abscissa(plant.A - plant.B @ K_full) < 0
    return {
        "problem": problem,
        "K_full": K_full,
        "lqr_stable": lqr_ok,
        "G": G,
        "iterations": st.iterations,
        "warm_start_feasible": ok0,
    }


def gain_schedule(
    params: ArmParams | ArmModel,
    q2_grid,
    start: Any,
    *,
    structure: CompensatorStructure | None = None,
    rho: float = _paper.COMPENSATOR_RHO,
    margin: float = 0.01,
    tol: float = KKT_TOLERANCE,
    devices=None,
    mode: str = "map",
    solver: BarrierNewton | None = None,
    **options,
) -> Design:
    """Redesign the full-state LQR and the LTR compensator at every q2 of a grid, in one vmapped call.

    Arguments:
        params: the arm.
        q2_grid: 1-D grid of q2 (rad), finite.
        start: the warm start, normally the q2 = 0 compensator design (a
            `jflex.Design`, a compensator `jflex.FastGain`, or a gain G with ``structure``).
        structure: the `CompensatorStructure` if ``start`` does not carry it.
        rho: the LTR control weight (eq. 26).
        margin: the stability margin of the canonical problem (fast time scale).
        tol: the KKT tolerance of each element's certificate (`jflex.design.certify`, the test of a single
            design).
        devices: JAX devices to shard the batch over (default all).
        mode: "map" (default): the batch is split over the devices (shard_map) and
            each device runs its elements one after the other (``lax.map``) inside
            one compiled call; "vmap": ``jax.vmap`` of the whole optimiser, for
            GPUs (on CPU its batched LAPACK calls can deadlock in XLA's thread
            pool, docs/architecture.md: there it warns and runs "map").
        solver: the `jflex.design.BarrierNewton` each element runs (default `BATCH_SOLVER`).
        **options: instead of ``solver``, fields of `BATCH_SOLVER` to change (`BATCH_DEFAULTS`), e.g.
            ``max_iterations=500``.

    Returns:
        A batched `jflex.Design` (leading axis over the grid): per element ``cost``, ``G``, ``kkt``,
        ``converged``, ``result`` (by the certificate of a single design), ``iterations``; ``q2`` (and
        ``grid["q2"]``) the grid; ``stats[i]`` holds the element's ``K_full`` (the redesigned full-state
        LQR gain), ``lqr_stable`` and ``warm_start_feasible`` (an element whose warm start misses the margin
        is not optimised: ``result`` no_stabilising_start). ``design[i]`` is element i, ``messages()`` one
        line per element.

    Raises:
        ValueError: bad grid, unknown options, or a start of the wrong shape.
    """
    q2 = check_grid("q2_grid", q2_grid)
    start = fast_gain(start, structure)
    if not start.is_compensator:
        raise ValueError("gain_schedule needs a compensator start (G and its structure)")
    model = arm_model(params)
    start.check_plant(fast_subsystem(model, float(q2[0])))
    if not rho > 0 or not margin >= 0:
        raise ValueError(f"rho must be > 0 and margin >= 0, got rho={rho}, margin={margin}")
    static = (model, start, jnp.asarray(float(margin)), jnp.asarray(float(rho)),
              _batch_solver(solver, options).compiled())
    if mode == "vmap" and all(d.platform == "cpu" for d in (jax.devices() if devices is None else devices)):
        warnings.warn("gain_schedule(mode='vmap') can deadlock on CPU (batched LAPACK calls in XLA's thread pool); "
                      "running mode='map' instead", RuntimeWarning, stacklevel=2)
        mode = "map"
    if mode == "vmap":
        out = batch_map(_schedule_kernel, q2, static=static, devices=devices, sequential=False)
    elif mode == "map":
        out = batch_map(_schedule_kernel, q2, static=static, devices=devices, sequential=True)
    else:
        raise ValueError(f"mode must be 'map' or 'vmap', got {mode!r}")
    margin, tol = float(margin), float(tol)
    designs = []
    for i in range(q2.size):
        problem = jax.tree_util.tree_map(lambda x: x[i], out["problem"])
        extra = dict(K_full=np.asarray(out["K_full"][i]), lqr_stable=bool(out["lqr_stable"][i]),
                     warm_start_feasible=bool(out["warm_start_feasible"][i]))
        if not extra["warm_start_feasible"]:
            d = certify(problem, start.G, margin=margin, tol=tol)
            d = dataclasses.replace(d, converged=False, result=RESULTS.no_stabilising_start,
                                    events=(("warm_start_infeasible", {}),))
        else:
            d = certify(problem, out["G"][i], margin=margin, tol=tol, iterations=int(out["iterations"][i]))
            if not extra["lqr_stable"]:
                d = dataclasses.replace(d, converged=False, result=RESULTS.infeasible)
        designs.append(dataclasses.replace(d, stats={**d.stats, **extra}))
    return stack_designs(designs, grid={"q2": q2})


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
    if start is not None:
        start = fast_gain(start, structure)
        if not start.is_compensator:
            raise ValueError("multi_model_design needs a compensator start (G and its structure) or None")
        structure = start.structure
    if structure is None:
        structure = CompensatorStructure((1, 3))
    elif not isinstance(structure, CompensatorStructure):
        structure = CompensatorStructure(tuple(structure))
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
