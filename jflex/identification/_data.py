"""The data `jflex.identify` fits: measured motion, and the paper's printed numbers.

- `MotionData`: an experiment's record sampled at a uniform rate (1 kHz in the
  paper's set-up): the applied joint torques u (held by the drive's zero-order hold
  from each sample to the next), the joint angles q and the tip position, each with
  its stated measurement uncertainty (standard deviation).
- `PaperTargets` / `paper_targets`: the numbers Section 4 prints for the model at
  q2 = 0 (H'22,s, H'21,s, mu, the open-loop fast frequencies sqrt(eig H'22,s)),
  with half a unit of the last printed digit as their uncertainty.
"""

from __future__ import annotations

import io
import pathlib

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ..control import TorqueReplay
from ..model import ArmParams, paper, two_time_scale
from ..sim import simulate
from ..validation import as_real_array, check_finite, check_option

#: The columns of a motion CSV file, in this order when written.
CSV_COLUMNS = ("t", "u1", "u2", "q1", "q2", "tip_x", "tip_y")

#: Relative tolerance on the sample spacing of `MotionData.t` (uniform sampling).
UNIFORM_RTOL = 1e-6


def _series(name, value, n_cols):
    arr = check_finite(name, as_real_array(name, value))
    if n_cols is None:
        if arr.ndim != 1:
            raise ValueError(f"{name} must have shape (n,), got {arr.shape}")
    elif arr.ndim != 2 or arr.shape[1] != n_cols:
        raise ValueError(f"{name} must have shape (n, {n_cols}), got {arr.shape}")
    return arr


def _std(name, value):
    if value is None:
        return None
    arr = as_real_array(name, value)
    if arr.shape == ():
        arr = jnp.full(2, arr)
    if arr.shape != (2,):
        raise ValueError(f"{name} must be a scalar or a pair (one per channel), got shape {arr.shape}")
    arr = check_finite(name, arr)
    if not np.all(np.asarray(arr) > 0):
        raise ValueError(f"{name} must be positive, got {np.asarray(arr)}")
    return arr


class MotionData(eqx.Module):
    """A measured motion of the arm: torques in, joint angles and tip position out.

    The record must start at rest (joint rates and deflections zero at t[0]): the
    output-error fit of `jflex.identify` starts its simulation there. The torque
    u[k] is taken as applied over [t[k], t[k+1]) (zero-order hold), as a digital
    drive does.

    Attributes:
        t: (n,) sample times, s, uniformly spaced (relative tolerance `UNIFORM_RTOL`).
        u: (n, 2) applied joint torques, N m.
        q: (n, 2) measured joint angles q1, q2, rad.
        tip: (n, 2) measured tip position (x, y) in the base frame, m.
        q_std: (2,) stated standard deviation of the joint-angle noise, rad, or
            None (then `jflex.identify` estimates it from the fit's residuals).
        tip_std: (2,) the same for the tip position, m, or None.

    Raises:
        ValueError: shapes that do not match, fewer than 3 samples, non-finite
            values, times not increasing or not uniformly spaced, a non-positive
            standard deviation, only one of q_std and tip_std given.
    """

    t: Float[Array, " n"]
    u: Float[Array, "n 2"]
    q: Float[Array, "n 2"]
    tip: Float[Array, "n 2"]
    q_std: Float[Array, "2"] | None
    tip_std: Float[Array, "2"] | None

    def __init__(self, t, u, q, tip, *, q_std=None, tip_std=None):
        self.t = _series("MotionData.t", t, None)
        self.u = _series("MotionData.u", u, 2)
        self.q = _series("MotionData.q", q, 2)
        self.tip = _series("MotionData.tip", tip, 2)
        n = self.t.shape[0]
        for name in ("u", "q", "tip"):
            if getattr(self, name).shape[0] != n:
                raise ValueError(f"MotionData.{name} has {getattr(self, name).shape[0]} samples, t has {n}")
        if n < 3:
            raise ValueError(f"MotionData needs at least 3 samples, got {n}")
        steps = np.diff(np.asarray(self.t))
        if not np.all(steps > 0):
            raise ValueError("MotionData.t must be strictly increasing")
        if np.max(np.abs(steps - steps.mean())) > UNIFORM_RTOL * steps.mean():
            t0, span = float(np.asarray(self.t)[0]), float(np.asarray(self.t)[-1] - np.asarray(self.t)[0])
            hint = (f"; t starts at {t0:.6g} s: absolute timestamps keep too few digits for the spacing in float64, "
                    "give the times relative to the start (t - t[0]) as recorded"
                    if abs(t0) > 1e3 * max(span, 1e-300) else "")
            raise ValueError(f"MotionData.t must be uniformly sampled (spacing varies from {steps.min():.6g} "
                             f"to {steps.max():.6g} s){hint}")
        self.q_std = _std("MotionData.q_std", q_std)
        self.tip_std = _std("MotionData.tip_std", tip_std)
        if (self.q_std is None) != (self.tip_std is None):
            raise ValueError("MotionData: give both q_std and tip_std, or neither (then both are estimated)")

    @property
    def n_samples(self) -> int:
        """The number of samples n."""
        return int(self.t.shape[0])

    @property
    def dt(self) -> float:
        """The sampling period h, s (the mean spacing of t)."""
        t = np.asarray(self.t)
        return float((t[-1] - t[0]) / (t.shape[0] - 1))

    @classmethod
    def from_csv(cls, path, *, q_std=None, tip_std=None) -> "MotionData":
        """Read a record from a CSV file with a header row naming the columns.

        The columns ``t, u1, u2, q1, q2, tip_x, tip_y`` (`CSV_COLUMNS`) must be
        present, in any order; other columns are ignored.

        Arguments:
            path: the file.
            q_std, tip_std: the stated noise standard deviations (see the attributes).

        Returns:
            The `MotionData`.

        Raises:
            ValueError: a required column missing, or the checks of the constructor.
        """
        path = pathlib.Path(path)
        text = path.read_text(encoding="utf-8-sig")  # utf-8-sig: a byte-order mark (spreadsheet export) is dropped
        header = next((line for line in text.splitlines() if line.strip()), None)
        if header is None:
            raise ValueError(f"{path}: empty file; a motion CSV needs a header row {list(CSV_COLUMNS)} and samples")
        if ";" in header and "," not in header:
            raise ValueError(f"{path}: the columns are separated by ';'; jflex reads comma-separated CSV with '.' "
                             "as the decimal point (export with ',' as the separator)")
        table = np.genfromtxt(io.StringIO(text), delimiter=",", names=True, dtype=np.float64)
        names = table.dtype.names or ()
        missing = [c for c in CSV_COLUMNS if c not in names]
        if missing:
            raise ValueError(f"{path}: missing column(s) {missing}; a motion CSV needs {list(CSV_COLUMNS)}, "
                             f"found {list(names)}")
        table = np.atleast_1d(table)
        if table.size == 0:
            raise ValueError(f"{path}: a header and no samples")
        col = {c: np.asarray(table[c], dtype=np.float64) for c in CSV_COLUMNS}
        return cls(
            col["t"],
            np.stack([col["u1"], col["u2"]], axis=1),
            np.stack([col["q1"], col["q2"]], axis=1),
            np.stack([col["tip_x"], col["tip_y"]], axis=1),
            q_std=q_std,
            tip_std=tip_std,
        )

    def to_csv(self, path) -> pathlib.Path:
        """Write the record as a CSV file with the columns `CSV_COLUMNS` (17 significant digits).

        The noise standard deviations are not written (pass them to `from_csv`).

        Returns:
            The path written.
        """
        path = pathlib.Path(path)
        table = np.column_stack([np.asarray(self.t), np.asarray(self.u), np.asarray(self.q), np.asarray(self.tip)])
        np.savetxt(path, table, delimiter=",", header=",".join(CSV_COLUMNS), comments="", fmt="%.17g")
        return path


def simulated_motion(
    params: ArmParams,
    u,
    dt: float = paper.CONTROL_PERIOD,
    *,
    q0=(0.0, 0.0),
    q_std=1e-4,
    tip_std=1e-4,
    seed: int = 0,
    **simulate_options,
) -> MotionData:
    """A synthetic experiment: replay torques on the model, sample, add Gaussian noise.

    The arm starts at rest at q0 with no deflection; `jflex.simulate` (its default
    adaptive Runge-Kutta-Merson, rtol 1e-9) applies u[k] over [k h, (k+1) h) and
    samples q and the tip position at every k h; independent Gaussian noise of
    standard deviation q_std (rad) and tip_std (m) is added to them, the same
    standard deviations being stated in the returned data.

    Arguments:
        params: the arm that "is measured".
        u: (n, 2) torques, N m.
        dt: the sampling period h, s.
        q0: (2,) initial joint angles, rad.
        q_std, tip_std: noise standard deviations (scalars or pairs); 0 gives
            noise-free data (then no uncertainty is stated: the fields are None).
        seed: seed of the noise (numpy's default generator).
        **simulate_options: passed to `jflex.simulate` (solver, rtol, atol, ...).

    Returns:
        A `MotionData` with t = k h, k = 0, ..., n - 1.

    Not jit-compatible (numpy noise, Python-level checks).
    """
    u = np.asarray(as_real_array("u", u))
    if u.ndim != 2 or u.shape[1] != 2 or u.shape[0] < 3:
        raise ValueError(f"u must have shape (n, 2) with n >= 3, got {u.shape}")
    dt = check_option("dt", dt, lower=0.0, strict_lower=True)
    q0 = np.asarray(as_real_array("q0", q0))
    if q0.shape != (2,):
        raise ValueError(f"q0 must have shape (2,), got {q0.shape}")
    n = u.shape[0]
    result = simulate(params, TorqueReplay(u, dt), t_final=(n - 1) * dt, dt_control=dt,
                      theta0=jnp.concatenate([jnp.asarray(q0), jnp.zeros(4)]), **simulate_options)
    if not bool(result.success):
        raise ValueError("simulated_motion: the simulation failed (see jflex.simulate's success flag)")
    rng = np.random.default_rng(seed)
    q_std_a, tip_std_a = (np.broadcast_to(np.asarray(s, dtype=np.float64), (2,)) for s in (q_std, tip_std))
    if np.any(q_std_a < 0) or np.any(tip_std_a < 0):
        raise ValueError("q_std and tip_std must be >= 0")
    q = np.asarray(result.q) + rng.standard_normal((n, 2)) * q_std_a
    tip = np.asarray(result.tip) + rng.standard_normal((n, 2)) * tip_std_a
    stated = bool(np.all(q_std_a > 0) and np.all(tip_std_a > 0))
    return MotionData(np.arange(n) * dt, u, q, tip,
                      q_std=q_std_a if stated else None, tip_std=tip_std_a if stated else None)


# --------------------------------------------------------------------------- the printed numbers

#: The groups of printed numbers `paper_targets` can include.
PAPER_GROUPS = ("H22p", "H21p", "mu", "frequencies")

#: Significant digits of every printed number used here (3: e.g. 3.17e2, -5.30, 0.0503, 85.3).
PRINTED_DIGITS = 3


def half_unit_last_digit(values, digits: int = PRINTED_DIGITS):
    """Half a unit of the last printed digit of numbers printed to ``digits`` significant digits.

    Arguments:
        values: the printed numbers (non-zero).
        digits: significant digits.

    Returns:
        0.5 * 10**(floor(log10|x|) - digits + 1), elementwise (numpy array).
    """
    values = np.asarray(values, dtype=np.float64)
    return 0.5 * 10.0 ** (np.floor(np.log10(np.abs(values))) - digits + 1)


class PaperTargets(eqx.Module):
    """Printed numbers of the model at q2 = 0, with their uncertainty (a `jflex.identify` datum).

    Attributes:
        values: (m,) the printed numbers, in the order of `labels`.
        uncertainty: (m,) their uncertainty, half a unit of the last printed digit.
        labels: (m,) names of the entries, e.g. "H22p[1,0]", "mu", "frequency[3]" (static).
        groups: the groups included, a subset of `PAPER_GROUPS` in that order (static).
        q2: the joint-2 angle of the printed matrices, rad (0).
    """

    values: Float[Array, " m"]
    uncertainty: Float[Array, " m"]
    labels: tuple[str, ...] = eqx.field(static=True)
    groups: tuple[str, ...] = eqx.field(static=True)
    q2: float = eqx.field(static=True, default=0.0)

    def __check_init__(self):
        m = len(self.labels)
        if self.values.shape != (m,) or self.uncertainty.shape != (m,):
            raise ValueError(f"PaperTargets: values {self.values.shape} and uncertainty {self.uncertainty.shape} "
                             f"must both have shape ({m},), one per label")
        if not np.all(np.asarray(self.uncertainty) > 0):
            raise ValueError("PaperTargets.uncertainty must be positive")
        unknown = [g for g in self.groups if g not in PAPER_GROUPS]
        if unknown or not self.groups:
            raise ValueError(f"PaperTargets.groups must be a non-empty subset of {PAPER_GROUPS}, got {self.groups}")


def paper_targets(include=PAPER_GROUPS) -> PaperTargets:
    """The paper's printed numbers for the model at q2 = 0, with half a unit of the last digit as uncertainty.

    Groups (Section 4, `jflex.paper`): "H22p" (H'22,s, 16 entries, row-major),
    "H21p" (H'21,s, 8), "mu" (the perturbation parameter of eq. 4, 0.0503),
    "frequencies" (the open-loop fast frequencies sqrt(eig H'22,s), printed 10.3,
    13.6, 67.4, 85.3 rad per unit of tau). All are printed to 3 significant digits.

    Arguments:
        include: the groups to include (any non-empty subset of `PAPER_GROUPS`).

    Returns:
        A `PaperTargets`.

    Raises:
        ValueError: an unknown or repeated group, or none.
    """
    if isinstance(include, str):
        include = (include,)
    include = tuple(include)
    unknown = [g for g in include if g not in PAPER_GROUPS]
    if unknown or not include or len(set(include)) != len(include):
        raise ValueError(f"include must be a non-empty subset of {PAPER_GROUPS} without repeats, got {include}")
    values, labels = [], []
    for group in PAPER_GROUPS:  # a fixed order, whatever the order asked
        if group not in include:
            continue
        if group == "H22p":
            values.append(np.asarray(paper.H22P).ravel())
            labels += [f"H22p[{i},{j}]" for i in range(4) for j in range(4)]
        elif group == "H21p":
            values.append(np.asarray(paper.H21P).ravel())
            labels += [f"H21p[{i},{j}]" for i in range(4) for j in range(2)]
        elif group == "mu":
            values.append(np.array([paper.MU]))
            labels.append("mu")
        else:
            values.append(np.asarray(paper.OPEN_LOOP_FREQUENCIES))
            labels += [f"frequency[{i}]" for i in range(4)]
    v = np.concatenate(values)
    groups = tuple(g for g in PAPER_GROUPS if g in include)
    return PaperTargets(jnp.asarray(v), jnp.asarray(half_unit_last_digit(v)), tuple(labels), groups)


def paper_target_values(params: ArmParams, groups: tuple[str, ...], q2=0.0) -> Float[Array, " m"]:
    """The model's values of the printed numbers, in the order of `paper_targets(groups)`.

    The frequencies are sqrt of the eigenvalues of H'22,s = K_tilde H22 computed, for
    differentiability, from the symmetric similar matrix K_tilde^(1/2) H22 K_tilde^(1/2)
    (ascending).

    Arguments:
        params: the arm.
        groups: the groups, as in `paper_targets`.
        q2: the joint-2 angle, rad.

    Returns:
        (m,) values; differentiable in the parameters (jit/vmap-compatible).
    """
    ts = two_time_scale(params, q2)
    out = []
    for group in PAPER_GROUPS:
        if group not in groups:
            continue
        if group == "H22p":
            out.append(ts.H22p.ravel())
        elif group == "H21p":
            out.append(ts.H21p.ravel())
        elif group == "mu":
            out.append(ts.mu[None])
        else:
            s = jnp.sqrt(jnp.diag(ts.K_tilde))
            sym = s[:, None] * ts.H22 * s[None, :]
            out.append(jnp.sqrt(jnp.linalg.eigvalsh(0.5 * (sym + sym.T))))
    return jnp.concatenate(out)

