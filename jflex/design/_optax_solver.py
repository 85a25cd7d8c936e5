"""optax transformations as compensator solvers, on the barrier function phi_mu of the interior point.

`OptaxSolver` minimises phi_mu(G) = J(G) + mu B(G) (`jflex.design.BarrierNewton`'s function; inf where
a constraint is violated, such steps rejected) for a decreasing sequence of mu, in coordinates relative
to the start (x = G / scale), with the `optax.GradientTransformation` it holds (`OptaxSolver.lbfgs`:
L-BFGS with a backtracking line search; `OptaxSolver.adam`: Adam; or any other): a cross-check of the
Newton method, not a replacement.
"""

from __future__ import annotations

from typing import Any, ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax

from ._barrier_newton import Objective, barrier_objective
from ._constraints import SpectralConstraints
from ._iterate import AbstractDesignSolver, SolverOutcome
from ._optax_minimiser import set_learning_rate
from ._ltr import ltr_cost

#: The presets of `OptaxSolver` (``method=`` of `jflex.design_compensator`).
OPTAX_OPTIMISERS = ("lbfgs", "adam")

#: The L-BFGS of `OptaxSolver.lbfgs`: memory 20, backtracking line search (one instance, so that a jitted step
#: compiles once per problem shape).
BARRIER_LBFGS = optax.lbfgs(memory_size=20, linesearch=optax.scale_by_backtracking_linesearch(
    max_backtracking_steps=40, store_grad=True))
#: The Adam of `OptaxSolver.adam`, its learning rate a hyperparameter set in the state.
BARRIER_ADAM = optax.inject_hyperparams(optax.adam)(learning_rate=1e-3)


def _phi(obj, scale, mu, formulation, margin, max_pole_magnitude):
    return lambda x: barrier_objective(obj, x * scale, mu, formulation, margin, max_pole_magnitude)


@eqx.filter_jit
def _optax_init(transform, obj, x, scale, mu, formulation, margin, max_pole_magnitude, learning_rate):
    state = set_learning_rate(transform.init(x), learning_rate)
    return state, _phi(obj, scale, mu, formulation, margin, max_pole_magnitude)(x)


@eqx.filter_jit
def _optax_step(transform, obj, x, state, fx, scale, mu, formulation, margin, max_pole_magnitude):
    """One optimiser step on phi_mu(x * scale); a step to a non-finite value (destabilising) is rejected."""
    f = _phi(obj, scale, mu, formulation, margin, max_pole_magnitude)
    if optax.tree_utils.tree_get(state, "value", default=None) is not None:  # a line search keeps F and grad
        value, grad = optax.value_and_grad_from_state(f)(x, state=state)
    else:
        value, grad = jax.value_and_grad(f)(x)
    updates, state = transform.update(grad, state, x, value=value, grad=grad, value_fn=f)
    x_new = optax.apply_updates(x, updates)
    f_new = f(x_new)
    ok = jnp.isfinite(f_new) & jnp.all(jnp.isfinite(x_new))
    return jnp.where(ok, x_new, x), state, jnp.where(ok, f_new, fx)


class OptaxObjective(eqx.Module):
    obj: Objective
    scale: jax.Array
    formulation: str = eqx.field(static=True)
    constraints: SpectralConstraints


class _OptaxState(eqx.Module):
    x: jax.Array
    fx: jax.Array
    mu: float
    iterations: int
    history: list
    done: bool


class OptaxSolver(AbstractDesignSolver):
    """An optax transformation on phi_mu, one barrier stage per `step` (module docstring).

    Fields:
        transform: the `optax.GradientTransformation` (`OptaxSolver.lbfgs`, `OptaxSolver.adam`, or any).
        label: its name in the design's record (``method``).
        mu0: the first barrier weight relative to J at the start.
        mu_factor: the factor of each barrier update.
        mu_final: the run ends when mu mu_factor < mu_final |phi|.
        steps_per_stage: optimiser steps per barrier weight.
        learning_rate: the step of a transformation whose learning rate is a hyperparameter
            (`optax.inject_hyperparams`; None: its own).
    """

    transform: Any = eqx.field(static=True, default=BARRIER_LBFGS)
    label: str = eqx.field(static=True, default="lbfgs")
    mu0: float = 1e-2
    mu_factor: float = 0.2
    mu_final: float = 1e-10
    steps_per_stage: int = 200
    learning_rate: float | None = None
    driver: ClassVar[str] = "host"

    def __check_init__(self):
        if not isinstance(self.transform, optax.GradientTransformation):
            raise ValueError(f"transform must be an optax.GradientTransformation, got {type(self.transform).__name__}")
        if not self.steps_per_stage >= 1:
            raise ValueError(f"steps_per_stage must be >= 1, got {self.steps_per_stage}")

    @classmethod
    def lbfgs(cls, *, steps_per_stage: int | None = None, **fields) -> "OptaxSolver":
        """L-BFGS (`BARRIER_LBFGS`), 200 steps per barrier stage by default."""
        return cls(BARRIER_LBFGS, "lbfgs", steps_per_stage=steps_per_stage or 200, **fields)

    @classmethod
    def adam(cls, learning_rate: float = 1e-3, *, steps_per_stage: int | None = None, **fields) -> "OptaxSolver":
        """Adam (`BARRIER_ADAM`) with ``learning_rate``, 500 steps per barrier stage by default."""
        return cls(BARRIER_ADAM, "adam", steps_per_stage=steps_per_stage or 500, learning_rate=learning_rate,
                   **fields)

    @property
    def name(self) -> str:
        return self.label

    @property
    def steps(self) -> int:
        return self.steps_per_stage

    def init(self, objective, G0):
        mu = self.mu0 * float(ltr_cost(objective.obj.problem, G0, check=False))
        return _OptaxState(G0 / objective.scale, jnp.asarray(jnp.inf), mu, 0, [], False)

    def step(self, objective, st):
        c = objective.constraints
        args = (objective.scale, jnp.asarray(st.mu), objective.formulation, c.margin, c.max_pole_magnitude)
        x = st.x
        state, fx = _optax_init(self.transform, objective.obj, x, *args, self.learning_rate)
        for _ in range(self.steps):
            x, state, fx = _optax_step(self.transform, objective.obj, x, state, fx, *args)
        history = st.history + [(float(st.mu), float(fx))]
        done = st.mu * self.mu_factor < self.mu_final * abs(float(fx)) or not np.isfinite(float(fx))
        return _OptaxState(x, fx, st.mu if done else st.mu * self.mu_factor, st.iterations + self.steps, history,
                           done)

    def terminate(self, objective, st):
        return st.done

    def postprocess(self, objective, st):
        result = "successful" if np.isfinite(float(st.fx)) else "nonfinite"
        return SolverOutcome(G=st.x * objective.scale, iterations=st.iterations, result=result, history=st.history,
                             state=st)

    def objective(self, problem, G0, constraints, formulation="margin"):
        scale = jnp.abs(G0) + 1e-3 * jnp.max(jnp.abs(G0))
        return OptaxObjective(Objective(problem, G0), scale, formulation, constraints)
