"""Any optax transformation as a solver of a smooth objective, behind the design solvers' interface.

`OptaxMinimiser` minimises F(x) for an objective that is a callable pytree, ``objective(x) -> (F, aux)``
(differentiated by `jax.value_and_grad`), with an `optax.GradientTransformation` it holds (L-BFGS with its
line search, Adam, or any other), keeping the best iterate (as optimistix's ``BestSoFar`` does). It is the
solver of `jflex.tune` (F a cost of the nonlinear sampled-data simulation), run by the same driver as the
compensator solvers (`jflex.design.iterative_solve`, ``driver = "host"``: a Python loop of compiled steps,
which checks every step for a non-finite cost).

A step to a non-finite F or gradient (for a simulation cost: a step out of the region where the loop can be
simulated) is not accepted: with a transformation whose learning rate is a hyperparameter
(`optax.inject_hyperparams`) the solver returns to the best iterate with a quarter of the step
(``shrink_on_nonfinite``), otherwise it stops there.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any, ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax

from ..validation import check_option
from ._iterate import AbstractDesignSolver, SolverOutcome

#: The L-BFGS of `OptaxMinimiser.lbfgs` (optax's zoom line search), one instance: a jitted step compiles once
#: per objective structure, not once per solver.
LBFGS = optax.lbfgs()
#: The Adam of `OptaxMinimiser.adam`: its learning rate a hyperparameter in the state (set at `init`), so one
#: instance serves every step size.
ADAM = optax.inject_hyperparams(optax.adam)(learning_rate=1.0)


@eqx.filter_jit
def _value_and_grad(objective, x):
    return jax.value_and_grad(objective, has_aux=True)(x)


@eqx.filter_jit
def _update(transform, objective, x, opt_state, value, grad):
    """One update; for a line-search transformation the value and gradient at the accepted point (it has
    evaluated them), else those recomputed; and the number of evaluations it took."""
    updates, opt_state = transform.update(grad, opt_state, x, value=value, grad=grad,
                                          value_fn=lambda d: objective(d)[0])
    x = optax.apply_updates(x, updates)
    get = optax.tree_utils.tree_get
    if get(opt_state, "value", default=None) is not None:
        value, grad = get(opt_state, "value"), get(opt_state, "grad")
        trials = get(opt_state, "num_linesearch_steps")
    else:
        (value, _), grad = jax.value_and_grad(objective, has_aux=True)(x)
        trials = jnp.asarray(1)
    return x, opt_state, value, grad, trials


def _has_learning_rate(opt_state) -> bool:
    return isinstance(getattr(opt_state, "hyperparams", None), dict) and "learning_rate" in opt_state.hyperparams


def set_learning_rate(opt_state, learning_rate: float | None):
    """``opt_state`` with its learning rate set, for a transformation made by `optax.inject_hyperparams` (the
    state holds it); unchanged for None or a transformation without one. Used by `OptaxMinimiser` and
    `jflex.design.OptaxSolver`."""
    if learning_rate is not None and _has_learning_rate(opt_state):
        opt_state.hyperparams["learning_rate"] = jnp.asarray(learning_rate, dtype=jnp.float64)
    return opt_state


class _MinimiserState(eqx.Module):
    x: Any
    value: Any
    grad: Any
    opt_state: Any
    best: tuple
    history: list
    iterations: int
    evaluations: int
    shrinks: int
    converged: bool
    stopped: str
    aux0: Any = None


class OptaxMinimiser(AbstractDesignSolver):
    """An optax transformation on a smooth objective, best iterate kept (module docstring).

    Fields:
        transform: the `optax.GradientTransformation` (L-BFGS with a line search, Adam, ...).
        max_iterations: the iteration budget.
        gtol: converged when |grad F| <= gtol at the best iterate.
        learning_rate: the step of a transformation whose learning rate is a hyperparameter (set in its
            state at `init`; None: the transformation's own).
        shrink_on_nonfinite: on a step to a non-finite F, return to the best iterate with a quarter of the
            step (transformations with a learning rate only; otherwise the run stops at the best iterate).
        callback: called after every accepted iteration with (iteration, F, |grad F|).

    The outcome's ``history`` holds ``values`` (F at the start and after each iteration, NaN for a step to a
    non-finite F), ``best_value``, ``best_grad_norm``, ``evaluations`` (line-search trials included),
    ``shrinks`` and ``aux_start`` (the objective's aux at the start).

    Use `OptaxMinimiser.lbfgs` or `OptaxMinimiser.adam`, or give any transformation.
    """

    transform: Any = eqx.field(static=True, default=LBFGS)
    max_iterations: int = 20
    gtol: float = 1e-3
    learning_rate: float | None = None
    shrink_on_nonfinite: bool = True
    callback: Callable | None = eqx.field(static=True, default=None)
    driver: ClassVar[str] = "host"
    name: ClassVar[str] = "optax"

    def __check_init__(self):
        if not isinstance(self.transform, optax.GradientTransformation):
            raise ValueError(f"transform must be an optax.GradientTransformation, got {type(self.transform).__name__}")
        check_option("max_iterations", self.max_iterations, lower=0, integer=True)
        check_option("gtol", self.gtol, lower=0.0)
        if self.learning_rate is not None:
            check_option("learning_rate", self.learning_rate, lower=0.0, strict_lower=True)

    @classmethod
    def lbfgs(cls, **fields) -> "OptaxMinimiser":
        """optax's L-BFGS with its zoom line search (`LBFGS`)."""
        return cls(LBFGS, **fields)

    @classmethod
    def adam(cls, learning_rate: float = 0.02, **fields) -> "OptaxMinimiser":
        """optax's Adam with step ``learning_rate`` (`ADAM`)."""
        return cls(ADAM, learning_rate=learning_rate, **fields)

    def _init_transform(self, x, shrinks: int = 0):
        # strong types throughout: a weakly typed initial state would compile the step twice
        opt_state = jax.tree.map(lambda a: jnp.array(a, dtype=jnp.asarray(a).dtype), self.transform.init(x))
        if not _has_learning_rate(opt_state):
            return opt_state
        lr = opt_state.hyperparams["learning_rate"] if self.learning_rate is None else self.learning_rate
        return set_learning_rate(opt_state, float(lr) * 0.25**shrinks)

    def init(self, objective, x0):
        (value, aux), grad = _value_and_grad(objective, x0)
        g = float(jnp.linalg.norm(grad))
        finite = bool(np.isfinite(float(value))) and bool(jnp.all(jnp.isfinite(grad)))
        return _MinimiserState(x0, value, grad, self._init_transform(x0), (float(value), x0, g, grad),
                               [float(value)], 0, 1, 0, finite and g <= self.gtol, "" if finite else "nonfinite", aux)

    def step(self, objective, st):
        x, opt_state, value, grad, trials = _update(self.transform, objective, st.x, st.opt_state, st.value, st.grad)
        it, evaluations = st.iterations + 1, st.evaluations + int(trials)
        if not (np.isfinite(float(value)) and bool(jnp.all(jnp.isfinite(grad)))):
            history = st.history + [float("nan")]
            if self.shrink_on_nonfinite and _has_learning_rate(st.opt_state):
                best_value, best_x, _, best_grad = st.best
                return dataclasses.replace(st, x=best_x, value=jnp.asarray(best_value), grad=best_grad,
                                           opt_state=self._init_transform(best_x, st.shrinks + 1), history=history,
                                           iterations=it, evaluations=evaluations, shrinks=st.shrinks + 1)
            return dataclasses.replace(st, history=history, iterations=it, evaluations=evaluations, stopped="nonfinite")
        g = float(jnp.linalg.norm(grad))
        if self.callback is not None:
            self.callback(it, float(value), g)
        best = (float(value), x, g, grad) if float(value) < st.best[0] else st.best
        return _MinimiserState(x, value, grad, opt_state, best, st.history + [float(value)], it, evaluations,
                               st.shrinks, g <= self.gtol and float(value) <= best[0], "", st.aux0)

    def terminate(self, objective, st):
        return st.converged or bool(st.stopped) or st.iterations >= int(self.max_iterations)

    def postprocess(self, objective, st):
        from ._solution import run_result_name

        result = "nonfinite" if st.stopped else ("successful" if st.converged else
                                                 run_result_name(False, st.iterations >= int(self.max_iterations)))
        history = dict(values=st.history, best_value=st.best[0], best_grad_norm=st.best[2],
                       evaluations=st.evaluations, shrinks=st.shrinks, aux_start=st.aux0)
        return SolverOutcome(G=st.best[1], iterations=st.iterations, result=result, history=history, state=st)
