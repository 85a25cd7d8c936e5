"""Differentiable Riccati equation (CARE) and LQR (paper eq. 15).

``solve_care`` has a ``custom_jvp``: differentiating the Riccati residual
A^T P + P A - P G P + Q = 0 (G = B R^-1 B^T) gives the Lyapunov equation
A_cl^T dP + dP A_cl + (dA^T P + P dA - P dG P + dQ) = 0 with the closed loop
A_cl = A - G P, solved with ``solve_lyapunov``. The forward solve is the sign
function of the Hamiltonian matrix followed by Newton-Kleinman refinement steps.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from ..validation import as_matrix, as_square, is_concrete
from ._lyapunov import _SIGN_MAX_ITERATIONS, _solve_lyapunov_unchecked
from ._spectral import is_stable

#: Relative CARE residual above which ``solve_care(check=True)`` reports failure.
CARE_RESIDUAL_TOLERANCE = 1e-8


@jax.jit
def _matrix_sign(Z):
    """Newton iteration for sign(Z) with determinant scaling; returns (sign(Z), converged).

    Compiled: called eagerly (from `solve_care` outside jit), its `lax.while_loop` on fresh
    closures would otherwise be traced and compiled again at every call.
    """
    N = Z.shape[0]
    tol = 10 * N * jnp.finfo(Z.dtype).eps

    def cond(state):
        k, _, change = state
        return (k < _SIGN_MAX_ITERATIONS) & (change > tol)

    def body(state):
        k, Zk, _ = state
        _, logabsdet = jnp.linalg.slogdet(Zk)
        c = jnp.exp(-logabsdet / N)
        c = jnp.where(jnp.isfinite(c), c, 1.0)
        Z_next = 0.5 * (c * Zk + jnp.linalg.inv(Zk) / c)
        change = jnp.max(jnp.abs(Z_next - Zk)) / jnp.maximum(jnp.max(jnp.abs(Z_next)), 1.0)
        change = jnp.where(jnp.isfinite(change), change, 0.0)
        return k + 1, Z_next, change

    _, W, change = jax.lax.while_loop(cond, body, (0, Z, jnp.inf))
    return W, change <= tol


def riccati_residual(
    A: Float[ArrayLike, "n n"],
    B: Float[ArrayLike, "n m"],
    Q: Float[ArrayLike, "n n"],
    R: Float[ArrayLike, "m m"],
    P: Float[ArrayLike, "n n"],
) -> Float[Array, ""]:
    """Relative residual of the CARE A^T P + P A - P B R^-1 B^T P + Q = 0.

    Arguments:
        A, B, Q, R: the problem, shapes (n, n), (n, m), (n, n), (m, m).
        P: candidate solution, shape (n, n).

    Returns:
        ||res||_F / (||A^T P||_F + ||P A||_F + ||P G P||_F + ||Q||_F), G = B R^-1 B^T.
    """
    A, B, Q, R, P = (jnp.asarray(x, dtype=jnp.float64) for x in (A, B, Q, R, P))
    G = B @ jnp.linalg.solve(R, B.T)
    terms = (A.T @ P, P @ A, -P @ G @ P, Q)
    residual = sum(terms)
    scale = sum(jnp.linalg.norm(t) for t in terms)
    return jnp.linalg.norm(residual) / jnp.where(scale > 0, scale, 1.0)


def _care_forward(A, B, Q, R, newton_steps=2):
    n = A.shape[0]
    G = B @ jnp.linalg.solve(R, B.T)
    G = 0.5 * (G + G.T)
    Qs = 0.5 * (Q + Q.T)
    H = jnp.block([[A, -G], [-Qs, -A.T]])
    W, sign_converged = _matrix_sign(H)
    eye = jnp.eye(n, dtype=A.dtype)
    # (W + I) annihilates the stable invariant subspace span [I; P].
    lhs = jnp.concatenate([W[:n, n:], W[n:, n:] + eye], axis=0)
    rhs = -jnp.concatenate([W[:n, :n] + eye, W[n:, :n]], axis=0)
    P = jnp.linalg.lstsq(lhs, rhs)[0]
    P = 0.5 * (P + P.T)
    # Newton-Kleinman refinement: P <- solution of A_cl^T P + P A_cl + Q + P G P = 0.
    for _ in range(newton_steps):
        A_cl = A - G @ P
        P = _solve_lyapunov_unchecked(A_cl.T, Qs + P @ G @ P, "kron")
        P = 0.5 * (P + P.T)
    return P, sign_converged


@jax.custom_jvp
def _solve_care_core(A, B, Q, R):
    P, _ = _care_forward(A, B, Q, R)
    return P


@_solve_care_core.defjvp
def _solve_care_jvp(primals, tangents):
    A, B, Q, R = primals
    dA, dB, dQ, dR = tangents
    P = _solve_care_core(A, B, Q, R)
    Rinv_Bt = jnp.linalg.solve(R, B.T)
    G = B @ Rinv_Bt
    A_cl = A - G @ P
    # dG = dB R^-1 B^T + B R^-1 dB^T - B R^-1 dR R^-1 B^T
    dG = dB @ Rinv_Bt + Rinv_Bt.T @ dB.T - Rinv_Bt.T @ dR @ Rinv_Bt
    rhs = dA.T @ P + P @ dA - P @ dG @ P + dQ
    dP = _solve_lyapunov_unchecked(A_cl.T, rhs, "kron")
    return P, dP


def _check_care_shapes(A, B, Q, R):
    A = as_square("A", A)
    B = as_matrix("B", B)
    Q = as_square("Q", Q)
    R = as_square("R", R)
    n = A.shape[0]
    if B.shape[0] != n:
        raise ValueError(f"B must have {n} rows like A {A.shape}, got shape {B.shape}")
    if Q.shape != A.shape:
        raise ValueError(f"Q must have the shape of A {A.shape}, got {Q.shape}")
    if R.shape != (B.shape[1], B.shape[1]):
        raise ValueError(f"R must be ({B.shape[1]}, {B.shape[1]}) to match B {B.shape}, got {R.shape}")
    if is_concrete(Q, R):
        # The LQR weights: R symmetric positive definite, Q symmetric positive semi-definite
        # (an indefinite weight gives a Riccati solution that is no cost, or none at all).
        for name, W, strict in (("R", R, True), ("Q", Q, False)):
            W = np.asarray(W)
            scale = max(1.0, float(np.max(np.abs(W)))) if W.size else 1.0
            if not np.allclose(W, W.T, rtol=0.0, atol=1e-12 * scale):
                raise ValueError(f"{name} must be symmetric, got an asymmetry of {float(np.max(np.abs(W - W.T))):.3g}")
            smallest = float(np.min(np.linalg.eigvalsh(W)))
            if (smallest <= 0.0) if strict else (smallest < -1e-12 * scale):
                kind = "positive definite" if strict else "positive semi-definite"
                raise ValueError(f"{name} must be {kind}, got smallest eigenvalue {smallest:.6g}")
    return A, B, Q, R


def solve_care(
    A: Float[ArrayLike, "n n"],
    B: Float[ArrayLike, "n m"],
    Q: Float[ArrayLike, "n n"],
    R: Float[ArrayLike, "m m"],
    *,
    check: bool = True,
) -> Float[Array, "n n"]:
    """Stabilising solution P of the CARE A^T P + P A - P B R^-1 B^T P + Q = 0.

    Forward algorithm: the sign function of the Hamiltonian [[A, -G], [-Q, -A^T]]
    (G = B R^-1 B^T; Newton iteration with determinant scaling), P from its
    stable invariant subspace, then two Newton-Kleinman steps (each a Lyapunov
    solve) that bring the residual to rounding level. Derivatives: implicit
    differentiation of the residual (module docstring).

    Failure is never silent. With ``check=True`` the result is tested: relative
    residual (``riccati_residual``) below ``CARE_RESIDUAL_TOLERANCE`` = 1e-8 and
    closed loop A - G P stable. Concrete inputs that fail raise ``ValueError``
    (saying which test failed); traced inputs (jit/vmap) get an
    ``equinox.error_if`` runtime error. With ``check=False`` the caller must test
    ``riccati_residual`` and the closed loop itself. Q and R are symmetrised;
    R must be positive definite and (A, B) stabilisable, (Q, A) with no
    unobservable modes on the imaginary axis, for a stabilising solution to exist.

    Arguments:
        A: state matrix, shape (n, n).
        B: input matrix, shape (n, m).
        Q: state weight, symmetric positive semidefinite, shape (n, n).
        R: input weight, symmetric positive definite, shape (m, m).
        check: test the result (see above).

    Returns:
        P, shape (n, n), symmetric, float64.
    """
    A, B, Q, R = _check_care_shapes(A, B, Q, R)
    R = 0.5 * (R + R.T)
    Q = 0.5 * (Q + Q.T)
    P = _solve_care_core(A, B, Q, R)
    if not check:
        return P
    residual = riccati_residual(A, B, Q, R, P)
    A_cl = A - B @ jnp.linalg.solve(R, B.T) @ P
    if is_concrete(A, B, Q, R):
        A_cl = np.asarray(A_cl)
        # A failed solve leaves NaN in P (and A_cl): report it as such, not as bad input.
        abscissa = float(np.max(np.linalg.eigvals(A_cl).real)) if np.all(np.isfinite(A_cl)) else float("nan")
        residual = float(residual)
        if not residual < CARE_RESIDUAL_TOLERANCE or not abscissa < 0:
            raise ValueError(
                "solve_care did not find a stabilising solution: relative residual "
                f"{residual:.3g} (tolerance {CARE_RESIDUAL_TOLERANCE:g}), closed-loop spectral abscissa "
                f"{abscissa:.6g} (must be < 0); check that R > 0, (A, B) is stabilisable and (Q, A) "
                "has no unobservable modes on the imaginary axis"
            )
        return P
    failed = ~(residual < CARE_RESIDUAL_TOLERANCE) | ~is_stable(jax.lax.stop_gradient(A_cl))
    return eqx.error_if(P, failed, "solve_care did not find a stabilising solution (residual or closed loop)")


def lqr(
    A: Float[ArrayLike, "n n"],
    B: Float[ArrayLike, "n m"],
    Q: Float[ArrayLike, "n n"],
    R: Float[ArrayLike, "m m"],
    *,
    check: bool = True,
) -> tuple[Float[Array, "m n"], Float[Array, "n n"]]:
    """Infinite-horizon LQR gain for x' = A x + B u, u = -K x (paper eq. 15).

    Minimises the integral of x^T Q x + u^T R u. Differentiable (through
    ``solve_care``), jit- and vmap-compatible; ``check`` as in ``solve_care``.

    Arguments:
        A: state matrix, shape (n, n).
        B: input matrix, shape (n, m).
        Q: state weight, shape (n, n).
        R: input weight, shape (m, m).
        check: test the Riccati solution (see ``solve_care``).

    Returns:
        (K, P): the gain K = R^-1 B^T P, shape (m, n), for u = -K x, and the
        stabilising Riccati solution P, shape (n, n).
    """
    A, B, Q, R = _check_care_shapes(A, B, Q, R)
    P = solve_care(A, B, Q, R, check=check)
    K = jnp.linalg.solve(0.5 * (R + R.T), B.T @ P)
    return K, P
