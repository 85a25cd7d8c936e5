"""Differentiable Lyapunov equations (paper eq. 21-22).

Everything here is float64, pure, and compatible with ``jax.jit``, ``jax.vmap``,
forward- and reverse-mode differentiation (hence ``jax.hessian``).

Derivatives are by implicit differentiation, never through the steps of the
forward algorithm:

- ``solve_lyapunov`` wraps its forward solve in ``jax.lax.custom_linear_solve``
  with the linear operator L_A(X) = A X + X A^T. Forward mode gives
  dX = L_A^{-1}(-(dA X + X dA^T) - dQ); reverse mode solves the adjoint
  equation A^T S + S A + Xbar = 0 (the ``transpose_solve``); both compose, so
  exact Hessians are available.
- ``solve_care`` has a ``custom_jvp``: differentiating the Riccati residual
  A^T P + P A - P G P + Q = 0 (G = B R^-1 B^T) gives the Lyapunov equation
  A_cl^T dP + dP A_cl + (dA^T P + P dA - P dG P + dQ) = 0 with the closed loop
  A_cl = A - G P, solved with ``solve_lyapunov``.

Forward algorithms (compared in ``benchmarks/bench_lyapunov.py``, tables in
``docs/benchmarks.md``): ``method="kron"`` (the default) solves the
Kronecker-product system (A (x) I + I (x) A) vec X = -vec Q by LU with one step
of iterative refinement: no iteration that could fail to converge, the smallest
backward error of the candidates near the stability boundary where the
compensator optimiser works, but O(n^6). ``method="sign"`` is the
matrix-sign-function Newton iteration with determinant scaling and two
refinement steps, O(n^3) per step: faster for larger n or batches, as accurate
away from the stability boundary, less accurate very close to it and for nearly
singular A. Some of the derivatives of the Lyapunov solution (``kron_factor``,
``kron_solve``) reuse one Kronecker factorisation for many right-hand sides.
"""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from ..validation import as_square, check_finite, is_concrete
from ._spectral import is_stable

_LYAPUNOV_METHODS = ("kron", "sign")
_SIGN_MAX_ITERATIONS = 100
_SIGN_REFINEMENT_STEPS = 2


def _lyapunov_operator(A, X):
    return A @ X + X @ A.T


def kron_factor(A):
    """LU factors of the Kronecker form A (x) I + I (x) A of L_A(X) = A X + X A^T (row-major vec)."""
    n = A.shape[0]
    eye = jnp.eye(n, dtype=A.dtype)
    return A, jax.scipy.linalg.lu_factor(jnp.kron(A, eye) + jnp.kron(eye, A))


def kron_solve(factor, Q, *, transpose=False):
    """X with A X + X A^T + Q = 0 (or A^T X + X A + Q = 0), from `kron_factor`, one refinement step.

    ``Q`` may carry leading batch axes (..., n, n): all right-hand sides share
    one factorisation. The transposed equation uses the same factors, since the
    Kronecker form of A^T is the transpose of that of A.
    """
    A, lu_piv = factor
    n = A.shape[0]
    batch = Q.shape[:-2]
    At = A.T if transpose else A
    trans = 1 if transpose else 0
    rhs = -Q.reshape(-1, n * n).T
    x = jax.scipy.linalg.lu_solve(lu_piv, rhs, trans=trans)
    # One step of iterative refinement: the residual is recomputed with the
    # structured operator (O(n^3)), the correction reuses the LU factors.
    X = x.T.reshape(-1, n, n)
    r = rhs - _lyapunov_operator(At, X).reshape(-1, n * n).T
    x = x + jax.scipy.linalg.lu_solve(lu_piv, r, trans=trans)
    return x.T.reshape(*batch, n, n)


def _lyap_kron(A, Q):
    """Solve A X + X A^T + Q = 0 by the Kronecker system, with one refinement step."""
    return kron_solve(kron_factor(A), Q)


def _sign_lyapunov_iteration(A, Q):
    """Newton iteration for the sign function of [[A, Q], [0, -A^T]] with determinant scaling.

    The (1,1) block converges to sign(A) (= -I iff A is stable) and the (1,2) block to 2 X.
    Returns (X, converged, sign_of_A).
    """
    n = A.shape[0]
    tol = 10 * n * jnp.finfo(A.dtype).eps

    def cond(state):
        k, _, _, change = state
        return (k < _SIGN_MAX_ITERATIONS) & (change > tol)

    def body(state):
        k, Ak, Qk, _ = state
        Ainv = jnp.linalg.inv(Ak)
        _, logabsdet = jnp.linalg.slogdet(Ak)
        c = jnp.exp(-logabsdet / n)
        c = jnp.where(jnp.isfinite(c), c, 1.0)
        A_next = 0.5 * (c * Ak + Ainv / c)
        Q_next = 0.5 * (c * Qk + (Ainv @ Qk @ Ainv.T) / c)
        change = jnp.max(jnp.abs(A_next - Ak)) / jnp.maximum(jnp.max(jnp.abs(A_next)), 1.0)
        change = jnp.where(jnp.isfinite(change), change, 0.0)
        return k + 1, A_next, Q_next, change

    _, sign_A, Q_inf, change = jax.lax.while_loop(cond, body, (0, A, Q, jnp.inf))
    converged = change <= tol
    return 0.5 * Q_inf, converged, sign_A


def _lyap_sign(A, Q):
    X, _, _ = _sign_lyapunov_iteration(A, Q)
    # Iterative refinement by the same iteration on the residual equation: the
    # plain iteration loses accuracy for ill-conditioned A (benchmarks/).
    for _ in range(_SIGN_REFINEMENT_STEPS):
        dX, _, _ = _sign_lyapunov_iteration(A, Q + _lyapunov_operator(A, X))
        X = X + dX
    return X


_LYAPUNOV_SOLVERS = {"kron": _lyap_kron, "sign": _lyap_sign}


@functools.partial(jax.jit, static_argnames=("method",))
def _solve_lyapunov_unchecked(A, Q, method):
    forward = _LYAPUNOV_SOLVERS[method]

    def matvec(X):
        return _lyapunov_operator(A, X)

    def solve(_matvec, rhs):
        # custom_linear_solve solves matvec(X) = rhs, i.e. A X + X A^T = rhs.
        return forward(A, -rhs)

    def transpose_solve(_vecmat, rhs):
        # The adjoint operator is S -> A^T S + S A.
        return forward(A.T, -rhs)

    return jax.lax.custom_linear_solve(matvec, -Q, solve, transpose_solve)


def solve_lyapunov(
    A: Float[ArrayLike, "n n"],
    Q: Float[ArrayLike, "n n"],
    *,
    check: bool = True,
    method: str = "kron",
) -> Float[Array, "n n"]:
    """Solve the continuous Lyapunov equation A X + X A^T + Q = 0 (paper eq. 22a, 22b).

    Q need not be symmetric (the adjoint equations of reverse mode are not); for
    symmetric Q the solution is symmetric up to rounding. Differentiable in A and
    Q by implicit differentiation (forward, reverse and higher order).

    Stability of A: the equation has a unique solution whenever no two
    eigenvalues of A sum to zero, but X is the controllability Gramian / the cost
    integral of eq. (21) only for a stable (Hurwitz) A. With ``check=True``:

    - concrete (non-traced) A that is not stable raises ``ValueError`` naming its
      spectral abscissa, before any solve;
    - under ``jit`` / ``vmap`` / ``grad`` the check is an ``equinox.error_if`` on
      the result: a runtime error with the same message, never a silent NaN;
    - non-finite A or Q raise ``ValueError`` (concrete) or a runtime error (traced).

    With ``check=False`` no stability test is made (and no eigenvalues are
    computed): the solution of the linear equation is returned whatever the
    spectrum of A. This is for callers that test stability themselves (e.g. an
    optimiser that maps unstable points to an infinite cost); for an A with
    lambda_i + lambda_j = 0 the result is then inf/NaN.

    Arguments:
        A: square matrix, shape (n, n).
        Q: right-hand side, shape (n, n).
        check: test that A is stable (see above).
        method: forward algorithm, ``"kron"`` (default, Kronecker-product LU
            solve, O(n^6)) or ``"sign"`` (matrix-sign-function iteration, O(n^3)
            per step; faster for n >= 16 or large batches away from the stability
            boundary, see the module docstring).

    Returns:
        X, shape (n, n), float64.
    """
    A = as_square("A", A)
    Q = as_square("Q", Q)
    if Q.shape != A.shape:
        raise ValueError(f"Q must have the shape of A {A.shape}, got {Q.shape}")
    if method not in _LYAPUNOV_METHODS:
        raise ValueError(f"method must be one of {_LYAPUNOV_METHODS}, got {method!r}")
    if check and is_concrete(A):
        abscissa = float(np.max(np.linalg.eigvals(np.asarray(A)).real))
        if not abscissa < 0:
            raise ValueError(
                f"solve_lyapunov: A is not stable (spectral abscissa {abscissa:.6g} >= 0); "
                "pass check=False to solve the linear equation anyway"
            )
    if check:
        A, Q = check_finite("A", A), check_finite("Q", Q)
    X = _solve_lyapunov_unchecked(A, Q, method)
    if check and not is_concrete(A):
        X = eqx.error_if(
            X,
            ~is_stable(jax.lax.stop_gradient(A)),
            "solve_lyapunov: A is not stable (spectral abscissa >= 0); pass check=False to solve anyway",
        )
    return X

