"""Closed-form derivatives of the LTR cost and the log-trace barrier (jflex._ltr_derivatives).

The reference for every number is ``jax.value_and_grad`` / ``jax.hessian`` through
`jflex.solve_lyapunov` (implicit differentiation, tested against finite differences in
test_linalg.py and test_compensator.py): the closed forms must agree with it to rounding.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jflex._compensator import ltr_cost
from jflex._ltr_derivatives import cost_derivatives, log_trace_derivatives
from jflex._optimise import _autodiff_model, _barrier, _Objective, _phi, _phi_model

from test_compensator import paper_problem_and_start

MARGIN = 0.01


@pytest.fixture(scope="session")
def problem_and_start():
    return paper_problem_and_start((2, 2))


def _rel(a, b):
    return float(jnp.max(jnp.abs(a - b)) / jnp.max(jnp.abs(b)))


@pytest.mark.parametrize("shift", [0.0, MARGIN])
def test_cost_derivatives_equal_autodiff(problem_and_start, shift):
    problem, G = problem_and_start
    J, g, H = jax.jit(lambda G: cost_derivatives(problem, G, shift=shift))(G)
    f = lambda G: ltr_cost(problem, G, shift=shift, check=False)  # noqa: E731
    assert abs(float(J) - float(f(G))) <= 1e-12 * float(f(G))
    assert _rel(g, jax.grad(f)(G)) < 1e-10
    assert _rel(H, jax.hessian(f)(G).reshape(G.size, G.size)) < 1e-10


@pytest.mark.parametrize("shift", [MARGIN, -0.5])
def test_log_trace_derivatives_equal_autodiff(problem_and_start, shift):
    # shift = margin: the interior-point barrier; shift = -c: the stabilising start's function.
    problem, G = problem_and_start
    b, g, H = jax.jit(lambda G: log_trace_derivatives(problem, G, shift=shift))(G)
    f = lambda G: _barrier(problem, G, shift, None)  # noqa: E731
    assert abs(float(b) - float(f(G))) <= 1e-12 * abs(float(f(G)))
    assert _rel(g, jax.grad(f)(G)) < 1e-10
    assert _rel(H, jax.hessian(f)(G).reshape(G.size, G.size)) < 1e-10


@pytest.mark.parametrize("formulation", ["margin", "shifted"])
def test_phi_model_equals_autodiff_of_phi(problem_and_start, formulation):
    # The optimiser's model is the exact (value, gradient, Hessian) of _phi, and inf where infeasible.
    problem, G = problem_and_start
    obj = _Objective(problem, G)
    mu = 1e-2 * float(ltr_cost(problem, G, check=False))
    closed = jax.jit(_phi_model(obj, formulation, MARGIN, None))
    auto = jax.jit(_autodiff_model(lambda G, mu: _phi(obj, G, mu, formulation, MARGIN, None)))
    for a, b in zip(closed(G, mu), auto(G, mu)):
        assert _rel(a, b) < 1e-10
    # A gain that destabilises the loop (10x the start, sign flipped) has phi = inf.
    assert not np.isfinite(float(closed(-10.0 * G, mu)[0]))
