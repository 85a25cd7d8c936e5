"""The compensator design of paper Section 3 (eq. 21-23): `design_compensator`, a preset over the objects.

The canonical problem is

    minimise J(G)  subject to  spectral abscissa of A_c(G) <= -margin   (margin 0.01)

(and, optionally, every closed-loop pole inside |lambda| <= max_pole_magnitude: the
`jflex.design.SpectralConstraints`), solved to a KKT point measured in relative coordinates,

    kkt = min_{nu >= 0} max(|| G o (grad J + sum_i nu_i grad c_i) || / J, sum_i nu_i |c_i| / J),

with c_i the spectral constraints near their bound (o: entrywise product; the minimum searched as
`kkt_residual` says).

The pieces live one per file: the constraints (`_constraints.py`), the solvers behind one interface and
one driver (`_iterate.py`; `BarrierNewton` in `_barrier_newton.py`, `FaceNewton` in `_active_set.py`,
`OptaxSolver` in `_optax_solver.py`, `MoerderCalise` in `_moerder_calise.py`), the strategies that wrap
them (`_strategies.py`: `RhoContinuation`, `Portfolio`, `MultiStart`, `Polish`, `ActiveSet`), the starts
(`_starts.py`) and the result with its status (`_solution.py`). Here: the KKT certificate, the result's
assembly, and `design_compensator` with `preset`, which map the keyword arguments (method=...,
formulation=..., rho_continuation=..., starts=..., polish=..., active_set=...) onto those objects.

The default call (no G0) makes the runs of `DEFAULT_PORTFOLIO` from the default start and from
`DEFAULT_STARTS` - 1 seeded perturbations of it, keeps the lowest J, and polishes it with a long run at
the smallest barrier weights (`POLISH_OPTIONS`). With a pole-magnitude bound it then runs the active-set
phase, which reaches the KKT point the interior point only approaches.
"""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import ArrayLike, Float

from ..validation import check_option
from ._constraints import SpectralConstraints
from ._ltr import (
    LTRProblem,
    _check_gain,
    closed_loop,
    cost_check,
    ltr_cost,
)
from ._barrier_newton import (  # noqa: F401
    BarrierNewton,
    Objective,
    autodiff_model,
    spectral_barrier,
    barrier_newton_host,
    _eigvals,
    _factor_below,
    barrier_objective,
    barrier_newton_run,
    is_feasible,
    phi_model,
    sum_models,
)
from ._iterate import HOST_LOOP_CHUNK  # noqa: F401
from ._moerder_calise import MoerderCalise, moerder_calise, moerder_calise_fixed_point_test  # noqa: F401
from ._optax_solver import OptaxSolver
from ._solution import RESULTS, Design, cost_confirmed, verdict
from ._starts import (  # noqa: F401
    DEFAULT_STARTS,
    START_SPREAD,
    _check_start_count,
    _perturbations,
    perturbed_starts,
    stabilising_start,
)
from ._strategies import (  # noqa: F401
    ACTIVE_SET_ROUNDS,
    CONTINUATION_STAGE_ITERATIONS,
    RELEASE_STATIONARITY,
    ActiveSet,
    MultiStart,
    Polish,
    Portfolio,
    RhoContinuation,
    _history_dict,
    _method_name,
)

METHODS = ("barrier-newton", "lbfgs", "adam", "moerder-calise")
FORMULATIONS = ("margin", "shifted")
KKT_TOLERANCE = 1e-6


# --------------------------------------------------------------------------- KKT measure


def kkt_residual(
    problem: LTRProblem,
    G: Float[ArrayLike, "p q"],
    *,
    margin: float = 0.01,
    max_pole_magnitude: float | None = None,
    active_tol: float = 1e-2,
    shift: float = 0.0,
) -> dict:
    """Relative KKT residual of the canonical problem at a feasible G.

        kkt = min_{nu >= 0} max( |G o (grad J + sum_i nu_i grad c_i)| / J,  sum_i nu_i |c_i| / J ),

    stationarity of the Lagrangian in relative coordinates and complementarity
    (nu_i c_i = 0), both relative to J. The constraints that may carry a
    multiplier are the spectral ones within ``active_tol`` of their bound
    (relative to the bound): c = alpha(A_c) + margin (in 1 / time) and, if
    given, c = (max |lambda| - max_pole_magnitude) / max_pole_magnitude. Their
    gradients come from the eigenvalue derivative (a simple rightmost eigenvalue
    or conjugate pair); where that eigenvalue is about to coalesce with another
    (condition number above `DEFECTIVE_CONDITION`, where it is not
    differentiable), the constraint is replaced by its pair's two cluster
    constraints (`jflex.design.constraints.PAIR_CONSTRAINTS`, `FAST_PAIR_CONSTRAINTS`),
    each with its own multiplier. The minimum is searched, not solved: for each support,
    the least-squares multipliers of stationarity, scaled by t in (0, 1] on a
    grid of 1000 (the maximum is convex along that ray), and nu = 0; so the
    value is an upper bound of the stated minimum. An interior-point end point
    3e-5 (in 1 / time, 0.3 % of the margin 0.01) inside the margin gets its
    multiplier and pays nu |c| for it. With no such constraint this is
    |G o grad J| / J.

    Returns:
        dict with ``kkt`` (the residual), ``stationarity`` (|G o grad J| / J),
        ``complementarity`` (sum nu_i |c_i| / J at the multipliers chosen),
        ``multipliers`` {name: nu}, ``active`` (names of the constraints considered).
    """
    G = _check_gain(problem, G)
    J, g = jax.value_and_grad(lambda G: ltr_cost(problem, G, shift=shift, check=False))(G)
    active = (SpectralConstraints(margin, max_pole_magnitude).active_gradients(problem, G, active_tol)
              if shift == 0.0 else [])
    return kkt_from_gradients(np.asarray(G).ravel(), np.asarray(g).ravel(), float(J), active)


def kkt_from_gradients(x, grad, J: float, active) -> dict:
    """The relative KKT residual of `kkt_residual` from the gradients, in any coordinates x.

        kkt = min_{nu >= 0} max(|x o (grad J + sum_i nu_i grad c_i)| / J, sum_i nu_i |c_i| / J)

    (the minimum searched as `kkt_residual` says).

    Arguments:
        x: the point (flat).
        grad: grad J at x (flat).
        J: the cost (> 0).
        active: (name, grad c_i (flat), c_i) of the constraints that may carry a multiplier.

    Returns:
        dict with ``kkt``, ``stationarity`` (|x o grad J| / J), ``complementarity``, ``multipliers``
        {name: nu} and ``active`` (the names).
    """
    s = np.abs(np.asarray(x, dtype=float).ravel())
    gx = np.asarray(grad, dtype=float).ravel() * s
    names = [name for name, _, _ in active]
    stationarity = float(np.linalg.norm(gx) / J)
    best = dict(kkt=stationarity, complementarity=0.0, nu=np.zeros(len(active)))
    if active:
        Acols = np.stack([np.asarray(gc, dtype=float).ravel() * s for _, gc, _ in active], axis=1)
        values = np.array([abs(c) for _, _, c in active])
        # Non-negative least squares for a few multipliers: try all supports.
        for mask in range(1, 2 ** len(active)):
            idx = [i for i in range(len(active)) if mask >> i & 1]
            nu_sub = np.linalg.lstsq(Acols[:, idx], -gx, rcond=None)[0]
            if np.all(nu_sub >= 0):
                nu_ls = np.zeros(len(active))
                nu_ls[idx] = nu_sub
                # max(stationarity, complementarity) is convex along t nu_ls, t in [0, 1]: a fine grid.
                t = np.linspace(0.0, 1.0, 1001)[1:]
                comp = t * float(nu_ls @ values) / J
                res = np.maximum(np.linalg.norm(gx[:, None] + np.outer(Acols @ nu_ls, t), axis=0) / J, comp)
                k = int(np.argmin(res))
                if res[k] < best["kkt"]:
                    best = dict(kkt=float(res[k]), complementarity=float(comp[k]), nu=t[k] * nu_ls)
    return dict(kkt=best["kkt"], stationarity=stationarity, complementarity=best["complementarity"],
                multipliers=dict(zip(names, best["nu"].tolist())), active=names)


# --------------------------------------------------------------------------- result


def _finalise(problem, G, *, method, formulation, margin, max_pole_magnitude, iterations, t0, tol, events, history,
              runs=1):
    """The `Design` at G: the feasibility test, the independent cost check and the KKT certificate."""
    G = jnp.asarray(G)
    N, P_w = problem.structure.split(G)
    ev = np.linalg.eigvals(np.asarray(closed_loop(problem, G)))
    alpha = float(np.max(ev.real))
    rad = float(np.max(np.abs(ev)))
    feasible = bool(np.all(np.isfinite(np.asarray(G)))) and bool(SpectralConstraints(margin, max_pole_magnitude)
                                                                 .is_feasible(ev, 1e-9, margin=formulation == "margin"))
    if feasible:
        check = cost_check(problem, G)
        shift = margin if formulation == "shifted" else 0.0
        kkt = kkt_residual(problem, G, margin=margin, max_pole_magnitude=max_pole_magnitude, shift=shift)
        cost = check["cost"]
        trustworthy = cost_confirmed(cost, check["cost_sign"]) and check["residual_L"] < 1e-8
    else:
        check, kkt, cost, trustworthy = {}, dict(kkt=np.inf, stationarity=np.inf, complementarity=np.inf,
                                                   multipliers={}, active=[]), np.inf, False
    converged, result = verdict(feasible, trustworthy, kkt["kkt"], tol)
    return Design(
        cost=float(cost), h2_norm=float(np.sqrt(cost)), controller=ltr_controller(problem.structure, N, P_w),
        theta=np.asarray(G).ravel(), G=G, kkt=float(kkt["kkt"]), stationarity=float(kkt["stationarity"]),
        complementarity=float(kkt["complementarity"]), multipliers=kkt["multipliers"], active=tuple(kkt["active"]),
        converged=bool(converged), result=result, iterations=int(iterations), wall_time_s=time.perf_counter() - t0,
        spectral_abscissa=alpha, max_pole=rad, margin=float(margin), max_pole_magnitude=max_pole_magnitude,
        cost_check=check, method=method, formulation=formulation, rho=float(problem.rho), history=history,
        stats=dict(iterations=int(iterations), runs=int(runs), tol=float(tol)),
        events=tuple(events), structure=problem.structure,
    )


def certify(
    problem: LTRProblem,
    G: Float[ArrayLike, "p q"],
    *,
    margin: float = 0.01,
    max_pole_magnitude: float | None = None,
    tol: float = KKT_TOLERANCE,
    iterations: int = 0,
    method: str = "barrier-newton",
    formulation: str = "margin",
    events=(),
    history=None,
) -> Design:
    """The `Design` at G: the one certificate of every LTR design (single, or each element of a batch).

    The feasibility test (numpy's eigenvalues of A_c against the constraints), the independent check of J
    (two Lyapunov solvers) and the relative KKT residual of `kkt_residual`; ``converged`` only for a
    feasible point with a confirmed J and kkt <= tol.

    Arguments:
        problem: the `LTRProblem`.
        G: the gain [N P_w].
        margin, max_pole_magnitude: the constraints (as in `design_compensator`).
        tol: the KKT tolerance.
        iterations, method, formulation, events, history: what the solver did, recorded in the result.

    Returns:
        The `Design` (``wall_time_s`` the time of this certificate).
    """
    return _finalise(problem, G, method=method, formulation=formulation, margin=margin,
                     max_pole_magnitude=max_pole_magnitude, iterations=iterations, t0=time.perf_counter(), tol=tol,
                     events=list(events), history=history)


def ltr_controller(structure, N, P_w) -> tuple:
    """(A_K, B_K, C_K, D_K) of the paper's compensator (eq. 17-19) with gains N, P_w.

    dz/dt = (P0 - P_w H0) z - N y, u_f = -H0 z in the convention u = C_K x_K + D_K y, dx_K/dt = A_K x_K + B_K y
    (`jflex.ControllerStructure.observer_canonical` is the same controller as a structure).

    Arguments:
        structure: the `CompensatorStructure`.
        N, P_w: the gains (p x r, p x m).

    Returns:
        (A_K, B_K, C_K, D_K) as numpy arrays.
    """
    H0, P0 = np.asarray(structure.H0()), np.asarray(structure.P0())
    N, P_w = np.asarray(N), np.asarray(P_w)
    return P0 - P_w @ H0, -N, -H0, np.zeros((H0.shape[0], N.shape[1]))


# --------------------------------------------------------------------------- methods


BARRIER_DEFAULTS = dict(mu0=1e-4, mu_factor=0.2, mu_final=1e-10, inner_tol=1e-9, max_inner=60,
                         max_iterations=1500, max_stages=200)

#: The runs of the default ``rho_continuation="portfolio"``, each from the same start: (continuation, mu0),
#: plain Newton at the problem's rho and the rho continuation, each at two barrier weights mu0 (times J0).
#: No run is best everywhere (`benchmarks/bench_optimisers.py` compares them): plain Newton at 1e-4 J0
#: reaches a given cost first; plain at 1e-2 J0 ends lowest on the paper problem (2, 2); the continuation
#: at 1e-4 J0 ends lowest on the model's own q2 = 0 problem (1, 3), at 1e-2 J0 on most random fast subsystems.
DEFAULT_PORTFOLIO = ((False, 1e-4), (False, 1e-2), (True, 1e-4), (True, 1e-2))


def _barrier_options(options):
    unknown = set(options) - set(BARRIER_DEFAULTS)
    if unknown:
        raise ValueError(f"unknown options for barrier-newton: {sorted(unknown)}")
    return {**BARRIER_DEFAULTS, **options}


_OPTAX_OPTIONS = ("mu0", "mu_factor", "mu_final", "steps_per_stage", "learning_rate")

#: The polishing run of `design_compensator` (``polish``): barrier Newton from the best end point, at the
#: small barrier weights only (mu0 1e-8 J, then the schedule's factor 0.2 down to mu_final 1e-10 J:
#: three stages), 300 iterations per stage.
POLISH_OPTIONS = dict(mu0=1e-8, max_inner=300, max_iterations=900)


#: The options Moerder-Calise takes through `design_compensator` (the others are its fields' defaults).
_MOERDER_CALISE_OPTIONS = ("max_iterations",)


def _check_options(method, options):
    known = {"barrier-newton": tuple(BARRIER_DEFAULTS), "lbfgs": _OPTAX_OPTIONS, "adam": _OPTAX_OPTIONS,
             "moerder-calise": _MOERDER_CALISE_OPTIONS}.get(method)
    if known is not None:
        unknown = set(options) - set(known)
        if unknown:
            raise ValueError(f"unknown options for {method}: {sorted(unknown)} (known: {sorted(known)})")


def preset(
    problem: LTRProblem,
    method: str = "barrier-newton",
    *,
    G0_given: bool = False,
    formulation: str = "margin",
    max_pole_magnitude: float | None = None,
    rho_continuation: bool | str | tuple[float, ...] | None = None,
    starts: int | None = None,
    start_seed: int = 0,
    polish: bool | None = None,
    active_set: bool | None = None,
    **options,
):
    """The solver (strategies around a solver) that `design_compensator`'s keyword arguments name.

    Arguments: as `design_compensator` (``G0_given``: whether a start is given; it changes the
    defaults). Returns the solver or strategy, e.g. for the default call
    ``ActiveSet(Polish(MultiStart(Portfolio((RhoContinuation(BarrierNewton(...), ()), ...)), 5), ...))``
    (`ActiveSet` only with a bound).
    """
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    if formulation not in FORMULATIONS:
        raise ValueError(f"formulation must be one of {FORMULATIONS}, got {formulation!r}")
    newton = method == "barrier-newton"
    if rho_continuation is None:
        rho_continuation = "portfolio" if newton and not G0_given else False
    if isinstance(rho_continuation, str) and rho_continuation != "portfolio":
        raise ValueError(
            f"rho_continuation must be a bool, 'portfolio' or a tuple of rho values, got {rho_continuation!r}")
    if rho_continuation is not False and not newton:
        raise ValueError(f"rho_continuation is implemented for method 'barrier-newton' only, not {method!r}")
    if starts is None:
        starts = DEFAULT_STARTS if newton and not G0_given else 1
    _check_start_count(starts)
    if polish is None:
        polish = newton and not G0_given
    if polish and not newton:
        raise ValueError(f"polish is implemented for method 'barrier-newton' only, not {method!r}")
    if active_set is None:
        active_set = newton and formulation == "margin" and max_pole_magnitude is not None
    if active_set and (not newton or formulation != "margin"):
        raise ValueError("active_set is implemented for method 'barrier-newton' on the margin formulation only, "
                         f"not {method!r} on {formulation!r}")
    if method == "moerder-calise" and formulation != "margin":
        raise ValueError("moerder-calise runs on the margin formulation only")
    _check_options(method, options)
    if newton:
        continued = () if rho_continuation is False else (
            "decades" if rho_continuation is True or isinstance(rho_continuation, str) else tuple(rho_continuation))
        if isinstance(rho_continuation, str):
            plans, keys = [], []
            for cont, mu0 in DEFAULT_PORTFOLIO:
                run = RhoContinuation(BarrierNewton(**{**BARRIER_DEFAULTS, **options, "mu0": options.get("mu0", mu0)}),
                                      continued if cont else ())
                key = (run.stages(problem), tuple(sorted(dataclass_items(run.solver))))
                if key not in keys:  # runs that became identical are run once
                    keys.append(key)
                    plans.append(run)
        else:
            plans = [RhoContinuation(BarrierNewton(**{**BARRIER_DEFAULTS, **options}), continued)]
    elif method in ("lbfgs", "adam"):
        plans = [getattr(OptaxSolver, method)(**options)]
    else:
        plans = [MoerderCalise(max_iterations=options.get("max_iterations", 2000))]
    solver = MultiStart(Portfolio(tuple(plans)) if len(plans) > 1 else plans[0], starts=starts, seed=start_seed)
    if polish:
        solver = Polish(solver, BarrierNewton(**{**BARRIER_DEFAULTS, **options, **POLISH_OPTIONS}))
    if active_set:
        solver = ActiveSet(solver)
    return solver


def dataclass_items(module) -> list:
    """(name, value) of a module's fields (for comparing solvers by their options)."""
    import dataclasses

    return [(f.name, getattr(module, f.name)) for f in dataclasses.fields(module) if f.name != "update"]


def design_compensator(
    problem: LTRProblem,
    solver=None,
    G0: Float[ArrayLike, "p q"] | None = None,
    *,
    method: str | None = None,
    formulation: str = "margin",
    margin: float = 0.01,
    max_pole_magnitude: float | None = None,
    tol: float = KKT_TOLERANCE,
    rho_continuation: bool | str | tuple[float, ...] | None = None,
    starts: int | None = None,
    start_seed: int = 0,
    polish: bool | None = None,
    active_set: bool | None = None,
    record_iterates: bool = False,
    constraints=None,
    **options,
) -> Design:
    """Design the fixed-order LTR compensator (paper Section 3).

    Arguments:
        problem: the `LTRProblem` of `ltr_problem`.
        solver: a solver or strategy object (`BarrierNewton`, `OptaxSolver`, `MoerderCalise`, or a
            strategy around one, e.g. ``MultiStart(Portfolio(...))``: run as it is; the keyword arguments
            below that build the run (method, rho_continuation, starts, start_seed, polish, active_set,
            options) are then not allowed), or None, or a method name (as ``method``).
        G0: a starting gain [N P_w]; it must satisfy the constraints (a
            ``ValueError`` otherwise). Default: `stabilising_start` from G = 0.
        method: the preset (`preset`) the keyword arguments build: "barrier-newton" (default: interior point with trust-region
            Newton steps on the exact Hessian), "lbfgs" (optax L-BFGS with a
            backtracking line search), "adam" (optax Adam) or "moerder-calise"
            (the fixed-point iteration of Moerder and Calise 1985).
        formulation: "margin" (canonical: min J s.t. alpha(A_c) <= -margin) or
            "shifted" (min J of the loop A_c + margin I, prescribed degree of
            stability; the reported ``cost`` is still the unshifted J).
        margin: the stability margin 0.01 (fast time scale), or the shift delta.
        max_pole_magnitude: optional bound on every closed-loop |lambda| (a
            bandwidth limit, see docs/compensator.md: without it the canonical problem
            can have no minimiser, its infimum reached as a compensator pole
            runs to -inf).
        tol: KKT tolerance (relative, 1e-6).
        rho_continuation: solve the problem first for larger control weights
            and warm-start each from the last (barrier-newton only): a tuple of
            rho values (decreasing, each above the problem's rho), True for
            1, 1e-1, ... (decades down to the problem's rho), False for none,
            or "portfolio": the runs of `DEFAULT_PORTFOLIO` from the same start
            (plain Newton and the decades, each at mu0 = 1e-4 J0 and at
            1e-2 J0), keeping the lowest J (every run's cost in
            ``history["runs"]``, and in ``message`` for one start). Default (None): "portfolio" when G0 is
            None and the method is barrier-newton, False otherwise. The runs
            end in different valleys (paper problem (2, 2), 16 starts: plain
            at 1e-2 J0 reaches J 14.50-15.07 from 9 of them, the continuation
            15.5-16.3 from 13) and plain Newton at 1e-4 J0 reaches a given
            cost first (`benchmarks/bench_optimisers.py`). With "portfolio",
            ``max_iterations`` applies to each run, ``iterations`` is their
            sum and the recorded iterates are those of all runs in order (the
            last one is the returned G only if the last run won).
            Each continuation stage runs at most ``CONTINUATION_STAGE_ITERATIONS``.
        starts: the number of starting points (multi-start): the start (G0,
            or the default start) and ``starts - 1`` seeded log-normal
            perturbations of it (`perturbed_starts`), each run with every run
            of the plan above, keeping the lowest J over all. Default (None):
            `DEFAULT_STARTS` (5) for barrier-newton when G0 is None, 1
            otherwise. From one start
            the lowest known minimum is often missed (paper problem (2, 2):
            the default start's four runs end at J 16.02 to 24.1, the best
            runs from its four perturbations at 15.99, 14.59, 14.57 and
            15.98); ``iterations`` sums
            all runs, ``history["runs"]`` lists each run's start and cost.
        start_seed: the seed of the perturbed starts.
        polish: barrier-newton only: after all runs, one more run from the
            best end point at the small barrier weights (`POLISH_OPTIONS`,
            which replace the call's mu0, max_inner and max_iterations for
            it), kept if its J is not higher. Default (None): True when G0 is
            None. With ``record_iterates`` its iterates are recorded even if
            it is not kept.
        active_set: barrier-newton, margin formulation only: a final phase
            that holds the constraints active at the end point (within 1e-2
            of their bound) as equalities and runs trust-region Newton on that
            face with the exact Hessian of the Lagrangian
            (`jflex.design.constraints.face_newton`, at most
            `jflex.design.constraints.ACTIVE_SET_MAX_ITERATIONS` iterations), in up
            to `ACTIVE_SET_ROUNDS` rounds: after a round that did not converge,
            a constraint whose multiplier ended negative on a nearly stationary
            face (`RELEASE_STATIONARITY`) is dropped, one that
            became active is added, a face whose trust region collapsed with
            nothing to change is restarted from its end point while each restart lowers
            its stationarity tenfold (a restart that ends less stationary is undone), and a margin
            eigenvalue about to coalesce
            with another (condition number above `DEFECTIVE_CONDITION`, where
            the face method stalls) is replaced by the pair's cluster
            constraints (`jflex.design.constraints.PAIR_CONSTRAINTS`), and likewise a
            bound eigenvalue by the largest pair's
            (`jflex.design.constraints.FAST_PAIR_CONSTRAINTS`); the result is kept if
            J is not higher. It reaches the KKT point that the
            interior point only approaches (paper problem, bound 1000: (2, 2)
            relative KKT residual 9e-5 -> 1.1e-7 in 3395 iterations; (1, 3)
            1.5e-2 -> 5.8e-8 in three rounds, the last on the pair's constraints).
            Default (None): True when ``max_pole_magnitude`` is given. Without
            the bound it is off: on the paper problem the margin's face holds
            no minimiser in the valley found (J falls while the gains and the
            fastest pole grow without bound; README).
        record_iterates: barrier-newton only: keep every iterate, as
            ``history["iterates"]``, a list of (seconds since the call began, G)
            (for time-to-target benchmarks; the costs are not evaluated during
            the run). The loop runs `HOST_LOOP_CHUNK` iterations per compiled
            call; each iterate gets its share of its chunk's wall time.
        constraints: the constraints as objects, in place of ``margin`` and ``max_pole_magnitude``: a
            `jflex.StabilityMargin` and optionally a `jflex.PoleBound`, e.g.
            ``(StabilityMargin(0.01), PoleBound(1000.0))``.
        options: method options (mu0, mu_factor, mu_final, inner_tol,
            max_inner, max_iterations for the interior point; steps_per_stage,
            learning_rate for optax; max_iterations for Moerder-Calise).

    Returns:
        A `jflex.Design` with its status ``result`` (`RESULTS`); ``converged`` is False (and
        ``message``, `design_message`, says why) unless a feasible KKT point within ``tol`` was reached
        with a cost that an independent solve confirms.
    """
    t0 = time.perf_counter()
    if not isinstance(problem, LTRProblem):
        hint = (" (an H2Problem or a Plant: use jflex.h2_design)" if type(problem).__name__ in ("H2Problem", "Plant")
                else " (build one with jflex.ltr_problem(A, B, C, K, obs_indices, rho))")
        raise ValueError(f"design_compensator needs an LTRProblem, got {type(problem).__name__}{hint}")
    margin, max_pole_magnitude = SpectralConstraints.from_options(constraints, margin, max_pole_magnitude, 0.01)
    margin = check_option("margin", margin, lower=0.0)
    tol = check_option("tol", tol, lower=0.0, strict_lower=True)
    if max_pole_magnitude is not None:
        max_pole_magnitude = check_option("max_pole_magnitude", max_pole_magnitude, lower=0.0, strict_lower=True)
    if isinstance(solver, str) or solver is None:
        if solver is not None and method is not None and solver != method:
            raise ValueError(f"two methods given: {solver!r} and method={method!r}")
        method = solver if method is None else method
    elif method is not None or options or any(
            x is not None for x in (rho_continuation, starts, polish, active_set)) or start_seed != 0:
        raise ValueError("a solver object is run as it is: method, rho_continuation, starts, start_seed, polish, "
                         "active_set and the method options go into the object")
    if solver is None or isinstance(solver, str):
        method = "barrier-newton" if method is None else method
        if record_iterates and method != "barrier-newton":
            raise ValueError(f"record_iterates is implemented for method 'barrier-newton' only, not {method!r}")
        solver = preset(problem, method, G0_given=G0 is not None, formulation=formulation,
                        max_pole_magnitude=max_pole_magnitude, rho_continuation=rho_continuation, starts=starts,
                        start_seed=start_seed, polish=polish, active_set=active_set, **options)
    else:
        if formulation not in FORMULATIONS:
            raise ValueError(f"formulation must be one of {FORMULATIONS}, got {formulation!r}")
        method = _method_name(solver)
    constraints = SpectralConstraints(margin, max_pole_magnitude)
    start_abscissa = -max(5 * margin, 0.05)  # of the default start (and of the perturbed starts)
    events = []
    if G0 is None:
        G0, ok = stabilising_start(problem, target_abscissa=start_abscissa)
        if not ok:
            raise RuntimeError("stabilising_start failed to find a gain with the required margin")
        events.append(("start", {}))
    else:
        G0 = _check_gain(problem, G0)
        ev = np.linalg.eigvals(np.asarray(closed_loop(problem, G0)))
        if not np.max(ev.real) < -margin:
            raise ValueError(
                f"G0 does not stabilise the augmented loop with margin {margin}: spectral abscissa {np.max(ev.real):.6g}"
            )
        if max_pole_magnitude is not None and not np.max(np.abs(ev)) < max_pole_magnitude:
            raise ValueError(f"G0 has a closed-loop pole of magnitude {np.max(np.abs(ev)):.6g} > {max_pole_magnitude}")
    iterates = []

    def record(began, Gs, ran):
        # A chunk's iterations run in one compiled call: its wall time is spread evenly over them.
        start, now = began - t0, time.perf_counter() - t0
        Gs = np.asarray(Gs)[np.asarray(ran)]
        for k, G in enumerate(Gs):
            iterates.append((start + (now - start) * (k + 1) / len(Gs), G))

    out = solver.solve(problem, jnp.asarray(G0), constraints, formulation, on_chunk=record if record_iterates else None)
    history = out.history
    if record_iterates:
        history = dict(_history_dict(history), iterates=iterates)
    runs = len(history.get("runs", ())) or 1 if isinstance(history, dict) else 1
    return _finalise(problem, out.G, method=method, formulation=formulation, margin=margin,
                     max_pole_magnitude=max_pole_magnitude, iterations=out.iterations, t0=t0, tol=tol,
                     events=events + list(out.events), history=history, runs=runs)
