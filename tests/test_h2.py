"""Fixed-order H2 design for any plant (`jflex.Plant`, `jflex.h2_design`, `jflex.compleib`).

The references are independent of the code under test: python-control's H2 norm of a closed loop
assembled here with numpy from the COMPleib formulas (A + B K C, B1 + B K D21, C1 + D12 K C); scipy's
Lyapunov solver and central differences for the derivatives; the identity that the paper's LTR cost is
an H2 cost; the Moerder-Calise fixed point at an interior minimum.
"""

import functools

import control
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg
import scipy.optimize

import jflex
from jflex.design import ControllerStructure, RESULTS, closed_loop, h2_problem, h2_problem_from_ltr
from jflex.design.derivatives import cost_derivatives, h2_derivatives, h2_moerder_calise_gain
from h2_reference import closed_loop as closed_loop_numpy  # the closed loop of K = [[D_K, C_K], [B_K, A_K]], numpy
from h2_reference import h2_squared, independent_kkt

MARGIN = 1e-3


def h2_python_control(plant, K, order):
    Acl, Bcl, Ccl, Dcl = closed_loop_numpy(plant, K)
    assert np.max(np.abs(Dcl)) == 0.0
    return float(control.system_norm(control.ss(Acl, Bcl, Ccl, Dcl), p=2))


@pytest.fixture(scope="module")
def he1():
    return jflex.compleib.load("HE1")


@pytest.fixture(scope="module")
def he1_static(he1):
    """The default static design of HE1 (three seeded starts, margin 1e-3), its iterates recorded."""
    return jflex.h2_design(he1, 0, margin=MARGIN, record_iterates=True)


@pytest.fixture(scope="module")
def he1_order1(he1):
    return jflex.h2_design(he1, 1, margin=MARGIN)


# --------------------------------------------------------------------------- plants


def test_compleib_has_the_66_plants_with_their_dimensions():
    names = jflex.compleib.names()
    assert len(names) == 66 and "HE1" in names and "AC2" in names
    for name in ("HE1", "AC6", "CSE1"):
        plant, info = jflex.compleib.load(name), jflex.compleib.info(name)
        d = plant.dimensions
        assert (d["n_x"], d["n_u"], d["n_y"], d["n_w"], d["n_z"]) == (info["nx"], info["nu"], info["ny"], info["nw"],
                                                                       info["nz"])
        assert plant.name == name
    with pytest.raises(ValueError, match="unknown COMPleib plant 'HE99'"):
        jflex.compleib.load("HE99")


def test_plant_validation_names_the_matrix():
    A = np.eye(3)
    with pytest.raises(ValueError, match="Plant.B2 has shape"):
        jflex.Plant(A=A, B1=np.ones((3, 1)), B2=np.ones((2, 1)), C1=np.ones((1, 3)), C2=np.ones((1, 3)))
    with pytest.raises(ValueError, match="Plant.D12 must have shape"):
        jflex.Plant(A=A, B1=np.ones((3, 1)), B2=np.ones((3, 1)), C1=np.ones((1, 3)), C2=np.ones((1, 3)),
                    D12=np.ones((2, 1)))
    with pytest.raises(ValueError, match="Plant.A"):
        jflex.Plant(A=np.full((3, 3), np.nan), B1=np.ones((3, 1)), B2=np.ones((3, 1)), C1=np.ones((1, 3)),
                    C2=np.ones((1, 3)))
    with pytest.raises(TypeError):
        jflex.Plant(A=A * 1j, B1=np.ones((3, 1)), B2=np.ones((3, 1)), C1=np.ones((1, 3)), C2=np.ones((1, 3)))


def test_plant_from_statespace_splits_inputs_and_outputs(he1):
    p = he1
    B = np.hstack([p.B1, p.B2])
    C = np.vstack([p.C1, p.C2])
    D = np.block([[p.D11, p.D12], [p.D21, np.zeros((p.C2.shape[0], p.B2.shape[1]))]])
    back = jflex.Plant.from_statespace(control.ss(p.A, B, C, D), n_w=p.B1.shape[1], n_z=p.C1.shape[0])
    for a in ("A", "B1", "B2", "C1", "C2", "D11", "D12", "D21"):
        np.testing.assert_array_equal(np.asarray(getattr(back, a)), np.asarray(getattr(p, a)))
    D_bad = D.copy()
    D_bad[-1, -1] = 1.0
    with pytest.raises(ValueError, match="D22"):
        jflex.Plant.from_statespace(control.ss(p.A, B, C, D_bad), n_w=p.B1.shape[1], n_z=p.C1.shape[0])
    with pytest.raises(ValueError, match="continuous-time"):
        jflex.Plant.from_statespace(control.ss(p.A, B, C, D, 0.1), n_w=p.B1.shape[1], n_z=p.C1.shape[0])


# --------------------------------------------------------------------------- cost and derivatives


def test_lq_plant_cost_is_trace_P_X0(rng):
    # The Moerder-Calise LQ cost trace(P X0), P from scipy's Lyapunov solver, is the squared H2 norm of
    # Plant.from_lq at the same static gain.
    n, m, r = 4, 2, 3
    A = rng.normal(size=(n, n)) - 4 * np.eye(n)
    B, C = rng.normal(size=(n, m)), rng.normal(size=(r, n))
    Q = np.diag([1.0, 0.0, 2.0, 0.5])
    R = np.array([[2.0, 0.3], [0.3, 1.0]])
    X0 = np.outer([1.0, 2.0, 0.0, 1.0], [1.0, 2.0, 0.0, 1.0]) + 0.1 * np.eye(n)
    K = 0.1 * rng.normal(size=(m, r))
    Acl = A + B @ K @ C
    P = scipy.linalg.solve_continuous_lyapunov(Acl.T, -(Q + C.T @ K.T @ R @ K @ C))
    problem = h2_problem(jflex.Plant.from_lq(A, B, C, Q, R, X0), 0)
    J = float(jflex.design.h2_cost(problem, jnp.asarray(-K)))
    assert J == pytest.approx(float(np.trace(P @ X0)), rel=1e-11)
    with pytest.raises(ValueError, match="R must be positive definite"):
        jflex.Plant.from_lq(A, B, C, Q, np.zeros((m, m)), X0)


def _random_plant(rng, nx=4, nw=2, nu=2, nz=3, ny=2):
    A = rng.normal(size=(nx, nx)) - 3.0 * np.eye(nx)
    return jflex.Plant(A=A, B1=rng.normal(size=(nx, nw)), B2=rng.normal(size=(nx, nu)), C1=rng.normal(size=(nz, nx)),
                       C2=rng.normal(size=(ny, nx)), D12=rng.normal(size=(nz, nu)), D21=rng.normal(size=(ny, nw)))


def test_h2_derivatives_against_scipy_differences_and_autodiff(rng):
    # A plant with every term present (cross terms C1^T D12, D21 != 0) and a first-order controller.
    # J is trace(M L M^T) whatever D_c (the derivative identity does not need D_c = 0).
    plant = _random_plant(rng)
    problem = h2_problem(plant, 1, structure=ControllerStructure.full(2, 2, 1))
    G = jnp.asarray(0.1 * rng.normal(size=problem.n_gains))
    J, g, H = h2_derivatives(problem, G)

    def J_scipy(Gm):
        Acl, Bcl, Ccl, _ = closed_loop_numpy(plant, -Gm)
        L = scipy.linalg.solve_continuous_lyapunov(Acl, -Bcl @ Bcl.T)
        return float(np.trace(Ccl @ L @ Ccl.T))

    G_np = np.asarray(G)
    assert G_np.size == 9  # K is (n_u + 1) x (n_y + 1)
    assert float(J) == pytest.approx(J_scipy(G_np), rel=1e-11)
    h = 1e-6
    fd = np.zeros(G_np.size)
    for i in range(G_np.size):
        E = np.zeros(G_np.size)
        E[i] = h
        fd[i] = (J_scipy(G_np + E.reshape(G_np.shape)) - J_scipy(G_np - E.reshape(G_np.shape))) / (2 * h)
    # Central differences at h = 1e-6: truncation ~h^2 |J'''| and rounding ~eps J / h, about 1e-9 relative.
    np.testing.assert_allclose(np.asarray(g).ravel(), fd, rtol=1e-6, atol=1e-8 * np.abs(fd).max())
    # The Hessian against central differences of the gradient (validated just above).
    grad = jax.jit(lambda G: h2_derivatives(problem, G)[1])
    H_fd = np.stack([(np.asarray(grad(G + h * E)) - np.asarray(grad(G - h * E))).ravel() / (2 * h)
                     for E in np.eye(G_np.size).reshape(G_np.size, *G_np.shape)])
    np.testing.assert_allclose(np.asarray(H), H_fd, rtol=1e-5, atol=1e-7 * np.abs(H_fd).max())


def test_the_ltr_cost_is_an_h2_cost(paper_problem, start):
    # The paper's LTR problem (eq. 24-27) as an H2 problem: the general Kronecker closed forms give the
    # value, gradient and Hessian of the paper-specific eigen-basis closed forms.
    h2 = h2_problem_from_ltr(paper_problem)
    J, g, H = h2_derivatives(h2, start)
    J_ltr, g_ltr, H_ltr = cost_derivatives(paper_problem, start)
    assert float(J) == pytest.approx(float(J_ltr), rel=1e-10)
    np.testing.assert_allclose(np.asarray(g), np.asarray(g_ltr), rtol=1e-7, atol=1e-9 * np.abs(g_ltr).max())
    np.testing.assert_allclose(np.asarray(H), np.asarray(H_ltr), rtol=1e-6, atol=1e-8 * np.abs(H_ltr).max())


# --------------------------------------------------------------------------- structures


def test_observer_canonical_structure_is_the_paper_compensator(paper_problem, start):
    # The paper's compensator (eq. 17-20) as a ControllerStructure on the plant (A, B, C) gives, for the
    # gain of [N P_w], the closed loop A~ - B~ G C~ of the LTR problem.
    p = paper_problem
    r, m = p.C.shape[0], p.B.shape[1]
    plant = jflex.Plant(A=p.A, B1=p.B, B2=p.B, C1=np.zeros((1, p.A.shape[0])), C2=p.C)
    structure = ControllerStructure.observer_canonical(p.structure.obs_indices, r)
    problem = h2_problem(plant, structure=structure)
    N, P_w = p.structure.split(start)
    K = np.asarray(structure.fixed).copy()
    K[m:, :r] = -np.asarray(N)
    H0 = np.asarray(p.structure.H0())
    K[m:, r:] = np.asarray(p.structure.P0()) - np.asarray(P_w) @ H0
    theta = problem.parameters(-K)
    np.testing.assert_allclose(np.asarray(problem.gain(theta)), -K, atol=1e-12)  # K lies in the structure
    Ac = np.asarray(problem.A_aug - problem.B_aug @ problem.gain(theta) @ problem.C_aug)
    np.testing.assert_allclose(Ac, np.asarray(jflex.design.closed_loop(p, start)), rtol=1e-12, atol=1e-12)


def test_ltr_problem_through_the_general_path_takes_the_same_iterates(paper_problem, start):
    """One engine: the paper's LTR problem given to `h2_design` as an H2Problem (`h2_problem_from_ltr`: the
    general Kronecker derivatives) and to `design_compensator` (its eigen-basis closed forms), one plain
    barrier-Newton run each from the same start under the same constraints (margin 0.01, |lambda| <= 1000),
    take the same iterates, up to rounding that the ill-conditioned Newton steps amplify (about 500x per 100
    iterations, measured): after 50 iterations the same G to 1e-12 relative (measured 6e-14), after 200 to
    1e-6 (measured 7e-9); the whole run ends after the same number of iterations (720) at the same J to 2e-4
    relative (measured 8.1e-5 with numpy's BLAS on two threads, 8.6e-8 on one: by then the iterates have
    moved apart along the valley by 2e-3 in G)."""
    from jflex.design import BarrierNewton

    general = h2_problem_from_ltr(paper_problem)
    kw = dict(max_pole_magnitude=1000.0, starts=1, polish=False, active_set=False, rho_continuation=False)
    for n, G_tol in ((50, 1e-12), (200, 1e-6), (1500, None)):
        a = jflex.design_compensator(paper_problem, None, start, max_iterations=n, **kw)
        b = jflex.h2_design(general, margin=0.01, max_pole_magnitude=1000.0, K0=-np.asarray(start), starts=1,
                            solver=BarrierNewton(mu0=1e-4, max_iterations=n), polish=None)
        dG = np.linalg.norm(np.asarray(a.G) - np.asarray(b.G)) / np.linalg.norm(np.asarray(a.G))
        assert a.iterations == b.iterations, (n, a.iterations, b.iterations)
        if G_tol is not None:
            assert a.iterations == n and dG <= G_tol, (n, dG)
        else:
            assert a.iterations < n and abs(a.cost - b.cost) <= 2e-4 * a.cost, (dG, a.cost, b.cost)


def test_feedthrough_constraint_is_built_in_or_refused(rng):
    # DIS5: D12 and D21 both non-zero, D11 = 0: every gain of the parametrisation has D12 D_K D21 = 0
    # (for order 1: 5 of the 9 entries of K stay free; for order 0 none, only K = 0 remains).
    plant = jflex.compleib.load("DIS5")
    assert h2_problem(plant, 0).n_parameters == 0
    problem = h2_problem(plant, 1)
    D12, D21 = np.asarray(plant.D12), np.asarray(plant.D21)
    for _ in range(3):
        K = -np.asarray(problem.gain(jnp.asarray(rng.normal(size=problem.n_parameters))))
        D_K = K[:D12.shape[1], :D21.shape[0]]
        assert np.max(np.abs(D12 @ D_K @ D21)) < 1e-12 * max(1.0, np.max(np.abs(K)))
    assert (problem.n_parameters, problem.n_gains) == (5, (3, 3))
    # AC4: D11 != 0 and no static gain makes D11 + D12 K D21 vanish: the H2 norm is infinite.
    with pytest.raises(ValueError, match="infinite for every controller"):
        h2_problem(jflex.compleib.load("AC4"), 0)


# --------------------------------------------------------------------------- design


def test_he1_static_design_is_a_certified_minimum(he1, he1_static):
    d = he1_static
    assert d.converged and d.result == RESULTS.successful, d.message
    # The certificate recomputed independently (scipy's Lyapunov solves and eigenvectors, tests/h2_reference.py),
    # not the design's own kkt: a relative KKT residual within the 1e-6 tolerance.
    assert independent_kkt(he1, d.K, np.asarray(d.structure.free), d.margin)["kkt"] <= 1e-6
    # The README's number (pinned: recomputed by python-control below and a local minimum for scipy).
    assert d.h2_norm == pytest.approx(0.0953640, rel=1e-5)
    assert d.spectral_abscissa <= -MARGIN
    # The H2 norm by python-control on the loop assembled here.
    assert d.h2_norm == pytest.approx(h2_python_control(he1, d.K, 0), rel=1e-9)
    assert d.controller[3].shape == (2, 1) and d.controller[0].shape == (0, 0)
    # Independent local searches (scipy BFGS on the squared H2 norm by scipy's Lyapunov solver) from
    # perturbations of the design end at no lower value.
    rng = np.random.default_rng(1)

    def J(k):
        Acl, Bcl, Ccl, _ = closed_loop_numpy(he1, k.reshape(d.K.shape))
        if np.max(np.linalg.eigvals(Acl).real) >= -MARGIN:
            return 1e6
        L = scipy.linalg.solve_continuous_lyapunov(Acl, -Bcl @ Bcl.T)
        return float(np.trace(Ccl @ L @ Ccl.T))

    for _ in range(3):
        res = scipy.optimize.minimize(J, d.K.ravel() * np.exp(0.1 * rng.normal(size=d.K.size)), method="BFGS",
                                      options=dict(gtol=1e-12, maxiter=2000))
        assert res.fun >= d.h2_norm**2 * (1 - 1e-7)


def test_he1_moerder_calise_fixed_point(he1, he1_static):
    # HE1 has D21 = 0 (the static LQ case) and its minimum is interior (no active constraint): the
    # Moerder-Calise map leaves the gain where it is.
    assert he1_static.multipliers == {}
    problem = h2_problem(he1, 0)
    G = jnp.asarray(-he1_static.K)
    G_next = h2_moerder_calise_gain(problem, G)
    assert float(jnp.linalg.norm(G_next - G) / jnp.linalg.norm(G)) < 1e-6


def test_first_order_controller_does_at_least_as_well(he1, he1_order1, he1_static):
    # Every static gain is a first-order controller with B_K = 0 and A_K = -1 (a decoupled mode inside
    # the margin), so the order-1 optimum is at most the static one.
    d = he1_order1
    assert d.converged, d.message
    assert d.h2_norm == pytest.approx(0.0875983, rel=1e-5)  # the README's number
    assert d.h2_norm <= he1_static.h2_norm * (1 + 1e-9)
    assert d.h2_norm == pytest.approx(h2_python_control(he1, d.K, 1), rel=1e-9)
    A_K, B_K, C_K, D_K = d.controller
    assert A_K.shape == (1, 1) and B_K.shape == (1, 1) and C_K.shape == (2, 1) and D_K.shape == (2, 1)


def test_no_stabilising_static_gain_is_reported():
    # A double integrator measured in position: u = k y gives s^2 - k, never inside the margin.
    plant = jflex.Plant(A=[[0.0, 1.0], [0.0, 0.0]], B1=[[0.0], [1.0]], B2=[[0.0], [1.0]], C1=[[1.0, 0.0], [0.0, 0.0]],
                        C2=[[1.0, 0.0]], D12=[[0.0], [1.0]])
    d = jflex.h2_design(plant, 0, starts=1)
    assert not d.converged and d.result == RESULTS.no_stabilising_start
    assert d.h2_norm == np.inf and "no stabilising controller" in d.message


def test_zero_h2_norm_is_a_global_minimum():
    # NN10 has B1 = 0: J = 0 for every stabilising controller, so the first stabilised start is optimal
    # (reported as converged with H2 norm 0, not as "no stabilising controller").
    plant = jflex.compleib.load("NN10")
    assert np.max(np.abs(np.asarray(plant.B1))) == 0.0
    d = jflex.h2_design(plant, 0, starts=1)
    assert d.converged and d.h2_norm == 0.0 and d.spectral_abscissa <= -MARGIN, d.message


def test_h2_norm_driven_to_zero_is_a_global_minimum():
    # On AC1 a static controller can keep the disturbance from z: the barrier method drives J from its start's
    # value to zero to rounding. J >= 0 for every controller, so that end point is a global minimum: reported
    # as converged (not as a KKT point whose relative residual is undefined), after the first start. J is
    # recomputed by scipy on the closed loop assembled with numpy (K = [[D_K]], order 0): below 1e-20 of the
    # start's J (the run reaches about 1e-27).
    plant = jflex.compleib.load("AC1")
    (theta0, ok), = jflex.design.h2_starts(plant, 0, starts=1)
    d = jflex.h2_design(plant, 0)

    J_scipy = functools.partial(h2_squared, plant)  # scipy's Lyapunov solve on the numpy closed loop

    problem = h2_problem(plant, 0)
    J0 = J_scipy(-np.asarray(problem.gain(jnp.asarray(theta0))))
    assert ok and J0 > 1e-3
    assert d.converged and d.result == RESULTS.successful, d.message
    assert d.stats["starts"] == 1 and d.spectral_abscissa <= -MARGIN and "global minimum" in d.message
    assert 0.0 <= J_scipy(d.K) <= 1e-20 * J0 and d.h2_norm ** 2 <= 1e-20 * J0


def test_bad_arguments_are_refused(he1):
    with pytest.raises(ValueError, match="margin"):
        jflex.h2_design(he1, 0, margin=-1.0)
    with pytest.raises(ValueError, match="order"):
        jflex.h2_design(he1, -1)
    with pytest.raises(ValueError, match="K0 must have shape"):
        jflex.h2_design(he1, 0, K0=np.zeros((3, 3)))


def test_recorded_iterates_are_the_runs_iterates_in_time_order(he1_static):
    # record_iterates keeps one (time, theta) per barrier-Newton iteration of every start: as many as the
    # design's iteration count, in increasing time within the call, each feasible (the interior point never
    # leaves the margin: numpy eigenvalues), and the end point of the design is one of them.
    d = he1_static
    trace = d.stats["iterates"]
    times = np.array([t for t, _ in trace])
    assert len(trace) == d.iterations > 0
    assert np.all(np.diff(times) > 0) and 0 < times[0] and times[-1] <= d.wall_time_s
    problem = h2_problem(jflex.compleib.load("HE1"), 0)
    for _, theta in trace:
        ev = np.linalg.eigvals(np.asarray(closed_loop(problem, problem.gain(jnp.asarray(theta)))))
        assert ev.real.max() < -MARGIN
    assert min(np.max(np.abs(theta - d.theta)) for _, theta in trace) == 0.0


def test_readme_statespace_example():
    # The README's second example, as printed there: a second-order controller for two masses on springs given
    # as a python-control StateSpace (inputs (w, u), outputs (z1, z2, y)). Its H2 norm (README: 1.5201) is
    # recomputed by python-control on the closed loop assembled with numpy; D12 D_K D21 = 0 forces D_K = 0.
    A = np.array([[0, 1, 0, 0], [-2, -0.1, 1, 0], [0, 0, 0, 1], [1, 0, -1, -0.1]])
    sys = control.ss(A, [[0, 0], [0, 1], [0, 0], [1, 0]],
                     [[0, 0, 1, 0], [0, 0, 0, 0], [0, 0, 1, 0]], [[0, 0], [0, 1], [0.1, 0]])
    plant = jflex.Plant.from_statespace(sys, n_w=1, n_z=2)
    design = jflex.h2_design(plant, order=2)
    A_K, B_K, C_K, D_K = design.controller
    assert design.converged, design.message
    assert (A_K.shape, B_K.shape, C_K.shape, D_K.shape) == ((2, 2), (2, 1), (1, 2), (1, 1))
    assert np.max(np.abs(D_K)) == 0.0
    assert h2_python_control(plant, design.K, 2) == pytest.approx(design.h2_norm, rel=1e-8)
    assert design.h2_norm == pytest.approx(1.5201, abs=5e-5)


def test_infinite_h2_norm_is_never_certified_finite():
    """D11 + D12 D_K D21 = 0 must hold exactly (to rounding) for a finite H2 norm. (a) D11 = [1e8, 1e8 + 5e-4]
    with one scalar D_K: the least-squares residual 2.5e-4 is 1e4 times the rounding of those numbers (about
    2e-8), so the norm is infinite for every controller (a tolerance relative to D11 alone, 1e-10 x 1e8, let it
    pass). (b) D12 = 0 and D11 = 1e-13: no controller reaches D11, so it must be exactly 0. (c) The same plant as
    (a) with D11 = [1e8, 1e8] is solvable (D_K = -1e8): accepted."""
    A, B = -np.eye(1), np.ones((1, 1))

    def plant(D11, D12):
        return jflex.Plant(A=A, B1=B, B2=B, C1=np.ones((2, 1)), C2=np.ones((1, 1)), D11=np.asarray(D11),
                           D12=np.asarray(D12), D21=np.ones((1, 1)))

    with pytest.raises(ValueError, match="infinite for every controller"):
        h2_problem(plant([[1e8], [1e8 + 5e-4]], [[1.0], [1.0]]), 0)
    with pytest.raises(ValueError, match="infinite for every controller"):
        h2_problem(plant([[1e-13], [0.0]], [[0.0], [0.0]]), 0)
    problem = h2_problem(plant([[1e8], [1e8]], [[1.0], [1.0]]), 0)
    assert problem.n_parameters == 0
    K = -np.asarray(problem.gain(jnp.zeros(0)))
    np.testing.assert_allclose(K, [[-1e8]], rtol=1e-15)


# --------------------------------------------------------------------------- units and unattained infima


def _in_units(plant, s_w=1.0, s_z=1.0):
    """The plant with w in units s_w times smaller (B1, D11, D21 times s_w) and z likewise (C1, D11, D12)."""
    f = np.asarray
    return jflex.Plant(A=plant.A, B1=f(plant.B1) * s_w, B2=plant.B2, C1=f(plant.C1) * s_z, C2=plant.C2,
                       D11=f(plant.D11) * s_w * s_z, D12=f(plant.D12) * s_z, D21=f(plant.D21) * s_w)


@pytest.mark.parametrize("s_w, s_z", [(1e-8, 1.0), (1.0, 1e8), (1e-100, 1.0), (1.0, 1e80)])
def test_units_of_w_and_z_do_not_change_the_design(he1, he1_static, s_w, s_z):
    """Scaling the units of w by s_w and of z by s_z multiplies J by (s_w s_z)^2 and leaves the optimal controller
    unchanged (J = trace(M^T M L) with N N^T and M^T M scaled by s_w^2 and s_z^2). The design in the new units is
    certified, its H2 norm is s_w s_z times HE1's 0.09536 to 1e-12 relative (the power-of-two normalisation is
    exact; the measured error is rounding, 1e-15), and its gain is HE1's to 1e-9 relative (measured 3e-10: both
    runs stop at KKT points within 3e-11 of each other). Before the normalisation 1e-8 never left its start and
    1e-100 was certified at the unmoved start, 1.5 % above the optimum."""
    d = jflex.h2_design(_in_units(he1, s_w, s_z), 0, margin=MARGIN)
    assert d.converged and d.result == RESULTS.successful, d.message
    np.testing.assert_allclose(d.h2_norm / (s_w * s_z), he1_static.h2_norm, rtol=1e-12)
    assert np.max(np.abs(d.G - he1_static.G)) <= 1e-9 * np.max(np.abs(he1_static.G))


def test_units_outside_float64_are_refused(he1):
    """J = 0.0954^2 (s_w s_z)^2: with s_w = 1e-170 it is 1e-343, below float64's smallest normal number; with
    s_z = 1e160, 1e318, above its largest. Either is a clear error naming the units to change, not a design
    (before: 'J = 0 to rounding, a global minimum' at an arbitrary start, and 'no stabilising controller')."""
    for s_w, s_z in [(1e-170, 1.0), (1.0, 1e160)]:
        with pytest.raises(ValueError, match="outside float64's range: rescale"):
            jflex.h2_design(_in_units(he1, s_w, s_z), 0)
    with pytest.raises(ValueError, match="below float64's normal range"):
        jflex.h2_design(_in_units(he1, 1e-310, 1.0), 0)


def test_unattained_infimum_is_not_certified():
    """dx/dt = -x + u + w, z = x, y = x, u = k y (D12 = 0: free control): J(k) = 1 / (2 (1 - k)) for k < 1 falls to
    the infimum 0 as k -> -inf, attained by no controller. The design must say so (RESULTS.unbounded), not
    certify 'J = 0 to rounding, a global minimum' at k = -1e42 as it did. With every pole within 100 (a
    PoleBound) the minimiser exists: k = -99, J = 1/200, to 1e-8 relative (the barrier's end point; measured
    2e-10)."""
    plant = jflex.Plant(A=[[-1.0]], B1=[[1.0]], B2=[[1.0]], C1=[[1.0]], C2=[[1.0]], D12=[[0.0]])
    d = jflex.h2_design(plant, 0, starts=1)
    assert not d.converged and d.result == RESULTS.unbounded, d.message
    assert "grow without bound" in d.message and "global minimum" not in d.message
    bounded = jflex.h2_design(plant, 0, starts=1, constraints=(jflex.StabilityMargin(1e-3), jflex.PoleBound(100.0)))
    assert bounded.converged, bounded.message
    np.testing.assert_allclose(bounded.cost, 1 / 200, rtol=1e-8)
    np.testing.assert_allclose(bounded.K, [[-99.0]], rtol=1e-8)


def test_feedthrough_that_fixes_d_k_is_named():
    """D11 = 0 with D12 = D21 = 1: a finite H2 norm needs D_K = 0. For the unstable dx/dt = x + u + w a static
    controller is then u = 0: no stabilising start, and the message says that the feedthrough condition fixed D_K
    (not only 'no start could be brought inside the margin'). A start K0 = 0.5 is projected onto D_K = 0 with a
    warning. A first-order controller (D_K = 0, C_K, B_K, A_K free) stabilises it, with D_K exactly 0."""
    plant = jflex.Plant(A=[[1.0]], B1=[[1.0]], B2=[[1.0]], C1=[[1.0]], C2=[[1.0]], D12=[[1.0]], D21=[[1.0]])
    d = jflex.h2_design(plant, 0, starts=1)
    assert d.result == RESULTS.no_stabilising_start and "fixes 1 free entry of D_K" in d.message, d.message
    with pytest.warns(UserWarning, match="K0 is not an admissible gain"):
        jflex.h2_design(plant, 1, starts=1, K0=np.array([[0.5, 0.0], [0.0, -1.0]]))
    d1 = jflex.h2_design(plant, 1, starts=1)
    assert d1.result != RESULTS.no_stabilising_start and d1.spectral_abscissa <= -1e-3, d1.message
    assert d1.controller[3][0, 0] == 0.0
