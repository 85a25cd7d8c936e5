"""Tests of the robustness measures (paper Fig. 2a, 2b, Section 4)."""

import control
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_compensator import paper_problem_and_start

import jflex
from jflex.design import (
    closed_loop,
    closed_loop_plant_modes,
    full_state_design,
    margins_from_sigma,
    min_sigma_over_frequency,
    return_difference_sigma,
)


@pytest.fixture(scope="session")
def plant():
    return jflex.paper_fast_subsystem()


@pytest.fixture(scope="session")
def lqr_design(plant):
    return full_state_design(plant)


@pytest.fixture(scope="session")
def stabilising_compensator():
    """A stabilising (2, 2) compensator of the paper problem (not the optimum: any stable loop will do here)."""
    return paper_problem_and_start((2, 2))


OMEGAS = np.logspace(-2, 3, 40)


def test_margins_identity_paper_value():
    # GM in [1/(1+s), 1/(1-s)], PM = 2 arcsin(s/2): s = 0.65 gives -4.35 dB, +9.12 dB, 37.9 deg (paper Sec. 4).
    m = margins_from_sigma(0.65)
    lo, hi = m["gain_margin_db"]
    assert np.isclose(float(lo), 20 * np.log10(1 / 1.65)) and np.isclose(float(lo), -4.35, atol=0.005)
    assert np.isclose(float(hi), 9.12, atol=0.005)
    assert np.isclose(float(m["phase_margin_deg"]), 37.9, atol=0.05)


def test_margins_full_state_bound():
    # s = 1: -6 dB < GM < inf and PM = 60 deg (the paper's full-state statement).
    m = margins_from_sigma(1.0)
    assert np.isclose(float(m["gain_margin_db"][0]), -6.02, atol=0.01)
    assert np.isinf(float(m["gain_margin_db"][1]))
    assert np.isclose(float(m["phase_margin_deg"]), 60.0)


def test_full_state_sigma_matches_python_control(plant, lqr_design):
    # I + K (jwI - A)^-1 B from python-control's frequency response of ss(A, B, K, 0).
    sig = np.asarray(return_difference_sigma(plant, lqr_design.K, OMEGAS))
    L = control.ss(np.asarray(plant.A), np.asarray(plant.B), np.asarray(lqr_design.K), np.zeros((2, 2)))
    resp = control.frequency_response(L, OMEGAS)
    H = np.asarray(resp.frdata)  # (outputs, inputs, freqs)
    ref = np.stack([np.linalg.svd(np.eye(2) + H[:, :, k], compute_uv=False) for k in range(len(OMEGAS))])
    np.testing.assert_allclose(sig, ref, rtol=1e-9)


def test_full_state_sigma_min_at_least_one(plant, lqr_design):
    # LQR (R = I) return difference satisfies sigma_min(I + L) >= 1 (Kalman inequality; paper: ">= 1.0").
    s, _ = min_sigma_over_frequency(plant, lqr_design.K)
    assert s >= 1 - 1e-9


def test_compensator_sigma_matches_python_control(plant, stabilising_compensator):
    # Independent construction of L = K_c P: python-control series of the compensator (y -> -u_t) and the plant.
    problem, G = stabilising_compensator
    st = problem.structure
    N, P_w = st.split(G)
    sig = np.asarray(return_difference_sigma(plant, (N, P_w), OMEGAS, structure=st))
    F = np.asarray(st.P0() - P_w @ st.H0())
    comp = control.ss(F, -np.asarray(N), np.asarray(st.H0()), np.zeros((2, 4)))  # y -> -u_t = H0 w
    P = control.ss(np.asarray(plant.A), np.asarray(plant.B), np.asarray(plant.C), np.zeros((4, 2)))
    H = np.asarray(control.frequency_response(control.series(P, comp), OMEGAS).frdata)
    ref = np.stack([np.linalg.svd(np.eye(2) + H[:, :, k], compute_uv=False) for k in range(len(OMEGAS))])
    np.testing.assert_allclose(sig, ref, rtol=1e-8)


def test_compensator_closed_loop_equals_augmented(plant, stabilising_compensator):
    # The loop closed at the plant input has the poles of A~ - B~ G C~ (eq. 20, 23).
    problem, G = stabilising_compensator
    st = problem.structure
    modes = closed_loop_plant_modes(plant, st.split(G), structure=st)
    ev_aug = np.linalg.eigvals(np.asarray(closed_loop(problem, G)))
    np.testing.assert_allclose(np.sort_complex(modes["eigenvalues"]), np.sort_complex(ev_aug), rtol=1e-8, atol=1e-8)
    assert len(modes["damping"]) == 4 and len(modes["compensator_poles"]) == 4


def test_full_state_modes_are_lqr_modes(plant, lqr_design):
    # The damping of A - B K (paper: 0.23, 0.25, 0.22, 0.31; NOTES.md: 0.229, 0.247, 0.219, 0.309).
    modes = closed_loop_plant_modes(plant, lqr_design.K)
    np.testing.assert_allclose(modes["damping"], jflex.paper.LQR_DAMPING, atol=0.006)


def test_sigma_is_jittable_and_vmaps_over_frequency(plant, lqr_design):
    f = jax.jit(lambda w: return_difference_sigma(plant, lqr_design.K, w))
    a = np.asarray(f(jnp.asarray(OMEGAS)))
    b = np.asarray(return_difference_sigma(plant, lqr_design.K, OMEGAS[:5]))
    np.testing.assert_allclose(a[:5], b, rtol=1e-12)


def test_bad_controller_shapes(plant, stabilising_compensator):
    problem, G = stabilising_compensator
    with pytest.raises(ValueError, match="full-state gain"):
        return_difference_sigma(plant, np.zeros((2, 7)), OMEGAS)
    with pytest.raises(ValueError, match="structure"):
        return_difference_sigma(plant, problem.structure.split(G), OMEGAS)
    with pytest.raises(ValueError, match="compensator gains"):
        return_difference_sigma(plant, (np.zeros((4, 3)), np.zeros((4, 2))), OMEGAS, structure=problem.structure)
