"""Full-state fast design: the LQR of paper eq. (15), Section 4.

The fast control is u_f = -K x with x = (z_f, dz_f/dtau) and K = [K_Pf K_Df]
(the sign convention that reproduces the printed gains; the paper's text writes
the law with a plus sign and absorbs the minus into K). K minimises the
integral of x^T Q x + u_f^T R u_f for the fast subsystem (A, B) of eq. (14b),
with the paper's weights Q = diag(0, 0, 0, 0, 0.015, 0, 0.005, 0.0005), R = I.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Complex, Float

from ..linalg import lqr, modal_damping
from ..model import FastSubsystem
from ..model import paper as _paper


class FullStateDesign(eqx.Module):
    """Result of `full_state_design`.

    Attributes:
        K: (m, 2r) gain, u_f = -K x.
        K_Pf: (m, r) gain on z_f (first r columns of K).
        K_Df: (m, r) gain on dz_f/dtau (last r columns of K).
        P: (2r, 2r) stabilising Riccati solution.
        closed_loop_eigenvalues: (2r,) eigenvalues of A - B K (complex).
        damping: (r,) closed-loop damping ratios, sorted by natural frequency.
        natural_frequencies: (r,) closed-loop natural frequencies (rad per unit tau), increasing.
        open_loop_frequencies: (r,) open-loop frequencies |eig(A)| (sqrt(eig(H'22s))), increasing.
    """

    K: Float[Array, "m s"]
    K_Pf: Float[Array, "m r"]
    K_Df: Float[Array, "m r"]
    P: Float[Array, "s s"]
    closed_loop_eigenvalues: Complex[Array, " s"]
    damping: Float[Array, " r"]
    natural_frequencies: Float[Array, " r"]
    open_loop_frequencies: Float[Array, " r"]


def paper_lqr_weights() -> tuple[Float[Array, "8 8"], Float[Array, "2 2"]]:
    """The paper's LQR weights of Section 4: Q = diag(0, 0, 0, 0, 0.015, 0, 0.005, 0.0005), R = I.

    Returns:
        (Q, R), float64.
    """
    return jnp.diag(jnp.asarray(_paper.LQR_Q_DIAG)), jnp.asarray(_paper.LQR_R)


def full_state_design(
    system: FastSubsystem,
    Q: Float[ArrayLike, "s s"] | None = None,
    R: Float[ArrayLike, "m m"] | None = None,
) -> FullStateDesign:
    """LQR full-state design of the fast subsystem (paper eq. 15, Section 4).

    Arguments:
        system: the `FastSubsystem` (A, B, C) of eq. (14b, 16b), e.g.
            ``paper_fast_subsystem()``; the state is (z_f, dz_f/dtau).
        Q: state weight (2r, 2r); default the paper's diag(_paper.LQR_Q_DIAG).
        R: input weight (m, m); default the paper's identity.

    Returns:
        A `FullStateDesign` with K = [K_Pf K_Df] (u_f = -K x), P, the closed-loop
        eigenvalues and their damping ratios and natural frequencies sorted by
        frequency, and the open-loop frequencies. Differentiable and vmap-able
        in ``system`` (modal_damping's pairing check runs only on concrete input).
    """
    A = jnp.asarray(system.A, dtype=jnp.float64)
    B = jnp.asarray(system.B, dtype=jnp.float64)
    n = A.shape[0]
    if n % 2:
        raise ValueError(f"the fast state (z_f, dz_f/dtau) has even dimension; A has shape {A.shape}")
    r = n // 2
    Q0, R0 = paper_lqr_weights()
    Q = Q0 if Q is None else jnp.asarray(Q, dtype=jnp.float64)
    R = R0 if R is None else jnp.asarray(R, dtype=jnp.float64)
    if Q.shape != (n, n):
        raise ValueError(f"Q must be ({n}, {n}) like A, got {Q.shape}")
    K, P = lqr(A, B, Q, R)
    eigenvalues = jnp.linalg.eigvals(A - B @ K)
    damping, natural_frequencies = modal_damping(eigenvalues)
    open_loop = jnp.sort(jnp.abs(jnp.linalg.eigvals(A)))[::2]
    return FullStateDesign(
        K=K,
        K_Pf=K[:, :r],
        K_Df=K[:, r:],
        P=P,
        closed_loop_eigenvalues=eigenvalues,
        damping=damping,
        natural_frequencies=natural_frequencies,
        open_loop_frequencies=open_loop,
    )

