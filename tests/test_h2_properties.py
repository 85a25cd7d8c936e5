"""Property-based tests of `jflex.h2_design` over random small plants (hypothesis), stable and unstable, with and
without D21, in units of w and z from 1e-6 to 1e6.

The promise under test (docs/guarantees.md): a design either raises a clear error, or says it did not converge,
or is certified, and then an independent check confirms it: J by scipy's Lyapunov solver on the closed loop
assembled with numpy, the margin by numpy's eigenvalues, and the relative KKT residual from scipy's adjoint
Lyapunov solve and eigenvectors (tests/h2_reference.py: no jflex code). Every plant here has the same shape
(n_x = 3, n_w = 2, n_u = 1, n_z = 2, n_y = 2, a first-order controller), so the design compiles once.
"""

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import jflex
from h2_reference import h2_squared, independent_kkt, random_plant
from jflex.design import RESULTS

ORDER = 1
#: J by scipy agrees with the certified J to 1e-8 relative, or to 10 times scipy's own rounding where that is
#: larger (the disagreement of its two Lyapunov solutions, trace(C L C^T) and trace(B^T S B)): the two differ by
#: the rounding of the Lyapunov solves, measured at most 2e-8 on the 60 seeded plants below (plant 57, whose
#: Hessian has condition number 8e19).
COST_AGREEMENT = 1e-8
#: The independent KKT residual of a certified design (certificate tol 1e-6): at most 2e-6, twice the tolerance
#: (the two residuals differ by the rounding of the gradients; measured independent residuals at most 5.9e-7 on the
#: 60 seeded plants).
KKT_CONFIRMED = 2e-6


def markov(d):
    """D_K and C_K A_K^i B_K, i = 0, 1, 2, of the design's controller, flattened (invariant to its coordinates)."""
    A_K, B_K, C_K, D_K = d.controller
    return np.concatenate([D_K.ravel()] + [(C_K @ np.linalg.matrix_power(A_K, i) @ B_K).ravel() for i in range(3)])


def confirm(plant, d):
    """The independent check of a certified design: (J agrees, margin met, KKT residual met)."""
    free = np.asarray(d.structure.free)
    chk = independent_kkt(plant, d.K, free, d.margin)
    rounding = max(COST_AGREEMENT, 10 * abs(chk["J"] - chk["J_dual"]) / chk["J"])
    return (abs(chk["J"] - d.cost) <= rounding * d.cost, chk["alpha"] <= -d.margin * (1 - 1e-9),
            chk["kkt"] <= KKT_CONFIRMED, chk)


@settings(max_examples=20, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**31), unstable=st.booleans(), d21=st.booleans(),
       log_w=st.floats(-6, 6), log_z=st.floats(-6, 6))
def test_every_certified_random_design_is_confirmed(seed, unstable, d21, log_w, log_z):
    """Either not converged with a stated reason, or certified and confirmed; the same plant with w in units
    1e4 times larger and z 1e3 times smaller gives the same controller (its Markov parameters to 1e-5 relative) and a J scaled by
    (1e4 1e-3)^2 = 100 (to 1e-9: the normalised problems differ only by the rounding of the scaled matrices)."""
    rng = np.random.default_rng(seed)
    s_w, s_z = 10.0 ** log_w, 10.0 ** log_z
    plant = random_plant(rng, unstable=unstable, d21=d21, s_w=s_w, s_z=s_z)
    d = jflex.h2_design(plant, ORDER)
    assert d.result in (RESULTS.successful, RESULTS.not_stationary, RESULTS.no_stabilising_start), d.message
    if not d.converged:
        assert d.message.startswith(("NOT converged", "no stabilising controller")), d.message
        return
    J_ok, margin_ok, kkt_ok, chk = confirm(plant, d)
    assert J_ok and margin_ok and kkt_ok, (d.message, chk)
    rescaled = jflex.Plant(A=plant.A, B1=np.asarray(plant.B1) * 1e4, B2=plant.B2, C1=np.asarray(plant.C1) * 1e-3,
                           C2=plant.C2, D12=np.asarray(plant.D12) * 1e-3, D21=np.asarray(plant.D21) * 1e4)
    e = jflex.h2_design(rescaled, ORDER)
    # the same point; near the tolerance the rounding of the rescaled matrices can leave it just short of the
    # certificate (measured: 4.4e-6 where the original had 9e-7), never far from it
    assert e.converged or (e.result == RESULTS.not_stationary and e.kkt <= 10 * KKT_CONFIRMED), e.message
    np.testing.assert_allclose(e.cost, d.cost * 100.0, rtol=1e-9)
    # a controller of order >= 1 is unique up to a change of its state's coordinates: compare the Markov
    # parameters D_K, C_K A_K^i B_K (i < 3) of the two, to 1e-5 of the largest (two KKT points within the
    # tolerance in an ill-conditioned valley: measured up to 1.3e-6, in C_K A_K^2 B_K; static gains agree to 3e-10,
    # test_h2.py::test_units_of_w_and_z_do_not_change_the_design)
    a, b = markov(d), markov(e)
    assert np.max(np.abs(a - b)) <= 1e-5 * np.max(np.abs(a))


def test_random_plants_are_certified_at_least_nine_times_in_ten():
    """Issue 28's measure on 60 seeded random plants (half unstable, one in five with D21 != 0, units of w and z
    log-uniform in 1e-6..1e6): at least 90 % of the plants with a stabilising first-order controller get a
    certified design that the independent check confirms, and none is certified without being confirmed
    (measured: 55 certified and confirmed; 3 not converged, at KKT 3e-6, 5e-6 and 7e-5 where J cannot
    be lowered beyond its rounding; 2 with no stabilising start found, both unstable; so 55 of at most 58,
    95 %). A plant counts as stabilisable when its design found a stabilising start."""
    rng = np.random.default_rng(2026)
    tally = dict(confirmed=0, not_converged=0, no_start=0)
    for i in range(60):
        s_w, s_z = 10.0 ** rng.uniform(-6, 6, size=2)
        plant = random_plant(rng, unstable=bool(i % 2), d21=i % 5 == 4, s_w=s_w, s_z=s_z)
        d = jflex.h2_design(plant, ORDER)
        if d.converged:
            J_ok, margin_ok, kkt_ok, chk = confirm(plant, d)
            assert J_ok and margin_ok and kkt_ok, (i, d.message, chk)
            tally["confirmed"] += 1
        elif d.result == RESULTS.no_stabilising_start:
            assert i % 2, (i, "a stable plant has the stabilising start K = 0 within reach")
            tally["no_start"] += 1
        else:
            tally["not_converged"] += 1
    stabilisable = 60 - tally["no_start"]
    assert tally["confirmed"] >= 0.9 * stabilisable, tally
    assert tally["confirmed"] == 55, tally


def test_d21_that_forces_d_k_to_zero_is_stated():
    """D12 = [0; 1] and an invertible D21 with D11 = 0: D12 D_K D21 = 0 forces D_K = 0, so a static controller is
    u = 0. For an unstable A the design finds no stabilising start and says that the finite-norm condition fixed
    D_K (the 4 such plants of issue 28's 60 were reported only as 'no start could be brought inside the
    margin')."""
    rng = np.random.default_rng(7)
    plant = random_plant(rng, unstable=True, d21=True)
    d = jflex.h2_design(plant, 0, starts=1)
    assert d.result == RESULTS.no_stabilising_start
    assert "fixes 2 free entries of D_K" in d.message, d.message  # D_K is 1 x 2 (n_u = 1, n_y = 2)
    assert h2_squared(plant, np.zeros((1, 2))) == np.inf  # u = 0 leaves the unstable A
