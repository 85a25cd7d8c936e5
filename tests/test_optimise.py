"""Tests of the compensator optimisation (issue 5, part 3): start, methods, KKT measure, honesty of the result."""

import jax
import numpy as np
import pytest
import scipy.linalg

from jflex.design import closed_loop, design_compensator, kkt_residual, ltr_cost, moerder_calise, stabilising_start
from jflex.design.derivatives import ltr_gradient
from jflex.design.solvers import barrier_newton_host, Objective, barrier_newton_run, phi_model

MARGIN = 0.01


@pytest.fixture(scope="session")
def default_design(paper_problem, start):
    """The default method from the default start, with a reduced iteration budget (shared by the tests)."""
    return design_compensator(paper_problem, None, start, max_iterations=150, max_inner=30)


def _kron_phi_model(*args):
    """`phi_model` with the Kronecker solver (evaluated whole, in the first phase)."""
    return phi_model(*args, solver="kron")


def _abscissa(problem, G):
    return np.max(np.linalg.eigvals(np.asarray(closed_loop(problem, G))).real)


def test_stabilising_start_has_margin(paper_problem, start):
    # G = 0 has abscissa 0 (undamped plant, nilpotent P0); the start must clear -0.05.
    assert _abscissa(paper_problem, np.zeros((4, 6))) > -1e-9
    assert _abscissa(paper_problem, start) < -0.05


def test_stabilising_start_can_keep_a_pole_bound(paper_problem, start):
    """From the start (abscissa below -0.05), move the abscissa down to -0.2 with every pole kept inside r = 1.5
    times the start's largest |lambda|: by numpy's eigenvalues the result meets both (the bound is a barrier
    at every step, so no iterate leaves it)."""
    ev = np.linalg.eigvals(np.asarray(closed_loop(paper_problem, start)))
    r = 1.5 * float(np.max(np.abs(ev)))
    G, ok = stabilising_start(paper_problem, start, target_abscissa=-0.2, max_pole_magnitude=r)
    ev = np.linalg.eigvals(np.asarray(closed_loop(paper_problem, G)))
    assert ok and ev.real.max() < -0.2 and np.abs(ev).max() < r


def test_g0_that_does_not_stabilise_is_rejected(paper_problem):
    with pytest.raises(ValueError, match="does not stabilise"):
        design_compensator(paper_problem, G0=np.zeros((4, 6)))


def test_bad_method_and_formulation(paper_problem, start):
    with pytest.raises(ValueError, match="method"):
        design_compensator(paper_problem, "bfgs", start)
    with pytest.raises(ValueError, match="formulation"):
        design_compensator(paper_problem, None, start, formulation="penalty")
    with pytest.raises(ValueError, match="unknown options"):
        design_compensator(paper_problem, None, start, learning_rate=1.0)


def test_default_design_is_feasible_and_improves(paper_problem, start, default_design):
    d = default_design
    # The margin constraint holds (alpha <= -0.01) and the cost fell from the start's.
    assert d.spectral_abscissa <= -MARGIN * (1 - 1e-9)
    assert _abscissa(paper_problem, d.G) <= -MARGIN * (1 - 1e-9)
    assert d.cost < 0.5 * float(ltr_cost(paper_problem, start))
    assert d.N.shape == (4, 4) and d.P_w.shape == (4, 2)


def test_reported_cost_matches_scipy(paper_problem, default_design):
    # Independent solve (scipy Bartels-Stewart) of eq. (22b) at the reported gain; the NOTES.md trap.
    d = default_design
    G = np.asarray(d.G)
    Ac = np.asarray(closed_loop(paper_problem, G))
    L = scipy.linalg.solve_continuous_lyapunov(Ac, -np.asarray(paper_problem.X0))
    res = np.linalg.norm(Ac @ L + L @ Ac.T + np.asarray(paper_problem.X0)) / np.linalg.norm(Ac @ L)
    Ct, R, Q = (np.asarray(m) for m in (paper_problem.C_aug, paper_problem.R, paper_problem.Q))
    J_scipy = np.trace((Q + Ct.T @ G.T @ R @ G @ Ct) @ L)
    assert res < 1e-8
    assert np.isclose(d.cost, J_scipy, rtol=1e-7)
    assert d.cost > 0


def test_converged_flag_is_honest(default_design):
    # The message says whether the run converged, and the flag agrees with the KKT residual computed by scipy
    # alone (tests/test_pins_design.py `independent_kkt`, margin counted active within 1e-2 of it): after 150
    # iterations the point is far from stationary (measured 1.1e-2 by scipy, 2.2e-2 by jflex's certificate),
    # so converged must be False; the same J by scipy to 1e-8 (the same problem).
    from test_pins_design import independent_kkt

    d = default_design
    assert ("NOT converged" in d.message) == (not d.converged)
    assert np.isfinite(d.kkt) and d.iterations > 0
    kkt, J, _, _ = independent_kkt((2, 2), d.N, d.P_w, active_rtol=1e-2)
    assert abs(J - d.cost) <= 1e-8 * J, (J, d.cost)
    assert d.converged == (kkt <= 1e-6) and not d.converged, (kkt, d.message)


def test_kkt_residual_without_active_constraint_is_relative_stationarity(paper_problem, start):
    # At the start (abscissa < -0.05, margin 0.01 inactive) kkt = |G o grad J| / J with grad J from eq. (22c).
    out = kkt_residual(paper_problem, start, margin=MARGIN)
    g = np.asarray(ltr_gradient(paper_problem, start))
    J = float(ltr_cost(paper_problem, start))
    assert out["active"] == []
    assert np.isclose(out["kkt"], np.linalg.norm(np.asarray(start) * g) / J, rtol=1e-8)


def test_kkt_residual_uses_the_margin_multiplier(paper_problem, default_design):
    # On the margin, kkt = min_{nu >= 0} max(|G o (grad J + nu grad alpha)| / J, nu |alpha + margin| / J),
    # and the complementarity term is nu |c| / J exactly.
    d = default_design
    out = kkt_residual(paper_problem, d.G, margin=MARGIN)
    assert all(nu >= 0 for nu in out["multipliers"].values())
    assert out["active"] == ["margin"]
    nu = out["multipliers"]["margin"]
    c = abs(_abscissa(paper_problem, d.G) + MARGIN)
    assert out["complementarity"] == pytest.approx(nu * c / d.cost, rel=1e-6, abs=1e-300)
    # Here the multiplier is used: it lowers the residual below the plain relative stationarity.
    assert nu > 0 and out["kkt"] < out["stationarity"]


def test_moerder_calise_decreases_and_keeps_margin(paper_problem, start):
    # The fixed-point iteration with its safeguarded step: J decreases monotonically, the margin holds.
    G, k, history = moerder_calise(paper_problem, start, margin=MARGIN, max_iterations=10)
    assert k >= 1 and len(history) >= 2
    assert np.all(np.diff(history) < 0)
    assert _abscissa(paper_problem, G) < -MARGIN


def test_lbfgs_short_run_is_feasible(paper_problem, start):
    # optax L-BFGS on the barrier function: destabilising steps rejected, the cost falls.
    d = design_compensator(paper_problem, "lbfgs", start, steps_per_stage=10, mu_final=1e-2)
    assert d.spectral_abscissa < -MARGIN
    assert d.cost < float(ltr_cost(paper_problem, start))


# --------------------------------------------------------------------------- a well-conditioned instance: rho = 1


@pytest.fixture(scope="session")
def rho1_problem(paper_problem):
    from jflex.design import ltr_problem

    p = paper_problem
    return ltr_problem(p.A, p.B, p.C, p.K_full, p.structure.obs_indices, 1.0)


@pytest.fixture(scope="session")
def rho1_design(rho1_problem, start):
    return design_compensator(rho1_problem, None, start)


def test_rho1_design_reaches_kkt_and_matches_moerder_calise(rho1_problem, rho1_design, start):
    # At rho = 1 the gains stay O(1) and the problem is well conditioned: the default must reach the
    # issue's KKT tolerance (1e-6, relative), and Moerder-Calise from the same start must end at the same
    # minimum (it stops when the margin blocks its step: within 1e-4 relative, and not below the
    # default's J). No Moerder-Calise fixed-point claim at the end point: the margin is active there
    # (abscissa -0.010007, multiplier 0.29, plain stationarity 1.8e-5), the full Moerder-Calise step
    # moves G by 6.8 % and destabilises the loop (abscissa +0.29), so the safeguarded step is blocked by
    # the constraint and an unchanged J is no evidence of stationarity.
    #
    # The KKT residual is checked by scipy alone, not by the certificate's own number (tests/test_pins_design.py
    # `independent_kkt` at rho = 1: scipy's Lyapunov solves and eigenvectors; the margin counted active within
    # 1e-3 of it, since the end point sits 6.8e-4 of the margin inside): measured 8.4e-9 (the certificate:
    # 1.1e-9), with the margin's multiplier positive; and the same J by scipy to 1e-8 (measured 5e-9).
    from test_pins_design import independent_kkt

    d = rho1_design
    assert d.converged, d.message
    kkt, J, nu, active = independent_kkt((2, 2), d.N, d.P_w, active_rtol=1e-3, rho=1.0)
    assert abs(J - d.cost) <= 1e-8 * J, (J, d.cost)
    assert kkt <= 1e-6 and active == ["margin"] and nu[0] > 0, (kkt, nu, active)
    assert d.spectral_abscissa <= -MARGIN * (1 - 1e-9)
    _, _, history = moerder_calise(rho1_problem, start, margin=MARGIN, max_iterations=3000)
    assert abs(history[-1] - d.cost) / d.cost < 1e-4
    assert d.cost <= history[-1] * (1 + 1e-9)


def test_rho_continuation_schedule_and_errors(paper_problem):
    from jflex.design import BarrierNewton, MultiStart, Polish, Portfolio, RhoContinuation
    from jflex.design.solvers import DEFAULT_PORTFOLIO, preset

    # Decades from 1 down to (excluding) the problem's rho = 1e-6, for True and for "portfolio".
    decades = (1.0, 0.1, 0.01, 1e-3, 1e-4, 1e-5)
    newton = BarrierNewton()
    assert RhoContinuation(newton).stages(paper_problem) == decades
    assert RhoContinuation(newton, ()).stages(paper_problem) == ()
    assert RhoContinuation(newton, (1e-2, 1e-7)).stages(paper_problem) == (1e-2,)
    with pytest.raises(ValueError, match="decreasing"):
        RhoContinuation(newton, (1e-3, 1e-2))
    assert RhoContinuation(newton, np.array([1e-2, 1e-7])).stages(paper_problem) == (1e-2,)
    assert preset(paper_problem, G0_given=True, rho_continuation=True).solver.stages(paper_problem) == decades
    # The default (None): the portfolio without G0, no continuation from a given G0 or for another method.
    default = preset(paper_problem)
    assert isinstance(default, Polish) and isinstance(default.solver, MultiStart)
    portfolio = default.solver.solver
    assert isinstance(portfolio, Portfolio)
    assert [(bool(r.stages(paper_problem)), r.solver.mu0) for r in portfolio.solvers] == list(DEFAULT_PORTFOLIO)
    assert preset(paper_problem, G0_given=True).solver.stages(paper_problem) == ()
    assert not isinstance(preset(paper_problem, "adam").solver, RhoContinuation)
    with pytest.raises(ValueError, match="'portfolio'"):
        preset(paper_problem, rho_continuation="always")
    with pytest.raises(ValueError, match="barrier-newton"):
        design_compensator(paper_problem, "adam", np.zeros((4, 6)) + 1.0, rho_continuation=True)


def test_portfolio_keeps_the_lowest_cost(paper_problem, start):
    # "portfolio" (the default without G0) runs the DEFAULT_PORTFOLIO from the same start and keeps
    # the lowest J; each run is checked against its own single-run call (same start, budget, mu0).
    from jflex.design.solvers import DEFAULT_PORTFOLIO

    budget = dict(max_iterations=40, max_inner=20)
    best = design_compensator(paper_problem, None, start, rho_continuation="portfolio", **budget)
    runs = best.history["runs"]
    assert [(r["rho_continuation"], r["mu0"]) for r in runs] == list(DEFAULT_PORTFOLIO)
    alone = [design_compensator(paper_problem, None, start, rho_continuation=continued, mu0=mu0, **budget)
             for continued, mu0 in DEFAULT_PORTFOLIO]
    for run, single in zip(runs, alone):
        assert abs(run["cost"] - single.cost) <= 1e-9 * single.cost
    assert best.cost == pytest.approx(min(r.cost for r in alone), rel=1e-9)
    assert best.iterations == sum(r.iterations for r in alone)
    assert f"best of {len(DEFAULT_PORTFOLIO)} runs" in best.message
    # A mu0 given by the caller replaces the portfolio's: the runs at two mu0 become one each.
    from jflex.design.solvers import preset

    assert len(preset(paper_problem, mu0=1e-3).solver.solver.solvers) == 2


def test_multistart_keeps_the_lowest_cost_over_perturbed_starts(paper_problem, start):
    # starts=3: the start and two seeded log-normal perturbations, each re-stabilised; the design is the
    # lowest of the single-start calls from those points (same budget), iterations summed.
    from jflex.design import perturbed_starts

    points = perturbed_starts(paper_problem, start, 3)
    assert points.shape == (3, 4, 6)
    np.testing.assert_array_equal(points[0], start)
    np.testing.assert_array_equal(points, perturbed_starts(paper_problem, start, 3))  # seeded
    assert all(_abscissa(paper_problem, G) < -0.05 for G in points)
    assert not np.allclose(points[1], points[2])
    budget = dict(max_iterations=30, max_inner=15)
    best = design_compensator(paper_problem, None, start, rho_continuation=False, starts=3, **budget)
    alone = [design_compensator(paper_problem, None, G, rho_continuation=False, **budget) for G in points]
    assert [r["start"] for r in best.history["runs"]] == [0, 1, 2]
    for run, single in zip(best.history["runs"], alone):
        assert abs(run["cost"] - single.cost) <= 1e-9 * single.cost
    assert best.cost == pytest.approx(min(r.cost for r in alone), rel=1e-9)
    assert best.iterations == sum(r.iterations for r in alone)
    assert "from each of 3 starts" in best.message
    with pytest.raises(ValueError, match="starts must be an integer"):
        design_compensator(paper_problem, None, start, starts=0)


def test_polish_continues_from_the_best_point(paper_problem, start):
    # polish=True: one more barrier-Newton run at the small barrier weights from the end point; it is
    # kept only if J did not rise, and its iterations are counted.
    from jflex.design.solvers import POLISH_OPTIONS

    budget = dict(max_iterations=30, max_inner=15)
    plain = design_compensator(paper_problem, None, start, rho_continuation=False, **budget)
    d = design_compensator(paper_problem, None, start, rho_continuation=False, polish=True, **budget)
    pol = d.history["polish"]
    assert pol["cost_before"] == pytest.approx(plain.cost, rel=1e-9)
    assert 0 < pol["iterations"] <= POLISH_OPTIONS["max_iterations"]
    assert d.iterations == plain.iterations + pol["iterations"]
    # After 30 iterations the run is far from its end: the polish lowers J and is kept.
    assert pol["kept"] and pol["cost_after"] < pol["cost_before"] * (1 - 1e-3)
    assert d.cost == pytest.approx(pol["cost_after"], rel=1e-9)
    assert "polish" in d.message
    with pytest.raises(ValueError, match="polish"):
        design_compensator(paper_problem, "lbfgs", start, polish=True)


def test_default_call_resolution(paper_problem):
    # Without G0 the default call is multi-start (DEFAULT_STARTS) and polished; with G0, one start, no polish.
    from jflex.design import DEFAULT_STARTS, BarrierNewton, MultiStart, OptaxSolver, Polish
    from jflex.design.solvers import POLISH_OPTIONS, preset

    default = preset(paper_problem)
    assert isinstance(default, Polish) and default.solver.starts == DEFAULT_STARTS == 5
    assert {k: getattr(default.polisher, k) for k in POLISH_OPTIONS} == POLISH_OPTIONS
    given = preset(paper_problem, G0_given=True)
    assert isinstance(given, MultiStart) and given.starts == 1
    assert preset(paper_problem, G0_given=True, starts=3).starts == 3
    lbfgs = preset(paper_problem, "lbfgs")  # the other methods: one start unless asked, no polish
    assert isinstance(lbfgs, MultiStart) and lbfgs.starts == 1 and isinstance(lbfgs.solver, OptaxSolver)
    for bad in (0, 2.5, True):
        with pytest.raises(ValueError, match="starts"):
            preset(paper_problem, starts=bad)
        with pytest.raises(ValueError, match="starts"):
            MultiStart(BarrierNewton(), starts=bad)


def test_record_iterates_gives_one_timed_iterate_per_newton_iteration(paper_problem, start):
    # The trace the optimiser benchmark uses for its time-to-target column: one (time, G) per
    # iteration, times increasing, the last iterate being the returned gain, and 20 Newton
    # iterations lower J below J(start) (the same decrease test_default_design_is_feasible_and_improves
    # checks on the returned design).
    # 40 iterations: more than one compiled chunk of the host loop (HOST_LOOP_CHUNK = 32).
    d = design_compensator(paper_problem, None, start, max_iterations=40, max_inner=30, record_iterates=True)
    iterates = d.history["iterates"]
    assert len(iterates) == d.iterations == 40
    times = np.array([t for t, _ in iterates])
    assert np.all(np.diff(times) > 0) and times[-1] <= d.wall_time_s
    np.testing.assert_array_equal(iterates[-1][1], np.asarray(d.G))
    assert float(ltr_cost(paper_problem, iterates[-1][1])) < float(ltr_cost(paper_problem, start))
    with pytest.raises(ValueError, match="record_iterates"):
        design_compensator(paper_problem, "lbfgs", start, record_iterates=True)


def test_design_result_defines_its_controller(paper_problem, default_design):
    # `jflex sweep` passes the Design itself to `sweep`: the result must carry its
    # structure, and the controller built from it must have exactly the design's gain.
    from jflex.control import fast_gain

    c = fast_gain(default_design)
    assert c.kind == "compensator"
    assert c.structure.obs_indices == paper_problem.structure.obs_indices == (2, 2)
    np.testing.assert_array_equal(np.asarray(c.G), np.asarray(default_design.G))


def test_stabilising_start_for_several_problems_rejects_mixed_structures(paper_problem):
    from jflex.design import ltr_problem, stabilising_start

    other = ltr_problem(paper_problem.A, paper_problem.B, paper_problem.C, paper_problem.K_full, (1, 3), 1e-6)
    with pytest.raises(ValueError, match="same structure"):
        stabilising_start([paper_problem, other])
    with pytest.raises(ValueError, match="non-empty"):
        stabilising_start([])


def test_chunked_host_loop_equals_while_loop(paper_problem, start):
    # The host-driven loop (compiled chunks of 32 iterations) and the lax.while_loop run the same body:
    # 75 iterations with 10 inner iterations per barrier stage cross two chunk boundaries and several
    # changes of mu, and must give the same iterate, cost, iteration and stage counts (same operations
    # in two compiled programs: equal to rounding). The Kronecker solver is used because its two
    # programs round alike; with the eigen basis the rounding of the two programs differs (1e-16 at
    # 10 iterations) and 75 iterations amplify it to 1e-11..1e-8, which is not the loop logic under test.
    import jax.numpy as jnp

    obj = Objective(paper_problem, start)
    mu0 = 1e-2 * ltr_cost(paper_problem, start, check=False)
    opts = dict(mu_factor=0.2, mu_final=1e-10, inner_tol=1e-9, max_inner=10, max_stages=200)
    host = barrier_newton_host(_kron_phi_model, (obj, "margin", MARGIN, None), start, mu0,
                                tuple(sorted(opts.items())) + (("max_iterations", jnp.asarray(75)),))
    loop = jax.jit(lambda G0, mu0: barrier_newton_run(_kron_phi_model(obj, "margin", MARGIN, None), G0, mu0,
                                                       max_iterations=75, **opts))(start, mu0)
    assert int(host.iterations) == int(loop.iterations) == 75
    assert int(host.stage) == int(loop.stage) >= 7
    np.testing.assert_allclose(np.asarray(host.G), np.asarray(loop.G), rtol=1e-10)
    np.testing.assert_allclose(float(host.f), float(loop.f), rtol=1e-10)


def test_two_phase_model_equals_eager_model(paper_problem, start):
    # The loop evaluates the eigen-basis model in two phases (the value at every trial point, the
    # derivatives only where the point is accepted; the scaled Hessian's eigendecomposition reused after a
    # rejection). The Kronecker model (solver="kron", an independent solver) is evaluated whole at every
    # trial point. Both must give the same iterates: 30 iterations with rejected steps among them and two
    # changes of mu, equal to 1e-8 relative (the two solvers agree to about 1e-11 at one point; 30
    # iterations amplify that; a stale gradient or Hessian after an accepted step would change the
    # iterates at order one).
    import jax.numpy as jnp

    obj = Objective(paper_problem, start)
    mu0 = 1e-2 * ltr_cost(paper_problem, start, check=False)
    opts = tuple(sorted(dict(mu_factor=0.2, mu_final=1e-10, inner_tol=1e-9, max_inner=12,
                             max_stages=200).items())) + (("max_iterations", jnp.asarray(30)),)

    iterates = []
    split = barrier_newton_host(phi_model, (obj, "margin", MARGIN, None), start, mu0, opts,
                                 lambda began, Gs, ran: iterates.extend(np.asarray(Gs)[np.asarray(ran)]))
    kron = barrier_newton_host(_kron_phi_model, (obj, "margin", MARGIN, None), start, mu0, opts)
    rejected = sum(np.array_equal(a, b) for a, b in zip([np.asarray(start)] + iterates, iterates))
    assert len(iterates) == 30 and rejected >= 2 and int(split.stage) >= 2
    assert int(split.stage) == int(kron.stage)
    np.testing.assert_allclose(np.asarray(split.G), np.asarray(kron.G), rtol=1e-8)
    np.testing.assert_allclose(float(split.f), float(kron.f), rtol=1e-8)


def _inaccurate_phi_model(*args):
    """`phi_model` whose eigen-basis derivatives are declared inaccurate everywhere: every derivative is then
    its Kronecker fallback (``exact``)."""
    import dataclasses

    import jax.numpy as jnp

    m = phi_model(*args)
    return dataclasses.replace(m, derivatives=lambda G, mu, aux: (*m.derivatives(G, mu, aux)[:3], jnp.asarray(False)))


def test_host_fallback_equals_the_fallback_in_the_loop(paper_problem, start):
    # Where the eigen basis is not accurate the derivatives are the Kronecker fallback's: inside the compiled
    # loop (a lax.cond, as barrier_newton_run compiles it) or, by default, computed by the host between compiled
    # calls (BarrierNewton.host_fallback: the loop stops with the state pending, a program of its own completes
    # it). With every point declared inaccurate, 30 iterations (rejected steps and two changes of mu among them)
    # must give the same iterates both ways, to 1e-8 relative as in the test above (two compiled programs round
    # differently, the iterations amplify it; a pending state completed at the wrong point or weight, or left
    # stale, changes the iterates at order one), and the same as the Kronecker model's whole evaluation. The
    # host path must have been taken: each accepted step stops a chunk, so 30 iterations take many more than
    # the one call of 32 they would take otherwise.
    import jax.numpy as jnp

    obj = Objective(paper_problem, start)
    mu0 = 1e-2 * ltr_cost(paper_problem, start, check=False)
    opts = dict(mu_factor=0.2, mu_final=1e-10, inner_tol=1e-9, max_inner=12, max_stages=200)
    args = (obj, "margin", MARGIN, None)
    chunks = []
    host = barrier_newton_host(_inaccurate_phi_model, args, start, mu0,
                                tuple(sorted(opts.items())) + (("max_iterations", jnp.asarray(30)),),
                                lambda began, Gs, ran: chunks.append(int(np.sum(ran))))
    loop = jax.jit(lambda G0, mu0: barrier_newton_run(_inaccurate_phi_model(*args), G0, mu0, max_iterations=30,
                                                       **opts))(start, mu0)
    kron = barrier_newton_host(_kron_phi_model, args, start, mu0,
                                tuple(sorted(opts.items())) + (("max_iterations", jnp.asarray(30)),))
    assert sum(chunks) == int(host.iterations) == int(loop.iterations) == 30 and len(chunks) >= 15, chunks
    assert int(host.stage) == int(loop.stage) == int(kron.stage) >= 2
    for other in (loop, kron):
        np.testing.assert_allclose(np.asarray(host.G), np.asarray(other.G), rtol=1e-8)
        np.testing.assert_allclose(float(host.f), float(other.f), rtol=1e-8)


# --------------------------------------------------------------------------- the objects behind design_compensator


def test_constraint_objects_share_one_feasibility_test(paper_problem, start):
    from jflex.design import PoleBound, SpectralConstraints, StabilityMargin
    from jflex.design.constraints import CONSTRAINT_TYPES, CONSTRAINTS

    lam = np.linalg.eigvals(np.asarray(closed_loop(paper_problem, start)))
    alpha, rad = lam.real.max(), np.abs(lam).max()
    for bound in (None, 1.01 * rad, 0.99 * rad):
        c = SpectralConstraints(MARGIN, bound)
        assert bool(c.is_feasible(lam)) == (alpha < -MARGIN and (bound is None or rad < bound))
    m, b = StabilityMargin(MARGIN), PoleBound(1000.0)
    assert float(m.of_eigenvalues(lam)) == pytest.approx(alpha + MARGIN, rel=1e-12)
    assert float(m.value(paper_problem, start)) == pytest.approx(alpha + MARGIN, rel=1e-9)
    assert float(b.value(paper_problem, start)) == pytest.approx((rad - 1000.0) / 1000.0, rel=1e-9)
    assert m.barrier_term == ("log_trace", MARGIN) and b.barrier_term == ("cayley_log_trace", 1000.0)
    assert tuple(CONSTRAINT_TYPES) == CONSTRAINTS
    with pytest.raises(ValueError, match="margin"):
        StabilityMargin(-1.0)
    with pytest.raises(ValueError, match="max_pole_magnitude"):
        SpectralConstraints(MARGIN, 0.0)


def test_solver_objects_give_the_keyword_call(paper_problem, start):
    # design_compensator's keywords are a preset over the objects: the same run by the object gives the
    # same numbers; the solver alone (BarrierNewton.solve) the same end point.
    from jflex.design import BarrierNewton, RhoContinuation, SpectralConstraints

    budget = dict(max_iterations=40, max_inner=20)
    d = design_compensator(paper_problem, None, start, **budget)
    e = design_compensator(paper_problem, RhoContinuation(BarrierNewton(**budget), ()), start)
    assert e.cost == d.cost and e.iterations == d.iterations and e.method == "barrier-newton"
    out = BarrierNewton(**budget).solve(paper_problem, start, SpectralConstraints(MARGIN))
    np.testing.assert_array_equal(np.asarray(out.G), np.asarray(d.G))
    assert out.iterations == d.iterations and out.result == "max_steps_reached"
    with pytest.raises(ValueError, match="mu_factor"):
        BarrierNewton(mu_factor=2.0)
    with pytest.raises(ValueError, match="as it is"):
        design_compensator(paper_problem, BarrierNewton(), start, starts=2)
    with pytest.raises(ValueError, match="two methods"):
        design_compensator(paper_problem, "adam", start, method="lbfgs")


def test_status_enum_and_message(default_design):
    # The result carries a status; the words are made from it by design_message, not by the solver.
    from jflex.design import RESULTS
    from jflex.design.solvers import design_message

    d = default_design
    assert bool(d.result == RESULTS.successful) == d.converged
    assert bool(d.result == RESULTS.not_stationary) == (not d.converged)
    assert d.message == design_message(d)
    assert d.stats["iterations"] == d.iterations and d.stats["tol"] == 1e-6
    assert d.events and d.events[-1][0] == "run"


def test_trust_region_update():
    import jax.numpy as jnp

    from jflex.linalg import TrustRegionUpdate

    u = TrustRegionUpdate(accept_ratio=0.1, shrink_to_step=False, grow_fraction=0.8, max_radius=float("inf"))
    f, r = jnp.asarray(1.0), jnp.asarray(1.0)
    ratio, noise = u.ratio(f, jnp.asarray(0.5), jnp.asarray(0.5))
    assert float(ratio) == 1.0 and bool(u.accept(f, 0.5, ratio, noise))
    assert float(u.radius(r, ratio, True, jnp.asarray(0.9))) == 2.0
    ratio, noise = u.ratio(f, jnp.asarray(jnp.inf), jnp.asarray(0.5))
    assert float(ratio) == -1.0 and float(u.radius(r, ratio, u.accept(f, jnp.inf, ratio, noise), 0.9)) == 0.25
