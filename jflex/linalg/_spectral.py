"""Spectral quantities: the spectral abscissa, stability with a margin, modal damping."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float

from ..validation import as_square, check_option, is_concrete


def spectral_abscissa(A: Float[ArrayLike, "n n"]) -> Float[Array, ""]:
    """The spectral abscissa max_i Re(lambda_i(A)).

    Differentiable wherever the rightmost eigenvalue (pair) is simple.

    Arguments:
        A: square matrix, shape (n, n) (a leading batch axis works under ``jax.vmap``).

    Returns:
        The largest real part of the eigenvalues of A, a float64 scalar.
    """
    A = as_square("A", A)
    return jnp.max(jnp.real(jnp.linalg.eigvals(A)))


def is_stable(A: Float[ArrayLike, "n n"], margin: float = 0.0) -> Bool[Array, ""]:
    """Whether A is Hurwitz with a margin: spectral abscissa < -margin.

    Arguments:
        A: square matrix, shape (n, n).
        margin: required distance of the spectrum from the imaginary axis (>= 0, finite;
            ``ValueError`` otherwise).

    Returns:
        A boolean scalar.
    """
    if is_concrete(margin):
        check_option("margin", margin, lower=0.0)
    return spectral_abscissa(A) < -margin


def modal_damping(eigenvalues: ArrayLike) -> tuple[Float[Array, " k"], Float[Array, " k"]]:
    """Damping ratios and natural frequencies of the modes of a spectrum of conjugate pairs.

    For each pair lambda = -zeta w_n +- j w_n sqrt(1 - zeta^2): w_n = |lambda| and
    zeta = -Re(lambda) / |lambda|. The spectrum must consist of 2k eigenvalues in
    complex-conjugate pairs (underdamped modes, as for the fast subsystem of
    eq. 14); the member with positive imaginary part represents each pair.
    Concrete input with real eigenvalues raises ``ValueError``; under ``jit`` that
    check is skipped (a real eigenvalue would then be reported as a mode of
    damping +-1).

    Arguments:
        eigenvalues: complex array of shape (2k,), e.g. ``jnp.linalg.eigvals(A - B K)``.

    Returns:
        (damping, natural_frequencies), each of shape (k,), sorted by increasing
        natural frequency.
    """
    eigenvalues = jnp.asarray(eigenvalues).astype(jnp.complex128)
    if eigenvalues.ndim != 1 or eigenvalues.shape[0] % 2:
        raise ValueError(f"eigenvalues must be a 1-D array of even length, got shape {eigenvalues.shape}")
    if is_concrete(eigenvalues):
        ev = np.asarray(eigenvalues)
        scale = max(1.0, float(np.max(np.abs(ev)))) if ev.size else 1.0
        n_upper = int(np.sum(ev.imag > 1e-12 * scale))
        if 2 * n_upper != ev.size:
            raise ValueError(
                "modal_damping needs complex-conjugate pairs only; got "
                f"{ev.size - 2 * n_upper} real (or unpaired) eigenvalues: {ev}"
            )
    k = eigenvalues.shape[0] // 2
    upper = eigenvalues[jnp.argsort(-jnp.imag(eigenvalues))[:k]]
    natural_frequencies = jnp.abs(upper)
    damping = -jnp.real(upper) / natural_frequencies
    order = jnp.argsort(natural_frequencies)
    return damping[order], natural_frequencies[order]

