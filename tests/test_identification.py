"""jflex.identify: the printed numbers (against scipy and numpy) and simulated motion (known truth).

Costs: one compiled fit of the printed numbers (reused for the case with mu dropped,
same shapes), one compiled simulation of the "experiment" and one compiled fit of the
motion (reused for every noise seed and for the zero-torque record).
"""

import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import least_squares

import jflex
from jflex.identification import (
    MotionData,
    PaperTargets,
    identify,
    paper_targets,
    simulated_motion,
)

#: Every mass, inertia and rigidity of the arm (the lengths and gravity fixed).
FREE_PAPER = ("link_masses", "hub2_mass", "payload_mass", "hub_inertias", "payload_inertia", "flexural_rigidities")
FREE_MOTION = ("flexural_rigidities", "payload_mass", "hub2_mass")
SEEDS = (0, 1, 2)
N_SAMPLES = 301  # 0.3 s at 1 kHz
DT = 1e-3
Q_STD, TIP_STD = 1e-4, 1e-4


# --------------------------------------------------------------------------- the printed numbers


def _printed():
    P = np.concatenate([np.asarray(jflex.paper.H22P).ravel(), np.asarray(jflex.paper.H21P).ravel(),
                        [jflex.paper.MU], np.asarray(jflex.paper.OPEN_LOOP_FREQUENCIES)])
    # Half a unit of the third significant digit, written out by hand for each kind of entry.
    half = 0.5 * 10.0 ** (np.floor(np.log10(np.abs(P))) - 2)
    return P, half


def _model_numbers(params):
    """The printed quantities from jflex.two_time_scale, frequencies by numpy's general eigensolver."""
    ts = jflex.two_time_scale(params, 0.0)
    H22p = np.asarray(ts.H22p)
    freq = np.sqrt(np.sort(np.linalg.eigvals(H22p).real))
    return np.concatenate([H22p.ravel(), np.asarray(ts.H21p).ravel(), [float(ts.mu)], freq])


def _params_from_log(base, x):
    e = np.exp(x)
    return base.replace(link_masses=e[0:2], hub2_mass=e[2], payload_mass=e[3], hub_inertias=e[4:6],
                        payload_inertia=e[6], flexural_rigidities=e[7:9])


@pytest.fixture(scope="module")
def paper_fit():
    return identify(jflex.ArmParams(), paper_targets(), free=FREE_PAPER)


@pytest.fixture(scope="module")
def scipy_paper_fit():
    """scipy's trust-region least squares on the same whitened residuals, finite-difference Jacobian."""
    base = jflex.ArmParams()
    P, half = _printed()
    x0 = np.log(np.concatenate([np.asarray(getattr(base, f)).ravel() for f in FREE_PAPER]))

    def resid(x):
        return (_model_numbers(_params_from_log(base, x)) - P) / half

    return least_squares(resid, x0, method="trf", x_scale="jac", xtol=1e-12, ftol=1e-12, gtol=1e-12)


def test_paper_targets_values_and_uncertainty():
    # 16 + 8 + 1 + 4 printed numbers, each with half a unit of its last (third significant) digit.
    targets = paper_targets()
    P, half = _printed()
    assert len(targets.labels) == 29
    np.testing.assert_array_equal(np.asarray(targets.values), P)
    np.testing.assert_allclose(np.asarray(targets.uncertainty), half, rtol=1e-12)
    # Spot checks written from the paper: 3.17e2 -> 0.5, -2.06e-1 -> 5e-4, mu 0.0503 -> 5e-5, 85.3 -> 0.05.
    u = dict(zip(targets.labels, np.asarray(targets.uncertainty)))
    assert u["H22p[0,0]"] == pytest.approx(0.5)
    assert u["H21p[2,0]"] == pytest.approx(5e-4)
    assert u["mu"] == pytest.approx(5e-5)
    assert u["frequency[3]"] == pytest.approx(0.05)
    assert paper_targets(("H21p", "mu")).labels == tuple(f"H21p[{i},{j}]" for i in range(4) for j in range(2)) + ("mu",)


def test_paper_fit_residuals_are_the_model_minus_the_printed_numbers(paper_fit):
    # Identity: the reported residuals are (model(fitted params) - printed) / uncertainty, the model
    # recomputed here by jflex.two_time_scale and numpy's eigvals (not the fit's symmetric eigensolver).
    P, half = _printed()
    assert paper_fit.converged, paper_fit.message
    expected = (_model_numbers(paper_fit.params) - P) / half
    np.testing.assert_allclose(paper_fit.residuals, expected, rtol=1e-7, atol=1e-7)
    assert paper_fit.chi2 == pytest.approx(float(np.sum(expected**2)), rel=1e-9)
    assert paper_fit.dof == 29 - 9


def test_paper_fit_matches_scipy(paper_fit, scipy_paper_fit):
    # An independent solver (scipy trust-region reflective, finite differences) on the same residuals
    # from the same start reaches the same minimum: every fitted log-parameter within 0.05 of its
    # standard error, the same chi2 to 1e-6.
    sol = scipy_paper_fit
    x_lib = np.log(np.concatenate([np.asarray(getattr(paper_fit.params, f)).ravel() for f in FREE_PAPER]))
    rel_se = np.concatenate([np.asarray(paper_fit.relative_standard_errors[f]).ravel() for f in FREE_PAPER])
    assert np.all(np.abs(x_lib - sol.x) <= 0.05 * rel_se)
    assert paper_fit.chi2 == pytest.approx(2 * sol.cost, rel=1e-6)


def test_paper_fit_jacobian_and_standard_errors_match_finite_differences(paper_fit):
    # The scaled Jacobian through the mode solver (implicit differentiation of the characteristic
    # equation's roots) against central differences of the numpy-side model in log parameters:
    # singular values to 1e-5 relative, standard errors sqrt(diag((J^T J)^-1)) to 1e-4.
    half = _printed()[1]
    base = paper_fit.params
    x = np.log(np.concatenate([np.asarray(getattr(base, f)).ravel() for f in FREE_PAPER]))
    h = 1e-5
    cols = []
    for i in range(x.size):
        e = np.zeros_like(x)
        e[i] = h
        cols.append((_model_numbers(_params_from_log(base, x + e)) - _model_numbers(_params_from_log(base, x - e)))
                    / (2 * h) / half)
    J = np.stack(cols, axis=1)
    np.testing.assert_allclose(paper_fit.singular_values, np.linalg.svd(J, compute_uv=False), rtol=1e-5)
    se = np.sqrt(np.diag(np.linalg.inv(J.T @ J))) * np.exp(x)
    got = np.concatenate([np.asarray(paper_fit.standard_errors[f]).ravel() for f in FREE_PAPER])
    np.testing.assert_allclose(got, se, rtol=1e-4)


def test_paper_fit_without_mu_cannot_fix_the_scale_of_EI(paper_fit):
    # Scaling both EI by c scales K by c and mu by 1/c and leaves H'22s, H'21s (and their
    # frequencies) unchanged (NOTES.md): without mu the direction (1, 1)/sqrt(2) in
    # (log EI1, log EI2) is exactly unidentifiable. mu is dropped by an infinite uncertainty
    # (same shapes as `paper_fit`, so the compiled fit is reused).
    full = paper_targets()
    unc = np.asarray(full.uncertainty).copy()
    unc[full.labels.index("mu")] = np.inf
    res = identify(jflex.ArmParams(), PaperTargets(full.values, jnp.asarray(unc), full.labels, full.groups),
                   free=FREE_PAPER)
    assert res.converged, res.message
    assert res.singular_values[-1] < 1e-9 * res.singular_values[0]
    assert len(res.unidentifiable) == 1
    combo = res.unidentifiable[0]
    assert set(combo) == {"flexural_rigidities[0]", "flexural_rigidities[1]"}
    np.testing.assert_allclose(list(combo.values()), [2**-0.5, 2**-0.5], atol=1e-3)
    assert np.all(np.isinf(res.standard_errors["flexural_rigidities"]))
    # the masses stay determined; with mu (paper_fit) everything is.
    assert np.isfinite(res.standard_errors["hub2_mass"])
    assert paper_fit.identifiable and not res.identifiable


# --------------------------------------------------------------------------- measured motion


def _torques(n=N_SAMPLES, dt=DT):
    t = np.arange(n) * dt
    return np.stack([0.3 * np.sin(2 * np.pi * 3 * t) + 0.2 * np.sin(2 * np.pi * 11 * t),
                     0.15 * np.sin(2 * np.pi * 5 * t + 1) + 0.1 * np.sin(2 * np.pi * 17 * t)], axis=1)


@pytest.fixture(scope="module")
def truth():
    return jflex.ArmParams.paper_mu()


@pytest.fixture(scope="module")
def start(truth):
    # 5 % stiffer, a 10 % heavier payload, a 5 % heavier hub 2.
    return truth.replace(flexural_rigidities=truth.flexural_rigidities * 1.05, payload_mass=0.11, hub2_mass=0.21)


@pytest.fixture(scope="module")
def motion_fits(truth, start):
    """Data from jflex.simulate (adaptive Merson, rtol 1e-9) plus Gaussian noise; one fit per seed."""
    u = _torques()
    out = []
    for seed in SEEDS:
        data = simulated_motion(truth, u, DT, q_std=Q_STD, tip_std=TIP_STD, seed=seed)
        out.append((data, identify(start, data, free=FREE_MOTION)))
    return out


def test_simulated_motion_replays_the_torques(truth):
    # The torque applied over [t_k, t_k+1) is u[k] (zero-order hold): simulate reports the held torque.
    u = _torques()
    result = jflex.simulate(truth, jflex.TorqueReplay(u, DT), t_final=(N_SAMPLES - 1) * DT, dt_control=DT,
                            theta0=jnp.zeros(6))
    np.testing.assert_array_equal(np.asarray(result.u), u)


def test_motion_fit_recovers_the_truth_within_its_standard_errors(motion_fits, truth):
    # Coverage over 3 noise seeds x 4 parameters (EI1, EI2, m_p, m_h2): every error within 3
    # reported standard errors (all 12 pass with probability 0.97 if the errors are right), and the
    # RMS of the 12 normalised errors within [0.52, 1.48] (99 % interval of sqrt(chi2_12 / 12)):
    # standard errors twice too small or twice too large fail.
    z = []
    for data, res in motion_fits:
        assert res.converged, res.message
        assert res.identifiable, res.unidentifiable
        for name in FREE_MOTION:
            err = np.asarray(getattr(res.params, name)) - np.asarray(getattr(truth, name))
            z.append(np.atleast_1d(err / res.standard_errors[name]))
        # The initial angles (true: 0) likewise.
        assert np.all(np.abs(res.initial_angles) <= 3 * res.initial_angles_std)
    z = np.concatenate(z)
    assert z.size == 12
    assert np.all(np.abs(z) <= 3.0), z
    assert 0.52 <= np.sqrt(np.mean(z**2)) <= 1.48, z


def test_motion_fit_reaches_the_noise(motion_fits):
    # At the fit the residuals are the noise: chi2 / dof = 1 +- 0.15 (its sd is sqrt(2 / 1200) = 0.04),
    # so the one-step-per-sample model (Merson, h = 1 ms) matches the adaptive simulation that made
    # the data to well within the noise (1e-4 rad, 1e-4 m).
    for data, res in motion_fits:
        assert res.residuals.shape == (N_SAMPLES, 4)
        assert abs(res.reduced_chi2 - 1.0) < 0.15
        np.testing.assert_allclose(res.noise_std["q"], [Q_STD, Q_STD])


def test_motion_fit_estimates_unstated_noise(motion_fits, start):
    # The same record with no stated noise: identify estimates each channel's standard deviation
    # from the residuals (truth 1e-4 rad and 1e-4 m; an RMS over 301 samples has a relative sd of
    # 1 / sqrt(602) = 4 %, so within 15 %), and the fit, weighted by those, agrees with the fit
    # with the stated noise to 0.2 standard errors.
    data, stated = motion_fits[0]
    unstated = MotionData(data.t, data.u, data.q, data.tip)
    res = identify(start, unstated, free=FREE_MOTION)
    assert res.converged and res.noise_estimated
    np.testing.assert_allclose(np.concatenate([res.noise_std["q"], res.noise_std["tip"]]), 1e-4, rtol=0.15)
    for name in FREE_MOTION:
        diff = np.asarray(getattr(res.params, name)) - np.asarray(getattr(stated.params, name))
        assert np.all(np.abs(diff) <= 0.2 * stated.standard_errors[name])


def test_motion_without_excitation_is_reported_unidentifiable(start):
    # No torque: the arm stays at rest whatever its parameters, so the Jacobian is exactly zero,
    # every singular value 0 and every standard error infinite; identify says so.
    u = np.zeros((N_SAMPLES, 2))
    rng = np.random.default_rng(5)
    data = MotionData(np.arange(N_SAMPLES) * DT, u, rng.normal(0, Q_STD, (N_SAMPLES, 2)),
                      np.array([2.0, 0.0]) + rng.normal(0, TIP_STD, (N_SAMPLES, 2)), q_std=Q_STD, tip_std=TIP_STD)
    res = identify(start, data, free=FREE_MOTION)
    assert np.all(res.singular_values == 0.0)
    assert not res.identifiable and len(res.unidentifiable) == 4
    for name in FREE_MOTION:
        assert np.all(np.isinf(res.standard_errors[name]))


# --------------------------------------------------------------------------- data handling and errors


def test_csv_round_trip(tmp_path, rng):
    n = 7
    t = np.arange(n) * 1e-3 + 0.25
    u, q, tip = rng.normal(size=(n, 2)), rng.normal(size=(n, 2)), rng.normal(size=(n, 2))
    data = MotionData(t, u, q, tip, q_std=1e-4, tip_std=(1e-4, 2e-4))
    back = MotionData.from_csv(data.to_csv(tmp_path / "m.csv"), q_std=1e-4, tip_std=(1e-4, 2e-4))
    for name in ("t", "u", "q", "tip", "q_std", "tip_std"):
        np.testing.assert_array_equal(np.asarray(getattr(back, name)), np.asarray(getattr(data, name)))
    assert back.dt == pytest.approx(1e-3, rel=1e-12)
    # Columns in another order, plus one that is ignored.
    cols = {"q2": q[:, 1], "tip_y": tip[:, 1], "t": t, "note": np.zeros(n), "u1": u[:, 0], "u2": u[:, 1],
            "q1": q[:, 0], "tip_x": tip[:, 0]}
    path = tmp_path / "shuffled.csv"
    np.savetxt(path, np.column_stack(list(cols.values())), delimiter=",", header=",".join(cols), comments="",
               fmt="%.17g")
    again = MotionData.from_csv(path)
    np.testing.assert_array_equal(np.asarray(again.q), q)
    assert again.q_std is None
    path = tmp_path / "missing.csv"
    np.savetxt(path, np.column_stack([t, u]), delimiter=",", header="t,u1,u2", comments="")
    with pytest.raises(ValueError, match="missing column"):
        MotionData.from_csv(path)


def test_bad_input():
    t = np.arange(5) * 1e-3
    z = np.zeros((5, 2))
    with pytest.raises(ValueError, match="u has 4 samples"):
        MotionData(t, z[:4], z, z)
    with pytest.raises(ValueError, match="shape"):
        MotionData(t, np.zeros((5, 3)), z, z)
    with pytest.raises(ValueError, match="uniformly"):
        MotionData(np.array([0, 1, 2.5, 3, 4]) * 1e-3, z, z, z)
    with pytest.raises(ValueError, match="increasing"):
        MotionData(t[::-1], z, z, z)
    with pytest.raises(ValueError, match="finite"):
        MotionData(t, z, np.full((5, 2), np.nan), z)
    with pytest.raises(ValueError, match="both"):
        MotionData(t, z, z, z, q_std=1e-4)
    with pytest.raises(ValueError, match="positive"):
        MotionData(t, z, z, z, q_std=0.0, tip_std=1e-4)
    p = jflex.ArmParams()
    targets = paper_targets("mu")
    with pytest.raises(ValueError, match="unknown parameter 'stiffness'"):
        identify(p, targets, free=("stiffness",))
    with pytest.raises(ValueError, match="twice"):
        identify(p, targets, free=("hub2_mass", "hub2_mass"))
    with pytest.raises(ValueError, match="at least one"):
        identify(p, targets, free=())
    with pytest.raises(ValueError, match="must be positive"):
        identify(p.replace(payload_mass=0.0), targets, free=("payload_mass",))
    with pytest.raises(TypeError, match="MotionData or PaperTargets"):
        identify(p, {"mu": 0.05}, free=("hub2_mass",))
    with pytest.raises(ValueError, match="subset"):
        paper_targets(("H22p", "K_Pf"))
    with pytest.raises(ValueError, match="TorqueReplay.u"):
        jflex.TorqueReplay(np.zeros((5, 3)), 1e-3)
