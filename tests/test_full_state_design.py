"""The full-state fast design of paper eq. (15), Section 4, against the printed numbers.

The fast subsystem is built from the printed H'22s, H'21s (3 significant digits).
Perturbing those inputs by half a unit in their last digit moves the LQR gains by
0.15 % to 9 % (relative spread over 300 samples, measured with scipy), so the
gains can only be expected to match the printed 3 digits to within about that:
the tests use 1 % relative, and all entries (except the two misprints) fall
inside 1 % (largest 0.99 %, K_Df(2,4) against its corrected value -1.0e-2).
"""

import jax
import numpy as np
import pytest
import scipy.linalg as sl

import jflex
from jflex import paper as _paper
from jflex.design import full_state_design

GAIN_RTOL = 0.01


@pytest.fixture(scope="session")
def system():
    return jflex.paper_fast_subsystem()


@pytest.fixture(scope="session")
def design(system):
    return full_state_design(system)


def test_gain_equals_scipy_lqr(system, design):
    """Independent solver: K = B^T P with scipy's CARE solution, same matrices, to 1e-9 relative."""
    A, B = np.asarray(system.A), np.asarray(system.B)
    P = sl.solve_continuous_are(A, B, np.diag(_paper.LQR_Q_DIAG), np.eye(2))
    K = B.T @ P
    assert np.max(np.abs(np.asarray(design.K) - K)) / np.max(np.abs(K)) < 1e-9
    np.testing.assert_array_equal(design.K_Pf, design.K[:, :4])
    np.testing.assert_array_equal(design.K_Df, design.K[:, 4:])


@pytest.mark.parametrize(
    "name, printed, corrected, misprints",
    [
        ("K_Pf", _paper.K_PF_PRINTED, _paper.K_PF_CORRECTED, _paper.K_PF_MISPRINTS),
        ("K_Df", _paper.K_DF_PRINTED, _paper.K_DF_CORRECTED, _paper.K_DF_MISPRINTS),
    ],
)
def test_gains_match_printed(design, name, printed, corrected, misprints):
    """Every printed entry within 1 % except the misprints, which match their corrected value instead."""
    K = np.asarray(getattr(design, name))
    rel = np.abs(K - corrected) / np.abs(corrected)
    assert np.all(rel < GAIN_RTOL), f"{name} relative differences from the paper:\n{rel}"
    for i, j in misprints:
        assert abs(K[i, j] - printed[i, j]) / abs(printed[i, j]) > 0.5, "the printed entry should be wrong"


def test_misprint_nature(design):
    """K_Pf(2,2) differs from print by its sign; K_Df(2,4) by a factor of 10 (exponent)."""
    assert np.sign(design.K_Pf[1, 1]) == -np.sign(_paper.K_PF_PRINTED[1, 1])
    assert 9.5 < _paper.K_DF_PRINTED[1, 3] / float(design.K_Df[1, 3]) < 10.5


def test_sign_convention(system, design):
    """u_f = -[K_Pf K_Df] x stabilises the loop (with the printed-and-corrected gains too); +K does not."""
    A, B = np.asarray(system.A), np.asarray(system.B)
    K_paper = np.hstack([_paper.K_PF_CORRECTED, _paper.K_DF_CORRECTED])
    assert np.max(np.linalg.eigvals(A - B @ K_paper).real) < 0
    assert np.max(np.linalg.eigvals(A + B @ K_paper).real) > 0
    assert np.max(np.asarray(design.closed_loop_eigenvalues).real) < 0


def test_damping_ratios_match_paper(design):
    """Damping 0.23, 0.25, 0.22, 0.31 by mode frequency: each within half a unit of the printed 2nd digit."""
    assert np.all(np.diff(np.asarray(design.natural_frequencies)) > 0)
    np.testing.assert_array_less(np.abs(np.asarray(design.damping) - _paper.LQR_DAMPING), 0.005)


def test_open_loop_frequencies(system, design):
    """sqrt(eig(H'22s)) (independent numpy computation) to 1e-10; against the paper's 10.3, 13.6, 67.4, 85.3:

    three round to the printed value; the third is 67.33, 0.07 below the printed 67.4 and outside the
    range 67.29..67.37 that half-unit perturbations of the printed H'22s produce: a slip in the paper.
    """
    w = np.sort(np.sqrt(np.linalg.eigvals(_paper.H22P).real))
    np.testing.assert_allclose(design.open_loop_frequencies, w, rtol=1e-10)
    w_paper = _paper.OPEN_LOOP_FREQUENCIES
    np.testing.assert_array_equal(np.round(w[[0, 1, 3]], 1), w_paper[[0, 1, 3]])
    assert 0.05 < w_paper[2] - w[2] < 0.1


def test_weights_scale_invariance(system, design):
    """Scaling Q and R by the same factor leaves K unchanged (P scales): explicit Q, R path."""
    scaled = full_state_design(system, Q=3.0 * np.diag(_paper.LQR_Q_DIAG), R=3.0 * np.eye(2))
    np.testing.assert_allclose(scaled.K, design.K, rtol=1e-9, atol=1e-14)
    np.testing.assert_allclose(scaled.P, 3.0 * np.asarray(design.P), rtol=1e-9, atol=1e-14)


def test_design_is_differentiable(system):
    """d(damping of mode 1)/d(Q_55) by jax.grad equals central differences (1e-6 relative)."""

    def first_damping(q55):
        Q = np.diag(_paper.LQR_Q_DIAG) + q55 * np.eye(8)[4][:, None] * np.eye(8)[4][None, :]
        return full_state_design(system, Q=Q).damping[0]

    g = float(jax.grad(first_damping)(0.0))
    h = 1e-6
    fd = (float(first_damping(h)) - float(first_damping(-h))) / (2 * h)
    assert abs(g - fd) < 1e-6 * abs(fd)


def test_q_shape_error(system):
    with pytest.raises(ValueError, match=r"Q must be \(8, 8\)"):
        full_state_design(system, Q=np.eye(4))
