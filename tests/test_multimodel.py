"""Gain-scheduled (batched) and multi-model compensator design (jflex.batch)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg
from test_sweep import (
    stabilising_compensator,  # the same cached start as tests/test_sweep.py
)

import jflex
from jflex.batch import (
    aggregate_model,
    gain_schedule,
    multi_model_design,
)
from jflex.design import CompensatorStructure, design_compensator, ltr_cost, ltr_problem
from jflex.design.solvers import autodiff_model, barrier_objective, Objective

# q2 = 180 deg: the start (stable at q2 = 0) is unstable there, so that element needs a start of its own.
SCHEDULE_Q2 = np.deg2rad([0.0, 20.0, 180.0])
ITERATIONS = 4  # a few Newton steps: the tests check the batching, not the optimum
#: The canonical margin-only problem at the paper's rho (the bounded default is tested in tests/test_schedule.py).
CANONICAL = dict(rho=1e-6, constraints=(jflex.StabilityMargin(0.01),))


@pytest.fixture(scope="session")
def start():
    return jflex.FastGain.compensator(stabilising_compensator(), CompensatorStructure((1, 3)))


@pytest.fixture(scope="session")
def schedule(paper_mu_model, start):
    return gain_schedule(paper_mu_model, SCHEDULE_Q2, start, max_iterations=ITERATIONS, mode="map", **CANONICAL)


@pytest.fixture(scope="session")
def multi(paper_mu_params, start):
    return multi_model_design(paper_mu_params, np.deg2rad([0.0, 20.0]), start, max_iterations=ITERATIONS,
                              check_grid_q2=np.deg2rad(np.arange(-180.0, 181.0, 10.0)))


def test_schedule_element_at_q2_zero_equals_single_design(schedule, paper_mu_model, start):
    # The single design: design_compensator (barrier-newton) from the same start with the same options on the
    # q2 = 0 problem (LQR target from full_state_design). Same algorithm, same arithmetic: equal to rounding.
    plant = jflex.fast_subsystem(paper_mu_model, 0.0)
    K = jflex.full_state_design(plant).K
    np.testing.assert_allclose(schedule.stats[0]["K_full"], np.asarray(K), rtol=1e-10, atol=1e-14)
    problem = ltr_problem(plant.A, plant.B, plant.C, K, (1, 3), 1e-6)
    single = design_compensator(problem, G0=start.G, max_iterations=ITERATIONS)
    np.testing.assert_allclose(schedule.G[0], np.asarray(single.G), rtol=1e-8)
    np.testing.assert_allclose(schedule.cost[0], single.cost, rtol=1e-9)
    assert bool(schedule.converged[0]) == single.converged


def test_non_converged_elements_are_flagged(schedule):
    # 4 iterations cannot reach the KKT tolerance 1e-6: no element converged, and each says so.
    assert not np.any(schedule.converged)
    msgs = schedule.messages()
    assert all("NOT converged" in m for m in msgs), msgs
    # q2 = 20 deg continues from q2 = 0; at 180 deg the 20 deg design misses the margin (the q2 = 0 start loses
    # it beyond about 100 deg), so that element gets a start of its own (repaired or new), not skipped.
    starts = [st["start"] for st in schedule.stats]
    assert starts[0] == "given" and starts[1] == "continuation" and starts[2] in ("repaired", "stabilising_start")
    assert [st["warm_start_feasible"] for st in schedule.stats] == [True, True, False]
    np.testing.assert_allclose(schedule.q2[~schedule.converged], SCHEDULE_Q2)
    assert list(schedule.iterations) == [ITERATIONS] * 3
    # Every element keeps the margin (its start is inside it, every accepted step is feasible).
    assert np.all(schedule.spectral_abscissa < -0.01)


def test_map_schedule_gains_stabilise_by_numpy(schedule, paper_mu_model):
    # mode="map" (the default, named here): at every grid point each element's G closes the
    # augmented loop of eq. (20) around the fast subsystem at its q2 with the margin (numpy's eigenvalues
    # of A~ - B~ G C~, built here from the plant, its redesigned LQR target and H0, P0 of (1, 3)), and the
    # full-state gain K_full stabilises the plant (numpy).
    structure = CompensatorStructure((1, 3))
    H0, P0 = np.asarray(structure.H0()), np.asarray(structure.P0())
    for i in range(3):
        plant = jflex.fast_subsystem(paper_mu_model, float(SCHEDULE_Q2[i]))
        A, B, C = (np.asarray(m) for m in plant)
        N, P_w = schedule.G[i][:, :4], schedule.G[i][:, 4:]
        closed = np.block([[A, -B @ H0], [-N @ C, P0 - P_w @ H0]])
        assert np.linalg.eigvals(closed).real.max() < -0.01
        assert np.linalg.eigvals(A - B @ schedule.stats[i]["K_full"]).real.max() < 0


def test_vmap_schedule_equals_map(schedule, paper_mu_model, start):
    # mode="vmap" runs the same optimiser per element under jax.vmap. On CPU that deadlocks (batched
    # LAPACK calls in XLA's thread pool, docs/architecture.md), so there it warns and runs mode="map":
    # bitwise the map schedule. On a GPU: the same gains as mode="map" to 1e-8 relative (batched and
    # unbatched LAPACK calls round differently) and the same flags.
    if jax.default_backend() == "cpu":
        with pytest.warns(RuntimeWarning, match="deadlock on CPU"):
            v = gain_schedule(paper_mu_model, SCHEDULE_Q2, start, max_iterations=ITERATIONS, mode="vmap", **CANONICAL)
        np.testing.assert_array_equal(v.G, schedule.G)
    else:
        v = gain_schedule(paper_mu_model, SCHEDULE_Q2, start, max_iterations=ITERATIONS, mode="vmap", **CANONICAL)
        np.testing.assert_allclose(v.G, schedule.G, rtol=1e-8, atol=1e-8 * np.abs(schedule.G).max())
    assert [st["warm_start_feasible"] for st in v.stats] == [st["warm_start_feasible"] for st in schedule.stats]
    np.testing.assert_array_equal(v.iterations, schedule.iterations)


def test_multi_model_costs_and_check(multi, paper_mu_params, start):
    # Every iterate of the barrier method keeps the margin at every design configuration.
    assert np.all(multi.stats["spectral_abscissae"] < -0.01)
    # J at q2 = 20 deg recomputed independently with scipy's Lyapunov solver (eq. 21-22).
    plant = jflex.fast_subsystem(paper_mu_params, float(np.deg2rad(20.0)))
    K = jflex.full_state_design(plant).K
    pr = ltr_problem(plant.A, plant.B, plant.C, K, (1, 3), 1e-6)
    Ac = np.asarray(pr.A_aug - pr.B_aug @ multi.G @ pr.C_aug)
    L = scipy.linalg.solve_continuous_lyapunov(Ac, -np.asarray(pr.X0))
    Qt = np.asarray(pr.Q) + np.asarray(pr.C_aug).T @ multi.G.T @ np.asarray(pr.R) @ multi.G @ np.asarray(pr.C_aug)
    np.testing.assert_allclose(multi.stats["costs"][1], np.trace(Qt @ L), rtol=1e-8)
    # The objective decreased from the start (sum of the start's costs).
    start_costs = []
    for q in (0.0, np.deg2rad(20.0)):
        plant = jflex.fast_subsystem(paper_mu_params, float(q))
        K = jflex.full_state_design(plant).K
        pr = ltr_problem(plant.A, plant.B, plant.C, K, (1, 3), 1e-6)
        start_costs.append(float(jflex.ltr_cost(pr, start.G, check=False)))
    assert multi.cost == pytest.approx(float(np.sum(multi.stats["costs"])), rel=1e-12)  # the sum
    assert multi.cost < sum(start_costs)
    assert not multi.converged  # 4 iterations
    # The claim about the fine grid is the fine grid's verdict.
    check = multi.stats["check"]
    assert multi.stats["stable_on_check_grid"] == bool(np.all(check.stable))
    assert check.stable[np.argmin(np.abs(check.q2))]


@pytest.mark.parametrize("aggregate", ["sum", "smoothmax"])
def test_multi_model_derivatives_are_those_of_the_aggregate(paper_mu_params, start, aggregate):
    # The optimiser's closed-form model of the aggregate (sum, or T log sum exp(phi_i / T)) equals
    # jax.value_and_grad / jax.hessian of that aggregate of the per-configuration barrier functions.
    objs = []
    for q in (0.0, np.deg2rad(20.0)):
        plant = jflex.fast_subsystem(paper_mu_params, float(q))
        pr = ltr_problem(plant.A, plant.B, plant.C, jflex.full_state_design(plant).K, (1, 3), 1e-6)
        objs.append(Objective(pr, start.G))
    costs = [float(ltr_cost(o.problem, start.G, check=False)) for o in objs]
    mu, T = 1e-2 * max(costs), 0.5 * abs(costs[0] - costs[1])  # both softmax weights well inside (0, 1)

    def phi(G, mu):
        v = jnp.stack([barrier_objective(o, G, mu, "margin", 0.01, None) for o in objs])
        return jnp.sum(v) if aggregate == "sum" else T * jax.nn.logsumexp(v / T)

    closed = jax.jit(aggregate_model(objs, 0.01, T, aggregate))(start.G, mu)
    auto = jax.jit(autodiff_model(phi))(start.G, mu)
    for a, b in zip(closed, auto):
        assert float(jnp.max(jnp.abs(a - b)) / jnp.max(jnp.abs(b))) < 1e-10


WIDE_Q2 = np.deg2rad([0.0, 120.0])


@pytest.fixture(scope="session")
def wide_multi(paper_mu_params):
    return multi_model_design(paper_mu_params, WIDE_Q2, None, max_iterations=ITERATIONS,
                              check_grid_q2=np.deg2rad(np.arange(-180.0, 181.0, 10.0)))


def test_multi_model_from_its_own_stabilising_start(wide_multi, paper_mu_params, start):
    # The test's q2 = 0 start loses the margin beyond about 100 deg (abscissa +0.82 at 120 deg), so it
    # cannot start a design that includes q2 = 120 deg ...
    with pytest.raises(ValueError, match="does not meet the margin"):
        multi_model_design(paper_mu_params, WIDE_Q2, start)
    # ... start=None finds one gain that meets it at both configurations at once, and the barrier
    # method's result still meets it at both.
    assert wide_multi.structure.obs_indices == (1, 3)
    assert np.all(wide_multi.stats["spectral_abscissae"] < -0.01)
    assert np.all(np.isfinite(wide_multi.stats["costs"]))


def test_bad_input(paper_mu_params, paper_mu_model, start):
    with pytest.raises(ValueError, match="pair with q2_values"):
        multi_model_design(paper_mu_params, [0.0, 0.1], start, payload_masses=[0.1])
    with pytest.raises(ValueError, match="does not meet the margin"):
        multi_model_design(paper_mu_params, [0.0, np.pi], start)
    with pytest.raises(ValueError, match="aggregate"):
        multi_model_design(paper_mu_params, [0.0], start, aggregate="mean")
    with pytest.raises(ValueError, match="non-finite"):
        gain_schedule(paper_mu_model, [0.0, np.nan], start)
    with pytest.raises(ValueError, match="unknown optimiser options"):
        gain_schedule(paper_mu_model, [0.0], start, max_iter=3)
    with pytest.raises(ValueError, match="G must be"):
        gain_schedule(paper_mu_model, [0.0], jflex.FastGain.compensator(jnp.zeros((4, 5)), start.structure))
    with pytest.raises(ValueError, match="not both"):
        gain_schedule(paper_mu_model, [0.0], start, solver=jflex.design.BarrierNewton(), max_iterations=3)
    with pytest.raises(ValueError, match="start design"):
        gain_schedule(paper_mu_model, [0.0], start, starts=3)
    with pytest.raises(ValueError, match="not both"):
        gain_schedule(paper_mu_model, [0.0], start, margin=0.02, constraints=(jflex.StabilityMargin(0.01),))
    with pytest.raises(ValueError, match="BarrierNewton"):
        multi_model_design(paper_mu_params, [0.0], start, solver="barrier-newton")


def test_solver_object_is_the_keyword_options(schedule, multi, paper_mu_model, paper_mu_params, start):
    # solver=BarrierNewton(max_iterations=4) is the same run as max_iterations=4 (the keyword options are the
    # fields of BATCH_SOLVER): the same gains to the last bit. Four Newton steps do not reach the tolerance:
    # the multi-model result says so (not_stationary, not converged).
    solver = jflex.design.BarrierNewton(max_iterations=ITERATIONS)
    again = gain_schedule(paper_mu_model, SCHEDULE_Q2, start, solver=solver, mode="map", **CANONICAL)
    np.testing.assert_array_equal(again.G, schedule.G)
    assert not multi.converged and multi.result == jflex.design.RESULTS.not_stationary
