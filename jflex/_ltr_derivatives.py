"""Exact first and second derivatives of the LTR cost and of the log-trace barrier.

The Newton optimiser of `jflex._optimise` needs, at every iterate, the value,
gradient and Hessian of

    J(G) = trace(Q_t(G) L),   A_s L + L A_s^T + X0~ = 0          (eq. 21-22),
    b(G) = log trace X,       A_s X + X A_s^T + I = 0            (the margin barrier),

with A_s = A~ - B~ G C~ + shift I and Q_t(G) = Q + C~^T G^T R G C~.
``jax.hessian`` through `jflex.solve_lyapunov` gets them exactly, but
refactors the Kronecker form of every Lyapunov operator for every solve of the
forward, adjoint and tangent passes. Here each operator A_s is factored once
and its LU factors are shared by the primal solve, the adjoint (transposed)
solve and the p q tangent solves of each (one matrix right-hand side): two
factorisations for J and b together instead of about eight.

Directional derivatives along the unit gain directions E_k (dA = -B~ E_k C~),
with L_s^{-1}(W) the X solving A_s X + X A_s^T + W = 0 and L_s^{-T}(W) the X
solving A_s^T X + X A_s + W = 0:

    dL_k = L_s^{-1}(dA L + L dA^T),           dS_k = L_s^{-T}(dA^T S + S dA + dQ_t),
    dg_k = 2 (R E_k C~ L C~^T + R G C~ dL_k C~^T - B~^T dS_k L C~^T - B~^T S dL_k C~^T),

the derivative of the gradient of eq. (22c), g = 2 (R G C~ L C~^T - B~^T S L C~^T),
and likewise for the barrier. The formulas use the symmetry of Q, R and X0~
(hence of L and S), which `jflex.ltr_problem` guarantees. The tests compare all three outputs with
``jax.hessian`` through `solve_lyapunov`.
"""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, Float

from ._compensator import LTRProblem, closed_loop
from ._linalg import _kron_factor, _kron_solve


def _unit_directions(problem: LTRProblem, G):
    """E_k (k = p q unit gains, row-major) and dA_k = -B~ E_k C~, shapes (k, p, q) and (k, n, n)."""
    p, q = G.shape
    E = jnp.eye(p * q, dtype=G.dtype).reshape(p * q, p, q)
    dA = -jnp.einsum("ai,kij,jb->kab", problem.B_aug, E, problem.C_aug)
    return E, dA


def cost_derivatives(
    problem: LTRProblem, G: Float[Array, "p q"], *, shift: float | Array = 0.0
) -> tuple[Float[Array, ""], Float[Array, "p q"], Float[Array, "k k"]]:
    """J(G), its gradient (eq. 22c) and its Hessian (k = p q, row-major vec of G), for the loop A_c + shift I.

    No stability test: for an unstable loop the numbers are those of the linear
    equations (the caller tests feasibility, as `ltr_cost(check=False)`).

    Arguments:
        problem: the `LTRProblem`.
        G: the gain [N P_w].
        shift: prescribed degree of stability delta (0: the paper's cost).

    Returns:
        (J, grad J of the shape of G, Hessian of shape (p q, p q)).
    """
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


def log_trace_derivatives(
    problem: LTRProblem, G: Float[Array, "p q"], *, shift: float | Array = 0.0
) -> tuple[Float[Array, ""], Float[Array, "p q"], Float[Array, "k k"]]:
    """b(G) = log trace X, (A_c + shift I) X + X (.)^T + I = 0, its gradient and Hessian.

    With shift = margin this is the interior-point barrier of the constraint
    alpha(A_c) <= -margin; with shift = -c the stabilising start's function of
    the bound c. No stability test (the caller tests feasibility).

    Arguments:
        problem: the `LTRProblem`.
        G: the gain [N P_w].
        shift: the shift of the loop.

    Returns:
        (b, grad b of the shape of G, Hessian of shape (p q, p q)).
    """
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
    HT = 0.5 * (HT + HT.T)
    gv = gT.ravel()
    return jnp.log(T), gT / T, HT / T - jnp.outer(gv, gv) / T**2
