"""`jflex.design.OptaxMinimiser`: any optax transformation on a smooth objective, on the design solvers' driver
(the solver of `jflex.tune`), checked on problems whose answer is known."""

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from jflex.design import OptaxMinimiser, iterative_solve


class Rosenbrock(eqx.Module):
    """sum 100 (x_{i+1} - x_i^2)^2 + (1 - x_i)^2: its one minimum is x = 1, F = 0."""

    def __call__(self, x):
        return jnp.sum(100.0 * (x[1:] - x[:-1] ** 2) ** 2 + (1.0 - x[:-1]) ** 2), ()


class Walled(eqx.Module):
    """|x - 2|^2 where every x_i < 1.5, inf beyond (a region the objective cannot leave, as a simulation cost
    beyond the loop's stability): the infimum over the region is at its wall."""

    def __call__(self, x):
        return jnp.where(jnp.all(x < 1.5), jnp.sum((x - 2.0) ** 2), jnp.inf), ()


def test_lbfgs_reaches_the_rosenbrock_minimum():
    # From 0 in four dimensions optax's L-BFGS with its line search reaches x = 1 (the known minimiser) and
    # stops on the gradient test: |grad F| <= 1e-8 there, by central differences of F (not the solver's own
    # gradient), and x within 1e-6 of 1.
    out = iterative_solve(OptaxMinimiser.lbfgs(max_iterations=200, gtol=1e-8), Rosenbrock(), jnp.zeros(4))
    assert out.result == "successful" and out.iterations < 200
    x = np.asarray(out.G)
    np.testing.assert_allclose(x, 1.0, atol=1e-6)
    F = lambda z: float(Rosenbrock()(jnp.asarray(z))[0])  # noqa: E731
    h = 1e-6
    fd = np.array([(F(x + h * e) - F(x - h * e)) / (2 * h) for e in np.eye(4)])
    assert np.linalg.norm(fd) <= 1e-6, fd
    assert out.history["evaluations"] >= out.iterations  # line-search trials counted


def test_a_step_to_a_nonfinite_value_is_not_taken():
    # Adam with a step of 1 jumps over the wall at 1.5 at once: every such step is refused (NaN in the
    # history), the run goes back to its best point with a quarter of the step each time, and the returned
    # point is finite and inside the region, below the start's F = 16.
    solver = OptaxMinimiser.adam(1.0, max_iterations=40, gtol=0.0)
    out = iterative_solve(solver, Walled(), jnp.zeros(4))
    values = np.asarray(out.history["values"])
    shrinks = out.history["shrinks"]
    assert shrinks >= 1 and int(np.sum(np.isnan(values))) == shrinks
    x = np.asarray(out.G)
    assert np.all(x < 1.5) and out.history["best_value"] == pytest.approx(float(np.sum((x - 2.0) ** 2)))
    assert out.history["best_value"] < 16.0
    # Without a learning rate to shrink (plain optax.sgd), the run stops at the best point instead.
    out = iterative_solve(OptaxMinimiser(optax.sgd(10.0), max_iterations=40), Walled(), jnp.zeros(4))
    assert out.result == "nonfinite" and out.iterations == 1 and np.all(np.asarray(out.G) == 0.0)


def test_bad_options_are_named():
    with pytest.raises(ValueError, match="optax.GradientTransformation"):
        OptaxMinimiser("adam")
    with pytest.raises(ValueError, match="max_iterations"):
        OptaxMinimiser.lbfgs(max_iterations=-1)
    with pytest.raises(ValueError, match="learning_rate"):
        OptaxMinimiser.adam(0.0)
