"""Exact first and second derivatives of the LTR cost and of the log-trace barrier.

The Newton optimiser of `jflex._optimise` needs, at every iterate, the value,
gradient and Hessian of

    J(G) = trace(Q_t(G) L),   A_s L + L A_s^T + X0~ = 0          (eq. 21-22),
    b(G) = log trace X,       A_s X + X A_s^T + I = 0            (the margin barrier),

with A_s = A~ - B~ G C~ + shift I and Q_t(G) = Q + C~^T G^T R G C~. The
gradient of J is eq. (22c), g = 2 U^T L C~^T with U = (R G C~)^T - S B~ and
A_s^T S + S A_s + Q_t = 0.

Eigen-basis solver (the default). With A_c = V diag(lambda) V^-1 (one
eigendecomposition serves J at shift 0, the barrier at the margin and the
feasibility test), the Lyapunov equation A_s X + X A_s^T + Q = 0 is solved by

    X = V [-(V^-1 Q V^-T) / D] V^T,   D_ij = lambda_i + lambda_j + 2 shift,

and its transpose by X = V^-T [-(V^T Q V) / D] V^-1, each followed by two
steps of iterative refinement on the real residual (O(n^3) per solve instead
of the O(n^6) of a Kronecker factorisation). The derivative of the gradient
along the unit gain E_ij = e_i e_j^T (dA = -b_i c_j^T, b_i a column of B~, c_j a
row of C~) needs the tangents dL and dS of rank-two right-hand sides, whose
eigen-basis forms are outer products divided by D. Contracted with the
projections the gradient takes, the Hessian is

    H[ij, ab] = 2 (R_ai (C~ L C~^T)_jb + T1 + T2 + T1^T + T2^T)[ij, ab],
    T1[ij, ab] = sum_mn nu_ma beta_mi F_mn eta_nj gamma_nb,
    T2[ij, ab] = sum_mn nu_ma eta_mj F_mn beta_ni gamma_nb,

with F = 1 / D, beta = V^-1 B~, eta = V^-1 L C~^T, nu = V^T U, gamma = V^T C~^T
(the transpose ^T swaps (ij) and (ab)): O(n^2 p^2 q^2) work, no tangent solve.
The barrier is the same with L -> X, U -> -S_m B~ (A_s^T S_m + S_m A_s + I = 0)
and no R term. Both use the symmetry of Q, R and X0~, which `jflex.ltr_problem`
guarantees.

The pole-magnitude barrier log trace X_r of the Cayley transform of A_c / r
(`_cayley_log_trace_eig_value`) shares the same eigenvectors; its derivation is in
that function's docstring. Its fallback (and its ``solver="kron"``) is
``jax.hessian`` through `solve_lyapunov`, not a Kronecker factorisation.

Kronecker solver (the reference, and the fallback). The Kronecker form of each
operator is factored once (`jflex._linalg._kron_factor`) and shared by the
primal, adjoint and p q tangent solves

    dL_k = L_s^{-1}(dA L + L dA^T),           dS_k = L_s^{-T}(dA^T S + S dA + dQ_t),
    dg_k = 2 (R E_k C~ L C~^T + R G C~ dL_k C~^T - B~^T dS_k L C~^T - B~^T S dL_k C~^T),

with L_s^{-1}(W) the X solving A_s X + X A_s^T + W = 0 and L_s^{-T}(W) that of
A_s^T X + X A_s + W = 0. With ``solver="auto"`` the eigen-basis result is used
unless its refined residual is above `EIGEN_RESIDUAL_TOLERANCE` or the
eigenvector matrix is numerically singular (a nearly defective A_c), and the
Kronecker one otherwise (a `lax.cond`: under vmap both are computed).

Measured (CPU, one thread, paper problem (2, 2), 24 gains, n = 12): J and the
barrier with their gradients and Hessians in 0.32 ms by the eigen basis against
2.7 ms by the Kronecker factorisations; they agree to 1e-11 relative or to the
conditioning of the point (a closed-loop pair 3.5e-9 from the margin: the
barrier's trace then has a relative condition of about 1e-6 for both solvers,
checked against a 40-digit solve). The tests compare the solvers with
``jax.hessian`` through `solve_lyapunov` ("eig" and "kron" directly, "auto" through the
optimiser's model), and the switch of "auto" to the Kronecker path.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jaxtyping import Array, Complex, Float

from ._compensator import LTRProblem, closed_loop
from ._linalg import _kron_factor, _kron_solve, solve_lyapunov

SOLVERS = ("auto", "eig", "kron")

#: Relative residual above which ``solver="auto"`` falls back to the Kronecker solve.
EIGEN_RESIDUAL_TOLERANCE = 1e-10
#: Condition number of the eigenvector matrix above which ``solver="auto"`` falls back: the value
#: and gradient come from refined solves (accurate to their residual), the Hessian's contractions
#: are not refined and carry an error of about cond(V)^2 eps, 1e-2 relative at this limit.
EIGENVECTOR_CONDITION_LIMIT = 1e7


class EigenFactor(NamedTuple):
    """A = V diag(lam) V^-1, shared by every Lyapunov solve of the shifted loops A + s I."""

    A: Float[Array, "n n"]
    lam: Complex[Array, " n"]
    V: Complex[Array, "n n"]
    Vinv: Complex[Array, "n n"]


def eigen_factor(A: Float[Array, "n n"]) -> EigenFactor:
    """The eigendecomposition of A (for `_eig_solve`)."""
    lam, V = jnp.linalg.eig(A)
    return EigenFactor(A, lam, V, jnp.linalg.inv(V))


def _eig_condition(factor: EigenFactor) -> Float[Array, ""]:
    return jnp.linalg.norm(factor.V) * jnp.linalg.norm(factor.Vinv)


def _inverse_sums(factor: EigenFactor, shift) -> Complex[Array, "n n"]:
    lam = factor.lam + shift
    return 1.0 / (lam[:, None] + lam[None, :])


def _eig_solve(factor: EigenFactor, Q, *, shift=0.0, transpose=False, refine=2):
    """X with A_s X + X A_s^T + Q = 0 (A_s^T X + X A_s + Q = 0 if transpose), A_s = A + shift I.

    Returns:
        (X, relative residual max|Q + A_s X + X A_s^T| / (max|Q| + 2 max|A_s| max|X|)).
    """
    A, _, V, W = factor
    F = _inverse_sums(factor, shift)
    As = A + shift * jnp.eye(A.shape[0], dtype=A.dtype)
    if transpose:
        As = As.T

        def once(Q):
            return (W.T @ (-(V.T @ Q @ V) * F) @ W).real
    else:

        def once(Q):
            return (V @ (-(W @ Q @ W.T) * F) @ V.T).real

    def residual(X):
        return Q + As @ X + X @ As.T

    X = once(Q)
    for _ in range(refine):
        X = X + once(residual(X))
    scale = jnp.max(jnp.abs(Q)) + 2 * jnp.max(jnp.abs(As)) * jnp.max(jnp.abs(X))
    return X, jnp.max(jnp.abs(residual(X))) / scale


def _pair_hessian(beta, eta, nu, gamma, F):
    """2 (T1 + T2 + T1^T + T2^T) of the module docstring, as a (p q, p q) matrix."""
    p, q = beta.shape[1], gamma.shape[1]
    T1 = jnp.einsum("mai,mn,njb->ijab", nu[:, :, None] * beta[:, None, :], F, eta[:, :, None] * gamma[:, None, :])
    T2 = jnp.einsum("maj,mn,nib->ijab", nu[:, :, None] * eta[:, None, :], F, beta[:, :, None] * gamma[:, None, :])
    T = (T1 + T2).real.reshape(p * q, p * q)
    return 2.0 * (T + T.T)


def cayley_transform(A: Float[Array, "n n"], radius) -> Float[Array, "n n"]:
    """(M - I)^-1 (M + I), M = A / radius: Hurwitz iff every eigenvalue of A lies inside |lambda| < radius."""
    M = A / radius
    eye = jnp.eye(A.shape[0], dtype=A.dtype)
    return jnp.linalg.solve(M - eye, M + eye)


# --------------------------------------------------------------------------- eigen basis


def _cost_eig_value(problem: LTRProblem, G, factor: EigenFactor, shift):
    """(J, relative residual, what `_cost_eig_derivatives` reuses): one solve, for L."""
    RGC = problem.R @ G @ problem.C_aug
    Qt = problem.Q + problem.C_aug.T @ G.T @ RGC
    L, rL = _eig_solve(factor, problem.X0, shift=shift)
    return jnp.trace(Qt @ L), rL, (RGC, Qt, L)


def _cost_eig_derivatives(problem: LTRProblem, G, factor: EigenFactor, shift, aux):
    """((gradient, Hessian) of J, relative residual of the adjoint solve S)."""
    B, C, R = problem.B_aug, problem.C_aug, problem.R
    p, q = G.shape
    RGC, Qt, L = aux
    S, rS = _eig_solve(factor, Qt, shift=shift, transpose=True)
    U = RGC.T - S @ B
    LCt = L @ C.T
    V, W = factor.V, factor.Vinv
    H = _pair_hessian(W @ B, W @ LCt, V.T @ U, V.T @ C.T, _inverse_sums(factor, shift))
    H = H + 2.0 * jnp.einsum("ai,jb->ijab", R, C @ LCt).reshape(p * q, p * q)
    return (2.0 * U.T @ LCt, 0.5 * (H + H.T)), rS


def _trace_derivatives(factor: EigenFactor, B, C, shift, X):
    """The gradient (p, q) and Hessian (p q, p q) of trace X along dA = -B E C, X solving
    A_s X + X A_s^T + I = 0 (before the log), with the adjoint solution S_m and its relative residual."""
    eye = jnp.eye(B.shape[0], dtype=B.dtype)
    Sm, rS = _eig_solve(factor, eye, shift=shift, transpose=True)
    XCt = X @ C.T
    U = -Sm @ B
    V, W = factor.V, factor.Vinv
    HT = _pair_hessian(W @ B, W @ XCt, V.T @ U, V.T @ C.T, _inverse_sums(factor, shift))
    return Sm, 2.0 * U.T @ XCt, HT, rS


def _log_of_trace(T, gT, HT):
    """(gradient, Hessian) of log T from T and the gradient and Hessian of T."""
    gv = gT.ravel()
    return gT / T, HT / T - jnp.outer(gv, gv) / T**2


def _log_trace_eig_value(problem: LTRProblem, G, factor: EigenFactor, shift):
    eye = jnp.eye(factor.A.shape[0], dtype=factor.A.dtype)
    X, rX = _eig_solve(factor, eye, shift=shift)
    T = jnp.trace(X)
    return jnp.log(T), rX, (X, T)


def _log_trace_eig_derivatives(problem: LTRProblem, G, factor: EigenFactor, shift, aux):
    X, T = aux
    _, gT, HT, rS = _trace_derivatives(factor, problem.B_aug, problem.C_aug, shift, X)
    return _log_of_trace(T, gT, HT), rS


def _cayley_log_trace_eig_value(problem: LTRProblem, G, factor: EigenFactor, radius):
    """log trace X_r, Cay X_r + X_r Cay^T + I = 0, Cay = (M - I)^-1 (M + I), M = A_c / radius.

    Cay = I + 2 N with N = (M - I)^-1 has the eigenvectors of A_c and the
    eigenvalues (lambda + r) / (lambda - r) (Hurwitz iff every |lambda| < r).
    Its derivative along a gain E is dCay = B^ E C^ with B^ = (2 / r) N B~ and
    C^ = C~ N, so the first-order terms are those of the margin barrier with
    B~ -> -B^, C~ -> C^; the second derivative of Cay,
    (2 / r^2)(N B~ E2 C~ N B~ E1 C~ N + (1 <-> 2)), adds to the Hessian of
    trace X_r the term (4 / r^2)(P_ja Z_bi + P_bi Z_ja), P = C^ X_r S_r N B~,
    Z = C^ B~ (S_r the adjoint solution), at the unit gains E1 = e_i e_j^T,
    E2 = e_a e_b^T (`_cayley_log_trace_eig_derivatives`).
    """
    eye = jnp.eye(factor.A.shape[0], dtype=factor.A.dtype)
    N = jnp.linalg.solve(factor.A / radius - eye, eye)
    cay = EigenFactor(eye + 2.0 * N, (factor.lam + radius) / (factor.lam - radius), factor.V, factor.Vinv)
    X, rX = _eig_solve(cay, eye)
    T = jnp.trace(X)
    return jnp.log(T), rX, (N, cay, X, T)


def _cayley_log_trace_eig_derivatives(problem: LTRProblem, G, factor: EigenFactor, radius, aux):
    B, C = problem.B_aug, problem.C_aug
    p, q = G.shape
    N, cay, X, T = aux
    C_eff = C @ N
    Sm, gT, HT, rS = _trace_derivatives(cay, -(2.0 / radius) * N @ B, C_eff, 0.0, X)
    P, Z = C_eff @ X @ Sm @ N @ B, C_eff @ B
    extra = jnp.einsum("ja,bi->ijab", P, Z) + jnp.einsum("bi,ja->ijab", P, Z)
    HT = HT + (4.0 / radius**2) * extra.reshape(p * q, p * q)
    return _log_of_trace(T, gT, 0.5 * (HT + HT.T)), rS


#: The eigen-basis terms in two phases, kind -> (value, derivatives):
#: value(problem, G, factor, parameter) -> (value, relative residual, aux);
#: derivatives(problem, G, factor, parameter, aux) -> ((gradient, Hessian), relative residual).
_EIG_TERMS = {
    "cost": (_cost_eig_value, _cost_eig_derivatives),
    "log_trace": (_log_trace_eig_value, _log_trace_eig_derivatives),
    "cayley_log_trace": (_cayley_log_trace_eig_value, _cayley_log_trace_eig_derivatives),
}


# --------------------------------------------------------------------------- Kronecker


def _unit_directions(problem: LTRProblem, G):
    """E_k (k = p q unit gains, row-major) and dA_k = -B~ E_k C~, shapes (k, p, q) and (k, n, n)."""
    p, q = G.shape
    E = jnp.eye(p * q, dtype=G.dtype).reshape(p * q, p, q)
    dA = -jnp.einsum("ai,kij,jb->kab", problem.B_aug, E, problem.C_aug)
    return E, dA


def _cost_kron(problem: LTRProblem, G, shift):
    n = problem.A_aug.shape[0]
    B, C, R = problem.B_aug, problem.C_aug, problem.R
    factor = _kron_factor(closed_loop(problem, G) + shift * jnp.eye(n))
    RGC = R @ G @ C
    Qt = problem.Q + C.T @ G.T @ RGC
    L = _kron_solve(factor, problem.X0)
    S = _kron_solve(factor, Qt, transpose=True)
    J = jnp.trace(Qt @ L)
    LCt = L @ C.T
    grad = 2.0 * (RGC @ LCt - B.T @ S @ LCt)

    E, dA = _unit_directions(problem, G)
    dAt = jnp.swapaxes(dA, -1, -2)
    dL = _kron_solve(factor, dA @ L + L @ dAt)
    RE_C = jnp.einsum("ij,kjl,lm->kim", R, E, C)
    dQt = jnp.swapaxes(RE_C, -1, -2) @ (G @ C) + (G @ C).T @ RE_C
    dS = _kron_solve(factor, dAt @ S + S @ dA + dQt, transpose=True)
    dgrad = 2.0 * (RE_C @ LCt + RGC @ dL @ C.T - B.T @ dS @ LCt - B.T @ S @ dL @ C.T)
    H = dgrad.reshape(G.size, G.size)
    return J, grad, 0.5 * (H + H.T)


def _log_trace_kron(problem: LTRProblem, G, shift):
    n = problem.A_aug.shape[0]
    B, C = problem.B_aug, problem.C_aug
    eye = jnp.eye(n)
    factor = _kron_factor(closed_loop(problem, G) + shift * eye)
    X = _kron_solve(factor, eye)
    Sm = _kron_solve(factor, eye, transpose=True)
    T = jnp.trace(X)
    XCt = X @ C.T
    gT = -2.0 * B.T @ Sm @ XCt

    _, dA = _unit_directions(problem, G)
    dAt = jnp.swapaxes(dA, -1, -2)
    dX = _kron_solve(factor, dA @ X + X @ dAt)
    dSm = _kron_solve(factor, dAt @ Sm + Sm @ dA, transpose=True)
    HT = (-2.0 * B.T @ (dSm @ XCt + Sm @ dX @ C.T)).reshape(G.size, G.size)
    return (jnp.log(T), *_log_of_trace(T, gT, 0.5 * (HT + HT.T)))


def _cayley_log_trace_kron(problem: LTRProblem, G, radius):
    """The Cayley barrier of `_cayley_log_trace_eig_value` by ``jax.hessian`` through `solve_lyapunov` (the fallback)."""
    eye = jnp.eye(problem.A_aug.shape[0], dtype=G.dtype)

    def f(G):
        return jnp.log(jnp.trace(solve_lyapunov(cayley_transform(closed_loop(problem, G), radius), eye, check=False)))

    value, grad = jax.value_and_grad(f)(G)
    H = jax.hessian(f)(G).reshape(G.size, G.size)
    return value, grad, 0.5 * (H + H.T)


# --------------------------------------------------------------------------- public


def _check_solver(solver):
    if solver not in SOLVERS:
        raise ValueError(f"solver must be one of {SOLVERS}, got {solver!r}")


_KRON_TERMS = {"cost": _cost_kron, "log_trace": _log_trace_kron, "cayley_log_trace": _cayley_log_trace_kron}


def _check_terms(terms):
    if any(kind not in _KRON_TERMS for kind, _ in terms):
        raise ValueError(f"term kinds must be 'cost', 'log_trace' or 'cayley_log_trace', got {[k for k, _ in terms]}")


def _by_kron(problem, G, terms):
    return tuple(_KRON_TERMS[kind](problem, G, parameter) for kind, parameter in terms)


class TermValues(NamedTuple):
    """The first phase of `derivatives`: the terms' values in the eigen basis, and what the second phase reuses."""

    values: tuple
    residual: Float[Array, ""]
    aux: tuple


def term_values(
    problem: LTRProblem, G: Float[Array, "p q"], terms: tuple[tuple[str, float], ...], factor: EigenFactor
) -> TermValues:
    """The values of the terms of `derivatives` at G, in the eigen basis only (no fallback).

    The first of `derivatives`' two phases: one Lyapunov solve per term (L for
    the cost, X for a barrier), no adjoint solve and no Hessian. An optimiser
    that rejects a trial point on its value alone stops here;
    `term_derivatives` completes an accepted one (and falls back to the
    Kronecker solves where the eigen basis is not accurate).

    Arguments:
        problem: the `LTRProblem`.
        G: the gain [N P_w].
        terms: as in `derivatives`.
        factor: `eigen_factor(closed_loop(problem, G))`.

    Returns:
        A `TermValues`: the values (one per term), the largest relative
        residual of their solves, and the solutions the second phase reuses.
    """
    _check_terms(terms)
    parts = [_EIG_TERMS[kind][0](problem, G, factor, parameter) for kind, parameter in terms]
    return TermValues(tuple(v for v, _, _ in parts), jnp.max(jnp.stack([r for _, r, _ in parts])),
                      tuple(aux for _, _, aux in parts))


def term_derivatives(
    problem: LTRProblem,
    G: Float[Array, "p q"],
    terms: tuple[tuple[str, float], ...],
    factor: EigenFactor,
    first: TermValues,
    *,
    solver: str = "auto",
    skip_fallback: Array | bool = False,
) -> tuple:
    """The second phase of `derivatives`: (value, gradient, Hessian) of each term from `term_values`' ``first``.

    Arguments:
        problem, G, terms, factor: those given to `term_values`.
        first: its result.
        solver: "auto" (the Kronecker solves, values included, where a residual
            of either phase exceeds `EIGEN_RESIDUAL_TOLERANCE` or the eigenvector
            matrix is numerically singular) or "eig".
        skip_fallback: as in `derivatives`.

    Returns:
        One (value, gradient of the shape of G, Hessian (p q, p q)) per term.
    """
    if solver not in ("auto", "eig"):
        raise ValueError(f"solver must be 'auto' or 'eig' here, got {solver!r}")
    parts = [_EIG_TERMS[kind][1](problem, G, factor, parameter, aux)
             for (kind, parameter), aux in zip(terms, first.aux)]
    out = tuple((v, g, H) for v, ((g, H), _) in zip(first.values, parts))
    if solver == "eig":
        return out
    residual = jnp.maximum(first.residual, jnp.max(jnp.stack([r for _, r in parts])))
    accurate = (residual <= EIGEN_RESIDUAL_TOLERANCE) & (_eig_condition(factor) <= EIGENVECTOR_CONDITION_LIMIT)
    return jax.lax.cond(accurate | skip_fallback, lambda: out, lambda: _by_kron(problem, G, terms))


def derivatives(
    problem: LTRProblem,
    G: Float[Array, "p q"],
    terms: tuple[tuple[str, float], ...],
    *,
    solver: str = "auto",
    factor: EigenFactor | None = None,
    skip_fallback: Array | bool = False,
) -> tuple:
    """Value, gradient and Hessian of several cost terms of one loop, sharing one eigendecomposition.

    Arguments:
        problem: the `LTRProblem`.
        G: the gain [N P_w].
        terms: pairs (kind, parameter): "cost" (J of the loop A_c + shift I)
            or "log_trace" (log trace X of that loop), with the shift; or
            "cayley_log_trace" (the pole-magnitude barrier, log trace X_r of the
            Cayley transform of A_c / radius), with the radius.
        solver: "auto" (eigen basis, Kronecker where the eigen basis is not
            accurate), "eig" or "kron" (see the module docstring).
        factor: `eigen_factor(closed_loop(problem, G))`, if the caller has it.
        skip_fallback: where True, "auto" returns the eigen-basis result even
            if inaccurate (for a point whose value the caller discards).

    Returns:
        One (value, gradient of the shape of G, Hessian (p q, p q)) per term.
        No stability test: for an unstable loop the numbers are those of the
        linear equations (the caller tests feasibility).
    """
    _check_solver(solver)
    _check_terms(terms)
    if solver == "kron":
        return _by_kron(problem, G, terms)
    factor = eigen_factor(closed_loop(problem, G)) if factor is None else factor
    first = term_values(problem, G, terms, factor)
    return term_derivatives(problem, G, terms, factor, first, solver=solver, skip_fallback=skip_fallback)


def cost_derivatives(
    problem: LTRProblem, G: Float[Array, "p q"], *, shift: float | Array = 0.0, solver: str = "auto"
) -> tuple[Float[Array, ""], Float[Array, "p q"], Float[Array, "k k"]]:
    """J(G), its gradient (eq. 22c) and its Hessian (k = p q, row-major vec of G), for the loop A_c + shift I.

    No stability test: for an unstable loop the numbers are those of the linear
    equations (the caller tests feasibility, as `ltr_cost(check=False)`).

    Arguments:
        problem: the `LTRProblem`.
        G: the gain [N P_w].
        shift: prescribed degree of stability delta (0: the paper's cost).
        solver: "auto", "eig" or "kron" (see `derivatives`).

    Returns:
        (J, grad J of the shape of G, Hessian of shape (p q, p q)).
    """
    return derivatives(problem, G, (("cost", shift),), solver=solver)[0]


def log_trace_derivatives(
    problem: LTRProblem, G: Float[Array, "p q"], *, shift: float | Array = 0.0, solver: str = "auto"
) -> tuple[Float[Array, ""], Float[Array, "p q"], Float[Array, "k k"]]:
    """b(G) = log trace X, (A_c + shift I) X + X (.)^T + I = 0, its gradient and Hessian.

    With shift = margin this is the interior-point barrier of the constraint
    alpha(A_c) <= -margin; with shift = -c the stabilising start's function of
    the bound c. No stability test (the caller tests feasibility).

    Arguments:
        problem: the `LTRProblem`.
        G: the gain [N P_w].
        shift: the shift of the loop.
        solver: "auto", "eig" or "kron" (see `derivatives`).

    Returns:
        (b, grad b of the shape of G, Hessian of shape (p q, p q)).
    """
    return derivatives(problem, G, (("log_trace", shift),), solver=solver)[0]
