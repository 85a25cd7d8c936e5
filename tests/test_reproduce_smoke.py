"""Smoke test of ``jflex reproduce --quick``: every report.json key and every figure the command writes.

One run per session (the `quick_reproduce` fixture), in a subprocess through `python -m jflex`. The expected
keys and files are those the full command writes (jflex/report/: _cli.py, _model_report.py,
_design_report.py, _sim_report.py); --quick leaves out, by design, the faster manoeuvre on the paper_mu arm (its
``fast_manoeuvre`` entry and two figures) and the paper-design runs on the stated arm
(``controllers_paper_design`` empty there), and this test checks that it leaves out nothing else.
"""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

import jflex

TOP = {"model", "paper_fast_design", "simulation", "wall_time_s"}
MODEL = {
    "mu", "paper_mu", "clamped_frequencies_rad_s", "clamped_frequencies_hz", "stiffness", "beta_l", "H22p",
    "paper_H22p", "H21p", "paper_H21p", "fast_open_loop_frequencies", "paper_fast_open_loop_frequencies",
    "paper_fast_open_loop_frequencies_from_printed_H22p", "fast_frequency_ratio_paper_over_jflex",
    "H22p_sign_pattern_matches_paper", "paper_mu_arm", "paper_implied_arm",
}
MODEL_PAPER_MU_ARM = {"flexural_rigidities", "mu", "clamped_frequencies_rad_s"}
MODEL_IMPLIED_ARM = {"description", "hub2_mass", "flexural_rigidities", "mu", "H22p", "H21p",
                     "fast_open_loop_frequencies", "max_relative_deviation_H22p", "max_relative_deviation_H21p"}
DESIGN = {"open_loop_frequencies", "lqr", "compensators", "wall_time_s"}
LQR = {"K_Pf", "K_Df", "K_Pf_paper", "K_Df_paper", "damping", "damping_paper", "natural_frequencies", "sigma_min",
       "sigma_min_frequency", "sigma_min_paper_bound"}
COMPENSATOR = {
    "obs_indices", "rho", "formulation", "margin", "max_pole_magnitude", "N", "P_w", "cost", "kkt",
    "converged", "result", "message", "method", "iterations", "wall_time_s", "spectral_abscissa", "max_pole",
    "multipliers",
    "cost_check", "moerder_calise", "paper",
    # written when the design is feasible (finite cost), as every one is here:
    "damping", "natural_frequencies", "compensator_poles", "sigma_min", "sigma_min_frequency", "gain_margin_db",
    "phase_margin_deg", "moerder_calise_fixed_point_change",
}
COST_CHECK = {"cost", "cost_sign", "cost_dual", "residual_L", "residual_S", "spectral_abscissa"}
SIMULATION = {"t_final", "dt_control", "solver", "manoeuvre", "fast_designs", "compensator_options",
              "compensator_choice", "quick", "paper_mu", "stated", "figures", "wall_time_s"}
ARM = {"mu", "flexural_rigidity", "controllers", "controllers_paper_design", "tip_wrong_way_start_slow"}
RUN = {
    "tip_y_residual_rms", "tip_y_elastic_rms", "elastic_energy_ratio", "flexible_mode_damping", "tip_y_peak_after_T",
    "joint_rms_error", "max_torque", "steps", "wall_time_s", "joint_rms_error_deg",
    "flexible_mode_frequencies_rad_s", "closed_loop_spectral_abscissa", "sampled_loop_spectral_radius",
    "sampled_loop_stable", "along_path", "energy_balance_error", "rejected_steps", "solver_success",
}
CONTROLLERS = ("slow", "composite_full_state", "composite_output")
FIGURES_FULL = [
    "fig2a_sigma.png", "fig2b_sigma_min.png",
    "fig3_joints_slow.png", "fig4_tip_slow.png", "fig5_joints_composite_full.png", "fig6_tip_composite_full.png",
    "fig7_joints_composite_output.png", "fig8_tip_composite_output.png",
    "fig_tip_y_elastic_paper_mu.png", "fig_tip_y_elastic_fast_manoeuvre.png", "fig_tip_y_elastic_stated.png",
    "fig_tip_y_stated.png", "fig_tip_y_fast_manoeuvre.png", "fig_tip_wrong_way_start.png",
]
#: What --quick leaves out by design (no faster manoeuvre).
FULL_ONLY_FIGURES = {"fig_tip_y_elastic_fast_manoeuvre.png", "fig_tip_y_fast_manoeuvre.png"}


@pytest.fixture(scope="session")
def quick_reproduce(tmp_path_factory):
    """``jflex reproduce --quick --no-progress --out DIR``, once per session: (DIR, report.json).

    In a subprocess (``python -m jflex``, the command as a user runs it), so that the whole reproduction's
    compiled programs do not stay in the test process."""
    out = tmp_path_factory.mktemp("reproduce_quick")
    done = subprocess.run([sys.executable, "-m", "jflex", "reproduce", "--quick", "--no-progress", "--out", str(out)],
                          capture_output=True, text=True, timeout=1800)
    assert done.returncode == 0, done.stderr[-3000:]
    with open(out / "report.json") as f:
        return out, json.load(f)


def test_report_json_has_every_key(quick_reproduce):
    _, report = quick_reproduce
    assert set(report) == TOP
    model = report["model"]
    assert set(model) == MODEL
    assert set(model["paper_mu_arm"]) == MODEL_PAPER_MU_ARM and set(model["paper_implied_arm"]) == MODEL_IMPLIED_ARM
    design = report["paper_fast_design"]
    assert set(design) == DESIGN and set(design["lqr"]) == LQR
    assert set(design["open_loop_frequencies"]) == {"jflex", "paper"}
    # (1, 3) then (2, 2), each margin-only then bounded (the README's four rows).
    assert [(tuple(c["obs_indices"]), c["max_pole_magnitude"]) for c in design["compensators"]] == [
        ((1, 3), None), ((1, 3), 1000.0), ((2, 2), None), ((2, 2), 1000.0)]
    for c in design["compensators"]:
        assert set(c) == COMPENSATOR, set(c) ^ COMPENSATOR
        assert set(c["cost_check"]) == COST_CHECK
        assert set(c["moerder_calise"]) == {"cost", "iterations", "start_cost", "note"}
    sim = report["simulation"]
    assert set(sim) == SIMULATION and sim["quick"] is True
    assert set(sim["fast_designs"]) == {"model", "paper"}
    assert set(sim["manoeuvre"]) == {"q0", "qf", "T", "velocity_profile"}
    for arm in ("paper_mu", "stated"):
        entry = sim[arm]
        assert set(entry) == ARM, (arm, set(entry) ^ ARM)  # no "fast_manoeuvre" in a quick run
        assert set(entry["controllers"]) == set(CONTROLLERS)
        for name in CONTROLLERS:
            extra = {"joint_rms_difference_from_slow_deg"} if name != "slow" else set()
            assert set(entry["controllers"][name]) == RUN | extra, (arm, name)
        expected_paper = {"composite_full_state", "composite_output"} if arm == "paper_mu" else set()
        assert set(entry["controllers_paper_design"]) == expected_paper
        for run in entry["controllers_paper_design"].values():
            assert set(run) == RUN
        assert set(entry["tip_wrong_way_start_slow"]) == {
            "tip_y_min_rise_m", "at_time_s", "rigid_tip_y_rise_at_that_time_m", "rigid_tip_y_min_rise_m"}


def test_every_figure_is_written(quick_reproduce):
    out, report = quick_reproduce
    expected = [f for f in FIGURES_FULL if f not in FULL_ONLY_FIGURES]
    for name in expected:
        path = out / name
        assert path.is_file(), name
        with open(path, "rb") as f:
            assert f.read(8) == b"\x89PNG\r\n\x1a\n", name  # a PNG file
        assert path.stat().st_size > 10_000, name  # a drawn figure, not an empty canvas
    assert sorted(report["simulation"]["figures"]) == sorted(f for f in expected if not f.startswith("fig2"))
    assert sorted(p for p in os.listdir(out) if p.endswith(".png")) == sorted(expected)
    md = (out / "report.md").read_text()
    for name in expected:
        assert f"({name})" in md, name


def test_quick_report_numbers_are_the_papers_where_they_must_be(quick_reproduce):
    # Numbers that do not depend on the iteration budgets of --quick, against the paper (NOTES.md): the
    # LQR damping 0.23, 0.25, 0.22, 0.31 (printed to two digits), the open-loop frequencies
    # sqrt(eig(H'22s)) 10.3, 13.6, 67.4, 85.3 (from the printed matrices 10.34, 13.64, 67.33, 85.33),
    # the paper_mu arm's mu = 0.0503 (to 0.1 %), and every quick design stabilising with the margin.
    _, report = quick_reproduce
    lqr = report["paper_fast_design"]["lqr"]
    np.testing.assert_allclose(lqr["damping"], [0.23, 0.25, 0.22, 0.31], atol=0.005)
    freqs = report["paper_fast_design"]["open_loop_frequencies"]["jflex"]
    np.testing.assert_allclose(np.sort(np.sqrt(np.linalg.eigvals(jflex.paper.H22P).real)), freqs, rtol=1e-9)
    # Printed to 0.1: within half a unit (0.05) of 10.3, 13.6 and 85.3; the printed 67.4 is a slip that
    # no rounding of the printed H'22s gives (67.29 to 67.37, README): within 0.1 of it.
    np.testing.assert_allclose(np.asarray(freqs)[[0, 1, 3]], [10.3, 13.6, 85.3], atol=0.05)
    assert abs(freqs[2] - 67.4) < 0.1
    assert report["simulation"]["paper_mu"]["mu"] == pytest.approx(0.0503, rel=1e-3)
    for c in report["paper_fast_design"]["compensators"]:
        assert c["spectral_abscissa"] <= -0.01 * (1 - 1e-9) and np.isfinite(c["cost"])
