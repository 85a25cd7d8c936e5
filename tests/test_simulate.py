"""Closed-loop simulation (`jflex.simulate`) of the three Section-4 controllers.

The numbers checked are those of the simulation issue (section 4), found by an
independent prototype of the two arms: on the paper_mu arm slow control tracks
the joints (RMS error below 2 deg) but leaves the flexible modes almost undamped
(damping below 0.02); the composite full-state control removes the vibration
(elastic energy ratio at most a tenth of the slow control's, damping at least
0.05) without appreciably changing the joint motion (within 1 deg RMS); the
output feedback keeps the ratio below a fifth of the slow control's. Plus the
integration checks: energy balance (work of the torques equals the change of
energy), the linearised loop against an independently assembled matrix, one-step
prediction of the sampled-data loop, gradients against finite differences, vmap
against single runs.

The three 8 s runs on the paper_mu arm are the session's (conftest.py
`paper_mu_runs`, with `jflex reproduce`'s controllers); the short runs share one
compiled simulation.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jflex
from jflex.control import ReferenceTrajectory, SlowControl
from jflex.sim import linearised_loop, simulate

# The controllers are those of `jflex reproduce` (conftest.py: `reproduce_fast_design`, the "model" fast
# design of the simulation section, with the compensator of `jflex.control.SIMULATION_COMPENSATOR`:
# obs_indices (1, 3), rho = 1e-2, margin 0.01, every pole within |lambda| <= 1000 in tau), and the three
# 8 s runs and their linearised loops are the session's shared ones (tests/test_pins_simulation.py pins
# their numbers).


@pytest.fixture(scope="module")
def design(reproduce_fast_design):
    return reproduce_fast_design


@pytest.fixture(scope="module")
def controllers(paper_mu_controllers):
    return paper_mu_controllers


@pytest.fixture(scope="module")
def runs(paper_mu_runs):
    """The paper's manoeuvre, 8 s, default solver, for the three controllers."""
    return paper_mu_runs


@pytest.fixture(scope="module")
def loops(paper_mu_loops):
    return paper_mu_loops


def test_simulation_compensator_fits(paper_mu_model, design):
    """The compensator closes a stable fast loop (eq. 17 on eq. 14) with the design's margin and bound:
    spectral abscissa <= -0.01 and every |lambda| <= 1000 (tau scale), by numpy."""
    s = jflex.fast_subsystem(paper_mu_model, 0.0)
    A, B, C = (np.asarray(m) for m in s)
    gain = design["compensator"]
    structure = gain.structure
    H0, P0, N, P_w = (np.asarray(m) for m in (structure.H0(), structure.P0(), gain.N, gain.P_w))
    closed = np.block([[A, -B @ H0], [-N @ C, P0 - P_w @ H0]])
    ev = np.linalg.eigvals(closed)
    assert np.max(ev.real) <= -0.01 * (1 - 1e-6)
    assert np.max(np.abs(ev)) <= 1000.0 * (1 + 1e-6)


# --------------------------------------------------------------------------- the paper's claims


def test_slow_control_tracks_but_leaves_vibration(runs, loops):
    """Slow control, paper_mu arm: joint RMS error < 2 deg; least flexible-mode damping < 0.02."""
    _, metrics = runs["slow"]
    assert metrics["success"]
    assert np.all(metrics["joint_rms_error_deg"] < 2.0), metrics["joint_rms_error_deg"]
    assert np.min(loops["slow"].flexible_damping) < 0.02, loops["slow"].flexible_damping


def test_composite_full_state_damps_without_changing_joints(runs, loops):
    """Composite full state: elastic energy ratio <= 0.1 x slow's, every flexible mode damped >= 0.05,
    joints within 1 deg RMS of the slow run (paper: "without appreciably modifying the joint motion")."""
    slow, slow_metrics = runs["slow"]
    full, metrics = runs["composite_full_state"]
    assert metrics["success"]
    assert metrics["elastic_energy_ratio"] <= 0.1 * slow_metrics["elastic_energy_ratio"]
    assert np.min(loops["composite_full_state"].flexible_damping) >= 0.05
    difference = np.degrees(np.sqrt(np.mean((np.asarray(full.q) - np.asarray(slow.q)) ** 2, axis=0)))
    assert np.all(difference < 1.0), difference


def test_composite_output_feedback(runs, loops):
    """Composite output feedback: elastic energy ratio <= 0.2 x slow's; the loop sampled at 1 ms
    (exact ZOH of plant and compensator) is stable: spectral radius < 1."""
    _, slow_metrics = runs["slow"]
    _, metrics = runs["composite_output"]
    assert metrics["success"]
    assert metrics["elastic_energy_ratio"] <= 0.2 * slow_metrics["elastic_energy_ratio"]
    assert loops["composite_output"].sampled_spectral_radius < 1.0


def test_output_feedback_loop_stable_along_the_manoeuvre(paper_mu_model, controllers):
    """The composite output-feedback loop linearised at rest at q2 = -pi/2, -pi/4, 0 (the manoeuvre's
    span) is stable in continuous time (spectral abscissa < 0) and sampled at 1 ms (radius < 1): the
    reason for rho = 1e-2 (`SIMULATION_COMPENSATOR`)."""
    from jflex.report import path_stability

    check = path_stability(paper_mu_model, controllers["composite_output"], n_points=3)
    assert check["max_spectral_abscissa"] < 0, check
    assert check["max_sampled_spectral_radius"] < 1, check


def test_tip_starts_the_wrong_way(runs):
    """Non-minimum-phase start (paper, Fig. 4): under slow control on the paper_mu arm the rigid arm's
    tip (same joint angles) rises from the start while the real tip first drops, by more than 0.1 mm
    within the first second (the prototype: about 0.7 mm)."""
    result, _ = runs["slow"]
    ts = np.asarray(result.ts)
    early = ts <= 1.0
    rise = np.asarray(result.tip)[early, 1] - np.asarray(result.tip)[0, 1]
    rigid_rise = np.asarray(result.rigid_tip)[early, 1] - np.asarray(result.rigid_tip)[0, 1]
    i = int(np.argmin(rise))
    assert rise[i] < -1e-4, rise[i]
    assert rigid_rise[i] > 0 and np.min(rigid_rise) >= -1e-12


def test_energy_balance(runs):
    """Work of the torques equals the change of energy: max |E(t) - E(0) - W(t)| <= 1e-6 max |W|."""
    for name, (_, metrics) in runs.items():
        assert metrics["energy_balance_error"] <= 1e-6, (name, metrics["energy_balance_error"])


def test_tip_settles_to_target(runs):
    """After T the tip's y error is the joints' slow settling: its RMS is below 1 cm on the paper_mu
    arm (a 2 m reach, joint errors of a few hundredths of a degree), for every controller."""
    for name, (_, metrics) in runs.items():
        assert metrics["tip_y_residual_rms"] < 1e-2, (name, metrics["tip_y_residual_rms"])


# --------------------------------------------------------------------------- the linearised loop


def test_linearised_slow_loop_matches_independent_matrix(paper_mu_model, loops):
    """The closed loop linearised at rest at q = 0: M theta'' + diag(0, K) theta = E u with
    u = -M11s (K_D q' + K_P q) (computed torque, f1s has no linear part at rest). Its eigenvalues,
    from numpy on the public mass matrix, equal linearised_loop's to 1e-8 relative."""
    M = np.asarray(jflex.mass_matrix(paper_mu_model, jnp.zeros(6)))
    K = np.zeros((6, 6))
    K[2:, 2:] = np.asarray(paper_mu_model.stiffness_matrix)
    E = np.zeros((6, 2))
    E[:2] = np.eye(2)
    M11 = M[:2, :2]
    Minv = np.linalg.inv(M)
    A = np.block([
        [np.zeros((6, 6)), np.eye(6)],
        [-Minv @ (K + E @ M11 @ (2.25 * E.T)), -Minv @ E @ M11 @ (3.0 * E.T)],
    ])
    ours = np.sort_complex(loops["slow"].eigenvalues)
    theirs = np.sort_complex(np.linalg.eigvals(A))
    np.testing.assert_allclose(ours, theirs, rtol=1e-8)
    # the sampled loop of a static law is expm(A_p h) + Gamma U: its eigenvalues near exp(lambda h)
    assert abs(loops["slow"].sampled_spectral_radius - np.max(np.abs(np.exp(theirs * 1e-3)))) < 1e-3


# --------------------------------------------------------------------------- short runs: sampled loop, vmap, grad


_SHORT = dict(t_final=0.02)


@pytest.fixture(scope="module")
def rest_controller():
    """Slow control holding q_d = 0 (a finished manoeuvre): the loop's equilibrium is at rest at 0."""
    return SlowControl(reference=ReferenceTrajectory(q0=(0.0, 0.0), qf=(0.0, 0.0), duration=1.0))


@pytest.fixture(scope="module")
def perturbation():
    theta0 = jnp.array([2e-4, -3e-4, 1e-6, -2e-7, 3e-6, 1e-7])
    theta_dot0 = jnp.array([1e-3, 0.0, 0.0, 1e-5, 0.0, 0.0])
    return theta0, theta_dot0


def test_sampled_loop_predicts_short_run(paper_mu_model, rest_controller, perturbation):
    """From a small perturbation of the rest state the nonlinear sampled-data run follows the
    linearised sampled loop x_{k+1} = S x_k (S from linearised_loop) to 1e-4 relative over 20 samples
    (the perturbation is 1e-4 rad: the nonlinear terms are of relative size 1e-4)."""
    theta0, theta_dot0 = perturbation
    result = simulate(paper_mu_model, rest_controller, theta0=theta0, theta_dot0=theta_dot0, **_SHORT)
    S = linearised_loop(paper_mu_model, rest_controller, t=5.0, theta=jnp.zeros(6)).sampled_matrix
    x = np.concatenate([np.asarray(theta0), np.asarray(theta_dot0)])
    states = np.concatenate([np.asarray(result.theta), np.asarray(result.theta_dot)], axis=1)
    for k in range(states.shape[0]):
        scale = np.linalg.norm(x)
        assert np.linalg.norm(states[k] - x) <= 1e-4 * scale + 1e-12, k
        x = S @ x


def test_vmap_and_save_every_match_single_runs(paper_mu_model, rest_controller, perturbation):
    """vmap over two initial states with save_every = 2 reproduces the two single runs at every
    second sample (to 1e-12, the same arithmetic)."""
    theta0, theta_dot0 = perturbation
    thetas = jnp.stack([theta0, -2.0 * theta0])
    batched = jax.vmap(
        lambda th: simulate(paper_mu_model, rest_controller, theta0=th, theta_dot0=theta_dot0, save_every=2, **_SHORT)
    )(thetas)
    for i in range(2):
        single = simulate(paper_mu_model, rest_controller, theta0=thetas[i], theta_dot0=theta_dot0, **_SHORT)
        np.testing.assert_allclose(batched.theta[i], single.theta[::2], rtol=1e-9, atol=1e-14)
        np.testing.assert_allclose(batched.u[i], single.u[::2], rtol=1e-9, atol=1e-14)
        np.testing.assert_allclose(batched.ts[i], single.ts[::2], atol=1e-15)


def test_gradient_matches_finite_differences(paper_mu_params, perturbation):
    """d/dK_D and d/dEI of the final joint-1 rate of a 20 ms run: reverse mode through the scan of
    diffeqsolves equals central finite differences (steps 1e-4 and 1e-3 relative) to 1e-4."""
    theta0, theta_dot0 = perturbation

    def final_rate(kd, ei_scale):
        params = paper_mu_params.replace(flexural_rigidities=paper_mu_params.flexural_rigidities * ei_scale)
        ctrl = SlowControl(K_D=kd, reference=ReferenceTrajectory(q0=(0.0, 0.0), qf=(0.0, 0.0), duration=1.0))
        result = simulate(params, ctrl, theta0=theta0, theta_dot0=theta_dot0, **_SHORT)
        return 1e3 * result.theta_dot[-1, 0]

    grad = jax.grad(final_rate, argnums=(0, 1))(jnp.asarray(3.0), jnp.asarray(1.0))
    f = jax.jit(final_rate)
    h_kd, h_ei = 3e-4, 1e-3
    fd_kd = (f(3.0 + h_kd, 1.0) - f(3.0 - h_kd, 1.0)) / (2 * h_kd)
    fd_ei = (f(3.0, 1.0 + h_ei) - f(3.0, 1.0 - h_ei)) / (2 * h_ei)
    assert abs(float(grad[0]) - float(fd_kd)) <= 1e-4 * abs(float(fd_kd)), (grad[0], fd_kd)
    assert abs(float(grad[1]) - float(fd_ei)) <= 1e-4 * max(abs(float(fd_ei)), 1e-3 * abs(float(fd_kd))), (grad[1], fd_ei)


@pytest.mark.parametrize("solver", ["tsit5", "dopri5", "kvaerno5"])
def test_alternative_solvers_agree(paper_mu_model, rest_controller, perturbation, solver):
    """Every solver `jflex.simulate` offers gives the same 20 ms run as Merson to 1e-8 of the largest
    angle: the runs integrate the same vector field to rtol 1e-9 / atol 1e-11 (each solver's local error
    estimate), so they differ by a few of those tolerances (measured max |theta - theta_merson| / max
    |theta|: tsit5 5.8e-9, dopri5 5.7e-9, kvaerno5 (implicit) 5.5e-9; twice that fails)."""
    theta0, theta_dot0 = perturbation
    ref = simulate(paper_mu_model, rest_controller, theta0=theta0, theta_dot0=theta_dot0, **_SHORT)
    scale = np.max(np.abs(np.asarray(ref.theta)))
    other = simulate(paper_mu_model, rest_controller, theta0=theta0, theta_dot0=theta_dot0, solver=solver, **_SHORT)
    assert bool(other.success)
    np.testing.assert_allclose(other.theta, ref.theta, rtol=0, atol=1e-8 * scale)


def test_bad_input(paper_mu_model, rest_controller):
    with pytest.raises(ValueError, match="whole number"):
        simulate(paper_mu_model, rest_controller, t_final=0.0105)
    with pytest.raises(ValueError, match="save_every"):
        simulate(paper_mu_model, rest_controller, t_final=0.01, save_every=3)
    with pytest.raises(ValueError, match="theta0"):
        simulate(paper_mu_model, rest_controller, t_final=0.01, theta0=jnp.zeros(4))
    with pytest.raises(ValueError, match="solver"):
        simulate(paper_mu_model, rest_controller, t_final=0.01, solver="euler-ish")
    with pytest.raises(ValueError, match="controller"):
        simulate(paper_mu_model, "slow", t_final=0.01)
