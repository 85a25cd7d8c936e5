"""The fast (boundary-layer) subsystem in state-space form (paper eq. 10, 14, 16).

In the fast time scale tau = t / sqrt(mu) the fast variables z_f = z - z_s obey
(eq. 10)

    d^2 z_f / dtau^2 = -H'_{22,s} z_f + H'_{21,s} u_f,

with the state x = (z_f, dz_f/dtau) this is x' = A x + B u_f (eq. 14) with

    A = [[0, I], [-H'_{22,s}, 0]],   B = [[0], [H'_{21,s}]],

and the measurement y = C x = z_f, C = [I 0] (eq. 16): the elastic forces are
measured, their rates are not.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from . import _paper


class FastSubsystem(NamedTuple):
    """The triple (A, B, C) of eq. (14b) and (16b), fast time scale tau.

    Attributes:
        A: (8, 8) state matrix [[0, I], [-H'22s, 0]].
        B: (8, 2) input matrix [[0], [H'21s]].
        C: (4, 8) output matrix [I, 0] (z_f measured, dz_f/dtau not).
    """

    A: Float[Array, "s s"]
    B: Float[Array, "s m"]
    C: Float[Array, "r s"]


def fast_subsystem_from_primed(H22p: Float[Array, "r r"], H21p: Float[Array, "r m"]) -> FastSubsystem:
    """Build (A, B, C) of eq. (14b, 16b) from the primed matrices.

    Arguments:
        H22p: H'_{22,s} (= K_tilde H_22 at d = 0), shape (r, r).
        H21p: H'_{21,s} (= K_tilde H_21 at d = 0), shape (r, m).

    Returns:
        The `FastSubsystem` (A, B, C), float64, with A of shape (2r, 2r).
    """
    H22p = jnp.asarray(H22p, dtype=jnp.float64)
    H21p = jnp.asarray(H21p, dtype=jnp.float64)
    if H22p.ndim != 2 or H22p.shape[0] != H22p.shape[1]:
        raise ValueError(f"H22p must be square, got shape {H22p.shape}")
    if H21p.ndim != 2 or H21p.shape[0] != H22p.shape[0]:
        raise ValueError(f"H21p must have {H22p.shape[0]} rows like H22p, got shape {H21p.shape}")
    r, m = H21p.shape
    zeros = jnp.zeros((r, r))
    eye = jnp.eye(r)
    A = jnp.block([[zeros, eye], [-H22p, zeros]])
    B = jnp.concatenate([jnp.zeros((r, m)), H21p], axis=0)
    C = jnp.concatenate([eye, zeros], axis=1)
    return FastSubsystem(A, B, C)


def paper_fast_subsystem() -> FastSubsystem:
    """The fast subsystem built from the paper's printed H'22s and H'21s (Section 4, q2 = 0).

    This is the route to reproduce the paper's fast design from its own numbers:
    the jflex model does not reproduce the printed matrices (see docs/reproduction.md
    and docs/model_vs_paper.md).

    Returns:
        The `FastSubsystem` (A, B, C) with A (8, 8), B (8, 2), C (4, 8).
    """
    return fast_subsystem_from_primed(np.asarray(_paper.H22P), np.asarray(_paper.H21P))
