"""Pins of the simulation table on the paper_mu arm (README, "Closed-loop simulations", first three rows).

The runs are those of `jflex reproduce`'s simulation section (conftest.py `paper_mu_runs`): the three
controllers of `jflex.paper_controllers` with the reproduce's "model" fast design, 8 s, the paper's
manoeuvre, the default solver (Merson) and 1 ms sampling. The README's table was printed by that
command; each number is pinned at the precision the table prints it (half a unit of its last digit),
recomputed here from the trajectories (numpy) where the quantity is a function of them, and the
paper's qualitative claims are checked with thresholds at 2x the measured values.
"""

import numpy as np
import pytest

import jflex

#: The README's table, paper_mu rows: elastic energy ratio (energy of the deflections at t_final over its
#: value at T), least flexible-mode damping of the loop linearised at rest at q_d(T), joint RMS errors (deg).
README = {
    "slow": dict(ratio="1.19e-5", damping="0.0033", joints=("0.037", "0.057")),
    "composite_full_state": dict(ratio="4.1e-7", damping="0.081", joints=("0.029", "0.069")),
    "composite_output": dict(ratio="4.0e-7", damping="0.026", joints=("0.042", "0.059")),
}


def assert_printed(value, printed):
    """``value`` rounds to ``printed`` at its number of significant digits (|value - printed| <= half a unit
    of the last printed digit, plus 1e-12 relative for the rounding of a value on the boundary)."""
    mantissa = printed.lower().split("e")[0].lstrip("-").replace(".", "").lstrip("0")
    digits = max(len(mantissa), 1)
    v = float(printed)
    unit = 10.0 ** (np.floor(np.log10(abs(v))) - digits + 1)
    assert abs(value - v) <= 0.5 * unit + 1e-12 * abs(v), (value, printed)


def test_assert_printed_rejects_neighbours():
    # The helper itself: 0.0033 accepts 0.00334 and 0.00325, rejects 0.00336 and 0.0032.
    assert_printed(0.00334, "0.0033")
    assert_printed(0.00325, "0.0033")
    for bad in (0.00336, 0.0032):
        with pytest.raises(AssertionError):
            assert_printed(bad, "0.0033")
    assert_printed(1.1949e-5, "1.19e-5")
    with pytest.raises(AssertionError):
        assert_printed(1.196e-5, "1.19e-5")


def elastic_energy(model, result):
    """0.5 d^T K d + 0.5 d_dot^T M22(theta) d_dot at every saved sample, from the states (numpy; the mass
    matrix from `jflex.mass_matrix`)."""
    theta, theta_dot = np.asarray(result.theta), np.asarray(result.theta_dot)
    K = np.asarray(model.stiffness_matrix)
    out = np.empty(theta.shape[0])
    for i in range(theta.shape[0]):
        M22 = np.asarray(jflex.mass_matrix(model, theta[i]))[2:, 2:]
        d, dd = theta[i, 2:], theta_dot[i, 2:]
        out[i] = 0.5 * d @ K @ d + 0.5 * dd @ M22 @ dd
    return out


@pytest.mark.parametrize("name", list(README))
def test_energy_ratio_and_joint_rms_pinned(paper_mu_model, paper_mu_runs, name):
    """Elastic energy ratio and joint RMS errors at the README's printed precision, each recomputed from
    the trajectory with numpy (the energy at the samples t = 4 s and t = 8 s; the RMS of q - q_d over all
    samples) and equal to `jflex.simulation_metrics`' to 1e-12 relative (the same numbers by another
    path: measured 1e-16 for the ratio and 0 for the RMS; 1e-12 leaves room for another summation order)."""
    result, metrics = paper_mu_runs[name]
    assert metrics["success"]
    ts = np.asarray(result.ts)
    i_T = int(np.argmin(np.abs(ts - 4.0)))
    assert abs(ts[i_T] - 4.0) < 1e-9 and abs(ts[-1] - 8.0) < 1e-9
    e = elastic_energy(paper_mu_model, result)
    ratio = e[-1] / e[i_T]
    assert ratio == pytest.approx(metrics["elastic_energy_ratio"], rel=1e-12)
    assert_printed(ratio, README[name]["ratio"])
    rms = np.degrees(np.sqrt(np.mean((np.asarray(result.q) - np.asarray(result.q_d)) ** 2, axis=0)))
    np.testing.assert_allclose(rms, metrics["joint_rms_error_deg"], rtol=1e-12)
    for value, printed in zip(rms, README[name]["joints"]):
        assert_printed(value, printed)


@pytest.mark.parametrize("name", list(README))
def test_least_flexible_damping_pinned(paper_mu_loops, name):
    """The least flexible-mode damping of the linearised loop at the README's precision (0.0033, 0.081,
    0.026). Independently of the participation-factor selection of the flexible modes: the least damping
    ratio -Re(lambda) / |lambda| over all eigenvalues of the loop (numpy) is the same number, i.e. the
    least damped mode of each loop is a flexible one (the joints' slow modes have damping 1, the
    compensator's are better damped). The two agree to 1e-12 relative (the same eigenvalue: measured 2.2e-16)."""
    loop = paper_mu_loops[name]
    least = float(np.min(loop.flexible_damping))
    ev = np.linalg.eigvals(np.asarray(loop.A_closed))
    zeta = -ev.real / np.abs(ev)
    assert float(np.min(zeta)) == pytest.approx(least, rel=1e-12)
    assert_printed(least, README[name]["damping"])


def test_slow_loop_damping_from_an_independent_matrix(paper_mu_model, paper_mu_loops):
    """The slow loop linearised at rest at q = 0, assembled here from the public mass matrix:
    M theta'' + diag(0, K) theta = E u, u = -M11 (K_D q' + K_P q) with the paper's K_P = 2.25 I, K_D = 3 I.
    Its least damping ratio (numpy) is the table's 0.0033, the same as linearised_loop's least flexible
    damping, to 5e-13 relative (two eigendecompositions of matrices assembled differently: measured 4.3e-14):
    the slow control leaves the flexible modes almost undamped."""
    import jax.numpy as jnp

    M = np.asarray(jflex.mass_matrix(paper_mu_model, jnp.zeros(6)))
    K = np.zeros((6, 6))
    K[2:, 2:] = np.asarray(paper_mu_model.stiffness_matrix)
    E = np.zeros((6, 2))
    E[:2] = np.eye(2)
    Minv = np.linalg.inv(M)
    M11 = M[:2, :2]
    A = np.block([[np.zeros((6, 6)), np.eye(6)],
                  [-Minv @ (K + E @ M11 @ (2.25 * E.T)), -Minv @ E @ M11 @ (3.0 * E.T)]])
    ev = np.linalg.eigvals(A)
    zeta = -ev.real / np.abs(ev)
    assert_printed(float(np.min(zeta)), README["slow"]["damping"])
    assert float(np.min(zeta)) == pytest.approx(float(np.min(paper_mu_loops["slow"].flexible_damping)), rel=5e-13)


def test_paper_claims_at_twice_the_measured_values(paper_mu_runs, paper_mu_loops):
    """The paper's claims (Section 4: slow control leaves the vibration, the composite laws damp it
    "without appreciably modifying the joint arm motion"), with thresholds at 2x today's values:
    composite energy ratios at most 0.07 (full state, measured 0.035) and 0.066 (output, 0.033) of the
    slow control's; least flexible damping of the slow loop below 0.0066 (measured 0.0033), of the
    composite loops at least 0.040 (full state, 0.081) and 0.013 (output, 0.026); joint RMS errors of
    the composite runs at most twice the slow run's largest (0.057 deg) and every joint RMS below
    2 x its measured value."""
    slow_ratio = paper_mu_runs["slow"][1]["elastic_energy_ratio"]
    full_ratio = paper_mu_runs["composite_full_state"][1]["elastic_energy_ratio"]
    out_ratio = paper_mu_runs["composite_output"][1]["elastic_energy_ratio"]
    assert full_ratio <= 0.07 * slow_ratio, full_ratio / slow_ratio
    assert out_ratio <= 0.066 * slow_ratio, out_ratio / slow_ratio
    assert np.min(paper_mu_loops["slow"].flexible_damping) < 0.0066
    assert np.min(paper_mu_loops["composite_full_state"].flexible_damping) >= 0.040
    assert np.min(paper_mu_loops["composite_output"].flexible_damping) >= 0.013
    slow_worst = float(np.max(paper_mu_runs["slow"][1]["joint_rms_error_deg"]))
    for name, row in README.items():
        rms = np.asarray(paper_mu_runs[name][1]["joint_rms_error_deg"])
        assert np.all(rms <= 2 * np.array([float(v) for v in row["joints"]])), (name, rms)
        assert np.max(rms) <= 2 * slow_worst, (name, rms)
