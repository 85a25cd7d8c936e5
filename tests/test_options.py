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
    converged, with a KKT residual (jflex.kkt_residual) above 1e-6."""
    J0, _ = _scipy_cost_and_abscissa(paper_problem, start)
    d = jflex.design_compensator(paper_problem, "adam", start, steps_per_stage=50, mu_final=1e-2)
    J, alpha = _scipy_cost_and_abscissa(paper_problem, d.G)
    assert d.method == "adam" and d.iterations == 50
    assert alpha <= -MARGIN
    assert J <= 0.6 * J0, (J, J0)
    assert abs(d.cost - J) <= 1e-8 * J
    assert jflex.kkt_residual(paper_problem, d.G, margin=MARGIN)["kkt"] > 1e-6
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
