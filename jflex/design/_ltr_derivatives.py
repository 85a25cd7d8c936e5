"""Exact first and second derivatives of the LTR cost and of the log-trace barrier.

The Newton optimiser of `jflex.design` needs, at every iterate, the value,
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

and its transpose by X = V^-T [-(V^T Q V) / D] V^-1, each followed by up to two
steps of iterative refinement on the real residual, until the relative residual
is at rounding level (O(n^3) per solve instead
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
(`_cayley_system`) shares the same eigenvectors; its derivation is in
that function's docstring. Its fallback (and its ``solver="kron"``) is
``jax.hessian`` through `solve_lyapunov`, not a Kronecker factorisation.

Kronecker solver (the reference, and the fallback). The Kronecker form of each
operator is factored once (`jflex.linalg.kron_factor`) and shared by the
primal, adjoint and p q tangent solves

    dL_k = L_s^{-1}(dA L + L dA^T),           dS_k = L_s^{-T}(dA^T S + S dA + dQ_t),
    dg_k = 2 (R E_k C~ L C~^T + R G C~ dL_k C~^T - B~^T dS_k L C~^T - B~^T S dL_k C~^T),

with L_s^{-1}(W) the X solving A_s X + X A_s^T + W = 0 and L_s^{-T}(W) that of
A_s^T X + X A_s + W = 0. With ``solver="auto"`` the eigen-basis result is used
unless its refined residual is above `EIGEN_RESIDUAL_TOLERANCE` or the
eigenvector matrix is numerically singular (a nearly defective A_c), and the
Kronecker one otherwise (a `lax.cond`: under vmap both are computed). A compiled loop that must stay
small takes the eigen-basis result and its accuracy flag (`eigen_term_derivatives`) and leaves
`kron_derivatives` to a program of its own (`jflex.design.BarrierNewton`'s ``host_fallback``).

The terms of one loop share the eigenvectors, so their equations are solved in
one stacked pass (`eig_solve_stacked`: the primal equations of every term at
once, then the adjoint ones) and their pair Hessians in one batched
contraction. The eigen-basis and Kronecker solvers agree to rounding or to the
conditioning of the point (near the margin the barrier's trace is itself
ill-conditioned for both). The tests compare the solvers with
``jax.hessian`` through `solve_lyapunov` ("eig" and "kron" directly, "auto" through the
optimiser's model), and the switch of "auto" to the Kronecker path.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Complex, Float

from ..linalg import kron_factor, kron_solve, solve_lyapunov
from ._ltr import LTRProblem, closed_loop

SOLVERS = ("auto", "eig", "kron")

#: Relative residual above which ``solver="auto"`` falls back to the Kronecker solve.
EIGEN_RESIDUAL_TOLERANCE = 1e-10
#: Relative residual at which the iterative refinement of an eigen-basis solve stops: a few roundings of
#: the residual's own computation, below which a refinement step cannot improve X.
REFINEMENT_TOLERANCE = 4 * float(jnp.finfo(jnp.float64).eps)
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
    """The eigendecomposition of A (for `eig_solve_stacked`)."""
    lam, V = jnp.linalg.eig(A)
    return EigenFactor(A, lam, V, jnp.linalg.inv(V))


def eigenvector_condition(factor: EigenFactor) -> Float[Array, ""]:
    """|V|_F |V^-1|_F of an `EigenFactor`: above `EIGENVECTOR_CONDITION_LIMIT` "auto" uses the Kronecker solves."""
    return jnp.linalg.norm(factor.V) * jnp.linalg.norm(factor.Vinv)


def _inverse_sums(lam: Complex[Array, "*k n"]) -> Complex[Array, "*k n n"]:
    """F_ij = 1 / (lambda_i + lambda_j), over a leading stack of eigenvalue vectors."""
    return 1.0 / (lam[..., :, None] + lam[..., None, :])


def eig_solve_stacked(V, W, Q, lam, A, *, transpose=False, refine=2):
    """X_k with A_k X_k + X_k A_k^T + Q_k = 0 (A_k^T X_k + X_k A_k + Q_k = 0 if transpose), for a stack k.

    Every A_k = V diag(lam_k) V^-1 shares the eigenvectors V (W = V^-1): the
    terms of one loop (J, the margin barrier, the Cayley barrier) are solved in
    one pass of stacked products instead of one pass per term (the ops at n = 12
    cost mostly their dispatch, so the stack costs about as much as one term).

    Arguments:
        V, W: (n, n) the shared eigenvectors and their inverse.
        Q: (k, n, n) right-hand sides.
        lam: (k, n) the eigenvalues of each A_k.
        A: (k, n, n) the A_k (for the refinement's real residual).
        transpose: solve the transposed equations.
        refine: at most this many steps of iterative refinement on the real
            residual, stopped once the relative residual (of the whole stack) is at
            most `REFINEMENT_TOLERANCE` (at the points of the paper problem the
            unrefined solve is already there: 1e-17 to 4e-16).

    Returns:
        (X (k, n, n), the largest relative residual
        max|Q_k + A_k X_k + X_k A_k^T| / (max|Q_k| + 2 max|A_k| max|X_k|) over k,
        F (k, n, n) = `_inverse_sums(lam)`).
    """
    F = _inverse_sums(lam)
    if transpose:
        A = jnp.swapaxes(A, -1, -2)

        def once(R):
            return jnp.einsum("ji,kjl,lm->kim", W, -jnp.einsum("ji,kjl,lm->kim", V, R, V) * F, W).real
    else:

        def once(R):
            return jnp.einsum("ij,kjl,ml->kim", V, -jnp.einsum("ij,kjl,ml->kim", W, R, W) * F, V).real

    def peak(M):
        return jnp.max(jnp.abs(M), axis=(-2, -1))

    def refined(X):
        R = Q + A @ X + X @ jnp.swapaxes(A, -1, -2)
        return X, R, jnp.max(peak(R) / (peak(Q) + 2 * peak(A) * peak(X)))

    def step(carry):
        X, R, _, k = carry
        return *refined(X + once(R)), k + 1

    X, _, relative, _ = jax.lax.while_loop(lambda c: (c[3] < refine) & (c[2] > REFINEMENT_TOLERANCE), step,
                                           (*refined(once(Q)), 0))
    return X, relative, F


def shifted_factor(factor: EigenFactor, shift):
    """The eigenvalues and the matrix of A + shift I, for `eig_solve_stacked` (same eigenvectors)."""
    return factor.lam + shift, factor.A + shift * jnp.eye(factor.A.shape[0], dtype=factor.A.dtype)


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


class _EigTerm(NamedTuple):
    """One kind of term, trace(Q_t X) or log trace X with A_t X + X A_t^T + Q = 0, in the eigen basis.

    Every A_t has the closed loop's eigenvectors, and its first-order change
    along a unit gain E is dA_t = -B_t E C_t. The callables:

    - ``system(problem, G, factor, parameter) -> (prep, Q, lam_t, A_t)``: the
      primal equation (what the term's other callables reuse in ``prep``);
    - ``value(prep, X) -> value``;
    - ``adjoint(problem, prep) -> Q_s``: the right-hand side of the adjoint
      equation A_t^T S + S A_t + Q_s = 0;
    - ``tangent(problem, prep, S) -> (B_t, C_t, U)``: U = (R G C~)^T - S B~ for
      J (eq. 22c), -S B_t for a barrier; the gradient of the trace is then
      2 U^T X C_t^T;
    - ``finish(problem, prep, X, S, gradient, Hessian) -> (gradient, Hessian)``:
      the term's own parts added to those of the trace (the R term of J, the
      log, the Cayley transform's second derivative).
    """

    system: Any
    value: Any
    adjoint: Any
    tangent: Any
    finish: Any


def _cost_system(problem: LTRProblem, G, factor: EigenFactor, shift):
    RGC = problem.R @ G @ problem.C_aug
    Qt = problem.Q + problem.C_aug.T @ G.T @ RGC
    return (RGC, Qt), problem.X0, *shifted_factor(factor, shift)


def _cost_tangent(problem: LTRProblem, prep, S):
    RGC, _ = prep
    return problem.B_aug, problem.C_aug, RGC.T - S @ problem.B_aug


def _cost_finish(problem: LTRProblem, prep, X, S, g, H):
    p, q = problem.R.shape[0], problem.C_aug.shape[0]
    H = H + 2.0 * jnp.einsum("ai,jb->ijab", problem.R, problem.C_aug @ X @ problem.C_aug.T).reshape(p * q, p * q)
    return g, 0.5 * (H + H.T)


def _log_of_trace(T, gT, HT):
    """(gradient, Hessian) of log T from T and the gradient and Hessian of T."""
    gv = gT.ravel()
    return gT / T, HT / T - jnp.outer(gv, gv) / T**2


def _eye_like(A):
    return jnp.eye(A.shape[-1], dtype=A.dtype)


def _log_trace_system(problem: LTRProblem, G, factor: EigenFactor, shift):
    return None, _eye_like(factor.A), *shifted_factor(factor, shift)


def _log_trace_tangent(problem: LTRProblem, prep, S):
    return problem.B_aug, problem.C_aug, -S @ problem.B_aug


def _log_trace_finish(problem: LTRProblem, prep, X, S, g, H):
    return _log_of_trace(jnp.trace(X), g, H)


def _cayley_system(problem: LTRProblem, G, factor: EigenFactor, radius):
    """log trace X_r, Cay X_r + X_r Cay^T + I = 0, Cay = (M - I)^-1 (M + I), M = A_c / radius.

    Cay = I + 2 N with N = (M - I)^-1 has the eigenvectors of A_c and the
    eigenvalues (lambda + r) / (lambda - r) (Hurwitz iff every |lambda| < r).
    Its derivative along a gain E is dCay = B^ E C^ with B^ = (2 / r) N B~ and
    C^ = C~ N, so the first-order terms are those of the margin barrier with
    B~ -> -B^, C~ -> C^; the second derivative of Cay,
    (2 / r^2)(N B~ E2 C~ N B~ E1 C~ N + (1 <-> 2)), adds to the Hessian of
    trace X_r the term (4 / r^2)(P_ja Z_bi + P_bi Z_ja), P = C^ X_r S_r N B~,
    Z = C^ B~ (S_r the adjoint solution), at the unit gains E1 = e_i e_j^T,
    E2 = e_a e_b^T (`_cayley_finish`).
    """
    eye = _eye_like(factor.A)
    N = jnp.linalg.solve(factor.A / radius - eye, eye)
    prep = (N @ problem.B_aug, problem.C_aug @ N, radius)
    return prep, eye, (factor.lam + radius) / (factor.lam - radius), eye + 2.0 * N


def _cayley_tangent(problem: LTRProblem, prep, S):
    NB, CN, radius = prep
    B_t = -(2.0 / radius) * NB
    return B_t, CN, -S @ B_t


def _cayley_finish(problem: LTRProblem, prep, X, S, g, H):
    NB, CN, radius = prep
    p, q = problem.B_aug.shape[1], problem.C_aug.shape[0]
    P, Z = CN @ X @ S @ NB, CN @ problem.B_aug
    extra = jnp.einsum("ja,bi->ijab", P, Z) + jnp.einsum("bi,ja->ijab", P, Z)
    H = H + (4.0 / radius**2) * extra.reshape(p * q, p * q)
    return _log_of_trace(jnp.trace(X), g, 0.5 * (H + H.T))


def _cost_adjoint(problem, prep):
    return prep[1]


def _log_trace_value(prep, X):
    return jnp.log(jnp.trace(X))


def _identity_adjoint(problem, prep):
    return _eye_like(problem.A_aug)


#: The eigen-basis terms, kind -> `_EigTerm`.
_EIG_TERMS = {
    "cost": _EigTerm(_cost_system, lambda prep, X: jnp.trace(prep[1] @ X), _cost_adjoint, _cost_tangent,
                     _cost_finish),
    "log_trace": _EigTerm(_log_trace_system, _log_trace_value, _identity_adjoint, _log_trace_tangent,
                          _log_trace_finish),
    "cayley_log_trace": _EigTerm(_cayley_system, _log_trace_value, _identity_adjoint, _cayley_tangent,
                                 _cayley_finish),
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
    factor = kron_factor(closed_loop(problem, G) + shift * jnp.eye(n))
    RGC = R @ G @ C
    Qt = problem.Q + C.T @ G.T @ RGC
    L = kron_solve(factor, problem.X0)
    S = kron_solve(factor, Qt, transpose=True)
    J = jnp.trace(Qt @ L)
    LCt = L @ C.T
    grad = 2.0 * (RGC @ LCt - B.T @ S @ LCt)

    E, dA = _unit_directions(problem, G)
    dAt = jnp.swapaxes(dA, -1, -2)
    dL = kron_solve(factor, dA @ L + L @ dAt)
    RE_C = jnp.einsum("ij,kjl,lm->kim", R, E, C)
    dQt = jnp.swapaxes(RE_C, -1, -2) @ (G @ C) + (G @ C).T @ RE_C
    dS = kron_solve(factor, dAt @ S + S @ dA + dQt, transpose=True)
    dgrad = 2.0 * (RE_C @ LCt + RGC @ dL @ C.T - B.T @ dS @ LCt - B.T @ S @ dL @ C.T)
    H = dgrad.reshape(G.size, G.size)
    return J, grad, 0.5 * (H + H.T)


def _log_trace_kron(problem: LTRProblem, G, shift):
    n = problem.A_aug.shape[0]
    B, C = problem.B_aug, problem.C_aug
    eye = jnp.eye(n)
    factor = kron_factor(closed_loop(problem, G) + shift * eye)
    X = kron_solve(factor, eye)
    Sm = kron_solve(factor, eye, transpose=True)
    T = jnp.trace(X)
    XCt = X @ C.T
    gT = -2.0 * B.T @ Sm @ XCt

    _, dA = _unit_directions(problem, G)
    dAt = jnp.swapaxes(dA, -1, -2)
    dX = kron_solve(factor, dA @ X + X @ dAt)
    dSm = kron_solve(factor, dAt @ Sm + Sm @ dA, transpose=True)
    HT = (-2.0 * B.T @ (dSm @ XCt + Sm @ dX @ C.T)).reshape(G.size, G.size)
    return (jnp.log(T), *_log_of_trace(T, gT, 0.5 * (HT + HT.T)))


def _cayley_log_trace_kron(problem: LTRProblem, G, radius):
    """The Cayley barrier of `_cayley_system` by ``jax.hessian`` through `solve_lyapunov` (the fallback)."""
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
    systems = [_EIG_TERMS[kind].system(problem, G, factor, parameter) for kind, parameter in terms]
    preps = tuple(s[0] for s in systems)
    Q, lam, A_t = (jnp.stack([s[i] for s in systems]) for i in (1, 2, 3))
    X, residual, F = eig_solve_stacked(factor.V, factor.Vinv, Q, lam, A_t)
    values = tuple(_EIG_TERMS[kind].value(prep, X[k]) for k, ((kind, _), prep) in enumerate(zip(terms, preps)))
    return TermValues(values, residual, (preps, X, F, lam, A_t))


def eigen_term_derivatives(
    problem: LTRProblem,
    G: Float[Array, "p q"],
    terms: tuple[tuple[str, float], ...],
    factor: EigenFactor,
    first: TermValues,
) -> tuple[tuple, Array]:
    """The second phase of `derivatives` in the eigen basis only, and whether that basis was accurate.

    Arguments:
        problem, G, terms, factor: those given to `term_values`.
        first: its result.

    Returns:
        (one (value, gradient of the shape of G, Hessian (p q, p q)) per term, accurate): ``accurate`` is
        False where a residual of either phase exceeds `EIGEN_RESIDUAL_TOLERANCE` or the eigenvector matrix
        is numerically singular, where "auto" takes `kron_derivatives` instead. A compiled loop that must
        stay small leaves that fallback to its caller (see `jflex.design.BarrierNewton`'s ``host_fallback``).
    """
    preps, X, F, lam, A_t = first.aux
    kinds = [_EIG_TERMS[kind] for kind, _ in terms]
    V, W = factor.V, factor.Vinv
    Q_s = jnp.stack([t.adjoint(problem, prep) for t, prep in zip(kinds, preps)])
    S, residual_S, _ = eig_solve_stacked(V, W, Q_s, lam, A_t, transpose=True)
    tangents = [t.tangent(problem, prep, S[k]) for k, (t, prep) in enumerate(zip(kinds, preps))]
    B_t, C_t, U = (jnp.stack([tg[i] for tg in tangents]) for i in range(3))
    XCt = X @ jnp.swapaxes(C_t, -1, -2)
    g = 2.0 * jnp.einsum("kni,knj->kij", U, XCt)
    H = jax.vmap(_pair_hessian)(jnp.einsum("ij,kjl->kil", W, B_t), jnp.einsum("ij,kjl->kil", W, XCt),
                                jnp.einsum("ji,kjl->kil", V, U), jnp.einsum("ji,klj->kil", V, C_t), F)
    out = tuple((first.values[k], *t.finish(problem, preps[k], X[k], S[k], g[k], H[k]))
                for k, t in enumerate(kinds))
    residual = jnp.maximum(first.residual, residual_S)
    accurate = (residual <= EIGEN_RESIDUAL_TOLERANCE) & (eigenvector_condition(factor) <= EIGENVECTOR_CONDITION_LIMIT)
    return out, accurate


def kron_derivatives(problem: LTRProblem, G: Float[Array, "p q"], terms: tuple[tuple[str, float], ...]) -> tuple:
    """The terms of `derivatives` by the Kronecker solves (``solver="kron"``, the fallback of "auto").

    Arguments:
        problem, G, terms: as in `derivatives`.

    Returns:
        One (value, gradient of the shape of G, Hessian (p q, p q)) per term.
    """
    _check_terms(terms)
    return tuple(_KRON_TERMS[kind](problem, G, parameter) for kind, parameter in terms)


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
        solver: "auto" (`kron_derivatives`, values included, where `eigen_term_derivatives` says the eigen
            basis is not accurate) or "eig".
        skip_fallback: as in `derivatives`.

    Returns:
        One (value, gradient of the shape of G, Hessian (p q, p q)) per term.
    """
    if solver not in ("auto", "eig"):
        raise ValueError(f"solver must be 'auto' or 'eig' here, got {solver!r}")
    out, accurate = eigen_term_derivatives(problem, G, terms, factor, first)
    if solver == "eig":
        return out
    return jax.lax.cond(accurate | skip_fallback, lambda: out, lambda: kron_derivatives(problem, G, terms))


@eqx.filter_jit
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

    Compiled (``equinox.filter_jit``; the kinds, solver and Python-float
    parameters static): called eagerly, its refinement loop and fallback
    conditional would otherwise be traced and compiled again at every call.
    """
    _check_solver(solver)
    _check_terms(terms)
    if solver == "kron":
        return kron_derivatives(problem, G, terms)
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
