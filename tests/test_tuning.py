"""jflex.tune: the simulation cost's gradient against central differences, tuning lowers the cost on
held-out manoeuvres, Scenario and tune validation.

One short configuration serves every test (the compiled objective is shared through the jit cache of
`objective_value_and_grad`, keyed on the problem's structure): the paper_mu arm under composite
full-state control (the LQR design on the model's fast subsystem, cheap to compute; the compensator
path differs only in which gain leaf is tuned), two tuning manoeuvres of T = 0.3 and 0.25 s run to
0.5 s (500 control intervals), two held-out ones (other angles and duration; a payload three times
heavier), the loop linearised at 2 points along each path.
"""

import re

import jax.numpy as jnp
import numpy as np
import pytest

import jflex
from jflex.tuning import (
    CostSettings,
    Scenario,
    objective_value_and_grad,
    tuning_problem,
)

SETTINGS = CostSettings(path_points=2)
ITERATIONS = 4
#: Upper bounds on the held-out cost ratios after / before (measured 0.783 and 0.686, see the test).
HELD_OUT_BOUND = np.array([0.85, 0.80])
TRAIN_BOUND = np.array([0.9, 0.9])


@pytest.fixture(scope="module")
def setup(paper_mu_params):
    model = jflex.arm_model(paper_mu_params)
    gains = jflex.fast_design(jflex.fast_subsystem(model, 0.0), compensator=False)
    controller = jflex.paper_controllers(paper_mu_params, design=gains)["composite_full_state"]
    train = [Scenario([0.0, -1.0], [0.0, 0.0], 0.3, t_final=0.5),
             Scenario([0.0, -0.5], [0.3, 0.0], 0.25, t_final=0.5)]
    held_out = [Scenario([0.2, -0.8], [-0.1, 0.2], 0.35, t_final=0.5),
                Scenario([0.0, -1.0], [0.0, 0.0], 0.3, t_final=0.5,
                         params=paper_mu_params.replace(payload_mass=0.3))]
    return paper_mu_params, controller, train, held_out


@pytest.fixture(scope="module")
def problem(setup):
    params, controller, train, _ = setup
    return tuning_problem(params, controller, train, SETTINGS)


def test_simulation_gradient_matches_central_differences(problem):
    """dF/d delta along a random direction v equals (F(eps v) - F(-eps v)) / (2 eps) to 1e-6 relative.

    Why 1e-6: the simulation inside F takes one fixed Merson step per 1 ms interval, so F is a smooth
    function of the gains (no adaptive step decisions); with eps = 1e-4 (relative units of the gains)
    the central difference's truncation error is O(eps^2 F''') ~ 1e-8 of F and its round-off
    ~1e-15 / eps ~ 1e-11. The measured agreement is about 1e-9 or better; a gradient wrong by a factor
    of two (or missing a term, e.g. the stability penalty's or one scenario's) is off by O(1).
    """
    delta0 = jnp.zeros_like(problem.controller0.fast.gain)
    (_, (costs, _)), grad = objective_value_and_grad(problem, delta0)
    assert np.all(np.isfinite(np.asarray(costs))) and np.all(np.asarray(costs) > 0)
    rng = np.random.default_rng(7)
    eps = 1e-4
    for _ in range(1):  # one direction: a gradient wrong in any component fails along a random one
        v = jnp.asarray(rng.normal(size=delta0.shape))
        v = v / jnp.linalg.norm(v)
        (Fp, _), _ = objective_value_and_grad(problem, delta0 + eps * v)
        (Fm, _), _ = objective_value_and_grad(problem, delta0 - eps * v)
        fd = (float(Fp) - float(Fm)) / (2 * eps)
        ad = float(jnp.vdot(grad, v))
        assert abs(ad) > 1e-3, "a direction along which F changes (else the check says nothing)"
        assert abs(ad - fd) <= 1e-6 * abs(ad), (ad, fd)


@pytest.fixture(scope="module")
def tuned(setup):
    params, controller, train, held_out = setup
    return jflex.tune(params, controller, train, held_out=held_out, optimiser="adam", iterations=ITERATIONS,
                      stability_margin=SETTINGS.stability_margin, path_points=SETTINGS.path_points)


def test_tuning_lowers_the_cost_on_held_out_scenarios(tuned):
    """After 4 Adam steps the held-out costs (never seen by the optimiser) fall to 0.783x and 0.686x the start's.

    The bounds 0.85 and 0.80 pass those and fail a tuning half as effective (a 11 % and 16 % fall,
    ratios 0.89 and 0.84) or none (1). The tuning scenarios' costs must fall too, each by at least 10 %
    (TRAIN_BOUND 0.9: a check that the optimiser's own scenarios improve, looser than the held-out
    bounds, not calibrated to the measured ratios).
    """
    before, after = np.asarray(tuned.held_out_before), np.asarray(tuned.held_out_after)
    assert before.shape == after.shape == (2,)
    ratio = after / before
    assert np.all(ratio <= HELD_OUT_BOUND), f"held-out cost ratios after/before {ratio}"
    train_ratio = np.asarray(tuned.cost_after) / np.asarray(tuned.cost_before)
    assert np.all(train_ratio <= TRAIN_BOUND), f"tuning cost ratios after/before {train_ratio}"


def test_tuning_result_is_honest(tuned, problem):
    """The returned controller is the best iterate, the constraint holds, and converged says what happened.

    F of the returned controller is the history's minimum over its finite entries (an Adam step to a
    non-finite cost is recorded as NaN and shrinks the step: as many NaNs as the message's shrinks, and the
    start's F finite); with 4 iterations and gtol 1e-3 the point is far from stationary, so converged must be
    False and the message say so. Stationarity is checked independently of tune's own gradient norm: a
    central difference of F along a random unit direction v at the returned delta bounds |dF/d delta| from
    below (|dF/d delta| >= |dF/d delta . v|), and must exceed gtol tenfold.
    """
    history = np.asarray(tuned.objective_history)
    assert history.shape == (ITERATIONS + 1,)
    finite = np.isfinite(history)
    match = re.search(r"Adam step shrunk (\d+)x", tuned.message)
    assert finite[0] and int(np.sum(~finite)) == (int(match.group(1)) if match else 0), (history, tuned.message)
    expected_F = np.mean(np.log(np.asarray(tuned.cost_after)))  # the penalty is zero where the constraint holds
    assert expected_F == pytest.approx(np.min(history[finite]), rel=1e-12)
    assert bool(tuned.stable) and np.all(np.asarray(tuned.stability_after) <= -SETTINGS.stability_margin)
    delta = jnp.asarray(tuned.delta)
    v = jnp.asarray(np.random.default_rng(11).normal(size=delta.shape))
    v = v / jnp.linalg.norm(v)
    eps = 1e-4
    (Fp, _), _ = objective_value_and_grad(problem, delta + eps * v)
    (Fm, _), _ = objective_value_and_grad(problem, delta - eps * v)
    assert 0.5 * (float(Fp) + float(Fm)) == pytest.approx(expected_F, rel=1e-6)  # the same F as tune's
    assert abs(float(Fp) - float(Fm)) / (2 * eps) > 10 * 1e-3
    assert not tuned.converged
    assert "budget" in tuned.message
    assert isinstance(tuned.controller, jflex.CompositeFullStateControl)
    assert not np.allclose(np.asarray(tuned.controller.fast.K), np.asarray(tuned.controller0.fast.K))


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"q_start": [0.0, 1.0, 2.0], "q_end": [0, 0], "T": 1.0}, "q_start must be the two joint angles"),
        ({"q_start": [0.0, np.nan], "q_end": [0, 0], "T": 1.0}, "q_start must be finite"),
        ({"q_start": [0, 0], "q_end": [0, 0], "T": -1.0}, "T must be a positive"),
        ({"q_start": [0, 0], "q_end": [0, 0], "T": [1.0, 2.0]}, "T must be a scalar"),
        ({"q_start": [0, 0], "q_end": [0, 0], "T": 4.0, "t_final": 3.0}, "must be finite and exceed T"),
        ({"q_start": [0, 0], "q_end": [0, 0], "T": 1.0, "params": "heavy"}, "params must be a jflex.ArmParams"),
    ],
)
def test_scenario_validation(kwargs, match):
    with pytest.raises(ValueError, match=match):
        Scenario(**kwargs)


def test_tune_validation(setup):
    params, controller, train, _ = setup
    with pytest.raises(ValueError, match="objective must be one of"):
        jflex.tune(params, controller, train, objective="overshoot")
    with pytest.raises(ValueError, match="at least one scenario"):
        jflex.tune(params, controller, [])
    with pytest.raises(ValueError, match="jflex.Scenario"):
        jflex.tune(params, controller, [(0.0, 1.0)])
    with pytest.raises(ValueError, match="CompositeFullStateControl or CompositeOutputControl"):
        jflex.tune(params, controller.slow, train)
    with pytest.raises(ValueError, match="optimiser must be one of"):
        jflex.tune(params, controller, train, optimiser="sgd")
