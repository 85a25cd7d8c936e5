"""Identification of the arm's physical parameters by least squares through the model.

`identify(params0, data, free=...)` fits the `ArmParams` fields named in ``free`` to
``data`` by minimising the sum of the squared residuals r = (model - datum) / sigma,
sigma the datum's stated uncertainty (standard deviation), with optimistix's
Levenberg-Marquardt solver. The model is differentiated end to end by JAX: the
clamped-mass mode solver (roots of the characteristic equation det F(b) = 0, with
derivatives by the implicit function theorem, `jflex.model.characteristic_roots`),
the mass matrix, and for motion data the diffrax simulation (forward mode,
`diffrax.ForwardMode`).

Each free field is parametrised by its logarithm (positivity; relative steps), so
the Jacobian J = dr / d(log p) is the *scaled* Jacobian: its singular values s_k
and right singular vectors v_k say how well the data fix each combination
sum_i v_ki log p_i of relative parameter changes: its standard error is 1 / s_k.
The covariance of the estimate is (J^T J)^-1 = sigma^2 (J_u^T W J_u)^-1 in terms of
the unscaled residuals (W = diag(1 / sigma^2)); the standard errors reported are
in physical units, p_i times the log-unit error (first order).

Two kinds of data:

- `PaperTargets` (`paper_targets()`): the printed H'22,s, H'21,s, mu and open-loop
  frequencies (Section 4, q2 = 0), uncertainty half a unit of the last printed digit;
- `MotionData`: a record of torques and the measured response. Output error: the
  simulation (`jflex.simulate` under `jflex.control.TorqueReplay`) replays the
  measured torques from rest at the initial joint angles and is compared with the
  measured joint angles and tip position at every sample.
"""

from __future__ import annotations

import dataclasses

import diffrax as dfx
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jaxtyping import Array, Float

from ..control import TorqueReplay
from ..model import ArmParams
from ..sim import simulate
from ..validation import check_option
from ._data import MotionData, PaperTargets, paper_target_values

#: The `ArmParams` fields `identify` can fit.
FIELDS = tuple(f.name for f in dataclasses.fields(ArmParams))

#: A combination whose standard error in log units exceeds this is reported as not
#: determined by the data (0.5: the data do not fix it to within about +-50 %).
MAX_LOG_ERROR = 0.5

#: Singular values below this fraction of the largest are treated as exact zeros
#: (a combination the data cannot determine at all: infinite standard error).
RANK_RTOL = 1e-9

#: The residual columns of motion data, one row per sample.
MOTION_COLUMNS = ("q1", "q2", "tip_x", "tip_y")


# --------------------------------------------------------------------------- free parameters


def _layout(params0: ArmParams, free) -> tuple[tuple[str, tuple[int, ...]], ...]:
    if isinstance(free, str):
        free = (free,)
    try:
        free = tuple(free)
    except TypeError:
        raise ValueError(f"free must be a sequence of ArmParams field names, got {free!r}") from None
    if not free:
        raise ValueError("free must name at least one ArmParams field")
    for name in free:
        if not isinstance(name, str) or name not in FIELDS:
            raise ValueError(f"free: unknown parameter {name!r}; the ArmParams fields are {FIELDS}")
    if len(set(free)) != len(free):
        raise ValueError(f"free names a field twice: {free}")
    layout = []
    for name in free:
        value = np.asarray(getattr(params0, name))
        if not np.all(value > 0):
            raise ValueError(f"free parameter {name!r} starts at {value}: identify fits log({name}), so its "
                             f"starting value must be positive")
        layout.append((name, tuple(value.shape)))
    return tuple(layout)


def _labels(layout) -> tuple[str, ...]:
    out = []
    for name, shape in layout:
        out += [name] if shape == () else [f"{name}[{i}]" for i in range(int(np.prod(shape)))]
    return tuple(out)


def _size(layout) -> int:
    return sum(int(np.prod(shape)) for _, shape in layout)


def _to_params(params0: ArmParams, layout, y) -> ArmParams:
    values, i = [], 0
    for _, shape in layout:
        size = int(np.prod(shape))
        values.append(jnp.exp(y[i:i + size]).reshape(shape))
        i += size
    # exp keeps every fitted value positive, so the fields need no re-validation.
    return eqx.tree_at(lambda p: [getattr(p, name) for name, _ in layout], params0, values)


def _from_params(params: ArmParams, layout) -> np.ndarray:
    return np.concatenate([np.log(np.asarray(getattr(params, name), dtype=np.float64)).ravel() for name, _ in layout])


# --------------------------------------------------------------------------- residuals


class _PaperResidual(eqx.Module):
    params0: ArmParams
    values: Float[Array, " m"]
    uncertainty: Float[Array, " m"]
    layout: tuple = eqx.field(static=True)
    groups: tuple = eqx.field(static=True)
    q2: float = eqx.field(static=True)

    def __call__(self, y, args=None):
        del args
        model = paper_target_values(_to_params(self.params0, self.layout, y), self.groups, self.q2)
        return (model - self.values) / self.uncertainty


class _MotionResidual(eqx.Module):
    params0: ArmParams
    u: Float[Array, "n 2"]
    measured: Float[Array, "n 4"]
    weights: Float[Array, "4"]
    q0: Float[Array, "2"]
    q0_scale: Float[Array, "2"]
    layout: tuple = eqx.field(static=True)
    dt: float = eqx.field(static=True)
    fit_initial_angles: bool = eqx.field(static=True)
    solver: object = eqx.field(static=True)
    stepsize_controller: object = eqx.field(static=True)
    max_steps_per_interval: int = eqx.field(static=True)

    def simulate(self, y):
        n_phys = _size(self.layout)
        params = _to_params(self.params0, self.layout, y[:n_phys])
        # The fitted initial angles are parametrised in units of the joint-angle noise
        # about the measured ones, so that the solver's tolerances mean the same for all.
        q0 = self.q0 + y[n_phys:] * self.q0_scale if self.fit_initial_angles else self.q0
        n = self.u.shape[0]
        return simulate(
            params,
            TorqueReplay(self.u, self.dt),
            t_final=(n - 1) * self.dt,
            dt_control=self.dt,
            theta0=jnp.concatenate([q0, jnp.zeros(4)]),
            solver=self.solver,
            stepsize_controller=self.stepsize_controller,
            max_steps_per_interval=self.max_steps_per_interval,
            adjoint=dfx.ForwardMode(),
        )

    def __call__(self, y, args=None):
        del args
        result = self.simulate(y)
        model = jnp.concatenate([result.q, result.tip], axis=1)
        r = (model - self.measured) * self.weights
        # A failed simulation gives no usable residual: NaN makes the solver reject the step.
        return jnp.where(result.success, r, jnp.nan)


def _value_and_jacobian(residual, y):
    """r(y) and dr/dy (forward mode, one column per parameter), the model traced once."""
    J, r = jax.jacfwd(lambda y_: (residual(y_), residual(y_)), has_aux=True)(y)
    return r, J


@eqx.filter_custom_jvp
def _residual_with_jacobian(y, residual):
    return residual(y)


@_residual_with_jacobian.def_jvp
def _residual_with_jacobian_jvp(primals, tangents):
    # The solver linearises the residual at every step and materialises the linear map
    # column by column; computing the Jacobian here, once, by jacfwd makes that map a
    # matrix product, so the compiled program holds the model (and its simulation) once.
    y, residual = primals
    ty = tangents[0]
    r, J = _value_and_jacobian(residual, y)
    if ty is None:
        return r, None
    return r, jnp.tensordot(J, ty, axes=1)


@eqx.filter_jit
def _fit(residual, y0, rtol, atol, max_steps):
    solver = optx.LevenbergMarquardt(rtol=rtol, atol=atol)
    sol = optx.least_squares(lambda y, args: _residual_with_jacobian(y, args), solver, y0, args=residual,
                             max_steps=max_steps, throw=False)
    # The solver's state holds the residual at its current iterate and the linear map
    # there (J times a vector): the Jacobian at the fit without tracing the model again.
    info = sol.state.f_info
    J = info.jac.as_matrix().reshape(info.residual.size, y0.size)
    return sol.value, sol.result, sol.stats["num_steps"], info.residual, J


# --------------------------------------------------------------------------- the result


class IdentificationResult(eqx.Module):
    """What `identify` returns (a pytree; numbers as numpy arrays and Python scalars).

    Attributes:
        params: the fitted `ArmParams` (the fields not in ``free`` as in params0).
        free: the fitted field names, in the order given.
        parameter_labels: one label per fitted scalar, e.g. "flexural_rigidities[1]".
        standard_errors: {field: standard error}, physical units, shape of the field
            (inf where the data do not determine it at all).
        relative_standard_errors: {field: standard error / value}.
        residuals: residuals at the fit, in units of the stated uncertainty:
            (m,) for `PaperTargets` (model - printed) / uncertainty, in the order of
            its labels; (n, 4) for `MotionData` (model - measured) / std, columns
            `MOTION_COLUMNS`.
        residual_labels: labels of the residuals' entries (paper) or columns (motion).
        singular_values: (p,) singular values of the scaled Jacobian
            dr / d(log p) at the fit, descending (nuisance initial angles projected out).
        singular_vectors: (p, p) the right singular vectors, one per row, over
            `parameter_labels` (coefficients of relative parameter changes).
        unidentifiable: the combinations the data do not determine: one dict
            {parameter label: coefficient} per singular value s with 1/s >
            max_log_error or s below the rank tolerance (largest coefficients first,
            those under 0.05 left out).
        chi2: sum of the squared residuals; dof: number of residuals minus fitted scalars.
        converged: the solver reported success and the residuals are finite.
        message: the solver's message (and, for motion data, the simulation's).
        num_steps: Levenberg-Marquardt steps taken.
        initial_angles: (2,) the initial joint angles used (fitted or measured), rad;
            None for paper targets.
        initial_angles_std: (2,) their standard errors (None unless fitted).
        noise_std: {"q": (2,), "tip": (2,)} the noise standard deviations the
            residuals are scaled by (stated, or estimated from the fit); None for paper targets.
        noise_estimated: whether noise_std was estimated from the residuals.
    """

    params: ArmParams
    free: tuple[str, ...] = eqx.field(static=True)
    parameter_labels: tuple[str, ...] = eqx.field(static=True)
    standard_errors: dict
    relative_standard_errors: dict
    residuals: np.ndarray
    residual_labels: tuple[str, ...] = eqx.field(static=True)
    singular_values: np.ndarray
    singular_vectors: np.ndarray
    unidentifiable: tuple = eqx.field(static=True)
    chi2: float = eqx.field(static=True)
    dof: int = eqx.field(static=True)
    converged: bool = eqx.field(static=True)
    message: str = eqx.field(static=True)
    num_steps: int = eqx.field(static=True)
    initial_angles: np.ndarray | None = None
    initial_angles_std: np.ndarray | None = None
    noise_std: dict | None = None
    noise_estimated: bool = eqx.field(static=True, default=False)

    @property
    def identifiable(self) -> bool:
        """True when every combination of the free parameters is determined (`unidentifiable` empty)."""
        return not self.unidentifiable

    @property
    def reduced_chi2(self) -> float:
        """chi2 / dof: about 1 when the model explains the data to their stated uncertainty."""
        return self.chi2 / max(self.dof, 1)

    def values(self) -> dict:
        """{field: fitted value} of the free fields (numpy arrays)."""
        return {name: np.asarray(getattr(self.params, name)) for name in self.free}


def _analyse(J, layout, n_nuisance, max_log_error):
    """Covariance (log units, all columns) and the identifiability of the physical columns."""
    J = np.asarray(J, dtype=np.float64)
    p = J.shape[1]
    _, s, Vt = np.linalg.svd(J, full_matrices=False)
    s_max = s[0] if s.size and s[0] > 0 else 1.0
    tiny = s <= RANK_RTOL * s_max
    inv2 = np.where(tiny, 0.0, 1.0 / np.where(tiny, 1.0, s) ** 2)
    var = (Vt.T**2) @ inv2
    touches_null = (np.abs(Vt[tiny]) > 1e-6).any(axis=0) if tiny.any() else np.zeros(p, bool)
    var = np.where(touches_null, np.inf, var)
    # Identifiability of the physical parameters: the nuisance columns projected out.
    n_phys = p - n_nuisance
    Jp = J[:, :n_phys]
    if n_nuisance:
        Q, _ = np.linalg.qr(J[:, n_phys:])
        Jp = Jp - Q @ (Q.T @ Jp)
    _, sp, Vtp = np.linalg.svd(Jp, full_matrices=False)
    sp_max = sp[0] if sp.size and sp[0] > 0 else 1.0
    labels = _labels(layout)
    combos = []
    for k in range(sp.size):
        if sp[k] <= RANK_RTOL * sp_max or 1.0 / sp[k] > max_log_error:
            v = Vtp[k] * np.sign(Vtp[k][np.argmax(np.abs(Vtp[k]))])
            order = np.argsort(-np.abs(v))
            combos.append({labels[i]: float(round(v[i], 4)) for i in order if abs(v[i]) >= 0.05})
    return np.sqrt(var), sp, Vtp, tuple(combos)


def _errors_by_field(params, layout, log_std):
    se, rel, i = {}, {}, 0
    for name, shape in layout:
        size = int(np.prod(shape))
        value = np.asarray(getattr(params, name), dtype=np.float64)
        r = log_std[i:i + size].reshape(shape)
        rel[name] = r
        se[name] = value * r
        i += size
    return se, rel


def _message(result) -> str:
    try:
        return str(optx.RESULTS[result]) or "successful"
    except (KeyError, TypeError, ValueError):  # pragma: no cover - an optimistix without message lookup
        return "successful" if result == optx.RESULTS.successful else "failed"


# --------------------------------------------------------------------------- identify


def identify(
    params0: ArmParams,
    data: MotionData | PaperTargets,
    free=("flexural_rigidities", "payload_mass", "hub2_mass"),
    *,
    rtol: float = 1e-7,
    atol: float = 1e-7,
    max_steps: int = 100,
    max_log_error: float = MAX_LOG_ERROR,
    fit_initial_angles: bool = True,
    solver=None,
    stepsize_controller=None,
    max_steps_per_interval: int = 64,
) -> IdentificationResult:
    """Fit physical parameters of the arm to data by least squares through the model.

    Minimises sum_k r_k^2, r = (model - datum) / sigma, over log p for the fields p
    of ``free`` (Levenberg-Marquardt, `optimistix.LevenbergMarquardt(rtol, atol)`,
    Jacobian by forward-mode differentiation of the model, the mode solver and for
    motion data the simulation included). The covariance of log p is (J^T J)^-1 at
    the fit (J = dr / d log p), i.e. sigma^2 (J_u^T W J_u)^-1 with the data's stated
    uncertainty as W; it is not rescaled by chi2 / dof (compare `reduced_chi2` with 1
    to see whether the stated uncertainty covers the misfit).

    Data:
        `PaperTargets` (`jflex.paper_targets()`): the model's H'22,s, H'21,s, mu and
        open-loop frequencies at q2 = 0 (`two_time_scale`) against the printed ones.
        EI does not enter the primed matrices except through the ratio EI2 / EI1 (a
        common scale of EI scales K and 1/mu only), so with EI free and no "mu"
        group the common scale is reported unidentifiable.

        `MotionData`: output error. The arm starts at rest with no deflection at the
        initial joint angles; `jflex.simulate` replays the measured torques
        (zero-order hold at the record's sampling period, `TorqueReplay`) and the
        simulated q and tip position are compared with the measured ones at every
        sample. With ``fit_initial_angles`` (default) the two initial angles are
        fitted too, starting from the measured q[0] (a nuisance parameter: using
        the noisy q[0] as exact would bias the fit by the noise of one sample);
        otherwise the measured q[0] is used as it is. If the data state no noise
        standard deviations, they are estimated: a first fit with unit weights
        (rad, m), then the standard deviation of each channel's residual, then a
        second fit weighted by them.

    Arguments:
        params0: the starting `ArmParams` (the fields not in ``free`` stay fixed).
        data: a `MotionData` or a `PaperTargets`.
        free: `ArmParams` field names to fit (pairs fit both entries). Their
            starting values must be positive.
        rtol, atol: Levenberg-Marquardt termination tolerances: it stops when a step
            changes every log p by less than atol + rtol |log p| and every residual
            (in units of its uncertainty) by less than atol + rtol |r|.
        max_steps: Levenberg-Marquardt step budget.
        max_log_error: combinations whose standard error in log units exceeds this
            are listed as unidentifiable (default `MAX_LOG_ERROR`).
        fit_initial_angles: motion data only, see above.
        solver: motion data only: the diffrax solver of `jflex.simulate` (default
            Runge-Kutta-Merson).
        stepsize_controller: motion data only (default ``diffrax.ConstantStepSize()``:
            one Merson step per sample, h = 1 ms; pass
            ``diffrax.PIDController(rtol, atol)`` for adaptive steps when the arm's
            frequencies make h too coarse).
        max_steps_per_interval: motion data only, step budget per sample interval.

    Returns:
        An `IdentificationResult`: ``params``, ``standard_errors``, ``residuals``,
        ``singular_values``, ``unidentifiable``, ``converged``, ...

    Raises:
        ValueError: an unknown or repeated field in ``free``, a free field starting
            at zero, options out of range.
        TypeError: params0 not `ArmParams`, data of another type.

    Not jit-compatible: a Python driver around jitted fits (the fit itself is
    compiled once per data shape and free set, and reused).
    """
    if not isinstance(params0, ArmParams):
        raise TypeError(f"params0 must be ArmParams, got {type(params0).__name__}")
    layout = _layout(params0, free)
    rtol = check_option("rtol", rtol, lower=0.0, strict_lower=True)
    atol = check_option("atol", atol, lower=0.0, strict_lower=True)
    max_steps = check_option("max_steps", max_steps, lower=1, integer=True)
    max_log_error = check_option("max_log_error", max_log_error, lower=0.0, strict_lower=True)
    y0 = jnp.asarray(_from_params(params0, layout))
    if isinstance(data, PaperTargets):
        residual = _PaperResidual(params0, data.values, data.uncertainty, layout, data.groups, float(data.q2))
        y, result, steps, r, J = _fit(residual, y0, rtol, atol, max_steps)
        return _result(params0, layout, y, result, steps, r, J, data.labels, max_log_error, n_nuisance=0)
    if not isinstance(data, MotionData):
        raise TypeError(f"data must be MotionData or PaperTargets (jflex.paper_targets()), got {type(data).__name__}")
    if not isinstance(fit_initial_angles, bool):
        raise TypeError(f"fit_initial_angles must be True or False, got {fit_initial_angles!r}")
    max_steps_per_interval = check_option("max_steps_per_interval", max_steps_per_interval, lower=1, integer=True)
    if stepsize_controller is None:
        stepsize_controller = dfx.ConstantStepSize()
    if solver is not None and not isinstance(solver, (str, dfx.AbstractSolver)):
        raise TypeError(f"solver must be a diffrax solver or a jflex.simulate solver name, got {type(solver).__name__}")
    measured = jnp.concatenate([data.q, data.tip], axis=1)
    q0 = data.q[0]
    y0 = jnp.concatenate([y0, jnp.zeros(2)]) if fit_initial_angles else y0

    def run(std, y_start):
        residual = _MotionResidual(params0, data.u, measured, jnp.asarray(1.0 / std), q0, jnp.asarray(std[:2]), layout,
                                   data.dt, fit_initial_angles, solver, stepsize_controller, int(max_steps_per_interval))
        return residual, _fit(residual, y_start, rtol, atol, max_steps)

    estimated = data.q_std is None
    if estimated:
        # First pass in SI units (rad, m); then each channel's residual spread as its noise.
        std1 = np.ones(4)
        _, (y1, _, _, r1, _) = run(std1, y0)
        n, p = r1.shape[0], y0.shape[0]
        std = np.sqrt(np.sum(np.asarray(r1) ** 2, axis=0) / max(n - p / 4.0, 1.0))
        std = np.where(std > 0, std, 1.0)
        y_start = np.asarray(y1).copy()
        if fit_initial_angles:  # the same initial angles in the second pass's units
            y_start[-2:] = y_start[-2:] * std1[:2] / std[:2]
        y_start = jnp.asarray(y_start)
    else:
        std = np.concatenate([np.asarray(data.q_std), np.asarray(data.tip_std)])
        y_start = y0
    residual, (y, result, steps, r, J) = run(std, y0 if y_start is None else y_start)
    n_nuisance = 2 if fit_initial_angles else 0
    out = _result(params0, layout, y, result, steps, r.reshape(-1), J.reshape(-1, y.shape[0]), MOTION_COLUMNS,
                  max_log_error, n_nuisance=n_nuisance)
    sim_ok = bool(residual.simulate(y).success)
    n_phys = _size(layout)
    log_std = _analyse(J.reshape(-1, y.shape[0]), layout, n_nuisance, max_log_error)[0]
    y = np.asarray(y)
    changes = {
        "residuals": np.asarray(r),
        "initial_angles": np.asarray(q0) + y[n_phys:] * std[:2] if fit_initial_angles else np.asarray(q0),
        "initial_angles_std": log_std[n_phys:] * std[:2] if fit_initial_angles else None,
        "noise_std": {"q": std[:2], "tip": std[2:]},
        "noise_estimated": estimated,
    }
    if not sim_ok:
        changes.update(converged=False, message=out.message + "; the simulation at the fit failed")
    return dataclasses.replace(out, **changes)


def _result(params0, layout, y, result, steps, r, J, residual_labels, max_log_error, n_nuisance):
    n_phys = _size(layout)
    params = _to_params(params0, layout, jnp.asarray(y)[:n_phys])
    log_std, s, Vt, combos = _analyse(J, layout, n_nuisance, max_log_error)
    se, rel = _errors_by_field(params, layout, log_std[:n_phys])
    r = np.asarray(r)
    finite = bool(np.all(np.isfinite(r)) and np.all(np.isfinite(np.asarray(J))))
    ok = bool(result == optx.RESULTS.successful) and finite
    message = _message(result) if bool(result != optx.RESULTS.successful) else "successful"
    if not finite:
        message += "; non-finite residuals or Jacobian at the end point"
    return IdentificationResult(
        params=params,
        free=tuple(name for name, _ in layout),
        parameter_labels=_labels(layout),
        standard_errors=se,
        relative_standard_errors=rel,
        residuals=r,
        residual_labels=tuple(residual_labels),
        singular_values=s,
        singular_vectors=Vt,
        unidentifiable=combos,
        chi2=float(np.sum(r**2)),
        dof=int(r.size - np.asarray(y).shape[0]),
        converged=ok,
        message=message,
        num_steps=int(steps),
    )

