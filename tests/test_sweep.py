"""Robustness sweeps over q2 and over several parameters (jflex.batch)."""

import functools
import os
import subprocess
import sys
import textwrap

import control
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jflex
import jflex.batch._sweep
from jflex.batch import (
    DEFAULT_FREQUENCIES,
    MODAL_CONDITION_MAX,
    SWEEP_CSV_COLUMNS,
    ModalSensitivity,
    scaled_fast_subsystem,
    sweep,
    sweep_parameters,
)
from jflex.design import (
    CompensatorStructure,
    closed_loop_plant_modes,
    ltr_problem,
    min_sigma_over_frequency,
    return_difference_sigma,
)
from jflex.control import FastGain
from jflex.report import read_sweep_csv, sweep_command

# 1 degree apart near 0 and beyond 107 deg, where the q2 = 0 LQR loses stability (found by the sweep itself,
# the tests only need a grid that has both stable and unstable points).
Q2_GRID = np.deg2rad([-180.0, -120.0, -60.0, -15.0, 0.0, 15.0, 60.0, 110.0, 150.0])
I0 = 4  # index of q2 = 0


@functools.lru_cache(maxsize=None)
def stabilising_compensator():
    """A (1, 3) compensator that stabilises the q2 = 0 loop with margin 0.05 (stabilising_start, not optimised).

    Shared with tests/test_multimodel.py (same module object), so it is computed once per session.
    """
    from jflex.design import stabilising_start

    model = jflex.arm_model(jflex.ArmParams.paper_mu())
    plant = jflex.fast_subsystem(model, 0.0)
    K = jflex.full_state_design(plant).K
    problem = ltr_problem(plant.A, plant.B, plant.C, K, (1, 3), 1e-6)
    G, ok = stabilising_start(problem, target_abscissa=-0.05)
    assert ok
    return np.asarray(G)


@pytest.fixture(scope="session")
def plant0(paper_mu_model):
    return jflex.fast_subsystem(paper_mu_model, 0.0)


@pytest.fixture(scope="session")
def lqr0(plant0):
    return jflex.full_state_design(plant0)


@pytest.fixture(scope="session")
def compensator0():
    return FastGain.compensator(stabilising_compensator(), CompensatorStructure((1, 3)))


@pytest.fixture(scope="session")
def full_state_sweep(paper_mu_model, lqr0):
    return sweep(paper_mu_model, Q2_GRID, lqr0)


@pytest.fixture(scope="session")
def compensator_sweep(paper_mu_model, compensator0):
    return sweep(paper_mu_model, Q2_GRID, compensator0)


def test_sweep_at_q2_zero_equals_single_point(full_state_sweep, compensator_sweep, lqr0, compensator0, plant0):
    # The full-state design's own damping and eigenvalues (eq. 15, computed once, no sweep).
    r = full_state_sweep
    assert r.q2[I0] == 0.0
    np.testing.assert_allclose(r.damping[I0], np.asarray(lqr0.damping), rtol=1e-10)
    np.testing.assert_allclose(r.spectral_abscissa[I0], np.max(np.real(lqr0.closed_loop_eigenvalues)), rtol=1e-10)
    # sigma_min against the eager numpy routine of jflex.design (2000-point grid, 60 golden steps).
    s, _ = min_sigma_over_frequency(plant0, lqr0.K)
    np.testing.assert_allclose(r.sigma_min[I0], s, rtol=1e-6)
    # Compensator: plant-mode damping by eigenvector share (sweep) vs by frequency matching (robustness).
    N, P_w = compensator0.structure.split(compensator0.G)
    modes = closed_loop_plant_modes(plant0, (N, P_w), structure=compensator0.structure)
    np.testing.assert_allclose(compensator_sweep.damping[I0], modes["damping"], rtol=1e-8)
    s, w = min_sigma_over_frequency(plant0, (N, P_w), structure=compensator0.structure)
    np.testing.assert_allclose(compensator_sweep.sigma_min[I0], s, rtol=1e-6)
    np.testing.assert_allclose(compensator_sweep.sigma_min_frequency[I0], w, rtol=1e-2)


def test_closed_form_singular_value_equals_robustness_svd(full_state_sweep, compensator_sweep, paper_mu_model, lqr0,
                                                          compensator0):
    # sigma_min of the sweep is recomputed at its minimising frequency by a direct solve (the 2x2 closed form,
    # under vmap): the same number as the SVD of return_difference_sigma (jflex.design) at that frequency.
    for result, ctrl in ((full_state_sweep, FastGain.full_state(lqr0.K)), (compensator_sweep, compensator0)):
        controller, structure = ctrl.loop_arguments()
        for i, q2 in enumerate(Q2_GRID):
            plant = jflex.fast_subsystem(paper_mu_model, float(q2))
            ref = np.asarray(return_difference_sigma(plant, controller, [result.sigma_min_frequency[i]],
                                                     structure=structure))[0, -1]
            np.testing.assert_allclose(result.sigma_min[i], ref, rtol=1e-10)


def _modal(ctrl, plant):
    loop = ctrl.loop_state_space(plant)
    eigenvalues, left, right = jax.lax.linalg.eig(ctrl.closed_loop(plant), compute_left_eigenvectors=True)
    return ModalSensitivity.build(eigenvalues, left, right, loop[1], loop[2])


def test_modal_sensitivity_equals_direct_svd(plant0, lqr0, compensator0):
    # 1 / sigma_max of (I + L)^-1 = I - C_L (sI - A_cl)^-1 B_L in the closed loop's modal coordinates (what the
    # sweep evaluates on its grid) against the SVD of I + L by direct solves (jflex.design).
    w = np.logspace(-2, 3, 7)
    for ctrl in (FastGain.full_state(lqr0.K), compensator0):
        arg, structure = ctrl.loop_arguments()
        A_L, B_L, C_L = (np.asarray(m) for m in ctrl.loop_state_space(plant0))
        # The identity the modal form relies on: the controller's closed loop is A_L - B_L C_L.
        np.testing.assert_allclose(np.asarray(ctrl.closed_loop(plant0)), A_L - B_L @ C_L, rtol=0, atol=1e-12)
        modal = _modal(ctrl, plant0)
        ref = np.asarray(return_difference_sigma(plant0, arg, w, structure=structure))[:, -1]
        np.testing.assert_allclose(np.asarray(modal.sigma_min(jnp.log(w))), ref, rtol=1e-10)
        assert float(modal.condition) < 1e4 and float(modal.biorthogonality) < 1e-12  # a well-conditioned basis


def test_modal_guard_flags_a_near_defective_loop():
    # A closed loop with a near-double pole (eigenvalues -1 and -1 - 1e-10 with one chain): its eigenvectors are
    # almost parallel, ||V|| ||V^-1|| ~ 1e10, so the modal evaluation must not be trusted there.
    A_cl = jnp.array([[-1.0, 1.0], [0.0, -1.0 - 1e-10]])
    eigenvalues, left, right = jax.lax.linalg.eig(A_cl, compute_left_eigenvectors=True)
    modal = ModalSensitivity.build(eigenvalues, left, right, jnp.eye(2), jnp.zeros((2, 2)))
    assert float(modal.condition) > MODAL_CONDITION_MAX


def test_direct_fallback_equals_modal_sweep(monkeypatch, paper_mu_model, lqr0, full_state_sweep):
    # With the guard forced (every point distrusted), sigma_min comes from direct solves
    # (jflex.design.min_sigma_over_frequency on the same grid): the same numbers as the modal sweep.
    assert not full_state_sweep.modal_fallback.any()  # the normal sweep needed no fallback on this grid
    monkeypatch.setattr(jflex.batch._sweep, "MODAL_CONDITION_MAX", 0.0)
    res = sweep(paper_mu_model, Q2_GRID, lqr0)
    assert res.modal_fallback.all()
    np.testing.assert_allclose(res.sigma_min, full_state_sweep.sigma_min, rtol=1e-9)
    np.testing.assert_allclose(res.sigma_min_frequency, full_state_sweep.sigma_min_frequency, rtol=1e-5)
    np.testing.assert_allclose(res.phase_margin_deg, full_state_sweep.phase_margin_deg, rtol=1e-9)  # NaN alike


def test_vmapped_sweep_equals_python_loop(full_state_sweep, compensator_sweep, paper_mu_model, lqr0, compensator0):
    # A loop over q2 with numpy eigenvalues and the eager direct-solve sigma routine: the same numbers at every
    # grid point. For the full-state design all closed-loop poles are plant modes: a conjugate pair is one mode
    # with damping -Re/|lambda|; a pair split into two real poles (at some q2 here) is one overdamped mode,
    # reported as damping +1 (or -1 for a positive pole).
    N, P_w = compensator0.structure.split(compensator0.G)
    for i, q2 in enumerate(Q2_GRID):
        plant = jflex.fast_subsystem(paper_mu_model, float(q2))
        A_cl = np.asarray(plant.A) - np.asarray(plant.B) @ np.asarray(lqr0.K)
        ev = np.linalg.eigvals(A_cl)
        np.testing.assert_allclose(full_state_sweep.spectral_abscissa[i], ev.real.max(), rtol=1e-9, atol=1e-12)
        assert bool(full_state_sweep.stable[i]) == (ev.real.max() < 0)
        zeta = np.asarray(full_state_sweep.damping[i])
        r = zeta.size
        up = ev[ev.imag > 0]
        overdamped = np.abs(zeta) == 1.0
        assert overdamped.sum() == r - up.size
        assert set(zeta[overdamped]) <= set(-np.sign(ev[ev.imag == 0].real))
        np.testing.assert_allclose(np.sort(zeta[~overdamped]), np.sort(-up.real / np.abs(up)), rtol=1e-8, atol=1e-12)
        np.testing.assert_allclose(np.sort(np.asarray(full_state_sweep.natural_frequencies[i])[~overdamped]),
                                   np.sort(np.abs(up)), rtol=1e-10)
        s, _ = min_sigma_over_frequency(plant, lqr0.K, omegas=DEFAULT_FREQUENCIES)
        np.testing.assert_allclose(full_state_sweep.sigma_min[i], s, rtol=1e-9)
        s, _ = min_sigma_over_frequency(plant, (N, P_w), structure=compensator0.structure, omegas=DEFAULT_FREQUENCIES)
        np.testing.assert_allclose(compensator_sweep.sigma_min[i], s, rtol=1e-9)


def test_lqr_sigma_min_at_least_one_python_control(full_state_sweep, plant0):
    # LQR return difference property (R = I): sigma_min(I + L(jw)) >= 1 at every frequency.
    # Independent: K from python-control's lqr, L(jw) by numpy on a dense grid.
    A, B = np.asarray(plant0.A), np.asarray(plant0.B)
    K, _, _ = control.lqr(A, B, np.diag(jflex.paper.LQR_Q_DIAG), np.eye(2))
    w = np.logspace(-2, 3, 4001)
    T = np.eye(2) + K @ np.linalg.solve(1j * w[:, None, None] * np.eye(8) - A, B.astype(complex))
    s = np.linalg.svd(T, compute_uv=False)[:, -1]
    assert s.min() >= 1 - 1e-9
    assert full_state_sweep.sigma_min[I0] >= 1 - 1e-9
    np.testing.assert_allclose(full_state_sweep.sigma_min[I0], s.min(), rtol=1e-6)
    assert full_state_sweep.stable[I0] and full_state_sweep.gain_margin_high_db[I0] == np.inf
    assert full_state_sweep.phase_margin_deg[I0] >= 60 - 1e-6  # 2 arcsin(1/2)


def test_margins_nan_where_unstable(full_state_sweep):
    # The grid has unstable points (q2 = 150, -180 deg for the q2 = 0 LQR); margins are not claimed there.
    bad = ~full_state_sweep.stable
    assert bad.any() and (~bad).any()
    assert np.all(np.isnan(full_state_sweep.phase_margin_deg[bad]))
    assert np.all(full_state_sweep.spectral_abscissa[bad] >= 0)


def test_parameter_sweep(paper_mu_params, full_state_sweep, lqr0):
    payload0 = float(paper_mu_params.payload_mass)
    res = sweep_parameters(paper_mu_params, Q2_GRID[[I0, 7]], lqr0, payload_masses=[payload0, payload0 + 0.5],
                           stiffness_scales=[1.0, 2.0])
    assert res.shape == (2, 2, 2)
    # The nominal payload and EI scale 1 is the q2 sweep's arm (same plant, mu / mu0 = 1).
    np.testing.assert_allclose(res.sigma_min[:, 0, 0], full_state_sweep.sigma_min[[I0, 7]], rtol=1e-9)
    np.testing.assert_allclose(res.damping[:, 0, 0], full_state_sweep.damping[[I0, 7]], rtol=1e-9)
    assert np.all(res.stiffness_scale[:, :, 1] == 2.0) and np.all(res.payload_mass[:, 1, :] == payload0 + 0.5)
    # A heavier payload or a softer arm changes the loop: the numbers differ from the nominal ones.
    assert not np.allclose(res.damping[0, 1, 0], res.damping[0, 0, 0])


def test_stiffness_scaling_speeds_up_the_plant(paper_mu_params):
    # NOTES.md: EI x c leaves H'22s, H'21s unchanged and divides mu by c, so in the design's time
    # scale the open-loop frequencies grow by sqrt(c).
    mu0 = jflex.two_time_scale(paper_mu_params, 0.0).mu
    p1 = scaled_fast_subsystem(paper_mu_params, mu0, jnp.asarray(0.3), paper_mu_params.payload_mass, jnp.asarray(1.0))
    p4 = scaled_fast_subsystem(paper_mu_params, mu0, jnp.asarray(0.3), paper_mu_params.payload_mass, jnp.asarray(4.0))
    w1 = np.sort(np.abs(np.linalg.eigvals(np.asarray(p1.A))))
    w4 = np.sort(np.abs(np.linalg.eigvals(np.asarray(p4.A))))
    np.testing.assert_allclose(w4, 2.0 * w1, rtol=1e-8)


@pytest.fixture(scope="module")
def two_device_sweeps():
    """One subprocess with two host devices: the largest differences between the sweeps sharded over both
    devices and on one, for the full-state design (5 values of q2, an odd size: the sharded batch is padded)
    and for a compensator (61 values, one padded chunk of 64). For the compensator also whether sigma_min and
    the damping are non-finite at the same points on both (1 or 0) and how many are finite: the largest
    difference is taken over the finite entries only, so a NaN on one side cannot pass unseen."""
    script = textwrap.dedent(
        """
        import jax, numpy as np, jflex
        from jflex.batch import sweep, several_cpu_devices
        assert len(jax.devices()) == 2 and several_cpu_devices(), jax.devices()
        model = jflex.arm_model(jflex.ArmParams.paper_mu())
        plant = jflex.fast_subsystem(model, 0.0)
        d = jflex.full_state_design(plant)
        q2 = np.linspace(-2.0, 2.0, 5)
        both, one = sweep(model, q2, d), sweep(model, q2, d, devices=jax.devices()[:1])
        # np.max of one array propagates a NaN (Python's max of two NaN-or-float values may drop it)
        diff = np.concatenate([np.ravel(both.sigma_min - one.sigma_min), np.ravel(both.damping - one.damping)])
        print(np.max(np.abs(diff)))
        problem = jflex.design.paper_ltr_problem(plant, (1, 3))
        G, ok = jflex.stabilising_start(problem, target_abscissa=-0.05)
        assert ok
        gain = jflex.FastGain.compensator(G, problem.structure)
        q2 = np.linspace(-np.pi, np.pi, 61)
        both, one = sweep(model, q2, gain), sweep(model, q2, gain, devices=jax.devices()[:1])
        a = np.concatenate([np.ravel(both.sigma_min), np.ravel(both.damping)])
        b = np.concatenate([np.ravel(one.sigma_min), np.ravel(one.damping)])
        finite = np.isfinite(a)
        same_mask = bool(np.array_equal(finite, np.isfinite(b)))
        print(float(np.max(np.abs(a[finite] - b[finite]))) if finite.any() else float("inf"))
        print(int(same_mask))
        print(int(finite.sum()), a.size)
        """
    )
    env = dict(os.environ)
    env["XLA_FLAGS"] = "--xla_force_host_platform_device_count=2 " + env.get("XLA_FLAGS", "")
    res = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-2000:]
    lines = res.stdout.strip().splitlines()[-4:]
    n_finite, n_total = (int(x) for x in lines[3].split())
    return [float(lines[0]), float(lines[1]), int(lines[2]), n_finite, n_total]


def test_sharded_over_two_cpu_devices_equals_unsharded(two_device_sweeps):
    # The full-state sweep sharded over two host devices equals the one-device sweep to rounding.
    assert two_device_sweeps[0] < 1e-12


def test_compensator_sweep_on_two_cpu_devices_does_not_hang(two_device_sweeps):
    # A compensator swept over 61 values of q2 on two host devices: with jax.vmap per device the two devices'
    # batched LAPACK calls deadlocked in XLA's CPU thread pool (0 % CPU, for as long as it was left);
    # batch_map now maps the elements one after the other on each device there (the fixture's subprocess
    # returns, within its 600 s limit). The numbers equal the single-device vmapped sweep's to rounding, with
    # any non-finite entries at the same points on both, and the comparison covers finite entries at all.
    worst, same_mask, n_finite, n_total = two_device_sweeps[1:]
    assert same_mask == 1, "sigma_min or damping non-finite at different q2 on two devices and on one"
    assert n_finite > 0, f"no finite sigma_min or damping among {n_total}"
    assert worst < 1e-10


def test_resumable_sweep(tmp_path, paper_mu_model, lqr0, full_state_sweep):
    first = sweep(paper_mu_model, Q2_GRID, lqr0, out_dir=str(tmp_path), chunk_size=4)
    chunks = sorted(f for f in os.listdir(tmp_path) if "_chunk" in f)
    assert len(chunks) == 3  # 9 points in chunks of 4
    kept = {f: os.path.getmtime(tmp_path / f) for f in chunks[:2]}
    os.remove(tmp_path / chunks[2])  # an interrupted run
    again = sweep(paper_mu_model, Q2_GRID, lqr0, out_dir=str(tmp_path), chunk_size=4)
    assert all(os.path.getmtime(tmp_path / f) == t for f, t in kept.items())  # finished chunks not recomputed
    np.testing.assert_array_equal(again.sigma_min, first.sigma_min)
    np.testing.assert_allclose(first.sigma_min, full_state_sweep.sigma_min, rtol=1e-12)


def test_bad_input(paper_mu_model, lqr0, compensator0):
    with pytest.raises(ValueError, match="non-finite"):
        sweep(paper_mu_model, [0.0, np.nan], lqr0)
    with pytest.raises(ValueError, match="1-D"):
        sweep(paper_mu_model, np.zeros((2, 2)), lqr0)
    with pytest.raises(ValueError, match="must be \\(2, 8\\)"):
        sweep(paper_mu_model, [0.0], FastGain.full_state(jnp.zeros((2, 6))))
    with pytest.raises(ValueError, match="does not stabilise"):
        sweep(paper_mu_model, [0.0, 1.0], FastGain.full_state(jnp.zeros((2, 8))))
    with pytest.raises(ValueError, match="G must be"):
        sweep(paper_mu_model, [0.0], FastGain.compensator(jnp.zeros((4, 5)), compensator0.structure))
    with pytest.raises(ValueError, match="positive"):
        sweep_parameters(jflex.ArmParams.paper_mu(), [0.0], lqr0, stiffness_scales=[1.0, -1.0])


def test_sweep_command_csv_and_plots(tmp_path, lqr0, compensator0):
    out = sweep_command(str(tmp_path), n_q2=9, progress=False, designs={"full_state": lqr0, "compensator": compensator0},
                        chunk_size=9)  # chunk shape = the fixtures' batch shape: no new compilation
    path = tmp_path / "sweep_q2.csv"
    with open(path) as f:
        header = f.readline().strip().split(",")
    assert tuple(header) == SWEEP_CSV_COLUMNS
    table = read_sweep_csv(str(path))
    assert set(table) == {"full_state", "compensator"}
    assert len(table["full_state"]["q2"]) == 9 and 0.0 in table["full_state"]["q2"]
    assert os.path.getsize(out["plot"]) > 10_000
    # Rerun: the finished chunks are loaded, the numbers are the same.
    again = sweep_command(str(tmp_path), n_q2=9, progress=False, designs={"full_state": lqr0, "compensator": compensator0},
                          chunk_size=9)
    np.testing.assert_array_equal(read_sweep_csv(again["csv"])["compensator"]["sigma_min"],
                                  table["compensator"]["sigma_min"])
