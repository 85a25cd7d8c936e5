"""One interface for the compensator solvers and one driver (after optimistix's ``_iterate.py``).

A solver is a frozen `eqx.Module` whose fields are its options (validated in ``__check_init__``) with

    init(objective, G0) -> state
    step(objective, state) -> state
    terminate(objective, state) -> bool (array)
    postprocess(objective, state) -> `SolverOutcome`

and a class attribute ``driver`` that says how `iterative_solve` runs it: ``"while"`` (the whole loop in
one compiled `lax.while_loop`), ``"chunks"`` (compiled chunks of `HOST_LOOP_CHUNK` iterations driven from
Python, so that the iterates can be timed and a new problem of the same shapes does not recompile) or
``"host"`` (a Python loop of steps, each compiled or not: the solvers whose step needs host decisions).
A compiled loop may stop to let the host finish what it left out of the compiled program (the rare
Kronecker fallback of the derivatives, see `jflex.design.BarrierNewton`): ``resume(objective, state)``
returns the state to go on from, or None where the run is over; `loop` (inside jit or vmap, no host)
runs the solver's ``self_contained()`` form instead.
The objective is a pytree the solver knows how to read (the problem, the constraints, the barrier weight).
"""

from __future__ import annotations

import time
from typing import Any, ClassVar

import equinox as eqx
import jax

#: Iterations per compiled call of the ``"chunks"`` driver.
HOST_LOOP_CHUNK = 32


class SolverOutcome(eqx.Module):
    """What one solver run returns.

    Attributes:
        G: the end point.
        iterations: iterations made.
        result: why it stopped, a name of `jflex.design.solvers.RUN_RESULTS`.
        events: what it did, as (kind, dict) pairs for `jflex.design.solvers.design_message`.
        history: solver dependent (a dict, or a list of costs).
        state: the final state.
    """

    G: Any
    iterations: int
    result: str = "successful"
    events: tuple = ()
    history: Any = None
    state: Any = None


class AbstractDesignSolver(eqx.Module):
    """The interface of the compensator solvers (module docstring).

    A solver also says what it minimises: ``objective(problem, G0, constraints, formulation)`` builds
    its objective, and `solve` runs it with `iterative_solve`; ``name`` labels its runs.
    """

    driver: ClassVar[str] = "while"
    name: ClassVar[str] = "solver"

    def objective(self, problem, G0, constraints, formulation: str = "margin"):
        raise NotImplementedError

    def solve(self, problem, G0, constraints, formulation: str = "margin", *, on_chunk=None) -> SolverOutcome:
        """One run on ``problem`` from G0 under ``constraints`` (`jflex.design.SpectralConstraints`)."""
        return iterative_solve(self, self.objective(problem, G0, constraints, formulation), G0, on_chunk=on_chunk)

    def init(self, objective, G0):
        raise NotImplementedError

    def step(self, objective, state):
        raise NotImplementedError

    def terminate(self, objective, state):
        raise NotImplementedError

    def postprocess(self, objective, state) -> SolverOutcome:
        raise NotImplementedError

    def is_iteration(self, objective, state):
        """Whether the step from ``state`` is an iteration (recorded as an iterate); a solver whose first step
        only evaluates its start says False there."""
        return True

    def resume(self, objective, state):
        """Where the compiled loop stopped for the host (module docstring): the state to go on from; None
        where the run is over (the default: no solver stops for the host unless it says so)."""
        return None

    def self_contained(self) -> AbstractDesignSolver:
        """The solver as it runs without a host (`loop`): one that never needs `resume`."""
        return self

    def compiled(self) -> AbstractDesignSolver:
        """The solver as the compiled drivers see it (e.g. an iteration limit made an array, so that a new
        limit does not recompile)."""
        return self


def _while_loop(solver, objective, st):
    return jax.lax.while_loop(lambda st: ~solver.terminate(objective, st),
                              lambda st: solver.step(objective, st), st)


def loop(solver: AbstractDesignSolver, objective, G0):
    """The solver's loop as a `lax.while_loop` (inside jit, vmap or `lax.map`): the final state of its
    ``self_contained()`` form."""
    solver = solver.self_contained()
    return _while_loop(solver, objective, solver.init(objective, G0))


@eqx.filter_jit
def _init(solver, objective, G0):
    return solver.init(objective, G0)


@eqx.filter_jit
def _while(solver, objective, st):
    return _while_loop(solver, objective, st)


@eqx.filter_jit
def _chunks_init(solver, objective, G0):
    st = solver.init(objective, G0)
    return st, ~solver.terminate(objective, st)


@eqx.filter_jit
def _chunk(solver, objective, st, chunk):
    """Up to ``chunk`` iterations in one compiled call; returns (state, go on, iterates, which ran)."""

    def one(st, _):
        go = ~solver.terminate(objective, st)
        counted = go & solver.is_iteration(objective, st)
        st = jax.lax.cond(go, lambda s: solver.step(objective, s), lambda s: s, st)
        return st, (st.G, counted)

    st, (Gs, ran) = jax.lax.scan(one, st, None, length=chunk)
    return st, ~solver.terminate(objective, st), Gs, ran


def iterative_solve(solver: AbstractDesignSolver, objective, G0, *, on_chunk=None, chunk: int = HOST_LOOP_CHUNK,
                    postprocess: bool = True):
    """Run ``solver`` on ``objective`` from G0 with the solver's driver.

    Arguments:
        solver: an `AbstractDesignSolver`.
        objective: what the solver minimises (its own type: a pytree, arrays traced).
        G0: the start.
        on_chunk: ``"chunks"`` driver only: called after every compiled call with the
            ``time.perf_counter()`` at which it began, the chunk's iterates (chunk, p, q) and a mask of the
            iterations that ran.
        chunk: iterations per compiled call of the ``"chunks"`` driver.
        postprocess: return the solver's `SolverOutcome` (else the final state).

    Returns:
        A `SolverOutcome` (or the final state).
    """
    compiled = solver.compiled()
    if solver.driver == "while":
        st = _init(compiled, objective, G0)
        while st is not None:
            last = st = _while(compiled, objective, st)
            st = compiled.resume(objective, st)
        st = last
    elif solver.driver == "chunks":
        st, go = _chunks_init(compiled, objective, G0)
        while st is not None:
            while bool(go):
                began = time.perf_counter()
                st, go, Gs, ran = _chunk(compiled, objective, st, chunk)
                if on_chunk is not None:
                    on_chunk(began, Gs, ran)
            last, st = st, compiled.resume(objective, st)
            go = True
        st = last
    elif solver.driver == "host":
        st = solver.init(objective, G0)
        while not bool(solver.terminate(objective, st)):
            st = solver.step(objective, st)
    else:
        raise ValueError(f"unknown driver {solver.driver!r}")
    return solver.postprocess(objective, st) if postprocess else st
