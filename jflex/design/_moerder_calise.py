"""The Moerder-Calise (1985) fixed-point iteration on J (paper Section 3, eq. 22c), as a solver.

    G <- G + t (G_MC(G) - G),   G_MC = R^-1 B~^T S L C~^T (C~ L C~^T)^-1,

the gain that solves eq. (22c) for S, L frozen at G, with t halved from 1 until the loop meets its
spectral constraints (`jflex.design.SpectralConstraints.is_feasible`) and J decreases. `MoerderCalise` is
the solver (host-driven: each step's backtracking is decided on the host); `moerder_calise` and
`moerder_calise_fixed_point_test` are the functions of the earlier interface.
"""

from __future__ import annotations

from typing import ClassVar

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from ._constraints import SpectralConstraints
from ._iterate import AbstractDesignSolver, SolverOutcome
from ._ltr import LTRProblem, _check_gain, closed_loop, ltr_cost, moerder_calise_gain


@eqx.filter_jit
def _mc_direction(problem, G):
    """G_MC(G) - G, the Moerder-Calise step (compiled once per shape, not once per problem)."""
    return moerder_calise_gain(problem, G) - G


@eqx.filter_jit
def _mc_feasible(problem, G, constraints):
    """The constraints' feasibility test at G."""
    return constraints.is_feasible(jnp.linalg.eigvals(closed_loop(problem, G)))


@eqx.filter_jit
def _mc_cost(problem, G):
    return ltr_cost(problem, G, check=False)


class MCObjective(eqx.Module):
    """J of one problem under its spectral constraints."""

    problem: LTRProblem
    constraints: SpectralConstraints


class _MCState(eqx.Module):
    G: Array
    J: float
    k: int
    history: list
    done: bool


class MoerderCalise(AbstractDesignSolver):
    """The safeguarded Moerder-Calise iteration (module docstring).

    Fields:
        max_iterations: iteration limit (>= 0).
        tol: stop when the relative decrease of J falls below it.
        min_step: the smallest step length t tried.
    """

    max_iterations: int = 2000
    tol: float = 1e-12
    min_step: float = 1e-12
    driver: ClassVar[str] = "host"
    name: ClassVar[str] = "moerder-calise"

    def __check_init__(self):
        if not self.max_iterations >= 0:
            raise ValueError(f"max_iterations must be >= 0, got {self.max_iterations}")

    def init(self, objective, G0):
        J = float(_mc_cost(objective.problem, G0))
        return _MCState(G0, J, 0, [J], False)

    def step(self, objective, st):
        problem, constraints = objective.problem, objective.constraints
        G, J = st.G, st.J
        D = _mc_direction(problem, G)
        t, accepted = 1.0, False
        while t > self.min_step:
            Gn = G + t * D
            if bool(_mc_feasible(problem, Gn, constraints)):
                Jn = float(_mc_cost(problem, Gn))
                if np.isfinite(Jn) and 0 < Jn < J:
                    accepted = True
                    break
            t *= 0.5
        if not accepted:
            return _MCState(G, J, st.k + 1, st.history, True)
        rel = (J - Jn) / J
        return _MCState(Gn, Jn, st.k + 1, st.history + [Jn], rel < self.tol)

    def terminate(self, objective, st):
        return st.done or st.k >= self.max_iterations

    def postprocess(self, objective, st):
        result = "successful" if st.done else "max_steps_reached"
        return SolverOutcome(G=st.G, iterations=st.k, result=result, history=st.history, state=st)

    def objective(self, problem, G0, constraints, formulation="margin"):
        if formulation != "margin":
            raise ValueError("moerder-calise runs on the margin formulation only")
        return MCObjective(problem, constraints)


def moerder_calise(
    problem: LTRProblem,
    G0: Float[ArrayLike, "p q"],
    *,
    margin: float = 0.01,
    max_pole_magnitude: float | None = None,
    max_iterations: int = 2000,
    tol: float = 1e-12,
) -> tuple[Float[Array, "p q"], int, list]:
    """The Moerder-Calise (1985) fixed-point iteration on J, with a feasibility-keeping step (`MoerderCalise`).

    Arguments:
        problem: the `LTRProblem`.
        G0: a feasible start.
        margin, max_pole_magnitude: the spectral constraints kept by every step.
        max_iterations, tol: as `MoerderCalise`.

    Returns:
        (G, iterations, history of J).
    """
    G = _check_gain(problem, G0)
    out = MoerderCalise(max_iterations=max_iterations, tol=tol).solve(
        problem, G, SpectralConstraints(margin, max_pole_magnitude))
    return out.G, out.iterations, out.history


def moerder_calise_fixed_point_test(
    problem: LTRProblem, G: Float[ArrayLike, "p q"], *, margin: float = 0.01, max_pole_magnitude: float | None = None
) -> float:
    """Relative change of J after one safeguarded Moerder-Calise step from G.

    At a stationary point the Moerder-Calise gain equals G and J does not move;
    at a KKT point on the margin (or on the pole-magnitude bound, if given)
    the step is blocked by the constraint. A value below 1e-6 says that G is a
    fixed point of the iteration (issue 5).
    """
    G = _check_gain(problem, G)
    J0 = float(ltr_cost(problem, G, check=False))
    _, _, history = moerder_calise(problem, G, margin=margin, max_pole_magnitude=max_pole_magnitude,
                                   max_iterations=1)
    return abs(history[-1] - J0) / J0
