"""Pins of the headline compensator designs (README, "Fixed-order compensator"; `jflex reproduce`).

The designs are those of the default `jflex.design_compensator` call on the paper problem (printed
H'22s, H'21s, rho = 1e-6, margin 0.01), with and without the bandwidth bound max |lambda| <= 1000
(conftest.py `default_designs`: the call `jflex reproduce` makes, computed once per session).

Every number is recomputed here from the returned N and P_w alone, with the paper's equations
built from scratch: the plant of eq. (14b, 16b) from the printed matrices, K* of eq. (15) by
scipy's Riccati solver, the compensator of eq. (17-19), the closed loop of eq. (20, 23) and the
cost of eq. (21, 22a, 26, 27) by scipy's Bartels-Stewart Lyapunov solver, in its dual form
J = trace(S X0~) (jflex computes trace((Q + C~^T G^T R G C~) L)); feasibility by numpy's
eigenvalues of that closed loop.
"""

import numpy as np
import pytest
import scipy.linalg
import scipy.optimize

import jflex

MARGIN = 0.01
BOUND = 1000.0
RHO = 1e-6
#: The paper's LQR weights (Section 4): Q = diag(0, 0, 0, 0, 0.015, 0, 0.005, 0.0005), R = I.
LQR_Q = np.diag([0.0, 0.0, 0.0, 0.0, 0.015, 0.0, 0.005, 0.0005])
LQR_R = np.eye(2)

#: J of today's default bounded designs (README table), measured from the default call on one and on two
#: BLAS threads (CI's process has two): (2, 2) 18.11120430046 and 18.11120430085, so it is checked to 1e-6
#: relative (issue 26's "same J", and its pinned 18.1112043); (1, 3) 18.1928534 and 18.1928500 (and
#: 18.1927740 on another build), certified points of the pair's face (the margin pair about to coalesce)
#: up to 4.4e-6 apart, so it is checked to 1e-5 about their middle. (2, 2)'s three best barrier runs end
#: within 2e-4 of each other (18.1255, 18.1269, 18.1289): which one the active-set phase finishes from
#: follows rounding, and the runs that end at 18.1265720 (another certified point, 8.5e-4 higher,
#: docs/compensator.md) are flagged by this pin.
BOUNDED_J = {(2, 2): 18.1112043, (1, 3): 18.1928137}
BOUNDED_J_RTOL = {(2, 2): 1e-6, (1, 3): 1e-5}
#: J of `jflex reproduce`'s margin-only designs (README table). The margin-only problem has no
#: minimiser in the valleys found (README): the end point depends on rounding (the default call in a
#: fresh process measured 14.3513 and 15.2756), so the pin is an upper bound, today's value + 1 %.
MARGIN_ONLY_J = {(2, 2): 14.41, (1, 3): 15.25}

STRUCTURES = [(2, 2), (1, 3)]
IDS = ["22", "13"]


def paper_plant():
    """(A, B, C) of eq. (14b, 16b) from the printed H'22s, H'21s: A = [[0, I], [-H'22s, 0]], B = [[0], [H'21s]],
    C = [I 0]."""
    H22, H21 = np.asarray(jflex.paper.H22P), np.asarray(jflex.paper.H21P)
    r, m = H21.shape
    A = np.block([[np.zeros((r, r)), np.eye(r)], [-H22, np.zeros((r, r))]])
    B = np.vstack([np.zeros((r, m)), H21])
    C = np.hstack([np.eye(r), np.zeros((r, r))])
    return A, B, C


def full_state_gain(A, B):
    """K* = R^-1 B^T P of eq. (15), P from scipy's CARE with the paper's weights."""
    P = scipy.linalg.solve_continuous_are(A, B, LQR_Q, LQR_R)
    return np.linalg.solve(LQR_R, B.T @ P)


def structure_matrices(obs_indices):
    """H0 and P0 of eq. (18, 19): H0 picks the last state of each block, P0 shifts down within each block."""
    p = sum(obs_indices)
    H0, P0 = np.zeros((len(obs_indices), p)), np.zeros((p, p))
    start = 0
    for i, li in enumerate(obs_indices):
        H0[i, start + li - 1] = 1.0
        for j in range(1, li):
            P0[start + j, start + j - 1] = 1.0
        start += li
    return H0, P0


def independent_loop(obs_indices, N, P_w):
    """The closed loop of eq. (17, 20, 23) and its LTR cost J (eq. 21-27), by scipy, from N and P_w alone.

    Plant x' = A x + B u_t, y = C x; compensator w' = P0 w + u_p, u_p = P_w u_t - N y, u_t = -H0 w. The cost
    weighs y1 = K* x - H0 w (eq. 24, 26) and rho |u_p|^2, with u_p = -(N C x + P_w H0 w), and the initial
    covariance X0~ = diag(B B^T, 0) (eq. 27): J = trace(S X0~), A_cl^T S + S A_cl + Q~ = 0.

    Returns:
        (A_cl, J, relative residual of the Lyapunov equation).
    """
    A, B, C = paper_plant()
    K = full_state_gain(A, B)
    H0, P0 = structure_matrices(obs_indices)
    N, P_w = np.asarray(N), np.asarray(P_w)
    A_cl = np.block([[A, -B @ H0], [-N @ C, P0 - P_w @ H0]])
    y1 = np.hstack([K, -H0])
    u_p = np.hstack([N @ C, P_w @ H0])
    Qt = y1.T @ y1 + RHO * u_p.T @ u_p
    S = scipy.linalg.solve_continuous_lyapunov(A_cl.T, -Qt)
    X0 = scipy.linalg.block_diag(B @ B.T, np.zeros((sum(obs_indices),) * 2))
    residual = np.linalg.norm(A_cl.T @ S + S @ A_cl + Qt) / np.linalg.norm(Qt)
    return A_cl, float(np.trace(S @ X0)), float(residual)


def independent_gradient(obs_indices, N, P_w, rho=RHO):
    """(J, dJ/dG, A_cl) at G = [N P_w] by scipy, from N and P_w alone (the closed loop and cost of
    `independent_loop`, at the LTR weight ``rho``): dJ/dG = 2 rho G Z L Z^T - (2 S L)[w rows] Z^T with Z = diag(C, H0) (u_p = -G Z x~),
    S and L from scipy's Lyapunov solves A_cl^T S + S A_cl + Q~ = 0, A_cl L + L A_cl^T + X0~ = 0."""
    A, B, C = paper_plant()
    K = full_state_gain(A, B)
    H0, P0 = structure_matrices(obs_indices)
    n, p = A.shape[0], sum(obs_indices)
    G = np.hstack([np.asarray(N), np.asarray(P_w)])
    A_cl = np.block([[A, -B @ H0], [-np.asarray(N) @ C, P0 - np.asarray(P_w) @ H0]])
    Z = scipy.linalg.block_diag(C, H0)
    y1 = np.hstack([K, -H0])
    Qt = y1.T @ y1 + rho * Z.T @ G.T @ G @ Z
    X0 = scipy.linalg.block_diag(B @ B.T, np.zeros((p, p)))
    S = scipy.linalg.solve_continuous_lyapunov(A_cl.T, -Qt)
    L = scipy.linalg.solve_continuous_lyapunov(A_cl, -X0)
    return float(np.trace(S @ X0)), 2 * rho * G @ Z @ L @ Z.T - (2 * S @ L)[n:, :] @ Z.T, A_cl


def independent_kkt(obs_indices, N, P_w, bound=None, active_rtol=1e-6, rho=RHO):
    """The relative KKT residual of G = [N P_w] for min J s.t. alpha(A_cl) <= -margin (and |lambda| <= bound),
    by scipy and numpy alone, in the certificate's measure: the larger of max_ij |G_ij (dJ/dG + sum_k nu_k
    dc_k/dG)_ij| / J and the complementarity max_k nu_k |c_k| / J, nu >= 0 by non-negative least squares
    (jflex's `kkt_residual` is not called).

    dJ/dG from `independent_gradient`; the constraint gradients from scipy's left and right eigenvectors
    (d lambda / dG = -conj(u_w) (Z v)^T / (u^H v), u_w the compensator rows of the left eigenvector) of every
    eigenvalue within ``active_rtol`` of the margin (d Re lambda) or of the bound (d |lambda|), one per
    conjugate pair.

    Returns:
        (kkt, J, multipliers, active constraint names).
    """
    J, gJ, A_cl = independent_gradient(obs_indices, N, P_w, rho)
    G = np.hstack([np.asarray(N), np.asarray(P_w)])
    n = A_cl.shape[0] - sum(obs_indices)
    Z = scipy.linalg.block_diag(paper_plant()[2], structure_matrices(obs_indices)[0])
    lam, U, V = scipy.linalg.eig(A_cl, left=True, right=True)
    gradients, names, gaps = [], [], []
    for i in np.flatnonzero(lam.imag >= 0):
        u, v = U[:, i], V[:, i]
        dlam = -np.outer(np.conj(u[n:]), Z @ v) / (np.conj(u) @ v)
        if abs(lam[i].real + MARGIN) <= active_rtol * MARGIN:
            gradients.append(np.real(dlam))
            names.append("margin")
            gaps.append(abs(lam[i].real + MARGIN))
        if bound is not None and abs(abs(lam[i]) - bound) <= active_rtol * bound:
            gradients.append(np.real(np.conj(lam[i]) * dlam) / abs(lam[i]))
            names.append("bound")
            gaps.append(abs(abs(lam[i]) - bound))
    b = G.ravel() * gJ.ravel()
    nu = np.zeros(0)
    if gradients:
        M = np.column_stack([G.ravel() * c.ravel() for c in gradients])
        nu = scipy.optimize.nnls(M, -b)[0]
        b = b + M @ nu
    return float(max(np.max(np.abs(b)), np.max(nu * np.array(gaps), initial=0.0)) / J), J, nu, names


def test_independent_gradient_is_the_derivative_of_J(start):
    """`independent_gradient` is dJ/dG of `independent_loop`'s J: central differences (step 1e-5 of the entry,
    the step of least error: 8e-5 at 1e-4, 3e-5 at 1e-7) at a stabilising gain (conftest's ``start``:
    `jflex.stabilising_start` of the (2, 2) problem, J 3400) agree with |G_ij| dJ/dG_ij to 2e-6 of J for every entry (twice the measured
    1.06e-6). A wrong sign, factor or block of the formula is off by the entry's whole share
    |G_ij dJ/dG_ij| / J, 1.3e-4 to 11 here."""
    G = np.asarray(start)
    r = paper_plant()[2].shape[0]
    J, gJ, _ = independent_gradient((2, 2), G[:, :r], G[:, r:])
    h = 1e-5
    for idx in np.ndindex(G.shape):
        E = np.zeros_like(G)
        E[idx] = h * abs(G[idx])
        Jp = independent_loop((2, 2), (G + E)[:, :r], (G + E)[:, r:])[1]
        Jm = independent_loop((2, 2), (G - E)[:, :r], (G - E)[:, r:])[1]
        assert abs((Jp - Jm) / (2 * h) - abs(G[idx]) * gJ[idx]) <= 2e-6 * J, idx


def test_independent_full_state_gain_is_the_problems():
    # The K* of the LTR target built here (scipy CARE) equals the one jflex puts in the problem, to 1e-9
    # relative: the scipy recomputations below weigh the same y1 = K* x - H0 w as the design did.
    A, B, _ = paper_plant()
    K = full_state_gain(A, B)
    K_jflex = np.asarray(jflex.full_state_design(jflex.paper_fast_subsystem()).K)
    np.testing.assert_allclose(K_jflex, K, rtol=1e-9, atol=1e-9 * np.abs(K).max())


@pytest.mark.parametrize("obs", STRUCTURES, ids=IDS)
def test_default_bounded_design_J(default_designs, obs):
    """J of the default bounded design: 18.1112043 for (2, 2) within 1e-6 relative, 18.1928137 for (1, 3)
    within 1e-5 (`BOUNDED_J`).

    J by scipy from the returned gains (module docstring); the design's own reported cost must agree
    with it to 1e-8 (the NOTES.md trap: a cost that an independent solve does not confirm).
    """
    d = default_designs[obs, BOUND]
    _, J, residual = independent_loop(obs, d.N, d.P_w)
    assert residual < 1e-10, residual
    assert abs(J - BOUNDED_J[obs]) <= BOUNDED_J_RTOL[obs] * BOUNDED_J[obs], J
    assert abs(d.cost - J) <= 1e-8 * J, (d.cost, J)


@pytest.mark.parametrize("obs", STRUCTURES, ids=IDS)
def test_default_bounded_design_is_a_feasible_kkt_point(default_designs, obs):
    """The default bounded design is converged: KKT residual <= 1e-6 (the issue's tolerance) by
    `independent_kkt` (scipy and numpy only; measured 4.1e-8 at the one-thread (2, 2) point and 5.7e-8 for
    (1, 3), where jflex's own certificate says 7.8e-8 and 8.2e-8), with the margin and the bound the active
    constraints and both multipliers positive; feasible by numpy's eigenvalues of the independently built
    closed loop (spectral abscissa <= -0.01, every |lambda| <= 1000, to 1e-9 relative: the design sits
    1e-10 inside), and both constraints active there (within 1e-6 relative: the README's minimiser on the
    margin and on the bound, with J above the margin-only end points)."""
    d = default_designs[obs, BOUND]
    assert d.converged, d.message
    kkt, _, nu, active = independent_kkt(obs, d.N, d.P_w, bound=BOUND)
    assert kkt <= 1e-6, (kkt, nu, active)
    assert set(active) == {"bound", "margin"}, active
    for name in ("bound", "margin"):  # the multiplier of each constraint (a coalesced pair may list it twice)
        assert sum(m for m, a in zip(nu, active) if a == name) > 0, (nu, active)
    A_cl, _, _ = independent_loop(obs, d.N, d.P_w)
    ev = np.linalg.eigvals(A_cl)
    alpha, radius = ev.real.max(), np.abs(ev).max()
    assert alpha <= -MARGIN * (1 - 1e-9), alpha
    assert radius <= BOUND * (1 + 1e-9), radius
    assert alpha >= -MARGIN * (1 + 1e-6) and radius >= BOUND * (1 - 1e-6), (alpha, radius)


def test_default_bounded_design_22_has_no_lower_feasible_neighbour(default_designs):
    """First-order optimality without any derivative, (2, 2): of 400 random relative perturbations
    G o (1 + h E) (h = 1e-7 to 1e-4), those that are feasible by numpy's eigenvalues (abscissa <= -0.01,
    |lambda| <= 1000) have a J (scipy) no lower than the design's, to 1e-12 relative. At a KKT point with
    non-negative multipliers every feasible direction raises J to first order; a point with a descent
    direction left (a negative multiplier, a non-stationary point) fails at the small h. Some
    perturbations must be feasible (both outcomes sampled).

    Not for (1, 3): there the margin holds a double eigenvalue (the pair has coalesced at -0.01), which a
    random perturbation splits to the wrong side almost always (1 of these 400 points was feasible), so
    the check has no sample; test_active_set.py projects the perturbations back onto the face of the
    pair's cluster constraints and the bound instead, for both structures."""
    obs = (2, 2)
    d = default_designs[obs, BOUND]
    G = np.asarray(d.G)
    N0 = G.shape[1] - len(obs)
    _, J, _ = independent_loop(obs, G[:, :N0], G[:, N0:])
    rng = np.random.default_rng(11)
    feasible = 0
    for h in (1e-7, 1e-6, 1e-5, 1e-4):
        for _ in range(100):
            Gp = G * (1 + h * rng.standard_normal(G.shape))
            A_cl, Jp, _ = independent_loop(obs, Gp[:, :N0], Gp[:, N0:])
            ev = np.linalg.eigvals(A_cl)
            if ev.real.max() <= -MARGIN and np.abs(ev).max() <= BOUND:
                feasible += 1
                assert Jp >= J * (1 - 1e-12), (h, Jp, J)
    assert 10 <= feasible <= 390, feasible


@pytest.mark.parametrize("obs", STRUCTURES, ids=IDS)
def test_default_margin_only_design(default_designs, obs):
    """The margin-only default (no pole bound): J at most today's + 1 % (14.41 -> 14.55 for (2, 2), 15.25 ->
    15.40 for (1, 3)), by scipy; feasible by numpy (abscissa <= -0.01); and not converged, saying why: the
    problem has no minimiser in the valley found (README), so a refactor that reports convergence here is
    wrong. The message names the KKT residual above the 1e-6 tolerance, which must be the residual
    `jflex.kkt_residual` gives (measured 6.3e-3 and 3.1e-2)."""
    d = default_designs[obs, None]
    A_cl, J, residual = independent_loop(obs, d.N, d.P_w)
    assert residual < 1e-10, residual
    assert J <= 1.01 * MARGIN_ONLY_J[obs], J
    assert abs(d.cost - J) <= 1e-8 * J, (d.cost, J)
    assert np.linalg.eigvals(A_cl).real.max() <= -MARGIN * (1 - 1e-9)
    assert d.converged is False
    assert independent_kkt(obs, d.N, d.P_w)[0] > 1e-6  # not a KKT point by scipy either (measured 4.0e-3, (2, 2))
    kkt = jflex.kkt_residual(default_designs.problem(obs), d.G, margin=MARGIN)["kkt"]
    assert kkt > 1e-6
    assert "NOT converged" in d.message and f"relative KKT residual {kkt:.2e}" in d.message, d.message


@pytest.mark.parametrize("obs", STRUCTURES, ids=IDS)
def test_design_controller_closes_the_papers_loop(default_designs, obs):
    """`Design.controller` (A_K, B_K, C_K, D_K) of the bounded design, closed around the printed plant as
    x' = A x + B u, u = C_K x_K + D_K y, x_K' = A_K x_K + B_K y, is the closed loop of eq. (17, 20) built
    here from N and P_w (`independent_loop`), entry by entry (to 1e-12 relative: the same products)."""
    d = default_designs[obs, BOUND]
    A_K, B_K, C_K, D_K = (np.asarray(x) for x in d.controller)
    A, B, C = paper_plant()
    closed = np.block([[A + B @ D_K @ C, B @ C_K], [B_K @ C, A_K]])
    A_cl, _, _ = independent_loop(obs, d.N, d.P_w)
    np.testing.assert_allclose(closed, A_cl, rtol=1e-12, atol=1e-12 * np.abs(A_cl).max())
    assert np.all(D_K == 0) and D_K.shape == (2, 4)
