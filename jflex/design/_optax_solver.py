"""optax transformations as compensator solvers, on the barrier function phi_mu of the interior point.

`OptaxSolver` minimises phi_mu(G) = J(G) + mu B(G) (`jflex.design.BarrierNewton`'s function; inf where
a constraint is violated, such steps rejected) for a decreasing sequence of mu, in coordinates relative
to the start (x = G / scale), with optax's L-BFGS (backtracking line search) or Adam: a cross-check of the
Newton method, not a replacement.
"""

from __future__ import annotations

from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax

from ._barrier_newton import Objective, barrier_objective
from ._constraints import SpectralConstraints
from ._iterate import AbstractDesignSolver, SolverOutcome
from ._ltr import ltr_cost

#: The optimisers `OptaxSolver` knows by name.
OPTAX_OPTIMISERS = ("lbfgs", "adam")


def _optax_parts(obj, scale, mu, formulation, margin, max_pole_magnitude, which, learning_rate):
    if which == "lbfgs":
        opt = optax.lbfgs(memory_size=20, linesearch=optax.scale_by_backtracking_linesearch(
            max_backtracking_steps=40, store_grad=True))
    else:
        opt = optax.adam(learning_rate)
    f = lambda x: barrier_objective(obj, x * scale, mu, formulation, margin, max_pole_magnitude)
    return opt, f


@eqx.filter_jit
def _optax_init(obj, x, scale, mu, formulation, margin, max_pole_magnitude, which, learning_rate):
    opt, f = _optax_parts(obj, scale, mu, formulation, margin, max_pole_magnitude, which, learning_rate)
    return opt.init(x), f(x)


@eqx.filter_jit
def _optax_step(obj, x, state, fx, scale, mu, formulation, margin, max_pole_magnitude, which, learning_rate):
    """One optimiser step on phi_mu(x * scale); a step to a non-finite value (destabilising) is rejected."""
    opt, f = _optax_parts(obj, scale, mu, formulation, margin, max_pole_magnitude, which, learning_rate)
    if which == "lbfgs":
        value, grad = optax.value_and_grad_from_state(f)(x, state=state)
        updates, state = opt.update(grad, state, x, value=value, grad=grad, value_fn=f)
    else:
        value, grad = jax.value_and_grad(f)(x)
        updates, state = opt.update(grad, state, x)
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
    """optax L-BFGS or Adam on phi_mu, one barrier stage per `step` (module docstring).

    Fields:
        optimiser: "lbfgs" (memory 20, backtracking line search) or "adam".
        mu0: the first barrier weight relative to J at the start.
        mu_factor: the factor of each barrier update.
        mu_final: the run ends when mu mu_factor < mu_final |phi|.
        steps_per_stage: optimiser steps per barrier weight (None: 200 for L-BFGS, 500 for Adam).
        learning_rate: Adam's.
    """

    optimiser: str = "lbfgs"
    mu0: float = 1e-2
    mu_factor: float = 0.2
    mu_final: float = 1e-10
    steps_per_stage: int | None = None
    learning_rate: float = 1e-3
    driver: ClassVar[str] = "host"

    def __check_init__(self):
        if self.optimiser not in OPTAX_OPTIMISERS:
            raise ValueError(f"optimiser must be one of {OPTAX_OPTIMISERS}, got {self.optimiser!r}")
        if self.steps_per_stage is not None and not self.steps_per_stage >= 1:
            raise ValueError(f"steps_per_stage must be >= 1, got {self.steps_per_stage}")

    @property
    def name(self) -> str:
        return self.optimiser

    @property
    def steps(self) -> int:
        return self.steps_per_stage or (200 if self.optimiser == "lbfgs" else 500)

    def init(self, objective, G0):
        mu = self.mu0 * float(ltr_cost(objective.obj.problem, G0, check=False))
        return _OptaxState(G0 / objective.scale, jnp.asarray(jnp.inf), mu, 0, [], False)

    def step(self, objective, st):
        c = objective.constraints
        args = (objective.scale, jnp.asarray(st.mu), objective.formulation, c.margin, c.max_pole_magnitude,
                self.optimiser, self.learning_rate)
        x = st.x
        state, fx = _optax_init(objective.obj, x, *args)
        for _ in range(self.steps):
            x, state, fx = _optax_step(objective.obj, x, state, fx, *args)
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
