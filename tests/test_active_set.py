"""Tests of the active-set phase (jflex/_active_set.py): eigenvalue derivatives, projection, the bounded design."""

import jax
import numpy as np
import pytest
import scipy.linalg

from jflex.design import closed_loop, design_compensator, kkt_residual, moerder_calise
from jflex.design.constraints import (
    bound_pair_constraints,
    constraint_values,
    face_constraints,
    face_newton,
    margin_pair_constraints,
    pair_invariants,
    project_onto_face,
)
from jflex.design.derivatives import eigen_factor
from jflex.design.constraints import FACE_TARGET, PAIR_CONSTRAINTS

MARGIN = 0.01
BOUND = 1000.0
BOTH = ("margin", "pole_magnitude")


@pytest.fixture(scope="session")
def bounded_design(paper_problem, start):
    """The bounded paper problem (2, 2) from the default start with a reduced interior-point budget.

    The interior point stops at the iteration limit (J 28.7); the active-set phase then runs.
    """
    return design_compensator(paper_problem, None, start, max_pole_magnitude=BOUND, max_iterations=150, max_inner=30)


@pytest.fixture(scope="session")
def bounded_design_13(default_designs):
    """The default bounded call for the paper's printed structure (1, 3) (multi-start, polish, active set),
    shared with tests/test_pins_design.py (conftest.py `default_designs`).

    Its active-set phase ends on the face of the rightmost pair's cluster constraints: the pair is about
    to coalesce on the margin (README, fixed-order compensator).
    """
    return default_designs.problem((1, 3)), default_designs[(1, 3), BOUND]


def _scipy_cost(problem, G):
    """J = trace(Q~ L) by scipy's Bartels-Stewart solver (independent of jflex's solvers)."""
    A_c = np.asarray(closed_loop(problem, G))
    C, Gn = np.asarray(problem.C_aug), np.asarray(G)
    Qt = np.asarray(problem.Q) + C.T @ Gn.T @ np.asarray(problem.R) @ Gn @ C
    L = scipy.linalg.solve_continuous_lyapunov(A_c, -np.asarray(problem.X0))
    return float(np.trace(Qt @ L))


def test_constraint_derivatives_match_central_differences(paper_problem, start):
    # First and second directional derivatives of c_m = alpha + margin and c_f = (rho - bound) / bound
    # (perturbation theory in the eigen basis) against central differences of numpy's eigenvalues along a
    # random relative direction h E at the start. The differences' truncation error falls as h^2 (exact
    # derivatives; a wrong one leaves an O(1) error): for the first derivatives 1.3e-4 at h = 1e-3 and
    # 1.3e-6 at h = 1e-4 for c_m. Tolerances where truncation and rounding are both small (measured
    # 1.3e-8 and 5.5e-10 at h = 1e-5 for the first; 1.8e-6 (c_m, h = 1e-4) and 2.2e-4 (c_f, h = 1e-3,
    # whose second difference is 1e-10 of |c_f| ~ 0.9 and loses digits at smaller h) for the second).
    G = np.asarray(start)
    E0 = np.random.default_rng(3).standard_normal(G.shape)
    cons = face_constraints(paper_problem, G, eigen_factor(closed_loop(paper_problem, G)), MARGIN, BOUND, BOTH)

    def c(E):
        ev = np.linalg.eigvals(np.asarray(closed_loop(paper_problem, G * (1 + E))))
        return np.array([ev.real.max() + MARGIN, (np.abs(ev).max() - BOUND) / BOUND])

    def errors(h, i):
        E = h * E0
        x = E.ravel()
        plus, centre, minus = c(E), c(0 * E), c(-E)
        d1 = float(x @ np.asarray(cons.jacobian)[:, i])
        d2 = float(x @ np.asarray(cons.hessians)[i] @ x)
        return (abs(d1 - (plus[i] - minus[i]) / 2) / abs(d1),
                abs(d2 - (plus[i] - 2 * centre[i] + minus[i])) / abs(d2))

    np.testing.assert_allclose(np.asarray(cons.values), c(0 * E0), rtol=1e-12)
    ratio = errors(1e-3, 0)[0] / errors(1e-4, 0)[0]
    assert 50 < ratio < 200  # h^2: 100
    for i in range(2):
        assert errors(1e-5, i)[0] <= 1e-7
    assert errors(1e-4, 0)[1] <= 1e-5
    assert errors(1e-3, 1)[1] <= 1e-3


def _conjugate_pair_basis(A_c):
    """U (orthogonal) whose first two columns span the real invariant subspace of the rightmost complex pair."""
    ev, W = np.linalg.eig(A_c)
    k = max((i for i in range(ev.size) if ev[i].imag > 0), key=lambda i: ev[i].real)
    return np.linalg.qr(np.stack([W[:, k].real, W[:, k].imag], axis=1), mode="complete")[0], ev[k]


def _numpy_pair_near(problem, G, target):
    """(s, p) of numpy's complex eigenvalue nearest ``target`` and its conjugate."""
    ev = np.linalg.eigvals(np.asarray(closed_loop(problem, G)))
    lam = ev[np.argmin(np.abs(ev - target))]
    return np.array([2 * lam.real, abs(lam) ** 2])


def test_pair_invariants_are_sum_and_product_of_the_pair(paper_problem, start):
    # An identity: trace and determinant of A_c on the invariant subspace of a conjugate pair are its sum
    # and product (numpy's eigenvalues), to rounding; the subspace from a basis perturbed by 1e-3 (the
    # Riccati iteration corrects it).
    A_c = np.asarray(closed_loop(paper_problem, start))
    U, lam = _conjugate_pair_basis(A_c)
    U_off = np.linalg.qr(U + 1e-3 * np.random.default_rng(2).standard_normal(U.shape))[0]
    for basis in (U, U_off):
        np.testing.assert_allclose(np.asarray(pair_invariants(A_c, basis)), [2 * lam.real, abs(lam) ** 2],
                                   rtol=1e-10)


def test_pair_constraints_are_the_root_conditions(rng):
    # The cluster constraints against their definition, on 20000 random real (s, p) (roots real or complex,
    # inside and outside): both roots of z^2 - s z + p have Re <= -margin iff c_sum <= 0 and c_product <= 0;
    # both lie in |z| <= R iff c_fast_product <= 0 and c_fast_q <= 0 (the Jury test). Roots by numpy.
    margin, R = MARGIN, 10.0
    s = rng.uniform(-30.0, 10.0, 20000)
    p = rng.uniform(-50.0, 200.0, 20000)
    roots = np.array([np.roots([1.0, -si, pi]) for si, pi in zip(s, p)])
    c_sum, c_product = (np.asarray(c) for c in margin_pair_constraints(s, p, margin))
    c_fp, c_fq = (np.asarray(c) for c in bound_pair_constraints(s, p, R))
    in_margin = np.all(roots.real <= -margin, axis=1)
    in_disc = np.all(np.abs(roots) <= R, axis=1)
    assert 0.1 < in_margin.mean() < 0.9 and 0.1 < in_disc.mean() < 0.9  # both outcomes sampled
    np.testing.assert_array_equal(in_margin, (c_sum <= 0) & (c_product <= 0))
    np.testing.assert_array_equal(in_disc, (c_fp <= 0) & (c_fq <= 0))


def test_pair_invariant_derivatives_match_central_differences(paper_problem, start):
    # (s, p) differentiated by JAX through the Riccati iteration of the pair's subspace (the basis fixed
    # at G), against central differences of numpy's eigenvalues of the pair along a random relative
    # direction: truncation O(h^2), so the error falls by about 100 from h = 1e-3 to 1e-4; at h = 1e-4
    # within 1e-6 (first) and 1e-4 (second).
    G = np.asarray(start)
    U, lam = _conjugate_pair_basis(np.asarray(closed_loop(paper_problem, G)))
    E0 = np.random.default_rng(5).standard_normal(G.shape)

    def sp(G):
        return pair_invariants(closed_loop(paper_problem, G), U)

    jac = np.asarray(jax.jacfwd(sp)(G)).reshape(2, -1)
    hess = np.asarray(jax.hessian(sp)(G)).reshape(2, G.size, G.size)

    def errors(h, i):
        E = h * E0 * G
        x = E.ravel()
        plus, centre, minus = (_numpy_pair_near(paper_problem, G + t * E, lam) for t in (1, 0, -1))
        d1, d2 = float(x @ jac[i]), float(x @ hess[i] @ x)
        return (abs(d1 - (plus[i] - minus[i]) / 2) / abs(d1),
                abs(d2 - (plus[i] - 2 * centre[i] + minus[i])) / abs(d2))

    for i in range(2):
        coarse, fine = errors(1e-3, i), errors(1e-4, i)
        assert 30 < coarse[0] / fine[0] < 300
        assert fine[0] <= 1e-6 and fine[1] <= 1e-4


def test_projection_lands_on_the_face(paper_problem, bounded_design):
    # From a point moved off the face (a relative perturbation of 1e-4 of every gain), six Newton steps put
    # both constraints back at FACE_TARGET (-1e-10), up to the eigenvalues' rounding at |G| ~ 1e6 (1e-12).
    G = np.asarray(bounded_design.G) * (1 + 1e-4 * np.random.default_rng(0).standard_normal(bounded_design.G.shape))
    before = np.asarray(constraint_values(paper_problem, G, MARGIN, BOUND, BOTH))
    assert np.max(np.abs(before - FACE_TARGET)) > 1e-6
    P, err = project_onto_face(paper_problem, G, MARGIN, BOUND, BOTH)
    ev = np.linalg.eigvals(np.asarray(closed_loop(paper_problem, P)))
    assert abs(ev.real.max() + MARGIN - FACE_TARGET) < 1e-12
    assert abs((np.abs(ev).max() - BOUND) / BOUND - FACE_TARGET) < 1e-12
    assert float(err) < 1e-12
    assert np.max(np.abs(P / G - 1)) < 1e-2  # a nearby point, not a jump


def test_bounded_design_reaches_a_kkt_point(paper_problem, bounded_design):
    # The target: a KKT point to 1e-6 in relative coordinates. `kkt_residual` differentiates J and
    # the constraints by autodiff, independently of the closed forms the face method uses; the point must be
    # feasible by numpy's eigenvalues, both constraints active with positive multipliers, and its J confirmed
    # by scipy. (No Moerder-Calise fixed-point claim here: with both constraints active its safeguarded step
    # is blocked by construction, so an unchanged J is no evidence of stationarity.)
    d = bounded_design
    assert d.converged, d.message
    assert "active-set phase" in d.message
    phase = d.history["active_set"]
    assert phase["kept"] and phase["cost_after"] < phase["cost_before"]
    k = kkt_residual(paper_problem, d.G, margin=MARGIN, max_pole_magnitude=BOUND)
    assert k["kkt"] <= 1e-6 and d.kkt <= 1e-6
    # Active: the margin and the bound, the bound held on the fastest pair (its eigenvalue's condition number
    # is above DEFECTIVE_CONDITION: the pair's product |lambda_1 lambda_2| <= R^2, the same set as
    # |lambda| <= R for a conjugate pair); both multipliers positive.
    assert set(k["active"]) == {"margin", "fast_pair_product"} and min(k["multipliers"].values()) > 0
    ev = np.linalg.eigvals(np.asarray(closed_loop(paper_problem, d.G)))
    assert -MARGIN - 1e-9 <= ev.real.max() <= -MARGIN * (1 - 1e-9)
    assert BOUND * (1 - 1e-9) <= np.abs(ev).max() <= BOUND * (1 + 1e-9)
    assert abs(_scipy_cost(paper_problem, d.G) - d.cost) <= 1e-8 * d.cost


@pytest.mark.parametrize("obs, active", [((2, 2), BOTH), ((1, 3), PAIR_CONSTRAINTS + ("pole_magnitude",))],
                         ids=["22", "13"])
def test_bounded_kkt_point_is_a_local_minimum_on_the_face(default_designs, obs, active):
    # Second-order check, independent of the Hessians, at the default bounded designs (`jflex reproduce`'s,
    # shared with tests/test_pins_design.py) of both structures: feasible points near the end point (random
    # relative perturbations of 1e-4 and 1e-3, projected back onto the face of its active constraints: the
    # margin and the bound for (2, 2), the rightmost pair's cluster constraints and the bound for (1, 3))
    # have a J (scipy) no lower than its J. The projected points must be feasible by numpy's eigenvalues
    # (abscissa <= -0.01, every |lambda| <= 1000, to 1e-9 relative: the face lies 1e-10 inside). Measured
    # increases of J: 8e-3 to 36 (relative) for (2, 2), 1.6e-5 to 8e-3 for (1, 3).
    problem, d = default_designs.problem(obs), default_designs[obs, BOUND]
    G = np.asarray(d.G)
    J = _scipy_cost(problem, G)
    rng = np.random.default_rng(1)
    for scale in (1e-4, 1e-3):
        for _ in range(2):
            P, err = project_onto_face(problem, G * (1 + scale * rng.standard_normal(G.shape)), MARGIN, BOUND,
                                       active)
            assert float(err) < 1e-9
            ev = np.linalg.eigvals(np.asarray(closed_loop(problem, P)))
            assert ev.real.max() <= -MARGIN * (1 - 1e-9) and np.abs(ev).max() <= BOUND * (1 + 1e-9)
            assert _scipy_cost(problem, P) >= J * (1 - 1e-12)


def test_face_newton_stops_at_once_at_its_own_end_point(paper_problem, bounded_design):
    # Restarted from the KKT point it found, the method is already stationary (no iteration) and the
    # multipliers agree with those of kkt_residual (least squares there, the same stationarity system).
    r = face_newton(paper_problem, bounded_design.G, margin=MARGIN, max_pole_magnitude=BOUND,
                    active=tuple(bounded_design.multipliers))
    assert r.converged and r.iterations == 0 and r.stationarity <= 1e-7
    for name, nu in bounded_design.multipliers.items():
        assert r.multipliers[name] == pytest.approx(nu, rel=1e-4)


def test_active_set_resolution_and_errors(paper_problem, start):
    # Default: on for barrier-newton on the margin formulation with a pole bound, off otherwise.
    from jflex.design import ActiveSet
    from jflex.design.solvers import preset

    assert isinstance(preset(paper_problem, max_pole_magnitude=BOUND), ActiveSet)
    assert not isinstance(preset(paper_problem), ActiveSet)
    assert not isinstance(preset(paper_problem, formulation="shifted", max_pole_magnitude=BOUND), ActiveSet)
    assert not isinstance(preset(paper_problem, "lbfgs", max_pole_magnitude=BOUND), ActiveSet)
    with pytest.raises(ValueError, match="rounds"):
        ActiveSet(None, rounds=0)
    with pytest.raises(ValueError, match="active_set"):
        design_compensator(paper_problem, "lbfgs", start, active_set=True)
    with pytest.raises(ValueError, match="max_pole_magnitude is None"):
        face_newton(paper_problem, start, margin=MARGIN, active=("pole_magnitude",))
    with pytest.raises(ValueError, match="active must be"):
        face_newton(paper_problem, start, margin=MARGIN, active=("spectral_radius",))
    with pytest.raises(ValueError, match="active must be"):
        face_newton(paper_problem, start, margin=MARGIN, active=("margin", "pair_sum"))
    # At the start the rightmost eigenvalue is real and the next is one of a conjugate pair: no cluster.
    with pytest.raises(ValueError, match="conjugate pair or two real"):
        face_newton(paper_problem, start, margin=MARGIN, active=PAIR_CONSTRAINTS)


def test_moerder_calise_respects_the_pole_bound(paper_problem, start):
    # 30 Moerder-Calise iterations from the start move the fastest pole out from r0 to r1 > r0; with the
    # bound (r0 + r1) / 2 every accepted iterate keeps all poles inside it, and J still decreases.
    def fastest(G):
        return float(np.abs(np.linalg.eigvals(np.asarray(closed_loop(paper_problem, G)))).max())

    G_free, _, _ = moerder_calise(paper_problem, start, margin=MARGIN, max_iterations=30)
    r0, r1 = fastest(start), fastest(G_free)
    assert r1 > 1.01 * r0
    bound = 0.5 * (r0 + r1)
    G, _, hist = moerder_calise(paper_problem, start, margin=MARGIN, max_pole_magnitude=bound, max_iterations=30)
    assert fastest(G) <= bound
    assert np.linalg.eigvals(np.asarray(closed_loop(paper_problem, G))).real.max() < -MARGIN
    assert all(b < a for a, b in zip(hist, hist[1:]))


def test_bounded_design_13_reaches_a_kkt_point_on_the_pair_face(bounded_design_13):
    # The printed structure (1, 3) with the bound: the margin's eigenvalue pair is about to coalesce at the
    # end (the single-eigenvalue face stalls there); the phase's last round holds the pair's cluster
    # constraints and the bound's, with non-negative multipliers. The same independent checks as for (2, 2):
    # kkt_residual (autodiff) <= 1e-6, feasibility by numpy, J by scipy (no Moerder-Calise fixed-point
    # claim: on the active constraints its step is blocked by construction).
    problem, d = bounded_design_13
    assert d.converged, d.message
    last = d.history["active_set"]["rounds"][-1]
    # (the bound on the fastest pair too: its eigenvalue's condition number, about 2.7e3, is above DEFECTIVE_CONDITION)
    assert set(PAIR_CONSTRAINTS) <= set(last["active"]) and "fast_pair_product" in last["active"]
    assert min(last["multipliers"].values()) >= 0 and last["stationarity"] <= 1e-7
    assert kkt_residual(problem, d.G, margin=MARGIN, max_pole_magnitude=BOUND)["kkt"] <= 1e-6
    ev = np.linalg.eigvals(np.asarray(closed_loop(problem, d.G)))
    assert ev.real.max() <= -MARGIN * (1 - 1e-9) and np.abs(ev).max() <= BOUND * (1 + 1e-9)
    assert abs(_scipy_cost(problem, d.G) - d.cost) <= 1e-8 * d.cost
