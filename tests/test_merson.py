"""The Runge-Kutta-Merson solver (`jflex.Merson`): tableau identities and order of convergence.

The reference is the exact solution of y' = y cos t, y(0) = 1, namely y = exp(sin t),
a smooth non-autonomous scalar ODE (so both the a-rows and the c-nodes matter).
"""

import diffrax as dfx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jflex.sim import Merson


def _field(t, y, args):
    return y * jnp.cos(t)


def _exact(t):
    return np.exp(np.sin(t))


@pytest.fixture(scope="module")
def solve():
    @jax.jit
    def run(t1, dt):
        sol = dfx.diffeqsolve(
            dfx.ODETerm(_field), Merson(), 0.0, t1, dt, jnp.array(1.0),
            stepsize_controller=dfx.ConstantStepSize(), max_steps=4096,
        )
        return sol.ys[-1]

    return run


def test_tableau_identities():
    """Row sums of A equal the nodes c, b sums to 1, the error weights sum to 0 (consistency),
    and the error weights are (1/30)(2, 0, -9, 8, -1) (Merson 1957)."""
    tab = Merson.tableau
    for row, c in zip(tab.a_lower, tab.c):
        assert abs(np.sum(row) - c) < 1e-15
    assert abs(np.sum(tab.b_sol) - 1.0) < 1e-15
    assert abs(np.sum(tab.b_error)) < 1e-15
    np.testing.assert_allclose(tab.b_error, np.array([2, 0, -9, 8, -1]) / 30, atol=1e-15)
    assert Merson().order(None) == 4


def test_global_order_is_four(solve):
    """Halving the step divides the global error at t = 2 by 2^4: the fitted slope is 4 +- 0.2."""
    t1 = 2.0
    ns = np.array([8, 16, 32, 64])
    errors = np.array([abs(float(solve(t1, t1 / n)) - _exact(t1)) for n in ns])
    slopes = np.log2(errors[:-1] / errors[1:])
    fitted = np.polyfit(np.log2(t1 / ns), np.log2(errors), 1)[0]
    assert np.all(np.abs(slopes - 4) < 0.2), slopes
    assert abs(fitted - 4) < 0.2, fitted


def test_local_error_and_estimate_orders():
    """One step of size h: the true local error is O(h^5) and the embedded estimate
    (the difference with the 3rd-order companion) O(h^4): slopes 5 and 4 (+- 0.25)."""
    solver = Merson()
    term = dfx.ODETerm(_field)
    hs = 0.2 / 2.0 ** np.arange(4)
    true_errors, estimates = [], []
    for h in hs:
        state = solver.init(term, 0.3, 0.3 + h, jnp.array(1.5), None)
        y1, y_error, _, _, _ = solver.step(term, 0.3, 0.3 + h, jnp.array(1.5), None, state, made_jump=False)
        exact = 1.5 * np.exp(np.sin(0.3 + h) - np.sin(0.3))
        true_errors.append(abs(float(y1) - exact))
        estimates.append(abs(float(y_error)))
    true_slopes = np.log2(np.array(true_errors[:-1]) / np.array(true_errors[1:]))
    estimate_slopes = np.log2(np.array(estimates[:-1]) / np.array(estimates[1:]))
    assert np.all(np.abs(true_slopes - 5) < 0.25), true_slopes
    assert np.all(np.abs(estimate_slopes - 4) < 0.25), estimate_slopes


def test_adaptive_solve_meets_tolerance():
    """With a PID controller at rtol = atol = 1e-9 the error at t = 10 is below 1e-7
    (about 100 x the tolerance allows for accumulation over the run)."""
    sol = dfx.diffeqsolve(
        dfx.ODETerm(_field), Merson(), 0.0, 10.0, 0.1, jnp.array(1.0),
        stepsize_controller=dfx.PIDController(rtol=1e-9, atol=1e-9),
    )
    assert abs(float(sol.ys[-1]) - _exact(10.0)) < 1e-7
    assert int(sol.stats["num_steps"]) < 2000
