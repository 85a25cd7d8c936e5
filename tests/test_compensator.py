"""Tests of the compensator structure and the LTR problem (paper eq. 17-27)."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg

import jflex
from jflex.design import (
    CompensatorStructure,
    closed_loop,
    cost_check,
    full_state_design,
    ltr_cost,
    ltr_problem,
    stabilising_start,
)
from jflex.design.derivatives import ltr_gradient
from jflex.design.solvers import moerder_calise_gain


@functools.lru_cache(maxsize=None)
def paper_problem_and_start(obs_indices):
    """The paper problem (rho = 1e-6) and its stabilising start, built once per test session.

    Shared (imported) by test_optimise.py and test_robustness.py so that nothing is computed twice.
    """
    s = jflex.paper_fast_subsystem()
    problem = ltr_problem(s.A, s.B, s.C, full_state_design(s).K, obs_indices, 1e-6)
    G, ok = stabilising_start(problem)
    assert ok
    return problem, G


@pytest.fixture(scope="session")
def fast_system():
    return jflex.paper_fast_subsystem()


@pytest.fixture(scope="session")
def K_full(fast_system):
    return full_state_design(fast_system).K


@pytest.fixture(scope="session", params=[(1, 3), (2, 2)], ids=["13", "22"])
def problem_and_gain(request):
    """The paper problem (rho = 1e-6) and a stabilising gain for both structures."""
    return paper_problem_and_start(request.param)


def test_structure_13_matches_eq_18_19():
    # eq. (18): H0 = block diag[(1), (0, 0, 1)]; eq. (19): P0 = diag(0, shift_3) with ones below the diagonal.
    st = CompensatorStructure((1, 3))
    assert st.order == 4
    np.testing.assert_array_equal(st.H0(), [[1, 0, 0, 0], [0, 0, 0, 1]])
    np.testing.assert_array_equal(st.P0(), [[0, 0, 0, 0], [0, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0]])


def test_structure_22_matches_eq_18_19():
    st = CompensatorStructure((2, 2))
    np.testing.assert_array_equal(st.H0(), [[0, 1, 0, 0], [0, 0, 0, 1]])
    np.testing.assert_array_equal(st.P0(), [[0, 0, 0, 0], [1, 0, 0, 0], [0, 0, 0, 0], [0, 0, 1, 0]])


@pytest.mark.parametrize("bad", [(0, 4), (1.5, 2.5), (), (-1, 5), (True, 3)])
def test_structure_rejects_bad_indices(bad):
    with pytest.raises(ValueError, match="obs_indices"):
        CompensatorStructure(bad)


def test_augmented_system_block_layout(fast_system):
    # eq. (20d, 20e): A~ = [[A, -B H0], [0, P0]], B~ = [[0], [I]], C~ = [[C, 0], [0, H0]].
    st = CompensatorStructure((1, 3))
    A, B, C = (np.asarray(m) for m in fast_system)
    At, Bt, Ct = (np.asarray(m) for m in st.augment(A, B, C))
    H0, P0 = np.asarray(st.H0()), np.asarray(st.P0())
    assert At.shape == (12, 12) and Bt.shape == (12, 4) and Ct.shape == (6, 12)
    np.testing.assert_array_equal(At[:8, :8], A)
    np.testing.assert_array_equal(At[:8, 8:], -B @ H0)
    np.testing.assert_array_equal(At[8:, :8], 0)
    np.testing.assert_array_equal(At[8:, 8:], P0)
    np.testing.assert_array_equal(Bt, np.vstack([np.zeros((8, 4)), np.eye(4)]))
    np.testing.assert_array_equal(Ct[:4, :8], C)
    np.testing.assert_array_equal(Ct[4:, 8:], H0)
    np.testing.assert_array_equal(Ct[:4, 8:], 0)
    np.testing.assert_array_equal(Ct[4:, :8], 0)


def test_augment_rejects_wrong_input_count(fast_system):
    with pytest.raises(ValueError, match="inputs"):
        CompensatorStructure((1, 1, 2)).augment(*fast_system)


def test_split_join_roundtrip():
    st = CompensatorStructure((1, 3))
    G = np.arange(24.0).reshape(4, 6)
    N, P_w = st.split(G)
    assert N.shape == (4, 4) and P_w.shape == (4, 2)
    np.testing.assert_array_equal(st.join(N, P_w), G)
    with pytest.raises(ValueError):
        st.split(np.zeros((3, 6)))


def test_weight_Q_is_the_square_of_y1(fast_system, K_full, rng):
    # eq. (24, 26): x~^T Q x~ = |K* x - H0 w|^2 for every x~ = (x, w).
    problem = ltr_problem(*fast_system, K_full, (2, 2), 1e-6)
    H0 = np.asarray(problem.structure.H0())
    for _ in range(3):
        x, w = rng.normal(size=8), rng.normal(size=4)
        xt = np.concatenate([x, w])
        y1 = np.asarray(K_full) @ x - H0 @ w
        assert np.isclose(xt @ np.asarray(problem.Q) @ xt, y1 @ y1, rtol=1e-12)
    # eq. (27): X0~ = diag(B B^T, 0); R = rho I.
    np.testing.assert_allclose(problem.X0[:8, :8], fast_system.B @ fast_system.B.T)
    assert np.all(np.asarray(problem.X0)[8:, :] == 0)
    np.testing.assert_array_equal(problem.R, 1e-6 * np.eye(4))


def test_ltr_problem_rejects_bad_shapes(fast_system, K_full):
    A, B, C = fast_system
    with pytest.raises(ValueError, match="K_full"):
        ltr_problem(A, B, C, K_full[:, :4], (1, 3), 1e-6)
    with pytest.raises(ValueError, match="rho"):
        ltr_problem(A, B, C, K_full, (1, 3), 0.0)
    with pytest.raises(ValueError, match="B must"):
        ltr_problem(A, B[:4], C, K_full, (1, 3), 1e-6)
    problem = ltr_problem(A, B, C, K_full, (1, 3), 1e-6)
    with pytest.raises(ValueError, match="G must"):
        ltr_cost(problem, np.zeros((4, 5)))


def test_unstable_gain_raises(fast_system, K_full):
    # G = 0 leaves the undamped plant modes on the imaginary axis: no finite cost.
    problem = ltr_problem(*fast_system, K_full, (1, 3), 1e-6)
    with pytest.raises(ValueError, match="not stable"):
        ltr_cost(problem, np.zeros((4, 6)))


def test_printed_gains_do_not_stabilise(fast_system, K_full):
    # NOTES.md: the printed N, P_w leave the loop of eq. (20) unstable for (1, 3).
    problem = ltr_problem(*fast_system, K_full, (1, 3), 1e-6)
    G = np.hstack([jflex.paper.N_PRINTED, jflex.paper.P_W_PRINTED])
    assert np.max(np.linalg.eigvals(np.asarray(closed_loop(problem, G))).real) > 0


def _scipy_cost(problem, G):
    Ac = np.asarray(closed_loop(problem, G))
    L = scipy.linalg.solve_continuous_lyapunov(Ac, -np.asarray(problem.X0))
    Ct, R, Q = (np.asarray(m) for m in (problem.C_aug, problem.R, problem.Q))
    return np.trace((Q + Ct.T @ G.T @ R @ G @ Ct) @ L)


def test_cost_matches_scipy(problem_and_gain):
    # Independent solver: scipy's Bartels-Stewart Lyapunov solve, same formula (eq. 21-22b).
    problem, G = problem_and_gain
    G = np.asarray(G)
    J = float(ltr_cost(problem, G))
    assert J > 0
    assert np.isclose(J, _scipy_cost(problem, G), rtol=1e-9)
    check = cost_check(problem, G)
    # trace(S X0~) = trace((Q + C~^T G^T R G C~) L): the two Lyapunov equations give the same J.
    assert np.isclose(check["cost_dual"], J, rtol=1e-9)
    assert check["residual_L"] < 1e-12 and check["residual_S"] < 1e-12


def test_three_gradients_agree(problem_and_gain):
    # autodiff through solve_lyapunov, eq. (22c), and central finite differences.
    problem, G = problem_and_gain
    g_auto = np.asarray(jax.grad(lambda G: ltr_cost(problem, G))(G))
    g_eq22c = np.asarray(ltr_gradient(problem, G))
    np.testing.assert_allclose(g_auto, g_eq22c, rtol=1e-7, atol=1e-9 * np.abs(g_eq22c).max())
    f = jax.jit(lambda G: ltr_cost(problem, G, check=False))
    G = np.asarray(G)
    for (i, j) in [(0, 0), (1, 3), (3, 5), (2, 4)]:
        h = 1e-5 * max(abs(G[i, j]), 1.0)
        E = np.zeros_like(G)
        E[i, j] = h
        fd = (float(f(G + E)) - float(f(G - E))) / (2 * h)
        assert np.isclose(fd, g_eq22c[i, j], rtol=1e-5, atol=1e-7 * np.abs(g_eq22c * np.abs(G)).max() / abs(G[i, j] + 1)), (i, j)


def test_moerder_calise_gain_solves_22c(problem_and_gain):
    # For S, L frozen at G, the Moerder-Calise gain G' makes R G' C~ L C~^T - B~^T S L C~^T = 0 (eq. 22c).
    problem, G = problem_and_gain
    from jflex.design.derivatives import lyapunov_pair

    Gm = np.asarray(moerder_calise_gain(problem, G))
    S, L = (np.asarray(m) for m in lyapunov_pair(problem, G))
    Ct, Bt, R = (np.asarray(m) for m in (problem.C_aug, problem.B_aug, problem.R))
    res = R @ Gm @ Ct @ L @ Ct.T - Bt.T @ S @ L @ Ct.T
    assert np.linalg.norm(res) <= 1e-8 * np.linalg.norm(Bt.T @ S @ L @ Ct.T)


def test_cost_is_jit_and_vmap_compatible(problem_and_gain):
    problem, G = problem_and_gain
    Gs = jnp.stack([G, 1.01 * G])
    batched = jax.jit(jax.vmap(lambda G: ltr_cost(problem, G, check=False)))(Gs)
    assert np.isclose(float(batched[0]), float(ltr_cost(problem, G)), rtol=1e-12)
