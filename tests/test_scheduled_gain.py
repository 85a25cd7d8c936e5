"""jflex.ScheduledGain: a fast gain scheduled in q2 (jflex/control/_scheduled_gain.py).

Independent references: numpy's ``np.interp`` (with ``period=2 pi`` for a periodic schedule) for the
interpolation; the fixed `jflex.FastGain` at the interpolated gain for the laws; the fixed gain's own
simulation for the identity; central finite differences for the gradient. The schedules are built
from arrays (no design): the full-state LQR gains of the paper_mu arm at a few q2 (cheap), and a
compensator gain G_FLY that flies the paper_mu loop (below).
"""

import diffrax as dfx
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jflex
from jflex.control import CompositeOutputControl, FastGain, ScheduledGain
from jflex.tuning import Scenario, scenario_cost

#: G = [N P_w] of `jflex.fast_design(jflex.fast_subsystem(ArmParams.paper_mu(), 0.0), max_iterations=100,
#: max_inner=20)` (obs_indices (1, 3), rho 1e-2, poles within 1000), printed to 17 digits: an input, not an
#: expected value; any compensator that flies the 1 ms loop would do (a stabilising start of the LTR problem
#: does not: its poles are beyond what the sampled loop follows).
G_FLY = np.array([
    [-5.2419613898295712e+00, 1.9469243871636788e+00, -1.6643865421454331e+00, 3.2105946965858179e-01,
     5.6336922368268191e+01, 3.1726115148546252e-01],
    [-1.2145071607739404e-01, 1.6469170524296822e-01, -1.0301037222267970e-01, -6.6512799589817789e-02,
     -2.2665820963554234e-01, 3.0790093236448923e-01],
    [-4.9068350714406750e-01, 3.4978501458983419e-01, -3.3892423769781993e-01, -1.0976381746679537e-01,
     -6.8188073821916842e-02, 1.4159259455330242e+00],
    [1.2103195581373727e+02, 1.8831920643136868e+01, 4.5367605138637806e+01, -3.4141773521048613e+01,
     -2.5332975348361824e+03, 1.7425949338832586e+02]])
STRUCTURE = jflex.CompensatorStructure((1, 3))
#: The grid of the simulated schedules: 3 nodes, the circle not covered (clamped outside [-pi/2, pi/2]).
SIM_GRID = np.array([-np.pi / 2, 0.0, np.pi / 2])
#: A short manoeuvre across q2 = 0 (through two interpolation intervals), 400 control intervals (T = 0.1 s for the
#: same angles asks for torques that make the fixed-step run diverge, with any of these gains).
SCENARIO = Scenario((0.0, -0.3), (0.0, 0.3), 0.3, t_final=0.4)


#: K_f = [K_Pf K_Df] of `jflex.full_state_design(jflex.fast_subsystem(ArmParams.paper_mu(), 0.0))`, printed (an input).
K_FLY = np.array([
    [1.6380541944493721e-02, -2.3949146812584546e-02, 8.1239031018784186e-02, -2.7474631192363971e-02,
     -1.0742628846495929e-01, -1.0970093075881017e-02, 4.0235400400657477e-02, 2.0708977937008004e-04],
    [-9.1027133712576125e-01, -2.5983688235771107e-01, 8.8093748904774338e-01, 1.2062690494809747e+00,
     -9.4114346707058358e-02, 1.4294142048475202e-02, -4.3417512674510474e-02, 4.7928135108569522e-03]])


@pytest.fixture(scope="module")
def lqr_schedule():
    """(grid, K(q2_i)): 5 full-state gains over the closed circle [-pi, pi], K(q2) = K_FLY (1 + 0.3 cos q2) +
    0.1 sin q2 (a smooth periodic family of gains; no stability is needed where only the laws are compared)."""
    grid = np.linspace(-np.pi, np.pi, 5)
    Ks = np.stack([K_FLY * (1 + 0.3 * np.cos(q)) + 0.1 * np.sin(q) for q in grid])
    return grid, Ks


def _design(G, q2, converged=True, K_full=None):
    """A single `jflex.Design` holding G (what `ScheduledGain` reads of a schedule's element)."""
    return jflex.Design(cost=1.0, h2_norm=1.0, controller=(np.zeros((4, 4)),) * 4, theta=np.ravel(G), G=np.asarray(G),
                        kkt=0.0, stationarity=0.0, complementarity=0.0, multipliers={}, active=(),
                        converged=converged, result=jflex.design.RESULTS.successful, iterations=0, wall_time_s=0.0,
                        spectral_abscissa=-1.0, max_pole=1.0, margin=0.01,
                        stats={} if K_full is None else {"K_full": np.asarray(K_full)}, structure=STRUCTURE)


# --------------------------------------------------------------------------- interpolation


def test_interpolation_reproduces_nodes_and_matches_numpy(rng):
    """At every node the scheduled gain is the node's gain (to 1e-15 of its size: the form g_i + w (g_{i+1} - g_i)
    is exact at w = 0, one rounding at w = 1); between nodes it is np.interp's linear interpolation of every entry
    (to 1e-13), with ``period=2 pi`` on a grid that covers the circle and held at the ends (np.interp's default)
    on one that does not. A gain off by a node's spacing (a wrong interval) differs by O(1)."""
    values = rng.normal(size=(6, 2, 3))
    for grid, periodic in ((np.sort(rng.uniform(-np.pi, np.pi, 6)), True),
                           (np.array([-1.2, -0.7, -0.1, 0.3, 0.8, 1.4]), False)):
        gain = FastGain.scheduled(grid, values, periodic=periodic)
        assert gain.is_scheduled and gain.periodic == periodic
        for q, v in zip(grid, values):
            np.testing.assert_allclose(gain.at(q).K, v, rtol=0, atol=1e-15 * np.max(np.abs(v)))
        qs = np.concatenate([rng.uniform(-np.pi, np.pi, 40), [-np.pi, np.pi - 1e-12, 3.0, -3.1]])
        at = jax.vmap(lambda q: gain.at(q).K)(jnp.asarray(qs))
        ref = np.stack([np.interp(qs, grid, values[:, i, j], period=2 * np.pi if periodic else None)
                        for i in range(2) for j in range(3)], axis=-1).reshape(qs.size, 2, 3)
        np.testing.assert_allclose(at, ref, rtol=0, atol=1e-13)


def test_switched_interval_takes_each_node_gain_on_its_side(rng):
    """On an interval given a switch point s the gain is the first node's on [q_i, s) and the second's on
    [s, q_{i+1}], exactly (no blend: a mix of two branches is what the switch avoids); the other intervals
    still match np.interp; a periodic grid's interval across +-pi takes its point in [-pi, pi). The gradient
    of a switched gain reaches only the node in use (one-hot), that of an interpolated one both (1 - w, w)."""
    grid = np.array([-2.0, -1.0, 0.5, 2.0])
    values = rng.normal(size=(4, 2, 3))
    gain = FastGain.scheduled(grid, values, periodic=False)
    switched = FastGain(values, q2_grid=grid, periodic=False, switch=[None, 0.2, None])
    for q, node in ((-0.999, 1), (0.19, 1), (0.2, 2), (0.49, 2)):
        np.testing.assert_array_equal(np.asarray(switched.at(q).K), values[node])
    for q in (-1.5, 1.1, 1.9):
        np.testing.assert_allclose(switched.at(q).K, gain.at(q).K, rtol=0, atol=1e-15)
    grad = jax.grad(lambda g: jnp.sum(FastGain(g, q2_grid=grid, periodic=False, switch=[None, 0.2, None]).at(0.1).K))(
        jnp.asarray(values))
    np.testing.assert_array_equal(np.asarray(grad).sum(axis=(1, 2)), [0.0, 6.0, 0.0, 0.0])
    w = (0.1 - -1.0) / 1.5
    grad = jax.grad(lambda g: jnp.sum(FastGain(g, q2_grid=grid, periodic=False).at(0.1).K))(jnp.asarray(values))
    np.testing.assert_allclose(np.asarray(grad).sum(axis=(1, 2)), [0.0, 6 * (1 - w), 6 * w, 0.0], rtol=1e-14)
    # Periodic: the interval from 2.0 across +-pi to -2.0 + 2 pi switches at 3.0 (given as such) or at -3.0
    # (given in [-pi, pi), unwrapped to 2 pi - 3).
    for at, before, after in ((3.0, 2.9, 3.05), (-3.0, 3.1, -2.95)):
        ring = FastGain(values, q2_grid=grid, periodic=True, switch=[None, None, None, at])
        np.testing.assert_array_equal(np.asarray(ring.at(before).K), values[3])
        np.testing.assert_array_equal(np.asarray(ring.at(after).K), values[0])
    with pytest.raises(ValueError, match="one point per interval"):
        FastGain(values, q2_grid=grid, periodic=False, switch=[None, 0.2])
    with pytest.raises(ValueError, match="must lie in its interval"):
        FastGain(values, q2_grid=grid, periodic=False, switch=[None, 0.6, None])
    with pytest.raises(ValueError, match="belong to a scheduled gain"):
        FastGain(values[0], switch=[0.1])


#: G = [N P_w] of two neighbouring elements of the docs' paper_mu schedule (docs/fly_schedule.md: 37 q2, refine=2,
#: nudge and carry_branch), at q2 = -70 and -65 deg, printed to 17 digits: inputs, on two branches (their gains
#: differ by a factor 5.5 in the largest entry), each certified at its own q2.
G_BRANCHES = np.array([
    [[-9.0892534237559914e+00, 3.3651608297716851e-01, -1.2851881732260669e+01, 7.3318825783731145e-01,
      3.1904887189805664e+04, 6.6954588214981914e+02],
     [3.4050172615818735e-03, 8.5884458196906722e-04, 3.5689219865587441e-03, -2.7484822237666675e-03,
      -1.9978366104706815e+01, -4.1204931279968465e-01],
     [-6.8656523883631353e+00, 3.9226881959176535e-01, -9.6007758463696593e+00, 4.0848122400262377e-01,
      2.2981566012563435e+04, 4.8301158926505991e+02],
     [4.1860614921259139e+02, -1.5213824567713838e+01, 5.9246715797411798e+02, -3.4174093144397723e+01,
      -1.4712570614507131e+06, -3.0874381578456359e+04]],
    [[-1.1002252299688426e+01, 5.5158699704916292e-01, -1.6871776138316719e+01, 1.2062879808492117e+00,
      5.7542719130762835e+03, 1.2351659305066767e+02],
     [4.2560712967985651e-03, 9.9031027845377013e-04, 5.8211263005803308e-03, -2.9736595175777407e-03,
      -3.3434961243467183e+00, -6.5071859806558066e-02],
     [-5.9451246352330411e+00, 4.1091375008647757e-01, -9.0146953030525605e+00, 5.4882874959442063e-01,
      2.9618011212512520e+03, 6.4240594798444960e+01],
     [4.1807668081088070e+02, -1.9182369273574707e+01, 6.4477156874830553e+02, -4.8172731024393109e+01,
      -2.2028798195191295e+05, -4.7230310746583173e+03]]])


def _frozen_abscissa(params, q2, G):
    """alpha of the frozen fast loop of eq. (20) at q2, built here with numpy from the structure's H0, P0."""
    H0, P0 = np.asarray(STRUCTURE.H0()), np.asarray(STRUCTURE.P0())
    A, B, C = (np.asarray(m) for m in jflex.fast_subsystem(params, float(q2)))
    return float(np.linalg.eigvals(np.block([[A, -B @ H0], [-G[:, :4] @ C, P0 - G[:, 4:] @ H0]])).real.max())


def test_switch_where_unstable_between_two_branches(paper_mu_params):
    """Between two neighbouring designs on different branches (-70 and -65 deg, G_BRANCHES) the linear
    interpolant destabilises the frozen fast loop (abscissa > 0 somewhere on 101 angles of the interval, by
    numpy's eigenvalues built here), whatever the grid; `switch_where_unstable` switches there instead, and the
    switched gain, evaluated by ``at`` (the law's own evaluation), keeps the frozen loop stable at all 101 angles
    (abscissa < 0; each node holds the design margin 0.01 at its own q2). The same pair at the same node twice
    (a constant gain) interpolates: no switch."""
    grid = np.deg2rad([-70.0, -65.0])
    gain = ScheduledGain(q2_grid=grid, gains=G_BRANCHES, structure=STRUCTURE, periodic=False)
    switched, report = jflex.switch_where_unstable(paper_mu_params, gain)
    assert len(report) == 1 and report[0]["switch_at"] is not None
    assert grid[0] < switched.switch[0] <= grid[1]
    fine = np.linspace(grid[0], grid[1], 101)
    linear = [_frozen_abscissa(paper_mu_params, x, np.asarray(gain.at(x).gain)) for x in fine]
    chosen = [_frozen_abscissa(paper_mu_params, x, np.asarray(switched.at(x).gain)) for x in fine]
    assert max(linear) > 0, max(linear)
    assert max(chosen) < 0, max(chosen)
    assert report[0]["interpolated_abscissa"] > 0 and report[0]["worst_abscissa"] < 0
    same = ScheduledGain(q2_grid=grid, gains=np.stack([G_BRANCHES[1]] * 2), structure=STRUCTURE, periodic=False)
    kept, report = jflex.switch_where_unstable(paper_mu_params, same)
    assert report[0]["switch_at"] is None and kept.switch == (None,)
    with pytest.raises(ValueError, match="scheduled compensator"):
        jflex.switch_where_unstable(paper_mu_params, FastGain.compensator(G_BRANCHES[0], STRUCTURE))
    with pytest.raises(ValueError, match="samples"):
        jflex.switch_where_unstable(paper_mu_params, gain, samples=2)


def test_periodic_schedule_is_continuous_across_pi(lqr_schedule):
    """On the closed grid [-pi, pi] (5 nodes: -pi and pi one configuration, kept once, their gains equal) the gain just below pi equals
    the gain just above -pi (within 1e-6 of its size for angles 2e-9 apart: the slope is at most |Delta K| / (pi / 2));
    q2 and q2 + 2 pi give the same gain (to 1e-13); a non-periodic schedule on the same nodes jumps there if the end
    gains differ (made to differ by 1: the jump is 1)."""
    grid, Ks = lqr_schedule
    gain = ScheduledGain(q2_grid=grid, gains=Ks)
    assert gain.periodic and len(gain.q2_grid) == 4 and gain.gain.shape == (4, 2, 8)
    scale = np.max(np.abs(Ks))
    below, above = np.asarray(gain.at(np.pi - 1e-9).K), np.asarray(gain.at(-np.pi + 1e-9).K)
    np.testing.assert_allclose(below, above, rtol=0, atol=1e-6 * scale)
    for q in (0.3, -2.0, 3.0):
        np.testing.assert_allclose(gain.at(q + 2 * np.pi).K, gain.at(q).K, rtol=0, atol=1e-13 * scale)
    jump = Ks.copy()
    jump[-1] = Ks[0] + 1.0
    clamped = ScheduledGain(q2_grid=grid, gains=jump, periodic=False)
    np.testing.assert_allclose(np.asarray(clamped.at(np.pi - 1e-12).K) - np.asarray(clamped.at(-np.pi).K), 1.0,
                               atol=1e-9)


def test_scheduled_gain_from_a_schedule_design(lqr_schedule):
    """ScheduledGain(schedule) takes each element's G (kind "compensator") or stats["K_full"] ("full_state") at
    schedule.q2: at the nodes it returns them (to 1e-15 of their size); certified_only drops the unconverged element, so at its
    q2 the gain is the average of its neighbours' (linear interpolation at the midpoint, to 1e-14); fast_gain of a
    batched design is its compensator schedule."""
    grid = np.array([-1.0, 0.0, 1.0])
    Gs = np.stack([G_FLY * (1 + 0.1 * k) for k in range(3)])
    Ks = lqr_schedule[1][:3]
    schedule = jflex.design.stack_designs([_design(G, q, converged=k != 1, K_full=K)
                                           for k, (G, q, K) in enumerate(zip(Gs, grid, Ks))], grid={"q2": grid})
    comp, full = ScheduledGain(schedule), ScheduledGain(schedule, kind="full_state")
    assert comp.is_compensator and comp.structure == STRUCTURE and not full.is_compensator
    for i, q in enumerate(grid):
        np.testing.assert_allclose(comp.at(q).G, Gs[i], rtol=0, atol=1e-15 * np.max(np.abs(Gs[i])))
        np.testing.assert_allclose(full.at(q).K, Ks[i], rtol=0, atol=1e-15 * np.max(np.abs(Ks[i])))
    certified = ScheduledGain(schedule, certified_only=True)
    assert certified.q2_grid == (-1.0, 1.0)
    np.testing.assert_allclose(certified.at(0.0).G, 0.5 * (Gs[0] + Gs[2]), rtol=1e-14, atol=1e-14)
    assert jflex.fast_gain(schedule).q2_grid == comp.q2_grid
    with pytest.raises(ValueError, match="at least 2"):
        ScheduledGain(jflex.design.stack_designs([_design(G_FLY, 0.0, converged=False)] * 2,
                                                 grid={"q2": [0.0, 1.0]}), certified_only=True)
    with pytest.raises(ValueError, match="batched jflex.Design over q2"):
        ScheduledGain(_design(G_FLY, 0.0))
    with pytest.raises(ValueError, match="K_full"):
        ScheduledGain(jflex.design.stack_designs([_design(G_FLY, 0.0)] * 2, grid={"q2": [0.0, 1.0]}),
                      kind="full_state")


def test_bad_input_is_named(lqr_schedule):
    """Wrong shapes, an unsorted, repeated, non-finite or out-of-range grid, non-finite gains, a structure that does
    not fit, different gains at -pi and pi of a periodic grid, and the fixed-gain-only operations: each a ValueError
    that names what is wrong."""
    grid, Ks = lqr_schedule
    cases = [
        (dict(q2_grid=grid, gains=Ks[:4]), "n_q2 = 5"),
        (dict(q2_grid=grid, gains=Ks[0]), "n_q2 = 5"),
        (dict(q2_grid=[[0.0, 1.0]], gains=Ks[:2]), "1-D grid"),
        (dict(q2_grid=[0.0], gains=Ks[:1]), "at least 2"),
        (dict(q2_grid=[0.0, -1.0, 1.0], gains=Ks[:3]), "strictly increasing"),
        (dict(q2_grid=[0.0, 0.0, 1.0], gains=Ks[:3]), "strictly increasing"),
        (dict(q2_grid=[0.0, np.nan, 1.0], gains=Ks[:3]), "non-finite"),
        (dict(q2_grid=[0.0, 1.0, 4.0], gains=Ks[:3]), r"within \[-pi, pi\]"),
        (dict(q2_grid=grid[:3], gains=np.where(np.arange(3)[:, None, None] == 1, np.inf, Ks[:3])), "nodes \\[1\\]"),
        (dict(q2_grid=grid[:3], gains=Ks[:3], structure=STRUCTURE), r"must be \(4, r \+ 2\)"),
        (dict(q2_grid=grid, gains=Ks + np.arange(5)[:, None, None]), "both -pi and pi"),
        (dict(q2_grid=grid, gains=Ks, kind="scheduled"), "kind must be one of"),
        (dict(), "needs a schedule"),
    ]
    for kwargs, message in cases:
        with pytest.raises(ValueError, match=message):
            ScheduledGain(**kwargs)
    with pytest.raises(ValueError, match="not both"):
        ScheduledGain(object(), q2_grid=grid, gains=Ks)
    with pytest.raises(ValueError, match="periodic and switch belong to a scheduled gain"):
        FastGain(Ks[0], periodic=True)
    gain = ScheduledGain(q2_grid=grid[:3], gains=Ks[:3])
    with pytest.raises(ValueError, match="take gain.at\\(q2\\) first"):
        gain.closed_loop(jflex.FastSubsystem(np.zeros((8, 8)), np.zeros((8, 2)), np.eye(4, 8)))
    with pytest.raises(ValueError, match="must be \\(2, 6\\) for this plant, got \\(2, 8\\)"):
        gain.check_plant(jflex.FastSubsystem(np.zeros((6, 6)), np.zeros((6, 2)), np.zeros((3, 6))))
    with pytest.raises(ValueError, match="K_f must have shape"):
        jflex.CompositeFullStateControl(jflex.SlowControl(), FastGain.scheduled(grid[:3], Ks[:3, :, :6]))


# --------------------------------------------------------------------------- the laws


def test_laws_evaluate_the_gain_at_the_measured_q2(paper_mu_params, lqr_schedule, rng):
    """At a state with q2 between nodes, the scheduled full-state law's u_f and the scheduled compensator's next
    state equal those of the fixed laws at the np.interp-interpolated gain (to 1e-12 relative: the same arithmetic,
    the ZOH of the compensator recomputed at the sample), and the continuous-time rate of the compensator too; the
    gain at the nodes' q2 would differ by O(1)."""
    model = jflex.arm_model(paper_mu_params)
    grid, Ks = lqr_schedule
    Gs = np.stack([G_FLY * (1 + 0.2 * k) for k in range(5)])
    theta = jnp.asarray([0.1, 0.7, 1e-3, -2e-4, 5e-4, 1e-4])
    theta_dot = jnp.asarray([0.2, -0.3, 1e-2, 3e-3, -4e-3, 2e-3])
    w = jnp.asarray(rng.normal(size=4))
    lerp = lambda V: np.stack([np.interp(0.7, grid, V[:, i, j]) for i in range(V.shape[1])  # noqa: E731
                               for j in range(V.shape[2])]).reshape(V.shape[1:])
    fixed = jflex.paper_controllers(model, {"full_state": FastGain(lerp(Ks)), "compensator": FastGain(lerp(Gs), STRUCTURE)})
    sched = SCENARIO.controllers(paper_mu_params, {"full_state": ScheduledGain(q2_grid=grid, gains=Ks),
                                                   "compensator": ScheduledGain(q2_grid=grid, gains=Gs,
                                                                                structure=STRUCTURE, periodic=False)})
    assert set(sched) == {"slow", "composite_full_state", "composite_output"}
    # the same reference for both (the scenario's): the slow law and z_f agree, only the gains matter
    fixed = {k: eqx.tree_at(lambda c: c.slow.reference, c, SCENARIO.reference()) if k != "slow" else c
             for k, c in fixed.items()}
    t = 0.05

    @eqx.filter_jit
    def laws(controllers):
        full, comp = controllers["composite_full_state"], controllers["composite_output"].discretise(model, 1e-3)
        u_f = full.output(model, t, theta, theta_dot, jnp.zeros(0)).u_f
        signals = comp.output(model, t, theta, theta_dot, w)
        return u_f, comp.update(model, t, theta, theta_dot, w, signals), comp.rate(model, t, theta, theta_dot, w)

    for ours, reference in zip(laws(sched), laws(fixed)):
        np.testing.assert_allclose(ours, reference, rtol=1e-12, atol=0)
    ls = sched["composite_output"].discretise(model, 1e-3)
    assert ls.Ad is None  # discretised at every sample
    with pytest.raises(ValueError, match="pass q2"):
        ls.tau_matrices()


# --------------------------------------------------------------------------- simulation: identity and gradient


def _sim_cost(params, controller):
    """J_s of `jflex.tuning.scenario_cost` (one fixed Merson step per 1 ms interval) on SCENARIO, with the parts."""
    return scenario_cost(params, controller, SCENARIO.q_start, SCENARIO.q_end, SCENARIO.T, SCENARIO.t_final)


@pytest.fixture(scope="module")
def scheduled_value_and_grad(paper_mu_params):
    """(controller of a 3-node compensator schedule via Scenario.controllers, jitted G -> (J, parts), dJ/dG)."""
    gain = ScheduledGain(q2_grid=SIM_GRID, gains=np.stack([G_FLY] * 3), structure=STRUCTURE)
    controller = SCENARIO.controllers(paper_mu_params, gain)["composite_output"]

    def cost(G):
        return _sim_cost(paper_mu_params, eqx.tree_at(lambda c: c.fast.gain, controller, G))

    return controller, eqx.filter_jit(jax.value_and_grad(cost, has_aux=True))


@pytest.mark.slow
def test_constant_schedule_flies_as_the_fixed_gain(paper_mu_params, scheduled_value_and_grad):
    """A schedule with the same G at every node is the fixed compensator: its run's J_s, residual tip RMS, elastic
    tip RMS and fast-torque mean square equal the fixed gain's run to 1e-12 relative (an identity: the
    interpolation g_i + w (g_{i+1} - g_i) returns g_i exactly, and the ZOH recomputed at each sample is the same
    matrix exponential of the same matrix; 1e-12 leaves room for a different operation order in the compiled scan,
    any real difference in the law is orders larger). The run is finite and the solver succeeded."""
    controller, value_and_grad = scheduled_value_and_grad
    (J_sched, parts_sched), _ = value_and_grad(controller.fast.gain)
    fixed = SCENARIO.controllers(paper_mu_params, FastGain(G_FLY, STRUCTURE))["composite_output"]
    J_fixed, parts_fixed = eqx.filter_jit(_sim_cost)(paper_mu_params, fixed)
    assert bool(parts_sched["success"]) and np.isfinite(float(J_sched))
    for key in ("vibration", "torque", "tip_y_residual_rms", "tip_y_elastic_rms"):
        assert float(parts_fixed[key]) > 0
        np.testing.assert_allclose(float(parts_sched[key]), float(parts_fixed[key]), rtol=1e-12, err_msg=key)
    np.testing.assert_allclose(float(J_sched), float(J_fixed), rtol=1e-12)


@pytest.mark.slow
def test_gradient_with_respect_to_the_schedule_matches_central_differences(scheduled_value_and_grad, rng):
    """dJ/dG of the schedule's node gains (reverse mode through jflex.simulate, the ZOH at each sample and the
    interpolation) along a random direction of relative size equals (J(G + eps V) - J(G - eps V)) / (2 eps) to 1e-6
    relative; on a schedule whose nodes differ (G_FLY scaled by 0.9, 1, 1.1), so that the manoeuvre from q2 = -0.3
    to 0.3 mixes them. Why 1e-6: one fixed Merson step per interval makes J smooth in G; eps = 1e-5 (relative units
    of each entry) gives a truncation error O(eps^2) ~ 1e-10 and round-off ~1e-16 J / eps ~ 1e-11 J. Every node
    gets a gradient (the path runs through [-pi/2, 0] and [0, pi/2], so all three carry weight); a gradient missing
    the interpolation's weights (e.g. all of it on one node) is off by O(1) along a random direction."""
    controller, value_and_grad = scheduled_value_and_grad
    G = jnp.asarray(np.stack([G_FLY * s for s in (0.9, 1.0, 1.1)]))
    (J, parts), grad = value_and_grad(G)
    assert bool(parts["success"]) and np.isfinite(float(J))
    grad = np.asarray(grad)
    for node in range(3):
        assert np.linalg.norm(grad[node]) > 0, f"node {node} gets no gradient"
    V = jnp.asarray(rng.normal(size=G.shape)) * jnp.abs(G)
    eps = 1e-5
    (Jp, _), _ = value_and_grad(G + eps * V)
    (Jm, _), _ = value_and_grad(G - eps * V)
    fd = (float(Jp) - float(Jm)) / (2 * eps)
    ad = float(np.vdot(grad, np.asarray(V)))
    assert abs(ad) > 1e-6 * float(J), "a direction along which J changes (else the check says nothing)"
    assert abs(ad - fd) <= 1e-6 * abs(ad), (ad, fd)


def test_sweep_closes_each_q2_with_the_interpolated_gain(paper_mu_params):
    """`jflex.sweep` of a full-state schedule: at each q2 of the sweep the loop is closed with the schedule's
    gain there. The schedule holds K_FLY at the nodes -pi/2, 0 and 2 K_FLY at pi/2, so at q2 = 0 and -pi/4 its
    rows equal the fixed K_FLY's sweep exactly (the interpolated gain is K_FLY bit for bit), and at pi/4 they
    equal the sweep of the fixed gain 1.5 K_FLY (the linear interpolation's midpoint) to rounding (1e-12)."""
    grid = SIM_GRID
    scheduled = ScheduledGain(q2_grid=grid, gains=np.stack([K_FLY, K_FLY, 2 * K_FLY]), kind="full_state")
    q2 = np.array([-np.pi / 4, 0.0, np.pi / 4])
    s = jflex.sweep(paper_mu_params, q2, scheduled)
    fixed = jflex.sweep(paper_mu_params, q2, FastGain.full_state(K_FLY))
    mid = jflex.sweep(paper_mu_params, q2, FastGain.full_state(1.5 * K_FLY))
    for name in ("spectral_abscissa", "sigma_min"):
        a, f, m = (np.asarray(getattr(r, name)) for r in (s, fixed, mid))
        np.testing.assert_array_equal(a[:2], f[:2])
        np.testing.assert_allclose(a[2], m[2], rtol=1e-12)
        assert abs(a[2] - f[2]) > 1e-6 * abs(f[2])  # and not the fixed gain's value there


@pytest.mark.slow
def test_switched_schedule_flies_the_folded_manoeuvre(paper_mu_params):
    """The README's and docs/fly_schedule.md's flight: the docs' schedule nodes (docs/schedule/fly_schedule_nodes.npz:
    58 elements of `jflex.gain_schedule` over the circle, not periodic), switched where they do not interpolate,
    fly the folded manoeuvre q2 -150 -> +150 deg in 4 s (8 s run, 1 ms sampling): the run finite, elastic energy
    ratio below 1e-6 and tip residual RMS below 3.8 mm (measured 4.87e-7 and 1.93 mm: twice as bad fails; the q2 = 0
    and multi-model compensators end at 2.2e6 and 2.5e4). The switch is on 8 intervals, those the docs list."""
    import pathlib

    data = np.load(pathlib.Path(__file__).resolve().parents[1] / "docs" / "schedule" / "fly_schedule_nodes.npz")
    order = np.argsort(data["q2"])
    gain = ScheduledGain(q2_grid=data["q2"][order], gains=data["G"][order], structure=STRUCTURE, periodic=False)
    switched, report = jflex.switch_where_unstable(paper_mu_params, gain)
    at = sorted(round(float(np.degrees(r["q2_from"])), 1) for r in report if r["switch_at"] is not None)
    assert at == [-112.5, -110.0, -107.5, -70.0, 70.0, 105.0, 107.5, 110.0], at
    folded = Scenario((0.0, np.deg2rad(-150.0)), (0.0, np.deg2rad(150.0)), 4.0)
    run = jflex.simulate(paper_mu_params, folded.controllers(paper_mu_params, switched)["composite_output"],
                         t_final=folded.t_final)
    m = jflex.simulation_metrics(run, manoeuvre_time=float(folded.T))
    assert m["success"]
    assert m["elastic_energy_ratio"] < 1e-6, m["elastic_energy_ratio"]
    assert m["tip_y_residual_rms"] < 3.8e-3, m["tip_y_residual_rms"]
