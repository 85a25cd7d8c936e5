"""The certified gain schedule over the q2 circle (jflex/batch/_schedule.py) and ``jflex schedule``."""

import numpy as np
import pytest
import scipy.linalg
from test_sweep import stabilising_compensator  # the same cached start as tests/test_sweep.py

import jflex
from jflex.batch import interval_ends, schedule_continuity
from jflex.design import CompensatorStructure, closed_loop, design_compensator, paper_ltr_problem

BOUNDED = (jflex.StabilityMargin(0.01), jflex.PoleBound(1000.0))
# Over the circle: 5 deg from q2 = 0 (continuation), then 85-95 deg steps (a start of its own, mostly); sorted,
# so that the continuation goes 0 -> 5 -> 90 -> 180 and 0 -> -90 -> -180.
GRID_DEG = np.array([-180.0, -90.0, 0.0, 5.0, 90.0, 180.0])


@pytest.fixture(scope="module")
def start():
    return jflex.FastGain.compensator(stabilising_compensator(), CompensatorStructure((1, 3)))


@pytest.fixture(scope="module")
def schedule(paper_mu_model, start):
    return jflex.gain_schedule(paper_mu_model, np.deg2rad(GRID_DEG), start)


def _problem(model, q2):
    return paper_ltr_problem(jflex.fast_subsystem(model, float(q2)), (1, 3), 1e-2)


@pytest.mark.slow
def test_every_element_has_a_start_and_meets_the_constraints(schedule, paper_mu_model):
    # No element skipped: each has a start, a finite J and, by numpy's eigenvalues of the closed loop of eq. (20)
    # built here from the plant at its q2 (not from the schedule's problem), the margin 0.01 and the bound 1000.
    # (The q2 = 0 element ends on both bounds, abscissa -0.01 and |lambda| 1000; at 5 deg its gain has abscissa
    # -0.00993, outside the margin, and the repair by `stabilising_start` moves the poles past the bound
    # (|lambda| 2373), so the 5 deg element takes a new start: docs/gain_schedule.md, "Where it does not hold".)
    starts = [st["start"] for st in schedule.stats]
    assert "none" not in starts and starts[2] == "given", starts
    assert np.all(np.isfinite(schedule.cost))
    structure = CompensatorStructure((1, 3))
    H0, P0 = np.asarray(structure.H0()), np.asarray(structure.P0())
    for i, q in enumerate(np.deg2rad(GRID_DEG)):
        A, B, C = (np.asarray(m) for m in jflex.fast_subsystem(paper_mu_model, float(q)))
        N, P_w = schedule.G[i][:, :4], schedule.G[i][:, 4:]
        ev = np.linalg.eigvals(np.block([[A, -B @ H0], [-N @ C, P0 - P_w @ H0]]))
        assert ev.real.max() <= -0.01 * (1 - 1e-8) and np.abs(ev).max() <= 1000.0 * (1 + 1e-8)
        assert schedule.stats[i]["lqr_stable"] and np.linalg.eigvals(A - B @ schedule.stats[i]["K_full"]).real.max() < 0


@pytest.mark.slow
def test_certified_elements_by_independent_checks(schedule, paper_mu_model):
    # Each certified element: J by scipy's Lyapunov solver (eq. 21-22: J = tr(Q~ L), A_c L + L A_c^T + X0 = 0) to
    # 1e-8, and the relative KKT residual recomputed by jflex.kkt_residual (autodiff gradients of J and of the
    # active eigenvalues) within the tolerance 1e-6.
    certified = np.flatnonzero(schedule.converged)
    assert certified.size >= 4, schedule.messages()
    for i in certified:
        pr = _problem(paper_mu_model, schedule.q2[i])
        G = schedule.G[i]
        Ac = np.asarray(closed_loop(pr, G))
        L = scipy.linalg.solve_continuous_lyapunov(Ac, -np.asarray(pr.X0))
        Qt = np.asarray(pr.Q) + np.asarray(pr.C_aug).T @ G.T @ np.asarray(pr.R) @ G @ np.asarray(pr.C_aug)
        np.testing.assert_allclose(schedule.cost[i], np.trace(Qt @ L), rtol=1e-8)
        kkt = jflex.kkt_residual(pr, G, margin=0.01, max_pole_magnitude=1000.0)
        assert kkt["kkt"] <= 1e-6 and set(kkt["active"]) == set(schedule[i].active)


@pytest.mark.slow
def test_q2_zero_element_equals_a_single_design(schedule, paper_mu_model, start):
    # The element at q2 = 0 is the single design's run (design_compensator from the same start with the same
    # options: one interior-point run, the active-set phase) inside one compiled lax.map instead of compiled
    # chunks: the same run up to rounding, which the flat face amplifies: J to 1e-7 (measured 9.6e-9 with numpy's
    # BLAS on one thread, 4.7e-8 on two: 1915.40887 vs 1915.40896), on the same face (the same active
    # constraints). G is not compared: the bounded face is so flat that two certified points lie apart in G by
    # 3.7e-5 (one thread) to 1.8e-4 (CI's two) of its largest entry.
    single = design_compensator(_problem(paper_mu_model, 0.0), G0=start.G, constraints=BOUNDED)
    assert single.converged
    np.testing.assert_allclose(schedule.cost[2], single.cost, rtol=1e-7)
    assert bool(schedule.converged[2]) and schedule[2].active == single.active, (schedule[2].active, single.active)


def _smooth_circle(q):
    base = np.arange(1.0, 21.0).reshape(4, 5)
    return base[None] * (1.0 + 0.3 * np.sin(q))[:, None, None]


def test_branch_switch_detection_on_a_known_jump():
    # Gains smooth on the circle (10 deg steps: relative jumps <= 0.3 * 0.17 = 0.05), except on a second branch
    # (3 G) for q2 in (100, 150] deg: a jump of about |2G| / |3G| = 0.67 entering and leaving it. Exactly those two
    # intervals are switches; none where the branch is smooth (the wrap-around 180 -> -170 included).
    q = np.deg2rad(np.arange(-170.0, 181.0, 10.0))
    G = _smooth_circle(q)
    other = (q > np.deg2rad(100.5)) & (q < np.deg2rad(150.5))
    G[other] *= 3.0
    c = schedule_continuity(q, G, cost=np.arange(q.size, dtype=float))
    switches = [(round(np.degrees(a)), round(np.degrees(b))) for a, b in zip(c.q2_left[c.switch], c.q2_right[c.switch])]
    assert switches == [(100, 110), (150, 160)]
    # Both ends are multiples s(q) = 1 + 0.3 sin q of the same matrix: the jump is |3 s_b - s_a| / (3 s_b) in
    # and |s_b - 3 s_a| / (3 s_a) out (about 2/3, plus the smooth change over the step).
    s_ = lambda d: 1.0 + 0.3 * np.sin(np.deg2rad(d))  # noqa: E731
    expected = [abs(3 * s_(110) - s_(100)) / (3 * s_(110)), abs(s_(160) - 3 * s_(150)) / (3 * s_(150))]
    np.testing.assert_allclose(c.jump[c.switch], expected, rtol=1e-12)
    assert c.jump.size == q.size  # the circle closes: 36 intervals for 36 points
    # Scale-free: the same gains in other units give the same switches.
    assert np.array_equal(schedule_continuity(q, 1e6 * G).switch, c.switch)
    # Without a midpoint check, nothing counts as interpolable.
    assert not c.interpolable.any()


def test_continuity_of_a_grid_that_does_not_close():
    # [0, 90] deg does not cover the circle: n - 1 intervals, no wrap-around.
    q = np.deg2rad(np.arange(0.0, 91.0, 10.0))
    left, right = interval_ends(q)
    assert list(left) == list(range(9)) and list(right) == list(range(1, 10))
    c = schedule_continuity(q, _smooth_circle(q), midpoint_abscissa=np.full(9, -0.02))
    assert not c.switch.any() and c.interpolable.all()
    with pytest.raises(ValueError, match="midpoint_abscissa"):
        schedule_continuity(q, _smooth_circle(q), midpoint_abscissa=np.zeros(3))


# The `jflex schedule` CLI is run, one process and two, by tests/test_distributed.py (its files, rows and counts).


# Carrying the branch (nudge=True, carry_branch=True) on a short arc, 10 deg steps from q2 = 0.
CARRY_GRID_DEG = np.array([0.0, 10.0, 20.0])


@pytest.fixture(scope="module")
def carried(paper_mu_model, start):
    return jflex.gain_schedule(paper_mu_model, np.deg2rad(CARRY_GRID_DEG), start, nudge=True, carry_branch=True)


def _loop_abscissa(model, q2, G):
    # alpha of the closed loop of eq. (20) built here from the plant at q2 (numpy's eigenvalues), not the schedule's.
    structure = CompensatorStructure((1, 3))
    H0, P0 = np.asarray(structure.H0()), np.asarray(structure.P0())
    A, B, C = (np.asarray(m) for m in jflex.fast_subsystem(model, float(q2)))
    N, P_w = G[:, :4], G[:, 4:]
    return float(np.linalg.eigvals(np.block([[A, -B @ H0], [-N @ C, P0 - P_w @ H0]])).real.max())


@pytest.mark.slow
def test_carried_branch_interpolates_where_the_face_point_does_not(carried, paper_mu_model):
    # Each element starts from its neighbour's certified gain nudged inside the constraints; where the active-set
    # phase's point would leave the branch, the interior point's end is kept and the element says so. The check is
    # the sampled property the schedule is for: the linear interpolant of neighbouring gains at the interval's
    # midpoint (5 and 15 deg), by numpy's eigenvalues of the plant there.
    starts = [st["start"] for st in carried.stats]
    assert starts[0] == "given" and all(k.startswith("nudged") or k.startswith("continuation") for k in starts[1:])
    q, G = np.asarray(carried.q2), np.asarray(carried.G)
    mids = [_loop_abscissa(paper_mu_model, (q[i] + q[i + 1]) / 2, (G[i] + G[i + 1]) / 2) for i in range(2)]
    # Stable at both midpoints (measured -0.0034 and -0.0119; the default schedule, nudge and carry_branch off, from
    # the same start: -0.0017 and +3.09, its 10 and 20 deg elements from new starts at G = 0).
    assert mids[0] <= -0.002 and mids[1] <= -0.006, mids
    kept = [i for i in range(3) if carried.stats[i].get("branch_kept")]
    assert kept, "no element kept its branch on this arc"
    for i in kept:
        # The face point it replaced: interpolated with the same neighbour, unstable at the midpoint (measured +1.09
        # at 15 deg); its J lower by a relative 1e-4 at most (measured 2.7e-6: the face is flat), and the element
        # says so.
        face = carried.stats[i]["face_G"]
        assert _loop_abscissa(paper_mu_model, (q[i - 1] + q[i]) / 2, (G[i - 1] + face) / 2) > 0
        assert 0 <= carried.cost[i] - carried.stats[i]["face_cost"] <= 1e-4 * carried.cost[i]
        assert "on the neighbour's branch" in carried[i].message, carried[i].message
        # Still within the constraints at its own q2.
        assert _loop_abscissa(paper_mu_model, q[i], G[i]) <= -0.01 * (1 - 1e-8)


def test_refine_must_be_a_level_count(paper_mu_model, start):
    for bad in (-1, 1.5, True):
        with pytest.raises(ValueError, match="refine"):
            jflex.gain_schedule(paper_mu_model, [0.0], start, refine=bad)
