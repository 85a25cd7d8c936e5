"""Bad input gets a clear error that names the argument, eagerly and under jit/vmap.

Each row of the tables is one bad input: the call, the error type, and a fragment of the
message that names the argument. The good input next to it (the same call with a valid
value) is known to work from the rest of the suite; here the point is that the bad one never
returns a number.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jflex

STABLE = np.array([[-1.0, 0.3], [0.0, -2.0]])
EYE2 = np.eye(2)
NAN2 = np.array([[np.nan, 0.0], [0.0, 1.0]])


def _ltr_args():
    plant = jflex.paper_fast_subsystem()
    K = np.zeros((plant.B.shape[1], plant.A.shape[0]))
    return plant, K


EAGER_CASES = [
    # (id, call, error type, message fragment)
    ("lyapunov NaN Q", lambda: jflex.solve_lyapunov(STABLE, NAN2), ValueError, "Q must be finite"),
    ("lyapunov NaN A", lambda: jflex.solve_lyapunov(NAN2, EYE2), ValueError, "A must be finite"),
    ("lyapunov complex A", lambda: jflex.solve_lyapunov(STABLE + 1j, EYE2), TypeError, "A must be real"),
    ("lyapunov unstable A", lambda: jflex.solve_lyapunov(-STABLE, EYE2), ValueError, "not stable"),
    ("lqr negative R", lambda: jflex.lqr(STABLE, EYE2, EYE2, -EYE2), ValueError, "R must be positive definite"),
    ("lqr indefinite R", lambda: jflex.lqr(STABLE, EYE2, EYE2, np.diag([1.0, -1.0])), ValueError, "R must be positive definite"),
    ("lqr indefinite Q", lambda: jflex.lqr(STABLE, EYE2, np.diag([1.0, -1.0]), EYE2), ValueError, "Q must be positive semi-definite"),
    ("lqr asymmetric R", lambda: jflex.lqr(STABLE, EYE2, EYE2, np.array([[1.0, 0.5], [0.0, 1.0]])), ValueError, "R must be symmetric"),
    ("is_stable negative margin", lambda: jflex.is_stable(STABLE, margin=-1.0), ValueError, "margin must be >= 0"),
    ("is_stable NaN margin", lambda: jflex.is_stable(STABLE, margin=float("nan")), ValueError, "margin must be finite"),
    ("spectral_abscissa NaN", lambda: jflex.spectral_abscissa(NAN2), ValueError, "A must be finite"),
    ("ltr_problem NaN plant", lambda: jflex.ltr_problem(np.full((8, 8), np.nan), *_ltr_args()[0][1:], _ltr_args()[1]), ValueError, "A must be finite"),
    ("ltr_problem rho inf", lambda: jflex.ltr_problem(*_ltr_args()[0], _ltr_args()[1], rho=float("inf")), ValueError, "rho must be finite"),
    ("ltr_problem rho 0", lambda: jflex.ltr_problem(*_ltr_args()[0], _ltr_args()[1], rho=0.0), ValueError, "rho must be positive"),
    ("ltr_problem NaN K", lambda: jflex.ltr_problem(*_ltr_args()[0], np.full_like(_ltr_args()[1], np.nan)), ValueError, "K_full must be finite"),
    ("ArmParams negative payload", lambda: jflex.ArmParams(payload_mass=-0.1), ValueError, "ArmParams.payload_mass must be >= 0"),
    ("ArmParams zero EI", lambda: jflex.ArmParams(flexural_rigidities=(1.0, 0.0)), ValueError, "ArmParams.flexural_rigidities must be positive"),
    ("ArmParams inf mass", lambda: jflex.ArmParams(hub2_mass=np.inf), ValueError, "ArmParams.hub2_mass must be finite"),
    ("ArmParams complex length", lambda: jflex.ArmParams(link_lengths=(1.0 + 1j, 1.0)), TypeError, "ArmParams.link_lengths must be real"),
]


@pytest.mark.parametrize("call, error, fragment", [c[1:] for c in EAGER_CASES], ids=[c[0] for c in EAGER_CASES])
def test_bad_input_raises_naming_the_argument(call, error, fragment):
    with pytest.raises(error, match=fragment):
        call()


def test_armparams_traced_bad_value_fails_under_vmap():
    # A vmapped payload sweep with one negative payload must fail, not give finite wrong numbers.
    def mu_of(payload):
        return jflex.two_time_scale(jflex.ArmParams.paper_mu().replace(payload_mass=payload), 0.0).mu

    good = jax.vmap(mu_of)(jnp.array([0.0, 0.1]))
    assert np.all(np.isfinite(np.asarray(good)))
    with pytest.raises(eqx.EquinoxRuntimeError, match="ArmParams.payload_mass must be >= 0"):
        jax.block_until_ready(jax.vmap(mu_of)(jnp.array([0.1, -0.1])))


# Under jax.jit an equinox.error_if surfaces as the runtime's error carrying the message
# (EquinoxRuntimeError under eqx.filter_jit or eagerly, a wrapped ValueError under jax.jit).
RUNTIME_ERRORS = (eqx.EquinoxRuntimeError, ValueError)


def test_armparams_traced_bad_value_fails_under_jit():
    make = jax.jit(lambda ei: jflex.ArmParams(flexural_rigidities=(ei, 1.0)).flexural_rigidities)
    np.testing.assert_array_equal(np.asarray(make(2.0)), [2.0, 1.0])
    with pytest.raises(RUNTIME_ERRORS, match="flexural_rigidities must be positive"):
        jax.block_until_ready(make(-1.0))


def test_solve_lyapunov_traced_nan_fails_under_jit():
    solve = jax.jit(lambda Q: jflex.solve_lyapunov(STABLE, Q))
    X = np.asarray(solve(EYE2))
    np.testing.assert_allclose(STABLE @ X + X @ STABLE.T + EYE2, 0.0, atol=1e-13)  # the good call: the equation holds
    with pytest.raises(RUNTIME_ERRORS, match="Q must be finite"):
        jax.block_until_ready(solve(NAN2))


STATE = np.zeros(6)
MORE_CASES = [
    ("accelerations NaN theta", lambda: jflex.accelerations(jflex.ArmParams(), np.full(6, np.nan), STATE, np.zeros(2)), ValueError, "theta must be finite"),
    ("accelerations inf u", lambda: jflex.accelerations(jflex.ArmParams(), STATE, STATE, np.array([np.inf, 0.0])), ValueError, "u must be finite"),
    ("mass_matrix complex theta", lambda: jflex.mass_matrix(jflex.ArmParams(), STATE + 1j), TypeError, "theta must be real"),
    ("two_time_scale NaN q2", lambda: jflex.two_time_scale(jflex.ArmParams(), float("nan")), ValueError, "q2 must be finite"),
    ("fast_subsystem NaN q2", lambda: jflex.fast_subsystem(jflex.ArmParams(), float("nan")), ValueError, "q2 must be finite"),
]


@pytest.mark.parametrize("call, error, fragment", [c[1:] for c in MORE_CASES], ids=[c[0] for c in MORE_CASES])
def test_bad_state_raises_naming_the_argument(call, error, fragment):
    with pytest.raises(error, match=fragment):
        call()


@pytest.fixture(scope="module")
def slow_controller():
    return jflex.paper_controllers(jflex.ArmParams.paper_mu(), {})["slow"]


SIM_CASES = [
    ("rtol negative", dict(rtol=-1e-6), "rtol must be positive"),
    ("atol NaN", dict(atol=float("nan")), "atol must be finite"),
    ("dt_control zero", dict(dt_control=0.0), "dt_control must be positive"),
    ("t_final inf", dict(t_final=float("inf")), "t_final must be finite"),
    ("t_final huge", dict(t_final=1e9), "MAX_SAVED_SAMPLES"),
    ("t_final negative", dict(t_final=-1.0), "t_final must be positive"),
    ("max steps zero", dict(max_steps_per_interval=0), "max_steps_per_interval must be >= 1"),
    ("theta0 NaN", dict(theta0=np.full(6, np.nan)), "theta0 must be finite"),
]


@pytest.mark.parametrize("kwargs, fragment", [c[1:] for c in SIM_CASES], ids=[c[0] for c in SIM_CASES])
def test_simulate_refuses_bad_settings_before_running(slow_controller, kwargs, fragment):
    with pytest.raises(ValueError, match=fragment):
        jflex.simulate(jflex.ArmParams.paper_mu(), slow_controller, **kwargs)


def test_fixed_step_blow_up_is_not_success():
    # A destabilising gain (-50 K: the fast loop's poles move far into the right half plane) with one
    # fixed 1 ms step per interval: the states overflow to inf/NaN within 0.5 s. The same run with the
    # LQR gain K stays finite and succeeds, so the flag reports the blow-up, not the step-size setting.
    import diffrax as dfx

    arm = jflex.ArmParams.paper_mu()
    K = jflex.full_state_design(jflex.fast_subsystem(arm, 0.0)).K
    runs = {}
    for scale in (1.0, -50.0):
        law = jflex.paper_controllers(arm, jflex.FastGain.full_state(scale * K))["composite_full_state"]
        runs[scale] = jflex.simulate(arm, law, t_final=0.5, stepsize_controller=dfx.ConstantStepSize())
    assert bool(runs[1.0].success) and np.all(np.isfinite(np.asarray(runs[1.0].theta)))
    assert not np.all(np.isfinite(np.asarray(runs[-50.0].theta)))
    assert not bool(runs[-50.0].success)


def test_paper_mu_refuses_a_non_finite_mu_at_once():
    # It used to compute the modes first and fail 11 s later with an unrelated message.
    with pytest.raises(ValueError, match="mu must be finite"):
        jflex.ArmParams.paper_mu(mu=float("inf"))
    with pytest.raises(ValueError, match="mu must be positive"):
        jflex.ArmParams.paper_mu(mu=0.0)


DESIGN_CASES = [
    ("bound zero", dict(max_pole_magnitude=0.0), "max_pole_magnitude must be positive"),
    ("bound inf", dict(max_pole_magnitude=float("inf")), "max_pole_magnitude must be finite"),
    ("margin negative", dict(margin=-0.01), "margin must be >= 0"),
    ("tol negative", dict(tol=-1.0), "tol must be positive"),
    ("tol NaN", dict(tol=float("nan")), "tol must be finite"),
    ("unknown option", dict(bogus=1), "unknown options for barrier-newton"),
    ("unknown Moerder-Calise option", dict(method="moerder-calise", bogus=3), "unknown options for moerder-calise"),
    ("starts zero", dict(starts=0), "starts must be an integer >= 1"),
]


@pytest.mark.parametrize("kwargs, fragment", [c[1:] for c in DESIGN_CASES], ids=[c[0] for c in DESIGN_CASES])
def test_design_compensator_refuses_bad_options_before_running(kwargs, fragment):
    plant = jflex.paper_fast_subsystem()
    problem = jflex.design.paper_ltr_problem(plant, (2, 2))
    with pytest.raises(ValueError, match=fragment):
        jflex.design_compensator(problem, **kwargs)


# --------------------------------------------------------------------------- plants, H2 designs, files, tuning

_HE1 = None


def _he1():
    global _HE1
    if _HE1 is None:
        _HE1 = jflex.compleib.load("HE1")
    return _HE1


class _ComplexSystem:
    """A state-space object with a complex A (python-control itself casts to real with a warning only)."""

    dt = 0
    A = np.array([[-1.0 + 1.0j]])
    B = np.array([[1.0, 1.0]])
    C = np.array([[1.0], [1.0]])
    D = np.zeros((2, 2))


class _DescriptorSystem(_ComplexSystem):
    A = np.array([[-1.0]])
    E = np.array([[2.0]])


@pytest.mark.parametrize("call, fragment", [
    (lambda: jflex.h2_design(_he1(), order=float("nan")), "order must be finite"),
    (lambda: jflex.h2_design(_he1(), order=1e300), "order must be >= 0 and <= 4"),
    (lambda: jflex.h2_design(_he1(), K0=np.full((2, 1), np.nan)), "K0 must be finite"),
    (lambda: jflex.Plant.from_statespace(__import__("control").tf([1], [1, 2, 1]), n_w=1, n_z=1),
     "got TransferFunction: convert it"),
    (lambda: jflex.Plant.from_statespace(_ComplexSystem(), n_w=1, n_z=1), "A has complex entries"),
    (lambda: jflex.Plant.from_statespace(_DescriptorSystem(), n_w=1, n_z=1), "descriptor system"),
    (lambda: jflex.Plant(A=np.zeros((0, 0)), B1=np.zeros((0, 1)), B2=np.zeros((0, 1)), C1=np.zeros((1, 0)),
                         C2=np.zeros((1, 0))), "at least one state"),
    (lambda: jflex.tuning.CostSettings(stability_margin=-1.0), "stability_margin must be >= 0"),
    (lambda: jflex.tune(jflex.ArmParams.paper_mu(), None, [jflex.Scenario((0.1, 0.2), (0.1, 0.2), 1.0, 2.0)]),
     r"holds still \(q_start = q_end"),
], ids=["order-nan", "order-huge", "K0-nan", "transfer-function", "complex", "descriptor", "no-states",
        "negative-stability-margin", "hold-still"])
def test_design_and_tuning_inputs_are_named(call, fragment):
    with pytest.raises(ValueError, match=fragment):
        call()


def _motion_csv(path, t, prefix=""):
    rows = ["t,u1,u2,q1,q2,tip_x,tip_y"] + [f"{float(ti)!r},0,0,0,0,1,0" for ti in t]
    path.write_text(prefix + "\n".join(rows) + "\n", encoding="utf-8")
    return path


def test_motion_csv_problems_are_named(tmp_path):
    # A byte-order mark before the header (as spreadsheet programs write UTF-8) is read as it should be.
    data = jflex.MotionData.from_csv(_motion_csv(tmp_path / "bom.csv", [0.0, 1e-3, 2e-3], prefix="\ufeff"))
    assert data.n_samples == 3
    empty = tmp_path / "empty.csv"
    empty.write_text("")
    with pytest.raises(ValueError, match="empty file"):
        jflex.MotionData.from_csv(empty)
    header_only = tmp_path / "header.csv"
    header_only.write_text("t,u1,u2,q1,q2,tip_x,tip_y\n")
    with pytest.raises(ValueError, match="no samples"):
        jflex.MotionData.from_csv(header_only)
    semicolon = tmp_path / "semicolon.csv"
    semicolon.write_text("t;u1;u2;q1;q2;tip_x;tip_y\n0;0;0;0;0;1;0\n")
    with pytest.raises(ValueError, match="separated by ';'"):
        jflex.MotionData.from_csv(semicolon)
    # Absolute timestamps (t = 1e9 s + k ms) lose the spacing's digits in float64: the error says so.
    with pytest.raises(ValueError, match=r"absolute timestamps.*t - t\[0\]"):
        jflex.MotionData.from_csv(_motion_csv(tmp_path / "abs.csv", 1e9 + 1e-3 * np.arange(5)))
