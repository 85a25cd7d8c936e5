"""Every option of the public API runs at least once: the design method "adam" and the formulation
"shifted" of `jflex.design_compensator` (the other solvers and modes are run in test_simulate.py and
test_multimodel.py). Short runs: the tests check that the option works and reports honestly, not the
optimum.
"""

import numpy as np
import scipy.linalg

import jflex

MARGIN = 0.01


def _scipy_cost_and_abscissa(problem, G):
    """J = trace((Q + C~^T G^T R G C~) L) with L from scipy's Lyapunov solver, and the spectral abscissa of
    A~ - B~ G C~ (eq. 20-23) by numpy."""
    G = np.asarray(G)
    A, B, C = (np.asarray(m) for m in (problem.A_aug, problem.B_aug, problem.C_aug))
    A_c = A - B @ G @ C
    L = scipy.linalg.solve_continuous_lyapunov(A_c, -np.asarray(problem.X0))
    Qt = np.asarray(problem.Q) + C.T @ G.T @ np.asarray(problem.R) @ G @ C
    return float(np.trace(Qt @ L)), float(np.linalg.eigvals(A_c).real.max())


def test_adam_lowers_the_cost_and_does_not_claim_convergence(paper_problem, start):
    """method="adam": 50 steps of one barrier stage from the stabilising start keep the margin (numpy) and
    lower J (scipy) to at most 0.6 of the start's (measured: 3400.2 -> 1754.4, 0.52; half that decrease,
    0.76, fails); they cannot reach the KKT tolerance (measured residual 4.9), so the result must say NOT
    converged. That the end point is no KKT point is checked without jflex's KKT code: the margin is
    inactive there (abscissa -0.185, below twice the margin, so no multiplier), and the relative gradient
    |G o grad J| / J by central differences of scipy's J (relative step 1e-5) is far above 1e-6 (measured
    4.90)."""
    J0, _ = _scipy_cost_and_abscissa(paper_problem, start)
    d = jflex.design_compensator(paper_problem, "adam", start, steps_per_stage=50, mu_final=1e-2)
    J, alpha = _scipy_cost_and_abscissa(paper_problem, d.G)
    assert d.method == "adam" and d.iterations == 50
    assert alpha <= -MARGIN
    assert J <= 0.6 * J0, (J, J0)
    assert abs(d.cost - J) <= 1e-8 * J
    assert alpha < -2 * MARGIN  # the margin inactive: stationarity alone decides
    G, h = np.asarray(d.G), 1e-5
    grad = np.zeros_like(G)
    for idx in np.ndindex(G.shape):
        E = np.zeros_like(G)
        E[idx] = h * G[idx]
        grad[idx] = (_scipy_cost_and_abscissa(paper_problem, G + E)[0]
                     - _scipy_cost_and_abscissa(paper_problem, G - E)[0]) / (2 * h)
    assert np.linalg.norm(grad) / J > 1e-6  # relative coordinates: the entries of G o grad J
    assert d.converged is False and "NOT converged" in d.message


def test_shifted_formulation_keeps_the_prescribed_stability(paper_problem, start):
    """formulation="shifted" (min J of the loop A_c + delta I, delta = 0.01): every iterate keeps the shifted
    loop stable, so the result's spectral abscissa (numpy) is below -0.01 (measured -0.0206); J (scipy,
    unshifted, the reported cost) falls to at most 0.3 of the start's in 30 Newton iterations (measured
    3400.2 -> 293.1, 0.086; half that decrease, 0.54, fails)."""
    J0, _ = _scipy_cost_and_abscissa(paper_problem, start)
    d = jflex.design_compensator(paper_problem, None, start, formulation="shifted", margin=MARGIN,
                                 max_iterations=30, max_inner=15)
    J, alpha = _scipy_cost_and_abscissa(paper_problem, d.G)
    assert d.formulation == "shifted"
    assert alpha < -MARGIN, alpha
    assert J <= 0.3 * J0, (J, J0)
    assert abs(d.cost - J) <= 1e-8 * J


def test_constraint_objects_are_the_keyword_constraints(paper_problem, start):
    """``constraints=(StabilityMargin(0.01), PoleBound(1000))`` is the same design as ``margin=0.01,
    max_pole_magnitude=1000``: the same gains bit for bit (30 barrier-Newton iterations from the same start;
    the objects are the constraints the solver runs under, not a second path), and the result records
    the bound."""
    kw = dict(starts=1, polish=False, active_set=False, rho_continuation=False, max_iterations=30)
    a = jflex.design_compensator(paper_problem, None, start, margin=MARGIN, max_pole_magnitude=1000.0, **kw)
    b = jflex.design_compensator(paper_problem, None, start, constraints=(jflex.StabilityMargin(MARGIN),
                                                                          jflex.PoleBound(1000.0)), **kw)
    np.testing.assert_array_equal(np.asarray(a.G), np.asarray(b.G))
    assert (b.margin, b.max_pole_magnitude, b.iterations) == (MARGIN, 1000.0, a.iterations)


def test_entry_points_name_a_wrong_argument(paper_problem):
    import pytest

    s = jflex.paper_fast_subsystem()
    with pytest.raises(ValueError, match="needs an LTRProblem, got tuple"):
        jflex.design_compensator((s.A, s.B, s.C))
    with pytest.raises(ValueError, match="use jflex.h2_design"):
        jflex.design_compensator(jflex.compleib.load("HE1"))
    with pytest.raises(ValueError, match="h2_problem_from_ltr"):
        jflex.h2_design(paper_problem)
    with pytest.raises(ValueError, match="must include a StabilityMargin"):
        jflex.design_compensator(paper_problem, constraints=(jflex.PoleBound(1000.0),))
    with pytest.raises(ValueError, match="not a design constraint"):
        jflex.h2_design(jflex.compleib.load("HE1"), constraints=(jflex.StabilityMargin(1e-3), 5.0))
    with pytest.raises(ValueError, match="not both"):
        jflex.design_compensator(paper_problem, margin=0.02, constraints=jflex.StabilityMargin(0.01))
