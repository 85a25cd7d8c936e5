"""Robustness measures of the fast designs (paper Fig. 2a, 2b and Section 4).

The loop is broken at the plant input u (the fast control). For the full-state
design u = -K x the loop transfer is L(s) = K (sI - A)^-1 B. For the compensator
of eq. (17), u = u_t = -H0 w with w' = (P0 - P_w H0) w - N y and y = C x:

    u_t = H0 (sI - F)^-1 N y,  F = P0 - P_w H0,

so with the negative-feedback convention u = -L u,
L(s) = -H0 (sI - F)^-1 N C (sI - A)^-1 B = K_c(s) P(s) with K_c = -H0 (sI - F)^-1 N.
The singular values of the return difference I + L(j w) give the multivariable
margins: with s = min_w sigma_min(I + L(j w)), GM in [1/(1+s), 1/(1-s)] and
PM = +-2 arcsin(s/2).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from ..linalg import golden_section_search, modal_damping
from ._ltr import CompensatorStructure

#: Golden-section steps of `min_sigma_over_frequency` (the bracket shrinks by 0.618 per step).
REFINE_STEPS = 60


def loop_state_space(system, controller, structure: CompensatorStructure | None = None):
    """(A_L, B_L, C_L) of the loop transfer L(s) = C_L (sI - A_L)^-1 B_L (broken at the plant input)."""
    A = jnp.asarray(system.A, dtype=jnp.float64)
    B = jnp.asarray(system.B, dtype=jnp.float64)
    C = jnp.asarray(system.C, dtype=jnp.float64)
    if not isinstance(controller, tuple):
        K = jnp.asarray(controller, dtype=jnp.float64)
        if K.shape != (B.shape[1], A.shape[0]):
            raise ValueError(f"a full-state gain K must be ({B.shape[1]}, {A.shape[0]}), got {K.shape}")
        return A, B, K  # full state: L = K (sI - A)^-1 B
    if len(controller) != 2 or structure is None:
        raise ValueError("a compensator is given as (N, P_w) together with structure= (a CompensatorStructure)")
    N, P_w = (jnp.asarray(m, dtype=jnp.float64) for m in controller)
    if N.shape != (structure.order, C.shape[0]) or P_w.shape != (structure.order, B.shape[1]):
        raise ValueError(
            f"compensator gains must be N ({structure.order}, {C.shape[0]}) and P_w ({structure.order}, "
            f"{B.shape[1]}), got {N.shape} and {P_w.shape}"
        )
    F, N_in, H_out = structure.compensator_matrices(jnp.concatenate([N, P_w], axis=1))
    s, p = A.shape[0], structure.order
    # States (x, w): x' = A x + B e, w' = F w + N_in C x; the loop output is -u_t = -H_out w.
    A_L = jnp.block([[A, jnp.zeros((s, p))], [N_in @ C, F]])
    B_L = jnp.concatenate([B, jnp.zeros((p, B.shape[1]))], axis=0)
    C_L = jnp.concatenate([jnp.zeros((B.shape[1], s)), -H_out], axis=1)
    return A_L, B_L, C_L


def return_difference_sigma(
    system,
    controller,
    omegas: Float[ArrayLike, " k"],
    *,
    structure: CompensatorStructure | None = None,
) -> Float[Array, "k m"]:
    """Singular values of the return difference I + L(j w), loop broken at the plant input (Fig. 2a).

    Arguments:
        system: the plant, anything with A, B, C (e.g. a `FastSubsystem`).
        controller: the full-state gain K (m, s), u = -K x; or a tuple (N, P_w)
            of compensator gains (eq. 17), with ``structure`` giving H0 and P0.
        omegas: frequencies (rad per unit of the plant's time, tau for the fast subsystem), shape (k,).
        structure: the `CompensatorStructure` of the gains (required for (N, P_w)).

    Returns:
        Singular values, shape (k, m), in decreasing order along the last axis.
        Pure JAX: jit-compatible, and vmap-able over the frequencies.
    """
    A_L, B_L, C_L = loop_state_space(system, controller, structure)
    omegas = jnp.asarray(omegas, dtype=jnp.float64)
    if omegas.ndim != 1:
        raise ValueError(f"omegas must be 1-D, got shape {omegas.shape}")
    return jax.vmap(lambda w: _sigma_at(A_L, B_L, C_L, w))(omegas)


def _sigma_at(A_L, B_L, C_L, omega):
    n = A_L.shape[0]
    m = B_L.shape[1]
    resolvent = jnp.linalg.solve(1j * omega * jnp.eye(n) - A_L, B_L.astype(jnp.complex128))
    T = jnp.eye(m) + C_L @ resolvent
    return jnp.linalg.svd(T, compute_uv=False)


@jax.jit
def _smallest_sigma_on_grid(A_L, B_L, C_L, omegas):
    """sigma_min(I + L(j w)) at each of the frequencies (direct solves; compiled once per shape)."""
    return jax.vmap(lambda w: _sigma_at(A_L, B_L, C_L, w)[-1])(omegas)


def margins_from_sigma(sigma_min: float | Float[ArrayLike, ""]) -> dict:
    """Multivariable gain and phase margins from the minimum singular value of I + L.

    GM in [1/(1+s), 1/(1-s)] (in dB; the upper bound is +inf for s >= 1) and
    PM = +-2 arcsin(s/2) (for s >= 2 capped at 180 deg). s = 0.65 gives
    -4.35 dB, +9.12 dB and 37.9 deg (paper: -4.4 dB < GM < 9.2 dB, +-38 deg).

    Returns:
        dict with ``gain_margin_db`` (lower, upper) and ``phase_margin_deg``.
    """
    s = jnp.asarray(sigma_min, dtype=jnp.float64)
    lower = 20 * jnp.log10(1 / (1 + s))
    upper = jnp.where(s < 1, 20 * jnp.log10(1 / jnp.where(s < 1, 1 - s, 1.0)), jnp.inf)
    pm = jnp.degrees(2 * jnp.arcsin(jnp.minimum(s / 2, 1.0)))
    return dict(gain_margin_db=(lower, upper), phase_margin_deg=pm)


def min_sigma_over_frequency(
    system, controller, *, structure: CompensatorStructure | None = None, omegas=None, refine: bool = True
) -> tuple[float, float]:
    """min over w of sigma_min(I + L(j w)) and the frequency where it is reached (eager, direct solves).

    The smallest singular value on a frequency grid, then (with ``refine``) a
    golden-section search (`jflex.linalg.golden_section_search`, `REFINE_STEPS`
    steps, in log w) between the grid neighbours of the grid minimum; the grid
    minimum is kept if the search finds nothing smaller.

    Arguments:
        system: the plant, anything with A, B, C (e.g. a `FastSubsystem`).
        controller: the full-state gain K, or (N, P_w) with ``structure`` (as in
            `return_difference_sigma`).
        structure: the `CompensatorStructure` of (N, P_w).
        omegas: the frequency grid (rad per unit of the plant's time), default
            `np.logspace(-3, 4, 2000)`.
        refine: run the golden-section search.

    Returns:
        (sigma_min, frequency).
    """
    omegas = np.logspace(-3, 4, 2000) if omegas is None else np.asarray(omegas)
    loop = loop_state_space(system, controller, structure)
    values = np.asarray(_smallest_sigma_on_grid(*loop, jnp.asarray(omegas)))
    i = int(np.argmin(values))
    if not refine:
        return float(values[i]), float(omegas[i])
    lo, hi = np.log(omegas[max(i - 1, 0)]), np.log(omegas[min(i + 1, len(omegas) - 1)])
    log_w, s = golden_section_search(lambda x: _smallest_sigma_on_grid(*loop, jnp.exp(x)[None])[0], lo, hi,
                                     REFINE_STEPS)
    if float(s) > values[i]:
        return float(values[i]), float(omegas[i])
    return float(s), float(np.exp(log_w))


def closed_loop_plant_modes(system, controller, *, structure: CompensatorStructure | None = None) -> dict:
    """Damping ratios and natural frequencies of the closed loop's plant modes.

    For the full-state design these are the modes of A - B K. For the
    compensator the closed loop (x, w) has s + p eigenvalues; the plant modes
    are the s/2 underdamped pairs nearest (in frequency) to the open-loop plant
    frequencies, and the remaining (compensator) poles are returned apart.

    Returns:
        dict with ``damping``, ``natural_frequencies`` (sorted by frequency,
        via `modal_damping`), ``eigenvalues`` (all closed-loop poles) and
        ``compensator_poles`` (those not counted as plant modes).
    """
    A_L, B_L, C_L = loop_state_space(system, controller, structure)
    A_cl = A_L - B_L @ C_L
    ev = np.linalg.eigvals(np.asarray(A_cl))
    s = np.asarray(system.A).shape[0]
    open_loop = np.sort(np.abs(np.linalg.eigvals(np.asarray(system.A))))[::2]
    upper = ev[ev.imag > 1e-9 * max(1.0, np.max(np.abs(ev)))]
    chosen = []
    for w0 in open_loop:
        candidates = [z for z in upper if not any(z == c for c in chosen)]
        chosen.append(min(candidates, key=lambda z: abs(np.log(abs(z) / w0))))
    plant = np.concatenate([np.array(chosen), np.conj(np.array(chosen))])
    damping, freq = modal_damping(jnp.asarray(plant))
    rest = [z for z in ev if not any(np.isclose(z, c) or np.isclose(z, np.conj(c)) for c in chosen)]
    assert len(plant) == s
    return dict(damping=np.asarray(damping), natural_frequencies=np.asarray(freq), eigenvalues=ev,
                compensator_poles=np.array(rest))
