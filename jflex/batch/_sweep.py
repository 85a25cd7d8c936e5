"""Robustness sweeps of a fixed fast design over the arm's configuration (beyond the paper).

The paper designs its fast control at q2 = 0 and checks it nowhere else. A sweep
holds a design fixed (the full-state LQR of eq. 15 or the fixed-order
compensator of eq. 17-20) and closes it around the fast subsystem (eq. 14b) of
the arm at every point of a grid: q2 alone (`sweep`), or q2 together with the
payload mass and a scaling of the flexural rigidity EI (`sweep_parameters`). At
every point it reports the closed-loop eigenvalues, the spectral abscissa, the
damping ratios of the plant modes, the minimum over frequency of the smallest
singular value of the return difference I + L(jw) with the loop broken at the
plant input (Fig. 2), its frequency, and the guaranteed gain and phase margins.

Every grid is one vmapped computation, sharded over all JAX devices by
`jflex.batch.batch_map` (in a multi-process run, `jflex.batch.initialize_processes`,
over every process's devices, with process 0's design); with ``out_dir`` it runs
chunk by chunk through `jflex.batch.run_chunked` and a rerun resumes from the
finished chunks.

Time scales. The design lives in the fast time scale tau = t / sqrt(mu0) of the
arm it was designed for (perturbation parameter mu0). An arm with other data has
its own mu; in real time its fast dynamics read mu z'' = -H'22s z + H'21s u, so in
the design's time scale d^2 z / dtau^2 = (mu0 / mu) (-H'22s z + H'21s u): the
plant matrices H'22s, H'21s are scaled by mu0 / mu. Scaling EI by c leaves H'22s
and H'21s unchanged but divides mu by c, so a stiffer arm is a faster plant for
the same controller (all frequencies are reported in rad per unit of the
design's tau).
"""

from __future__ import annotations

from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Complex, Float

from ..control import FastGain, fast_gain
from ..design import (
    CompensatorStructure,
    margins_from_sigma,
    min_sigma_over_frequency,
)
from ..linalg import golden_section_search
from ..model import (
    ArmModel,
    ArmParams,
    FastSubsystem,
    arm_model,
    fast_subsystem,
    fast_subsystem_from_primed,
    two_time_scale,
)
from ._distributed import broadcast_from_main, is_main_process
from ._sharding import batch_map, run_chunked

#: Default frequency grid (rad per unit tau) for the minimum singular value; refined locally by golden section.
DEFAULT_FREQUENCIES = np.logspace(-2, 3, 241)
#: Golden-section steps of the local refinement of the minimising frequency (bracket shrinks 0.618^n).
REFINE_STEPS = 40
#: Guards of the modal evaluation of sigma_min (`ModalSensitivity`). A point is recomputed by direct
#: solves (`jflex.design.min_sigma_over_frequency`) if ||V||_F ||V^-1||_F of the closed loop's
#: eigenvectors exceeds MODAL_CONDITION_MAX (rounding amplified beyond ~1e-10), if V^-1 V differs from I by
#: more than MODAL_BIORTHOGONALITY_MAX, or if the modal and the direct value at the minimising frequency
#: differ by more than MODAL_CHECK_RTOL (relative).
MODAL_CONDITION_MAX = 1e6
MODAL_BIORTHOGONALITY_MAX = 1e-10
MODAL_CHECK_RTOL = 1e-9
_MODAL_DIAGNOSTICS = ("modal_condition", "modal_biorthogonality", "modal_check")

SWEEP_CSV_COLUMNS = (
    "q2",
    "design",
    "spectral_abscissa",
    "min_damping",
    "sigma_min",
    "sigma_min_frequency",
    "gain_margin_low_db",
    "gain_margin_high_db",
    "phase_margin_deg",
    "stable",
)


# --------------------------------------------------------------------------- results


class SweepResult(eqx.Module):
    """Closed-loop robustness of one fixed design over a grid of configurations.

    Every field has the grid's shape in front: ``(n_q2,)`` for `sweep`,
    ``(n_q2, n_payload, n_scale)`` for `sweep_parameters`.

    Attributes:
        q2, payload_mass, stiffness_scale: the grid coordinates (broadcast).
        eigenvalues: closed-loop eigenvalues (..., n), complex, sorted by real part (rightmost last).
        spectral_abscissa: max real part of the closed-loop eigenvalues (stability if < 0).
        damping: (..., r) damping ratios of the plant modes, by increasing natural frequency.
        natural_frequencies: (..., r) their natural frequencies, rad per unit tau.
        min_damping: the smallest plant-mode damping ratio.
        sigma_min: min over frequency of the smallest singular value of I + L(jw) (plant input).
        sigma_min_frequency: the frequency where it is reached, rad per unit tau.
        gain_margin_low_db, gain_margin_high_db, phase_margin_deg: the guaranteed margins
            from sigma_min (NaN where the closed loop is unstable).
        stable: spectral abscissa < 0.
        modal_fallback: True where the modal evaluation of sigma_min was not trusted (near-defective
            closed loop, see `MODAL_CONDITION_MAX`) and sigma_min was recomputed by direct solves.
        design: "full_state" or "compensator" (static).
    """

    q2: Float[Array, "..."]
    payload_mass: Float[Array, "..."]
    stiffness_scale: Float[Array, "..."]
    eigenvalues: Complex[Array, "... n"]
    spectral_abscissa: Float[Array, "..."]
    damping: Float[Array, "... r"]
    natural_frequencies: Float[Array, "... r"]
    min_damping: Float[Array, "..."]
    sigma_min: Float[Array, "..."]
    sigma_min_frequency: Float[Array, "..."]
    gain_margin_low_db: Float[Array, "..."]
    gain_margin_high_db: Float[Array, "..."]
    phase_margin_deg: Float[Array, "..."]
    stable: Bool[Array, "..."]
    modal_fallback: Bool[Array, "..."]
    design: str = eqx.field(static=True, default="full_state")

    @property
    def shape(self) -> tuple[int, ...]:
        return tuple(np.shape(self.spectral_abscissa))

    def unstable_q2(self) -> np.ndarray:
        """The q2 values of the grid where the closed loop is unstable (any payload / scaling)."""
        return np.unique(np.asarray(self.q2)[~np.asarray(self.stable)])

    def rows(self) -> list[dict]:
        """One dict per grid point with the columns of `SWEEP_CSV_COLUMNS` (q2 grids)."""
        out = []
        for i in range(int(np.size(self.spectral_abscissa))):
            idx = np.unravel_index(i, self.shape)
            out.append(
                {
                    "q2": float(np.asarray(self.q2)[idx]),
                    "design": self.design,
                    "spectral_abscissa": float(np.asarray(self.spectral_abscissa)[idx]),
                    "min_damping": float(np.asarray(self.min_damping)[idx]),
                    "sigma_min": float(np.asarray(self.sigma_min)[idx]),
                    "sigma_min_frequency": float(np.asarray(self.sigma_min_frequency)[idx]),
                    "gain_margin_low_db": float(np.asarray(self.gain_margin_low_db)[idx]),
                    "gain_margin_high_db": float(np.asarray(self.gain_margin_high_db)[idx]),
                    "phase_margin_deg": float(np.asarray(self.phase_margin_deg)[idx]),
                    "stable": bool(np.asarray(self.stable)[idx]),
                }
            )
        return out


# --------------------------------------------------------------------------- input checks


def compensator_start(start, structure, caller: str, default_obs_indices: tuple[int, ...] = (1, 3)):
    """The optional compensator start of a batched design and its structure (`gain_schedule`,
    `multi_model_design`).

    Arguments:
        start: None, or what `jflex.fast_gain` makes a compensator from (a `jflex.Design`, a compensator
            `FastGain`, or a gain G with ``structure``).
        structure: a `CompensatorStructure`, its observability indices, or None.
        caller: the entry point's name, for the error.
        default_obs_indices: the structure's indices where neither ``start`` nor ``structure`` gives one.

    Returns:
        (the start as a compensator `FastGain`, or None; its `CompensatorStructure`).

    Raises:
        ValueError: a start that is not a compensator.
    """
    if start is not None:
        start = fast_gain(start, structure)
        if not start.is_compensator:
            raise ValueError(f"{caller} needs a compensator start (G and its structure) or None")
        return start, start.structure
    if structure is None:
        return None, CompensatorStructure(tuple(default_obs_indices))
    return None, structure if isinstance(structure, CompensatorStructure) else CompensatorStructure(tuple(structure))


def check_grid(name: str, values, *, positive: bool = False, nonnegative: bool = False) -> np.ndarray:
    """A 1-D, non-empty, finite float64 grid, or a ValueError naming what is wrong (eager, before compilation)."""
    arr = np.asarray(values, dtype=np.float64)
    if arr.ndim == 0:
        arr = arr.reshape(1)
    if arr.ndim != 1:
        raise ValueError(f"{name} must be a 1-D grid, got shape {arr.shape}")
    if arr.size == 0:
        raise ValueError(f"{name} is empty")
    bad = ~np.isfinite(arr)
    if bad.any():
        raise ValueError(f"{name} has {int(bad.sum())} non-finite value(s) (NaN or inf) at index {np.flatnonzero(bad)[:5]}")
    if positive and np.any(arr <= 0):
        raise ValueError(f"{name} must be positive, got min {arr.min()}")
    if nonnegative and np.any(arr < 0):
        raise ValueError(f"{name} must be >= 0, got min {arr.min()}")
    return arr


def check_nominal_stability(controller: FastGain, plant: FastSubsystem, what: str = "the nominal point") -> float:
    """Raise ValueError unless the controller stabilises the plant (numpy, eager); returns the spectral abscissa."""
    controller.check_plant(plant)
    A_cl = np.asarray(controller.closed_loop(FastSubsystem(*(jnp.asarray(m) for m in plant))))
    if not np.all(np.isfinite(A_cl)):
        raise ValueError(f"the {controller.kind} design has non-finite gains")
    abscissa = float(np.max(np.linalg.eigvals(A_cl).real))
    if not abscissa < 0:
        raise ValueError(
            f"the {controller.kind} design does not stabilise {what} (spectral abscissa {abscissa:.4g} >= 0): "
            "a sweep of it would say nothing"
        )
    return abscissa


# --------------------------------------------------------------------------- kernels


def plant_modes(eigenvalues: Complex[Array, " n"], eigenvectors: Complex[Array, "n n"], n_plant: int):
    """Damping ratios and natural frequencies of the plant modes of a closed loop.

    The plant modes are the n_plant / 2 conjugate pairs whose eigenvectors have
    the largest share of their norm in the first n_plant (plant) coordinates;
    each pair is represented by its member with positive imaginary part (a real
    eigenvalue can stand in for a mode only if fewer pairs exist, then with
    damping +-1).

    Returns:
        (damping, natural_frequencies), each (n_plant / 2,), by increasing frequency.
    """
    r = n_plant // 2
    share = jnp.sum(jnp.abs(eigenvectors[:n_plant, :]) ** 2, axis=0) / jnp.sum(jnp.abs(eigenvectors) ** 2, axis=0)
    upper = jnp.imag(eigenvalues) > 0
    score = jnp.where(upper, share, share - 2.0)
    chosen = eigenvalues[jnp.argsort(-score)[:r]]
    w = jnp.abs(chosen)
    zeta = -jnp.real(chosen) / w
    order = jnp.argsort(w)
    return zeta[order], w[order]


def _small_solve(M, rhs):
    """M^-1 rhs by Gaussian elimination with partial pivoting, unrolled over the (small) dimension.

    Plain XLA operations instead of the LAPACK custom call of ``jnp.linalg.solve``:
    the batched LAPACK LU of the vmapped frequency grid hung in execution when the
    batch was sharded over 2 host CPU devices (jax 0.10.2).
    """
    n = M.shape[0]
    aug = jnp.concatenate([M, rhs], axis=1)
    rows = jnp.arange(n)
    for k in range(n):
        pivot = k + jnp.argmax(jnp.abs(aug[k:, k]))
        perm = rows.at[k].set(pivot).at[pivot].set(k)
        aug = aug[perm]
        factors = jnp.where(rows > k, aug[:, k] / aug[k, k], 0.0)
        aug = aug - factors[:, None] * aug[k][None, :]
    x = aug[:, n:]
    for k in range(n - 1, -1, -1):  # back substitution on the upper-triangular part
        xk = (aug[k, n:] - aug[k, k + 1:n] @ x[k + 1:]) / aug[k, k]
        x = x.at[k].set(xk)
    return x


def _smallest_singular_value(loop, omega) -> Float[Array, ""]:
    """sigma_min(I + L(j omega)) for the loop matrices (A_L, B_L, C_L) of `jflex.FastGain.loop_state_space`, by a direct solve.

    The same quantity as the last column of `jflex.design.return_difference_sigma`
    (tests check the equality); for two inputs the SVD of T = I + L is replaced by
    sigma_min = |det T| / sigma_max(T) (`_sigma_max_2x2`). The sweep uses it once per
    point, to check the modal evaluation at the minimising frequency.
    """
    A_L, B_L, C_L = loop
    n, m = A_L.shape[0], B_L.shape[1]
    T = jnp.eye(m) + C_L @ _small_solve(1j * omega * jnp.eye(n) - A_L, B_L.astype(jnp.complex128))
    if m != 2:
        return jnp.linalg.svd(T, compute_uv=False)[-1]
    return jnp.abs(T[0, 0] * T[1, 1] - T[0, 1] * T[1, 0]) / _sigma_max_2x2(T)


def _margins(sigma):
    m = margins_from_sigma(sigma)
    low, high = m["gain_margin_db"]
    return low, high, m["phase_margin_deg"]


def _sigma_max_2x2(S):
    """Largest singular value of (..., 2, 2) matrices: the root of the larger eigenvalue of S^H S.

    S^H S = [[p, q], [q*, r]], sigma_max^2 = (p + r) / 2 + sqrt(((p - r) / 2)^2 + |q|^2):
    sums of squares only, no cancellation.
    """
    p = jnp.abs(S[..., 0, 0]) ** 2 + jnp.abs(S[..., 1, 0]) ** 2
    r = jnp.abs(S[..., 0, 1]) ** 2 + jnp.abs(S[..., 1, 1]) ** 2
    q = jnp.conj(S[..., 0, 0]) * S[..., 0, 1] + jnp.conj(S[..., 1, 0]) * S[..., 1, 1]
    return jnp.sqrt(0.5 * (p + r) + jnp.sqrt(0.25 * (p - r) ** 2 + jnp.abs(q) ** 2))


class ModalSensitivity(eqx.Module):
    """The sensitivity S(s) = (I + L(s))^-1 in the closed loop's modal coordinates.

    With A_cl = A_L - B_L C_L = V diag(lambda) V^-1, the push-through identity gives
    S(s) = I - C_L (sI - A_cl)^-1 B_L = I - sum_k P_k / (s - lambda_k), P_k = (C_L v_k)(u_k B_L)
    with u_k the k-th row of V^-1; so sigma_min(I + L(jw)) = 1 / sigma_max(S(jw)) costs
    O(n m^2) per frequency instead of an O(n^3) solve. V^-1 comes from the left
    eigenvectors w_k (rows w_k^H / (w_k^H v_k)), so one eigendecomposition (the one
    the eigenvalues and plant modes need anyway) serves everything.

    Attributes:
        eigenvalues: (n,) closed-loop eigenvalues lambda_k.
        residues: (n, m, m) the rank-one residues P_k.
        condition: ||V||_F ||V^-1||_F, how far the modal evaluation may amplify rounding.
        biorthogonality: max |V^-1 V - I|, the check that the left and right vectors invert each other.
    """

    eigenvalues: Complex[Array, " n"]
    residues: Complex[Array, "n m m"]
    condition: Float[Array, ""]
    biorthogonality: Float[Array, ""]

    @classmethod
    def build(cls, eigenvalues, left, right, B_L, C_L) -> "ModalSensitivity":
        """From the closed loop's eigendecomposition and the loop's B_L, C_L.

        Arguments:
            eigenvalues: (n,) of A_cl = A_L - B_L C_L.
            left, right: (n, n) left and right eigenvectors (columns), as
                ``jax.lax.linalg.eig(A_cl, compute_left_eigenvectors=True)`` returns them.
            B_L, C_L: the loop's input and output matrices.
        """
        scale = jnp.sum(jnp.conj(left) * right, axis=0)  # w_k^H v_k
        V_inv = jnp.conj(left).T / scale[:, None]
        n = right.shape[0]
        residues = (C_L @ right).T[:, :, None] * (V_inv @ B_L)[:, None, :]
        condition = jnp.linalg.norm(right) * jnp.linalg.norm(V_inv)
        biorthogonality = jnp.max(jnp.abs(V_inv @ right - jnp.eye(n)))
        return cls(eigenvalues, residues, condition, biorthogonality)

    def sigma_min(self, log_omega):
        """sigma_min(I + L(j omega)) at omega = exp(log_omega) (any shape)."""
        resolvent = 1.0 / (1j * jnp.exp(log_omega)[..., None] - self.eigenvalues)
        m = self.residues.shape[1]
        S = jnp.eye(m) - jnp.tensordot(resolvent, self.residues, axes=1)
        sigma_max = _sigma_max_2x2(S) if m == 2 else jnp.linalg.svd(S, compute_uv=False)[..., 0]
        sigma = 1.0 / sigma_max
        return jnp.where(jnp.isfinite(sigma), sigma, jnp.inf)


def _sigma_min_over_frequency(modal: ModalSensitivity, loop, log_omegas):
    """min over omega of sigma_min(I + L(j omega)): a log grid, then golden section around the grid minimum.

    Grid and refinement use the modal evaluation; the value at the minimising
    frequency is then recomputed by a direct solve (`_smallest_singular_value`), and
    the relative difference between the two is returned as the modal check.
    (`jflex.design.min_sigma_over_frequency` does the same eagerly with direct solves.)

    Returns:
        (sigma_min, frequency, modal_check).
    """
    sig = modal.sigma_min(log_omegas)
    i = jnp.argmin(sig)
    n = log_omegas.shape[0]
    lo = log_omegas[jnp.maximum(i - 1, 0)]
    hi = log_omegas[jnp.minimum(i + 1, n - 1)]
    log_w, s = golden_section_search(modal.sigma_min, lo, hi, REFINE_STEPS)
    better = s < sig[i]
    log_w, s = jnp.where(better, log_w, log_omegas[i]), jnp.where(better, s, sig[i])
    omega = jnp.exp(log_w)
    direct = _smallest_singular_value(loop, omega)
    check = jnp.abs(s - direct) / jnp.maximum(direct, jnp.finfo(jnp.float64).tiny)
    return direct, omega, check


def _loop_point(plant: FastSubsystem, controller: FastGain, log_omegas) -> dict:
    """All the sweep's numbers for one plant and a fixed controller (one batch element)."""
    loop = controller.loop_state_space(plant)
    A_cl = controller.closed_loop(plant)  # = A_L - B_L C_L
    eigenvalues, left, right = jax.lax.linalg.eig(A_cl, compute_left_eigenvectors=True)
    n_plant = plant.A.shape[0]
    damping, natural_frequencies = plant_modes(eigenvalues, right, n_plant)
    abscissa = jnp.max(jnp.real(eigenvalues))
    stable = abscissa < 0
    modal = ModalSensitivity.build(eigenvalues, left, right, loop[1], loop[2])
    sigma, sigma_frequency, check = _sigma_min_over_frequency(modal, loop, log_omegas)
    gm_low, gm_high, pm = _margins(sigma)
    nan = jnp.nan
    return {
        "eigenvalues": eigenvalues[jnp.argsort(jnp.real(eigenvalues))],
        "spectral_abscissa": abscissa,
        "damping": damping,
        "natural_frequencies": natural_frequencies,
        "min_damping": jnp.min(damping),
        "sigma_min": sigma,
        "sigma_min_frequency": sigma_frequency,
        "gain_margin_low_db": jnp.where(stable, gm_low, nan),
        "gain_margin_high_db": jnp.where(stable, gm_high, nan),
        "phase_margin_deg": jnp.where(stable, pm, nan),
        "stable": stable,
        "modal_condition": modal.condition,
        "modal_biorthogonality": modal.biorthogonality,
        "modal_check": check,
    }


def _q2_kernel(q2, static):
    model, controller, log_omegas = static
    return _loop_point(fast_subsystem(model, q2), controller.at(q2), log_omegas)


def scaled_fast_subsystem(nominal: ArmParams, mu_design, q2, payload_mass, stiffness_scale) -> FastSubsystem:
    """The fast subsystem (eq. 14b) of a varied arm, in the time scale of the design's arm.

    The arm is ``nominal`` with the payload mass replaced and both EI multiplied by
    ``stiffness_scale``; with its own mu, d^2 z / dtau^2 = (mu_design / mu) (-H'22s z + H'21s u)
    in the design's tau = t / sqrt(mu_design) (module docstring).

    Arguments:
        nominal: the design's `ArmParams`.
        mu_design: the design's perturbation parameter mu0.
        q2: joint-2 angle, rad; payload_mass: kg; stiffness_scale: the EI factor (> 0).

    Returns:
        The `FastSubsystem` with H'22s and H'21s scaled by mu_design / mu.
    """
    params = nominal.replace(payload_mass=payload_mass).scale_stiffness(stiffness_scale)
    ts = two_time_scale(params, q2)
    speed = mu_design / ts.mu
    return fast_subsystem_from_primed(speed * ts.H22p, speed * ts.H21p)


def _parameter_kernel(point, static):
    nominal, mu_design, controller, log_omegas = static
    plant = scaled_fast_subsystem(nominal, mu_design, point["q2"], point["payload_mass"], point["stiffness_scale"])
    return _loop_point(plant, controller.at(point["q2"]), log_omegas)


def _run(kernel, batched, static, out_dir, chunk_size, tag, devices, progress):
    if out_dir is None:
        return batch_map(kernel, batched, static=static, devices=devices)
    callback = None
    if progress:
        callback = progress if callable(progress) else _print_progress(tag)
    out, _ = run_chunked(
        kernel, batched, out_dir, static=static, chunk_size=chunk_size, tag=tag, devices=devices, progress=callback
    )
    return out


def _print_progress(tag):
    def report(done, total):
        if is_main_process():
            print(f"{tag}: chunk {done}/{total}", flush=True)

    return report


def _log_frequencies(frequencies) -> jnp.ndarray:
    w = check_grid("frequencies", DEFAULT_FREQUENCIES if frequencies is None else frequencies, positive=True)
    if w.size < 3:
        raise ValueError(f"frequencies needs at least 3 points, got {w.size}")
    return jnp.asarray(np.log(np.sort(w)))


def sweep(
    params: ArmParams | ArmModel,
    q2_grid,
    design: Any,
    *,
    structure: CompensatorStructure | None = None,
    nominal_q2: float = 0.0,
    frequencies=None,
    out_dir: str | None = None,
    chunk_size: int = 128,
    devices=None,
    progress=False,
) -> SweepResult:
    """Robustness of a fixed fast design over a grid of q2 (one vmapped, sharded computation).

    Arguments:
        params: the arm (`ArmParams` or `ArmModel`) whose fast subsystem (eq. 14b)
            is closed with the design at every q2.
        q2_grid: 1-D array of joint-2 angles, rad (finite).
        design: the fast gain: a `jflex.FastGain` (fixed, or scheduled in q2: `jflex.ScheduledGain`, then
            closed at each q2 with its interpolated gain), or what `jflex.fast_gain` makes one from (a
            `FullStateDesign`, a `jflex.Design`, a gain array with ``structure``).
        structure: the `CompensatorStructure` if the design does not carry it.
        nominal_q2: the configuration the design must stabilise (checked eagerly).
        frequencies: the frequency grid (rad per unit tau) for sigma_min, default
            `DEFAULT_FREQUENCIES` (log-spaced 1e-2..1e3), refined locally.
        out_dir: if given, run chunk by chunk with resumable, atomic chunk files there.
        chunk_size: batch elements per chunk (with out_dir).
        devices: JAX devices to shard over (default all).
        progress: with out_dir, print (True) or call ``progress(done, total)``.

    Returns:
        A `SweepResult` with shape (n_q2,).

    Raises:
        ValueError: non-finite or non-1-D grid, gains of the wrong shape, or a
            design that does not stabilise the nominal point (before compiling).
    """
    q2 = check_grid("q2_grid", q2_grid)
    controller = broadcast_from_main(fast_gain(design, structure))  # one design for every process
    model = arm_model(params)
    check_nominal_stability(controller.at(float(nominal_q2)), fast_subsystem(model, float(nominal_q2)),
                            f"q2 = {nominal_q2}")
    log_w = _log_frequencies(frequencies)
    out = _run(_q2_kernel, q2, (model, controller, log_w), out_dir, chunk_size, f"sweep_{controller.kind}", devices,
               progress)
    out = _direct_fallback(out, lambda i: fast_subsystem(model, float(q2[i])), lambda i: controller.at(float(q2[i])),
                           log_w)
    payload = np.full(q2.shape, float(model.params.payload_mass))
    return _result(out, controller.kind, q2=q2, payload_mass=payload, stiffness_scale=np.ones(q2.shape))


def sweep_parameters(
    params: ArmParams,
    q2_grid,
    design: Any,
    *,
    payload_masses=None,
    stiffness_scales=None,
    structure: CompensatorStructure | None = None,
    nominal_q2: float = 0.0,
    frequencies=None,
    out_dir: str | None = None,
    chunk_size: int = 128,
    devices=None,
    progress=False,
) -> SweepResult:
    """Robustness of a fixed fast design over q2 x payload mass x EI scaling (one vmapped computation).

    The design was made for ``params`` (its time scale is that arm's mu); every
    grid point is the arm with that payload and both EI multiplied by the scale,
    expressed in the design's time scale (module docstring).

    Arguments:
        params: the nominal arm (`ArmParams`) the design belongs to.
        q2_grid: 1-D grid of q2, rad.
        design: as in `sweep`.
        payload_masses: 1-D grid of payload masses, kg (>= 0); default the nominal one.
        stiffness_scales: 1-D grid of EI factors (> 0); default 1.
        structure, nominal_q2, frequencies, out_dir, chunk_size, devices, progress: as in `sweep`.

    Returns:
        A `SweepResult` with shape (n_q2, n_payload, n_scale).
    """
    if not isinstance(params, ArmParams):
        params = arm_model(params).params
    q2 = check_grid("q2_grid", q2_grid)
    payload = check_grid(
        "payload_masses", [float(params.payload_mass)] if payload_masses is None else payload_masses, nonnegative=True
    )
    scales = check_grid("stiffness_scales", [1.0] if stiffness_scales is None else stiffness_scales, positive=True)
    controller = broadcast_from_main(fast_gain(design, structure))  # one design for every process
    check_nominal_stability(controller.at(float(nominal_q2)), fast_subsystem(params, float(nominal_q2)),
                            f"q2 = {nominal_q2}")
    mu_design = two_time_scale(params, float(nominal_q2)).mu
    log_w = _log_frequencies(frequencies)
    Q2, PM, SC = np.meshgrid(q2, payload, scales, indexing="ij")
    batched = {"q2": Q2.ravel(), "payload_mass": PM.ravel(), "stiffness_scale": SC.ravel()}
    out = _run(_parameter_kernel, batched, (params, mu_design, controller, log_w), out_dir, chunk_size,
               f"sweep_parameters_{controller.kind}", devices, progress)
    out = _direct_fallback(
        out,
        lambda i: scaled_fast_subsystem(params, mu_design, *(jnp.asarray(batched[k][i]) for k in batched)),
        lambda i: controller.at(float(batched["q2"][i])),
        log_w,
    )
    out = {k: np.asarray(v).reshape(Q2.shape + np.shape(v)[1:]) for k, v in out.items()}
    return _result(out, controller.kind, q2=Q2, payload_mass=PM, stiffness_scale=SC)


def _direct_fallback(out: dict, plant_at, controller_at, log_omegas) -> dict:
    """Recompute sigma_min by direct solves where the modal evaluation is not trusted (eager, numpy).

    Arguments:
        out: the kernel's flat outputs (batch axis first), with the modal diagnostics.
        plant_at: index -> the `FastSubsystem` of that batch element.
        controller_at: index -> the fixed gain at that batch element (`jflex.FastGain.at`).
        log_omegas: the frequency grid (log rad per unit tau).

    Returns:
        The outputs without the diagnostics, sigma_min, its frequency and the margins
        replaced where needed, and ``modal_fallback`` marking those elements.
    """
    out = {k: np.array(v) for k, v in out.items()}
    diagnostics = [out.pop(k) for k in _MODAL_DIAGNOSTICS]
    limits = (MODAL_CONDITION_MAX, MODAL_BIORTHOGONALITY_MAX, MODAL_CHECK_RTOL)
    trusted = np.logical_and.reduce([d <= limit for d, limit in zip(diagnostics, limits)])  # NaN: not trusted
    out["modal_fallback"] = ~trusted
    omegas = np.exp(np.asarray(log_omegas))
    for i in np.flatnonzero(~trusted):
        gains, structure = controller_at(i).loop_arguments()
        sigma, omega = min_sigma_over_frequency(plant_at(i), gains, structure=structure, omegas=omegas)
        stable = bool(out["stable"][i])
        out["sigma_min"][i], out["sigma_min_frequency"][i] = sigma, omega
        for key, value in zip(("gain_margin_low_db", "gain_margin_high_db", "phase_margin_deg"), _margins(sigma)):
            out[key][i] = float(value) if stable else np.nan
    return out


def _result(out: dict, kind: str, **coords) -> SweepResult:
    fields = {k: np.asarray(v) for k, v in out.items()}
    fields["stable"] = fields["stable"].astype(bool)
    fields["modal_fallback"] = fields["modal_fallback"].astype(bool)
    return SweepResult(**coords, **fields, design=kind)


# --------------------------------------------------------------------------- the sweep study / CLI body


def q2_grid_with_zero(n_q2: int = 361) -> np.ndarray:
    """n_q2 values of q2 evenly spaced on [-pi, pi] with q2 = 0 exactly among them (n_q2 odd)."""
    if n_q2 < 3 or n_q2 % 2 == 0:
        raise ValueError(f"n_q2 must be odd and >= 3 so that q2 = 0 is on the grid, got {n_q2}")
    grid = np.linspace(-np.pi, np.pi, n_q2)
    grid[n_q2 // 2] = 0.0
    return grid


def nominal_designs(params: ArmParams | None = None, *, obs_indices=None, progress: bool = False,
                    which: tuple[str, ...] = ("full_state", "compensator")) -> dict:
    """The q2 = 0 designs of the model's own fast subsystem.

    The full-state LQR with the paper's weights (eq. 15) and the canonical
    compensator: `jflex.design.design_compensator` with its defaults on the
    LTR problem (rho = 1e-6) of that plant and that LQR gain.

    Arguments:
        params: the arm (default `ArmParams.paper_mu()`).
        obs_indices: the compensator's measured outputs (default: the LTR problem's).
        progress: print what is being designed.
        which: the designs to return, among "full_state" and "compensator" (the LQR alone takes
            a second, the compensator minutes).

    Returns:
        {"full_state": FullStateDesign, "compensator": Design}, the keys of ``which``.

    Raises:
        ValueError: an unknown name in ``which``.
    """
    from ..design import design_compensator, full_state_design, paper_ltr_problem

    unknown = set(which) - {"full_state", "compensator"}
    if unknown or not which:
        raise ValueError(f"which must name 'full_state' and/or 'compensator', got {tuple(which)!r}")
    params = ArmParams.paper_mu() if params is None else params
    plant = fast_subsystem(params, 0.0)
    lqr_design = full_state_design(plant)
    if "compensator" not in which:
        return {"full_state": lqr_design}
    kwargs = {} if obs_indices is None else {"obs_indices": tuple(obs_indices)}
    problem = paper_ltr_problem(plant, K_full=lqr_design.K, **kwargs)
    if progress:
        print("designing the canonical compensator at q2 = 0 ...", flush=True)
    compensator = design_compensator(problem)
    if progress:
        print(f"  {compensator.message}", flush=True)
    return {name: d for name, d in (("full_state", lqr_design), ("compensator", compensator)) if name in which}


