"""Differentiable matrix equations: Lyapunov, Riccati (CARE) and LQR (paper eq. 15, 21-22).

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

Forward algorithms (chosen by measurement, see ``benchmarks/bench_lyapunov.py``):
the Lyapunov equation is solved by the Kronecker-product system
(A (x) I + I (x) A) vec X = -vec Q with an LU solve and one step of iterative
refinement (``method="kron"``, the default). Measured on CPU (one thread):
it has the smallest backward error of all candidates (kron, sign function,
eigen-decomposition, complex-Schur Bartels-Stewart, scipy) at spectral
abscissae from -1e-1 down to -1e-6, where the compensator optimiser works
(at -1e-8 Schur is 5x better: 6e-17 against 3e-16), needs
no iteration (nothing to fail to converge), and costs about 0.25 ms at n = 12
(the augmented system of eq. 20), but grows as n^6 (about 5 ms at n = 24, and
vmap of the LU is no faster per system than a single call).
``method="sign"`` (matrix-sign-function Newton iteration with determinant
scaling and two refinement steps, O(n^3) per step) is 3-10x faster for
n >= 16 or batched, equally accurate down to an abscissa of -1e-6, but loses
accuracy at -1e-8 and for nearly singular A. The eigen-decomposition is the
fastest, but 10x less accurate and unreliable for non-normal A.
The CARE is solved by the sign function of the Hamiltonian matrix followed by
Newton-Kleinman refinement steps.
"""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float

_LYAPUNOV_METHODS = ("kron", "sign")
_SIGN_MAX_ITERATIONS = 100
_SIGN_REFINEMENT_STEPS = 2
#: Relative CARE residual above which ``solve_care(check=True)`` reports failure.
CARE_RESIDUAL_TOLERANCE = 1e-8


# --------------------------------------------------------------------------- helpers


def _is_concrete(*xs) -> bool:
    return not any(isinstance(x, jax.core.Tracer) for x in xs)


def _as_matrix(name: str, x: ArrayLike) -> Float[Array, "a b"]:
    x = jnp.asarray(x, dtype=jnp.float64)
    if x.ndim != 2:
        raise ValueError(f"{name} must be a 2-D matrix, got shape {x.shape}")
    return x


def _as_square(name: str, x: ArrayLike) -> Float[Array, "n n"]:
    x = _as_matrix(name, x)
    if x.shape[0] != x.shape[1]:
        raise ValueError(f"{name} must be square, got shape {x.shape}")
    return x


def spectral_abscissa(A: Float[ArrayLike, "n n"]) -> Float[Array, ""]:
    """The spectral abscissa max_i Re(lambda_i(A)).

    Differentiable wherever the rightmost eigenvalue (pair) is simple.

    Arguments:
        A: square matrix, shape (n, n) (a leading batch axis works under ``jax.vmap``).

    Returns:
        The largest real part of the eigenvalues of A, a float64 scalar.
    """
    A = _as_square("A", A)
    return jnp.max(jnp.real(jnp.linalg.eigvals(A)))


def is_stable(A: Float[ArrayLike, "n n"], margin: float = 0.0) -> Bool[Array, ""]:
    """Whether A is Hurwitz with a margin: spectral abscissa < -margin.

    Arguments:
        A: square matrix, shape (n, n).
        margin: required distance of the spectrum from the imaginary axis (>= 0).

    Returns:
        A boolean scalar.
    """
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
    if _is_concrete(eigenvalues):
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


# --------------------------------------------------------------------------- Lyapunov


def _lyapunov_operator(A, X):
    return A @ X + X @ A.T


def _kron_factor(A):
    """LU factors of the Kronecker form A (x) I + I (x) A of L_A(X) = A X + X A^T (row-major vec)."""
    n = A.shape[0]
    eye = jnp.eye(n, dtype=A.dtype)
    return A, jax.scipy.linalg.lu_factor(jnp.kron(A, eye) + jnp.kron(eye, A))


def _kron_solve(factor, Q, *, transpose=False):
    """X with A X + X A^T + Q = 0 (or A^T X + X A + Q = 0), from `_kron_factor`, one refinement step.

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
    return _kron_solve(_kron_factor(A), Q)


def _sign_lyapunov_iteration(A, Q):
    """Newton iteration for the sign function of [[A, Q], [0, -A^T]] with determinant scaling.

    The (1,1) block converges to sign(A) (= -I iff A is stable) and the (1,2) block to 2 X.
    Returns (X, converged, sign_of_A).
    """
    n = A.shape[0]
    eye = jnp.eye(n, dtype=A.dtype)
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
      the result: a runtime error with the same message, never a silent NaN.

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
    A = _as_square("A", A)
    Q = _as_square("Q", Q)
    if Q.shape != A.shape:
        raise ValueError(f"Q must have the shape of A {A.shape}, got {Q.shape}")
    if method not in _LYAPUNOV_METHODS:
        raise ValueError(f"method must be one of {_LYAPUNOV_METHODS}, got {method!r}")
    if check and _is_concrete(A):
        abscissa = float(np.max(np.linalg.eigvals(np.asarray(A)).real))
        if not abscissa < 0:
            raise ValueError(
                f"solve_lyapunov: A is not stable (spectral abscissa {abscissa:.6g} >= 0); "
                "pass check=False to solve the linear equation anyway"
            )
    X = _solve_lyapunov_unchecked(A, Q, method)
    if check and not _is_concrete(A):
        X = eqx.error_if(
            X,
            ~is_stable(jax.lax.stop_gradient(A)),
            "solve_lyapunov: A is not stable (spectral abscissa >= 0); pass check=False to solve anyway",
        )
    return X


# --------------------------------------------------------------------------- Riccati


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
    A = _as_square("A", A)
    B = _as_matrix("B", B)
    Q = _as_square("Q", Q)
    R = _as_square("R", R)
    n = A.shape[0]
    if B.shape[0] != n:
        raise ValueError(f"B must have {n} rows like A {A.shape}, got shape {B.shape}")
    if Q.shape != A.shape:
        raise ValueError(f"Q must have the shape of A {A.shape}, got {Q.shape}")
    if R.shape != (B.shape[1], B.shape[1]):
        raise ValueError(f"R must be ({B.shape[1]}, {B.shape[1]}) to match B {B.shape}, got {R.shape}")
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
    if _is_concrete(A, B, Q, R):
        abscissa = float(spectral_abscissa(A_cl))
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
