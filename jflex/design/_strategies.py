"""Strategies: solvers that wrap solvers (after optimistix's ``BestSoFar``).

Each strategy is a frozen `eqx.Module` whose constants are its fields, with the solvers' method

    solve(problem, G0, constraints, formulation="margin", *, on_chunk=None) -> SolverOutcome

so that strategies nest: ``ActiveSet(Polish(MultiStart(Portfolio((...)))))`` is the default design of
`jflex.design_compensator`.

- `RhoContinuation`: the solver at larger control weights rho first, each warm-starting the next.
- `Portfolio`: several runs from the same start, the lowest J kept.
- `MultiStart`: the start and seeded log-normal perturbations of it (`jflex.design.perturbed_starts`),
  the lowest J kept.
- `Polish`: one more run from the end point with another solver (small barrier weights), kept if J is
  not higher.
- `ActiveSet`: Newton on the face of the active spectral constraints (`jflex.design.FaceNewton`) in
  rounds with the active set updated after each; reaches the KKT point the interior point only approaches.

The runs are compared on the objective they minimise (J of the shifted loop for "shifted") at feasible
end points (`jflex.design.SpectralConstraints.is_feasible`).
"""

from __future__ import annotations

import itertools
from typing import Any

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from ._active_set import FaceNewton, face_newton
from ._barrier_newton import BarrierNewton, _eigvals
from ._constraints import (CLUSTER_FORMS, CONSTRAINTS, DEFECTIVE_CONDITION, FAST_PAIR_CONSTRAINTS, SpectralConstraints,
                           is_closed_pair)
from ._iterate import AbstractDesignSolver, SolverOutcome
from ._ltr import closed_loop, ltr_cost, ltr_problem
from ._starts import START_SPREAD, _perturbations

#: Iteration budget of each intermediate stage of the rho continuation.
CONTINUATION_STAGE_ITERATIONS = 200
#: Rounds of the active-set phase (each a face run with the active set updated after the last).
ACTIVE_SET_ROUNDS = 6
#: The face stationarity below which a constraint with a negative multiplier is released.
RELEASE_STATIONARITY = 1e-4


def _objective_value(problem, G, constraints: SpectralConstraints, formulation: str) -> float:
    """J (of the shifted loop for "shifted") at a feasible G, else inf."""
    if not bool(constraints.is_feasible(_eigvals(closed_loop(problem, G))) & jnp.all(jnp.isfinite(G))):
        return np.inf
    shift = constraints.margin if formulation == "shifted" else 0.0
    return float(ltr_cost(problem, G, shift=shift, check=False))


def _history_dict(history):
    """A run's history as a dict (the list of an optax or Moerder-Calise run becomes its ``trace``)."""
    return history if isinstance(history, dict) else dict(trace=history)


def _describe(solver) -> dict:
    """A run's label in the tables (``rho_continuation`` and ``mu0`` for the interior point)."""
    inner = solver.solver if isinstance(solver, RhoContinuation) else solver
    if isinstance(inner, BarrierNewton):
        return dict(rho_continuation=isinstance(solver, RhoContinuation) and bool(solver.rhos), mu0=float(inner.mu0))
    return {}


def _method_name(solver) -> str:
    """The name of the innermost solver (a solver's ``name``) of a solver or strategy."""
    while not isinstance(solver, AbstractDesignSolver):
        inner = getattr(solver, "solver", None)
        if inner is None:
            inner = getattr(solver, "solvers", (None,))[0]
        if inner is None:
            return type(solver).__name__
        solver = inner
    return solver.name


def decades(problem) -> tuple[float, ...]:
    """1, 1e-1, ... down to the decade above the problem's rho (the default continuation)."""
    rho = float(problem.rho)
    return tuple(10.0**k for k in range(0, int(np.floor(np.log10(rho))) - 1, -1))


class RhoContinuation(eqx.Module):
    """``solver`` at the control weights ``rhos`` (each warm-starting the next), then at the problem's rho.

    Fields:
        solver: the inner solver (with a ``max_iterations`` field).
        rhos: the control weights (decreasing; those at or below the problem's rho are skipped), or
            "decades" (`decades`).
        stage_iterations: the iteration budget of each intermediate stage (at most the solver's).
    """

    solver: Any
    rhos: Any = "decades"
    stage_iterations: int = CONTINUATION_STAGE_ITERATIONS

    def __check_init__(self):
        if isinstance(self.rhos, str):
            if self.rhos != "decades":
                raise ValueError(f"rhos must be 'decades' or a tuple of rho values, got {self.rhos!r}")
        else:
            rhos = [float(r) for r in self.rhos]
            if any(not np.isfinite(r) or r <= 0 for r in rhos) or any(a <= b for a, b in zip(rhos, rhos[1:])):
                raise ValueError(f"rho_continuation must be positive and strictly decreasing, got {self.rhos!r}")

    def stages(self, problem) -> tuple[float, ...]:
        """The control weights of the intermediate stages (the problem's own rho excluded)."""
        rhos = decades(problem) if isinstance(self.rhos, str) else tuple(float(r) for r in self.rhos)
        rho = float(problem.rho)
        return tuple(r for r in rhos if r > rho * (1 + 1e-12))

    def solve(self, problem, G0, constraints, formulation="margin", *, on_chunk=None) -> SolverOutcome:
        stages, iterations = [], 0
        stage_solver = eqx.tree_at(lambda s: s.max_iterations, self.solver,
                                   min(self.solver.max_iterations, self.stage_iterations))
        for rho in self.stages(problem):
            stage_problem = ltr_problem(problem.A, problem.B, problem.C, problem.K_full, problem.structure.obs_indices,
                                        rho)
            out = stage_solver.solve(stage_problem, G0, constraints, formulation, on_chunk=on_chunk)
            G0 = out.G
            iterations += out.iterations
            stages.append(dict(rho=float(rho), cost=float(ltr_cost(stage_problem, G0, check=False)),
                               iterations=out.iterations))
        out = self.solver.solve(problem, G0, constraints, formulation, on_chunk=on_chunk)
        events = ((("continuation", dict(stages=stages)),) if stages else ()) + tuple(out.events)
        return SolverOutcome(out.G, iterations + out.iterations, out.result, events,
                             dict(_history_dict(out.history), continuation=stages), out.state)


def _best_of(problem, runs, constraints, formulation):
    costs = [_objective_value(problem, r.G, constraints, formulation) for r in runs]
    return costs, int(np.argmin(np.nan_to_num(costs, nan=np.inf)))


class Portfolio(eqx.Module):
    """The ``solvers`` from the same start, the lowest J kept (every run's cost in ``history["runs"]``).

    Fields:
        solvers: a tuple of solvers or strategies.
    """

    solvers: tuple

    def __check_init__(self):
        if not self.solvers:
            raise ValueError("a Portfolio needs at least one solver")

    def runs(self, problem, G0, constraints, formulation="margin", *, on_chunk=None):
        """Every run's `SolverOutcome`, in order."""
        return [s.solve(problem, G0, constraints, formulation, on_chunk=on_chunk) for s in self.solvers]

    def solve(self, problem, G0, constraints, formulation="margin", *, on_chunk=None) -> SolverOutcome:
        return MultiStart(self, starts=1).solve(problem, G0, constraints, formulation, on_chunk=on_chunk)


class MultiStart(eqx.Module):
    """The start and ``starts - 1`` seeded log-normal perturbations of it, each run by ``solver``, the lowest
    J kept over all runs.

    Each perturbation G0 * exp(spread * N(0, 1)) (numpy's ``default_rng(seed)``) is re-stabilised
    (`jflex.design.stabilising_start`) to an abscissa below ``-max(5 margin, 0.05)`` (and inside the pole
    bound); at most 4 ``starts`` are tried, one at a time after the runs from the starts before.

    Fields:
        solver: a solver or strategy (a `Portfolio`: each of its runs from each start).
        starts: the number of starting points (>= 1).
        seed: the seed of the perturbations.
        spread: standard deviation of log |G| of the perturbations.
    """

    solver: Any
    starts: int = 5
    seed: int = 0
    spread: float = START_SPREAD

    def __check_init__(self):
        n = self.starts
        if not (isinstance(n, (int, np.integer)) and not isinstance(n, bool) and n >= 1):
            raise ValueError(f"starts must be an integer >= 1, got {n!r}")

    def solve(self, problem, G0, constraints, formulation="margin", *, on_chunk=None) -> SolverOutcome:
        n = int(self.starts)
        target = -max(5 * constraints.margin, 0.05)
        found = _perturbations(problem, G0, 4 * n, seed=self.seed, spread=self.spread, target_abscissa=target,
                               max_pole_magnitude=constraints.max_pole_magnitude)
        solvers = self.solver.solvers if isinstance(self.solver, Portfolio) else (self.solver,)
        runs, labels, n_started = [], [], 0
        for i, S in enumerate(itertools.islice(itertools.chain([G0], found), n)):
            S = jnp.asarray(S)
            n_started += 1
            for s in solvers:
                runs.append(s.solve(problem, S, constraints, formulation, on_chunk=on_chunk))
                labels.append(dict(start=i, method=_method_name(s), **_describe(s)))
        costs, best = _best_of(problem, runs, constraints, formulation)
        events, history = [], runs[best].history
        if n_started < n:
            events.append(("missing_starts", dict(found=n_started - 1, wanted=n - 1)))
        if len(runs) > 1:
            events.append(("best_of", dict(runs=labels, costs=[float(c) for c in costs], best=best, starts=n_started,
                                           per_start=len(solvers), seed=self.seed)))
            table = [dict(start=lab["start"], cost=c, iterations=r.iterations,
                          **{k: v for k, v in lab.items() if k in ("rho_continuation", "mu0")})
                     for lab, r, c in zip(labels, runs, costs)]
            history = dict(_history_dict(history), runs=table, best_run=best)
        events.extend(runs[best].events)
        return SolverOutcome(runs[best].G, sum(r.iterations for r in runs), runs[best].result, tuple(events), history,
                             runs[best].state)


class Polish(eqx.Module):
    """``solver`` run, then ``polisher`` from its end point (if feasible), kept if J is not higher.

    Fields:
        solver: the solver or strategy whose end point is polished.
        polisher: the polishing solver (the default design: `BarrierNewton` at the small barrier weights,
            `jflex.design.solvers.POLISH_OPTIONS`).
    """

    solver: Any
    polisher: Any

    def solve(self, problem, G0, constraints, formulation="margin", *, on_chunk=None) -> SolverOutcome:
        out = self.solver.solve(problem, G0, constraints, formulation, on_chunk=on_chunk)
        before = _objective_value(problem, out.G, constraints, formulation)
        if not np.isfinite(before):
            return out
        pol = self.polisher.solve(problem, out.G, constraints, formulation, on_chunk=on_chunk)
        shift = constraints.margin if formulation == "shifted" else 0.0
        after = float(ltr_cost(problem, pol.G, shift=shift, check=False))
        kept = bool(np.isfinite(after) and after <= before)
        p = self.polisher
        event = ("polish", dict(iterations=pol.iterations, mu0=float(getattr(p, "mu0", np.nan)),
                                max_inner=getattr(p, "max_inner", None), cost_before=float(before), cost_after=after,
                                kept=kept, events=tuple(pol.events)))
        history = dict(_history_dict(out.history),
                       polish=dict(cost_before=before, cost_after=after, iterations=pol.iterations, kept=kept))
        return SolverOutcome(pol.G if kept else out.G, out.iterations + pol.iterations, pol.result if kept else out.result,
                             tuple(out.events) + (event,), history, pol.state if kept else out.state)


class ActiveSet(eqx.Module):
    """``solver`` run, then the active-set phase from its end point (margin formulation).

    The constraints within ``active_tol`` of their bound (`jflex.design.SpectralConstraints.near_active`)
    are held as equalities by ``face`` (`jflex.design.FaceNewton`), in up to ``rounds`` rounds: after a
    round that did not converge, a constraint whose multiplier ended negative on a nearly stationary face
    (stationarity <= ``release_stationarity``) is dropped, one that became active is added, a face whose
    trust region collapsed with nothing to change is restarted from its end point while each restart
    lowers its stationarity tenfold, and an eigenvalue about to coalesce with another (condition number
    above ``defective_condition``, and the two a conjugate or a real pair) is replaced by its pair's
    cluster constraints. The face's end point is kept if J is not higher.

    Fields:
        solver: the solver or strategy before the phase.
        face: the face solver.
        rounds, release_stationarity, defective_condition, active_tol: as above.
    """

    solver: Any
    face: FaceNewton = eqx.field(default_factory=FaceNewton)
    rounds: int = ACTIVE_SET_ROUNDS
    release_stationarity: float = RELEASE_STATIONARITY
    defective_condition: float = DEFECTIVE_CONDITION
    active_tol: float = 1e-2

    def __check_init__(self):
        if not self.rounds >= 1:
            raise ValueError(f"rounds must be >= 1, got {self.rounds}")

    def solve(self, problem, G0, constraints, formulation="margin", *, on_chunk=None) -> SolverOutcome:
        if formulation != "margin":
            raise ValueError("the active-set phase runs on the margin formulation only")
        out = self.solver.solve(problem, G0, constraints, formulation, on_chunk=on_chunk)
        if not np.isfinite(_objective_value(problem, out.G, constraints, formulation)):
            return out
        G, its, record = self.phase(problem, out.G, constraints)
        history = dict(_history_dict(out.history), active_set=record)
        return SolverOutcome(G, out.iterations + its, out.result, tuple(out.events) + (("active_set", record),),
                             history, out.state)

    def _near(self, problem, G, constraints):
        return constraints.near_active(problem, G, self.active_tol, self.defective_condition)

    def phase(self, problem, G, constraints: SpectralConstraints):
        """The active-set phase from G: (G, iterations, record). G is the face's end point if J is not higher."""
        margin, bound = constraints.margin, constraints.max_pole_magnitude
        active = tuple(name for name, _, _ in self._near(problem, G, constraints))
        if not active:
            return G, 0, dict(rounds=[], active_tol=self.active_tol)
        cost_before = float(ltr_cost(problem, G, check=False))
        rounds, point, iterations, restarted = [], G, 0, np.inf
        for _ in range(self.rounds):
            try:
                face = face_newton(problem, point, margin=margin, max_pole_magnitude=bound, active=active,
                                   max_iterations=self.face.max_iterations, tol=self.face.tol)
            except ValueError as err:  # a pair that is no conjugate or real pair: no cluster to hold
                rounds.append(dict(active=list(active), error=str(err)))
                break
            iterations += face.iterations
            rounds.append(dict(active=list(active), cost=face.cost, stationarity=face.stationarity,
                               multipliers=face.multipliers, iterations=face.iterations, stalled=face.stalled,
                               eigenvalue_condition=face.eigenvalue_condition, wall_time_s=face.wall_time_s,
                               face_tolerance=self.face.tol, defective_condition=self.defective_condition))
            if face.stationarity > restarted:
                # A restart that ended less stationary than the run it restarted: that run's end point stands.
                rounds[-1]["reverted"] = True
                break
            point = face.G
            if face.converged:
                break
            # A constraint held on one eigenvalue this round keeps that form unless switched here, one held on
            # its pair keeps that form.
            near = {name for name, _, _ in self._near(problem, point, constraints)}
            # Least-squares multipliers away from stationarity swing in sign (paper problem (2, 2): -26 to +18
            # during the descent); a constraint is released only where the face is nearly stationary.
            released = face.stationarity <= self.release_stationarity
            keep = {name for name in active if face.multipliers[name] >= 0 or not released}
            ev = np.asarray(_eigvals(closed_loop(problem, point)))
            for single, cluster in CLUSTER_FORMS:
                if single in active:
                    near -= set(cluster)  # switched below, if at all
                if set(cluster) & set(active):
                    near.discard(single)
                # (only where its eigenvalue and the next are a pair: an ill-conditioned eigenvalue with no
                # partner near it keeps its single form, and the face is restarted below)
                pair_kind = "fast" if cluster == FAST_PAIR_CONSTRAINTS else "slow"
                if (face.stalled and single in active
                        and face.eigenvalue_condition[single] > self.defective_condition
                        and is_closed_pair(ev, pair_kind)):
                    keep = (keep - {single}) | set(cluster)
                    near.discard(single)  # held by its cluster from now on, though still near its bound
            keep |= near
            new = tuple(name for name in CONSTRAINTS if name in keep)
            if not new:
                break
            if new == active:
                # A collapsed trust region on an unchanged face: restart it from the end point (the collapse
                # can come from a run of rejected steps that a fresh radius gets past) while each restart
                # lowers the stationarity tenfold, else stop.
                if not face.stalled or face.stationarity > 0.1 * restarted:
                    break
                restarted = face.stationarity
            else:
                restarted = np.inf
            active = new
        cost_after = float(ltr_cost(problem, point, check=False))
        kept = bool(np.isfinite(cost_after) and cost_after <= cost_before * (1 + 1e-12))
        record = dict(rounds=rounds, cost_before=cost_before, cost_after=cost_after, kept=kept)
        return (point if kept else G), iterations, record
