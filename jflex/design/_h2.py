"""Fixed-order H2 output feedback for any plant in LFT form (`jflex.design.Plant`).

A controller of order k,

    dx_K/dt = A_K x_K + B_K y,    u = C_K x_K + D_K y,

closes the loop around the plant; with the augmented state (x, x_K) it is the static output feedback
(u, dx_K/dt) = K (y, x_K), K = [[D_K, C_K], [B_K, A_K]], of the augmented plant

    A~ = [[A, 0], [0, 0]],  B~ = [[B2, 0], [0, I]],  C~ = [[C2, 0], [0, I]],
    B1~ = [B1; 0],  C1~ = [C1, 0],  D12~ = [D12, 0],  D21~ = [D21; 0].

In the sign convention of the paper's compensator problem (`jflex.design.LTRProblem`), G = -K, the
closed loop is A_c = A~ - B~ G C~, its disturbance input N = B1~ - B~ G D21~, its performance output
M = C1~ - D12~ G C~ and its feedthrough D_c = D11 + D12 D_K D21. The squared H2 norm of w -> z is

    J(G) = trace(M^T M L),   A_c L + L A_c^T + N N^T = 0,

finite iff A_c is stable and D_c = 0, with the gradient

    dJ/dG = -2 (D12~^T M L C~^T + B~^T S L C~^T + B~^T S N D21~^T),   A_c^T S + S A_c + M^T M = 0,

and the Hessian from the tangent solves of both Lyapunov equations (`h2_derivatives`). The paper's LTR
cost is this problem with B1~ = [B; 0], D21~ = 0, C1~ = [K*, -H0; 0] and D12~ = [0; sqrt(rho) I]
(`h2_problem_from_ltr`): one problem, one solver stack (`jflex.design.BarrierNewton` under the spectral
constraints of `jflex.design.SpectralConstraints`).

The free gains are an affine set: vec G = g0 + E theta, E with orthonormal columns (a structure mask,
the observer canonical form of the paper, and the feedthrough constraint D_c = 0 are all of this form).
The solvers run on theta.
"""

from __future__ import annotations

import dataclasses
import functools
import time
import warnings
from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ..linalg import kron_factor, kron_solve, solve_lyapunov
from ..validation import check_option
from ._barrier_newton import BarrierNewton, barrier_newton_host, mu_free_model, sum_models, terms_model
from ._constraints import SpectralConstraints
from ._ltr import LTRProblem, closed_loop
from ._ltr_derivatives import derivatives, eigen_factor
from ._optimise import kkt_from_gradients
from ._plant import Plant
from ._solution import RESULTS, ZERO_NOTE, Design, cost_confirmed, verdict
from ._starts import shift_continuation, shift_stage_options


# --------------------------------------------------------------------------- structure


class ControllerStructure(eqx.Module):
    """Which entries of K = [[D_K, C_K], [B_K, A_K]] are free, and the values of the others.

    Attributes:
        order: the controller order k >= 0 (0: static output feedback u = D_K y).
        n_u, n_y: the plant's numbers of controls and measurements.
        free: a boolean mask of shape (n_u + k, n_y + k), as a tuple of tuples (static).
        fixed: the values of K at the entries that are not free, shape (n_u + k, n_y + k).

    Use `ControllerStructure.full` (every entry free), `ControllerStructure.observer_canonical` (the
    paper's eq. 17-19) or give a mask.
    """

    order: int = eqx.field(static=True)
    n_u: int = eqx.field(static=True)
    n_y: int = eqx.field(static=True)
    free: tuple = eqx.field(static=True)
    fixed: Float[Array, "a b"]

    def __init__(self, order: int, n_u: int, n_y: int, free=None, fixed=None):
        for label, v, low in (("order", order, 0), ("n_u", n_u, 1), ("n_y", n_y, 1)):
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < low:
                raise ValueError(f"ControllerStructure: {label} must be an integer >= {low}, got {v!r}")
        shape = (n_u + order, n_y + order)
        mask = np.ones(shape, dtype=bool) if free is None else np.asarray(free, dtype=bool)
        if mask.shape != shape:
            raise ValueError(f"ControllerStructure: free must have shape {shape} ((n_u + k, n_y + k)), got "
                             f"{mask.shape}")
        if not mask.any():
            raise ValueError("ControllerStructure: no free entry")
        values = np.zeros(shape) if fixed is None else np.asarray(fixed, dtype=float)
        if values.shape != shape or not np.all(np.isfinite(values)):
            raise ValueError(f"ControllerStructure: fixed must be a finite array of shape {shape}")
        self.order, self.n_u, self.n_y = int(order), int(n_u), int(n_y)
        self.free = tuple(tuple(bool(b) for b in row) for row in mask)
        self.fixed = jnp.asarray(np.where(mask, 0.0, values))

    @classmethod
    def full(cls, n_u: int, n_y: int, order: int = 0) -> "ControllerStructure":
        """Every entry of (A_K, B_K, C_K, D_K) free."""
        return cls(order, n_u, n_y)

    @classmethod
    def observer_canonical(cls, obs_indices: tuple[int, ...], n_y: int) -> "ControllerStructure":
        """The paper's compensator (eq. 17-19) in this form: D_K = 0, C_K = -H0, B_K = -N free,
        A_K = P0 - P_w H0 (the columns of A_K that H0 selects free, the others those of P0).

        Arguments:
            obs_indices: the observability indices (l_1, ..., l_m), m = n_u, order = sum l_i.
            n_y: the number of measurements.
        """
        from ._ltr import CompensatorStructure

        cs = CompensatorStructure(tuple(obs_indices))
        m, k = cs.n_inputs, cs.order
        H0, P0 = np.asarray(cs.H0()), np.asarray(cs.P0())
        free = np.zeros((m + k, n_y + k), dtype=bool)
        fixed = np.zeros((m + k, n_y + k))
        fixed[:m, n_y:] = -H0
        free[m:, :n_y] = True
        selected = H0.any(axis=0)
        free[m:, n_y:][:, selected] = True
        fixed[m:, n_y:] = np.where(selected[None, :], 0.0, P0)
        return cls(k, m, n_y, free, fixed)

    @property
    def shape(self) -> tuple[int, int]:
        """The shape (n_u + k, n_y + k) of K."""
        return self.n_u + self.order, self.n_y + self.order

    def split(self, K, xp=jnp) -> tuple[Array, Array, Array, Array]:
        """(A_K, B_K, C_K, D_K) of K = [[D_K, C_K], [B_K, A_K]] (empty A_K, B_K, C_K for k = 0); ``xp=numpy``
        splits a numpy K on the host."""
        K = xp.asarray(K)
        m, r = self.n_u, self.n_y
        return K[m:, r:], K[m:, :r], K[:m, r:], K[:m, :r]


# --------------------------------------------------------------------------- problem


class H2Problem(eqx.Module):
    """The fixed-order H2 problem of one plant and one controller structure (module docstring).

    Attributes:
        A_aug, B_aug, C_aug: A~, B~, C~ (the closed loop is A~ - B~ G C~, G = -K).
        B1_aug, D21_aug, C1_aug, D12_aug: B1~, D21~, C1~, D12~.
        basis: E, (p q, n_theta), orthonormal columns: vec G = offset + E theta (row-major vec).
        offset: g0, (p q,).
        plant: the `Plant` (None for a problem made from an `LTRProblem`).
        structure: the `ControllerStructure` (None for a problem made from an `LTRProblem`).
    """

    A_aug: Float[Array, "n n"]
    B_aug: Float[Array, "n p"]
    C_aug: Float[Array, "q n"]
    B1_aug: Float[Array, "n w"]
    D21_aug: Float[Array, "q w"]
    C1_aug: Float[Array, "z n"]
    D12_aug: Float[Array, "z p"]
    basis: Float[Array, "pq t"]
    offset: Float[Array, " pq"]
    plant: Plant | None = None
    structure: ControllerStructure | None = None

    @property
    def n_gains(self) -> tuple[int, int]:
        """The shape (p, q) of G."""
        return self.B_aug.shape[1], self.C_aug.shape[0]

    @property
    def n_parameters(self) -> int:
        """The number of free parameters theta."""
        return self.basis.shape[1]

    def gain(self, theta: Float[Array, " t"]) -> Float[Array, "p q"]:
        """G(theta) = reshape(g0 + E theta) (G = -K)."""
        return (self.offset + self.basis @ theta).reshape(self.n_gains)

    def parameters(self, G: Float[Array, "p q"]) -> Float[Array, " t"]:
        """theta = E^T (vec G - g0): the parameters of G (its projection on the affine set)."""
        return self.basis.T @ (jnp.asarray(G).ravel() - self.offset)


def _null_space(M: np.ndarray, tol: float = 1e-10) -> np.ndarray:
    """An orthonormal basis of the null space of M (columns), by the SVD."""
    if M.size == 0:
        return np.eye(M.shape[1])
    _, s, Vt = np.linalg.svd(M)
    rank = int(np.sum(s > tol * max(1.0, s[0] if s.size else 0.0)))
    return Vt[rank:].T


def h2_problem(plant: Plant, order: int = 0, *, structure: ControllerStructure | None = None) -> H2Problem:
    """The H2 problem of ``plant`` for a controller of ``order`` (or of the given ``structure``).

    The feedthrough D_c = D11 + D12 D_K D21 must vanish for the H2 norm to be finite: where D12 and D21
    are both non-zero this is a linear constraint on D_K, built into the parameters (E theta spans
    only gains that meet it).

    Arguments:
        plant: the `Plant`.
        order: the controller order k >= 0 (ignored if ``structure`` is given).
        structure: a `ControllerStructure` (default: every entry free).

    Returns:
        The `H2Problem`.

    Raises:
        ValueError: a structure that does not fit the plant, or one for which D_c = 0 has no solution (the
            H2 norm is infinite for every controller of that structure: the message says so).
    """
    if not isinstance(plant, Plant):
        raise ValueError(f"h2_problem needs a jflex.Plant, got {type(plant).__name__}")
    d = plant.dimensions
    if structure is None:
        order = check_option("order", order, lower=0, upper=max(d["n_x"], 1), integer=True)
        structure = ControllerStructure.full(d["n_u"], d["n_y"], int(order))
    if (structure.n_u, structure.n_y) != (d["n_u"], d["n_y"]):
        raise ValueError(f"the structure is for n_u, n_y = {structure.n_u}, {structure.n_y}; the plant has "
                         f"{d['n_u']}, {d['n_y']}")
    k, nx, nu, ny, nw, nz = structure.order, d["n_x"], d["n_u"], d["n_y"], d["n_w"], d["n_z"]
    A, B1, B2, C1, C2 = (np.asarray(getattr(plant, a)) for a in ("A", "B1", "B2", "C1", "C2"))
    D11, D12, D21 = (np.asarray(getattr(plant, a)) for a in ("D11", "D12", "D21"))
    A_aug = np.block([[A, np.zeros((nx, k))], [np.zeros((k, nx)), np.zeros((k, k))]])
    B_aug = np.block([[B2, np.zeros((nx, k))], [np.zeros((k, nu)), np.eye(k)]])
    C_aug = np.block([[C2, np.zeros((ny, k))], [np.zeros((k, nx)), np.eye(k)]])
    B1_aug = np.vstack([B1, np.zeros((k, nw))])
    D21_aug = np.vstack([D21, np.zeros((k, nw))])
    C1_aug = np.hstack([C1, np.zeros((nz, k))])
    D12_aug = np.hstack([D12, np.zeros((nz, k))])

    p, q = structure.shape
    mask = np.asarray(structure.free).ravel()
    E = np.eye(p * q)[:, mask]
    g0 = -np.asarray(structure.fixed).ravel()  # G = -K
    # D_c(G) = D11 - D12 [G]_D D21, affine in theta: D_c = d0 + T theta.
    def feedthrough(g):
        return (D11 - D12 @ g.reshape(p, q)[:nu, :ny] @ D21).ravel()

    d0 = feedthrough(g0)
    T = np.stack([feedthrough(g0 + E[:, i]) - d0 for i in range(E.shape[1])], axis=1) if E.shape[1] else None
    if T is not None and np.max(np.abs(T), initial=0.0) > 0:
        theta_p = np.linalg.lstsq(T, -d0, rcond=None)[0]
        # Solvable iff the least-squares residual is rounding: FEEDTHROUGH_ROUNDING eps times the sizes of the
        # terms that cancel in it (relative to D11 alone, a residual of 5e-4 beside D11 = 1e8 passed as zero).
        residual = np.max(np.abs(d0 + T @ theta_p), initial=0.0)
        rounding = FEEDTHROUGH_ROUNDING * np.finfo(float).eps * (
            np.max(np.abs(d0), initial=0.0) + np.max(np.abs(T)) * np.sum(np.abs(theta_p)))
        if residual > rounding:
            raise ValueError(_INFINITE_H2.format(name=plant.name or "the plant", k=k))
        g0 = g0 + E @ theta_p
        E = E @ _null_space(T)
    elif np.any(d0 != 0):
        # No free gain reaches D_c (D12 = 0, D21 = 0 or a structure that fixes D_K): D11 itself must vanish.
        raise ValueError(_INFINITE_H2.format(name=plant.name or "the plant", k=k))
    f = jnp.asarray
    return H2Problem(f(A_aug), f(B_aug), f(C_aug), f(B1_aug), f(D21_aug), f(C1_aug), f(D12_aug), f(E), f(g0),
                     plant, structure)


#: The feedthrough equation D11 + D12 D_K D21 = 0 counts as solved when its least-squares residual is at most this
#: many machine epsilons times the sizes of its terms (`h2_problem`).
FEEDTHROUGH_ROUNDING = 1e3

_INFINITE_H2 = ("the H2 norm of {name} is infinite for every controller of this structure (order {k}): "
                "D11 + D12 D_K D21 = 0 has no solution D_K")


def h2_problem_from_ltr(problem: LTRProblem) -> H2Problem:
    """The paper's LTR problem (eq. 24-27) as an `H2Problem` in its gain G = [N P_w].

    B1~ = [B; 0] (X0~ = B1~ B1~^T), D21~ = 0, C1~ = [[K*, -H0], [0, 0]] (Q = C1~^T C1~) and
    D12~ = [[0], [sqrt(rho) I]] (R = D12~^T D12~): J of this problem is `jflex.ltr_cost`.

    Arguments:
        problem: the `LTRProblem`.

    Returns:
        The `H2Problem` (every entry of G free; ``plant`` and ``structure`` None).
    """
    s, m = problem.B.shape
    n, p = problem.B_aug.shape
    q = problem.C_aug.shape[0]
    y1 = jnp.concatenate([problem.K_full, -problem.structure.H0()], axis=1)
    C1 = jnp.concatenate([y1, jnp.zeros((p, n))], axis=0)
    D12 = jnp.concatenate([jnp.zeros((m, p)), jnp.sqrt(problem.rho) * jnp.eye(p)], axis=0)
    B1 = jnp.zeros((n, m)).at[:s].set(problem.B)
    return H2Problem(problem.A_aug, problem.B_aug, problem.C_aug, B1, jnp.zeros((q, m)), C1, D12,
                     jnp.eye(p * q), jnp.zeros(p * q))


# --------------------------------------------------------------------------- cost and derivatives


def _loop_terms(problem: H2Problem, G):
    Ac = closed_loop(problem, G)
    M = problem.C1_aug - problem.D12_aug @ G @ problem.C_aug
    N = problem.B1_aug - problem.B_aug @ G @ problem.D21_aug
    return Ac, M, N


def h2_cost(problem: H2Problem, G: Float[Array, "p q"], *, check: bool = True, method: str = "kron") -> Array:
    """J(G) = ||T_zw||_2^2 of the closed loop (module docstring), by one Lyapunov solve.

    Arguments:
        problem: the `H2Problem`.
        G: the gain (G = -K), shape ``problem.n_gains``.
        check: raise if the closed loop is unstable (`jflex.solve_lyapunov`).
        method: the Lyapunov algorithm, "kron" or "sign".

    Returns:
        The squared H2 norm. Differentiable through `jflex.solve_lyapunov`.
    """
    Ac, M, N = _loop_terms(problem, G)
    L = solve_lyapunov(Ac, N @ N.T, check=check, method=method)
    return jnp.trace(M @ L @ M.T)


def h2_derivatives(problem: H2Problem, G: Float[Array, "p q"]) -> tuple[Array, Array, Array]:
    """J(G), its gradient and its Hessian (p q, p q) in G, by one Kronecker factorisation.

    The tangents along the unit gains E_k (dA = -B~ E_k C~, dM = -D12~ E_k C~, dN = -B~ E_k D21~):

        dL = L^-1(dA L + L dA^T + dN N^T + N dN^T),  dS = L^-T(dA^T S + S dA + dM^T M + M^T dM),
        d(grad) = -2 (D12~^T (dM L + M dL) C~^T + B~^T (dS L + S dL) C~^T + B~^T (dS N + S dN) D21~^T),

    with L^-1(W) the X of A_c X + X A_c^T + W = 0. No stability test (the caller tests feasibility).
    """
    B, C, D12, D21 = problem.B_aug, problem.C_aug, problem.D12_aug, problem.D21_aug
    Ac, M, N = _loop_terms(problem, G)
    factor = kron_factor(Ac)
    L = kron_solve(factor, N @ N.T)
    S = kron_solve(factor, M.T @ M, transpose=True)
    J = jnp.trace(M @ L @ M.T)
    grad = -2.0 * (D12.T @ M @ L @ C.T + B.T @ S @ L @ C.T + B.T @ S @ N @ D21.T)

    p, q = G.shape
    E = jnp.eye(p * q, dtype=G.dtype).reshape(p * q, p, q)
    dA = -jnp.einsum("ai,kij,jb->kab", B, E, C)
    dM = -jnp.einsum("ai,kij,jb->kab", D12, E, C)
    dN = -jnp.einsum("ai,kij,jb->kab", B, E, D21)
    t = lambda X: jnp.swapaxes(X, -1, -2)  # noqa: E731
    dNNt = dN @ N.T
    dL = kron_solve(factor, dA @ L + L @ t(dA) + dNNt + t(dNNt))
    dMtM = t(dM) @ M
    dS = kron_solve(factor, t(dA) @ S + S @ dA + dMtM + t(dMtM), transpose=True)
    dgrad = -2.0 * (D12.T @ (dM @ L + M @ dL) @ C.T + B.T @ (dS @ L + S @ dL) @ C.T
                    + B.T @ (dS @ N + S @ dN) @ D21.T)
    H = dgrad.reshape(p * q, p * q)
    return J, grad, 0.5 * (H + H.T)


def h2_moerder_calise_gain(problem: H2Problem, G: Float[Array, "p q"]) -> Float[Array, "p q"]:
    """The Moerder-Calise map of the static LQ case (D21~ = 0, every gain free): the G that zeroes the
    gradient with S and L frozen at the given G,

        G+ = (D12~^T D12~)^-1 (B~^T S + D12~^T C1~) L C~^T (C~ L C~^T)^-1.

    Its fixed points are the stationary points of J (Moerder and Calise, 1985).

    Raises:
        ValueError: D21~ != 0 (the frozen-S, L equation is then not solved by this formula).
    """
    if np.any(np.asarray(problem.D21_aug) != 0):
        raise ValueError("h2_moerder_calise_gain needs D21 = 0 (the static LQ case)")
    Ac, M, N = _loop_terms(problem, G)
    L = solve_lyapunov(Ac, N @ N.T, check=False)
    S = solve_lyapunov(Ac.T, M.T @ M, check=False)
    C, D12 = problem.C_aug, problem.D12_aug
    rhs = (problem.B_aug.T @ S + D12.T @ problem.C1_aug) @ L @ C.T
    return jnp.linalg.solve(D12.T @ D12, jnp.linalg.solve((C @ L @ C.T).T, rhs.T).T)


# --------------------------------------------------------------------------- the model on theta


def _project(problem: H2Problem, g, H):
    E = problem.basis
    return E.T @ g.ravel(), E.T @ H @ E


def _h2_model(problems: tuple[H2Problem, ...], theta_safe, constraints: SpectralConstraints):
    """model(theta, mu) -> (phi, grad, Hessian) of phi = sum_i J_i + mu sum_i barriers_i; inf if infeasible."""
    terms = constraints.barrier_terms("margin")

    def one(problem, theta):
        G = problem.gain(theta)
        factor = eigen_factor(closed_loop(problem, G))
        ok = constraints.is_feasible(factor.lam) & jnp.all(jnp.isfinite(theta))
        Gs = jnp.where(ok, G, problem.gain(theta_safe))
        J, g, H = h2_derivatives(problem, Gs)
        barriers = tuple((b, *_project(problem, gb, Hb)) for b, gb, Hb in derivatives(problem, Gs, terms, solver="kron"))
        return ok, (J, *_project(problem, g, H)), barriers

    return sum_models([terms_model(functools.partial(one, p)) for p in problems])


@functools.lru_cache(maxsize=None)
def _h2_model_factory(margin: float, max_pole_magnitude: float | None):
    """make_model(problems, theta_safe) for `barrier_newton_host`, one function per constraint set (so that
    a new call with the same constraints and shapes does not recompile)."""
    constraints = SpectralConstraints(margin, max_pole_magnitude)

    def make_model(problems, theta_safe):
        return _h2_model(problems, theta_safe, constraints)

    return make_model


def _stabilise_theta_model(problems, c):
    """The shift-continuation function of `jflex.design.stabilising_start` (sum over the plants) on theta:
    sum_i log trace X_i, (A_c,i - c I) X + X (.)^T + I = 0, finite iff every alpha_i < c."""

    def one(problem, theta):
        G = problem.gain(theta)
        ok = (jnp.max(jnp.linalg.eigvals(jax.lax.stop_gradient(closed_loop(problem, G))).real) < c) & jnp.all(
            jnp.isfinite(theta))
        (b, g, H), = derivatives(problem, G, (("log_trace", -c),), solver="kron")
        return jnp.where(ok & jnp.isfinite(b), b, jnp.inf), *_project(problem, g, H)

    return sum_models([mu_free_model(lambda theta, mu, p=p: one(p, theta)) for p in problems])


def _gain(problem, theta) -> np.ndarray:
    """G(theta) by numpy (no JAX dispatch)."""
    f = np.asarray
    return (f(problem.offset) + f(problem.basis) @ np.asarray(theta, dtype=float)).reshape(problem.n_gains)


def _poles(problem, theta):
    """The closed-loop eigenvalues at theta, by numpy (feasibility tests only; no JAX dispatch)."""
    f = np.asarray
    return np.linalg.eigvals(f(problem.A_aug) - f(problem.B_aug) @ _gain(problem, theta) @ f(problem.C_aug))


@eqx.filter_jit
def _evaluate(problems, theta):
    """(J by the Kronecker solver, J by the matrix-sign solver, the gradient of J in theta), summed over the
    plants; one compiled call (the end-point checks of `h2_design`)."""
    J = J_sign = 0.0
    grad = jnp.zeros_like(theta)
    for p in problems:
        Jp, g = jax.value_and_grad(lambda G, p=p: h2_cost(p, G, check=False))(p.gain(theta))
        J, grad = J + Jp, grad + p.basis.T @ g.ravel()
        J_sign = J_sign + h2_cost(p, p.gain(theta), check=False, method="sign")
    return J, J_sign, grad


def _cost(problems, theta) -> float:
    """J at theta, summed over the plants (`_evaluate`)."""
    return float(_evaluate(problems, jnp.asarray(theta))[0])


def _abscissa(problems, theta):
    return max(float(np.max(_poles(p, theta).real)) for p in problems)


def _stabilise_theta(problems, theta, target, *, max_stages=60, inner=25):
    """`jflex.design.stabilising_start`'s shift continuation on theta: (theta, success)."""
    return shift_continuation(lambda th: _abscissa(problems, th), lambda th, c: barrier_newton_host(
        _stabilise_theta_model, (problems, c), th, jnp.asarray(0.0), shift_stage_options(inner)).G,
        theta, target, max_stages)


# --------------------------------------------------------------------------- result and design


#: The polishing run of `h2_design` from an end point that misses the KKT test: the same interior point from the
#: smallest barrier weight (only mu0 differs from the default run, so it reuses the run's compiled program).
H2_POLISH = BarrierNewton(mu0=1e-10)
#: A polished point is kept if its J is at most this much (relative) above the end point's, or the two Lyapunov
#: solvers' disagreement on J there if larger: J's rounding.
H2_POLISH_NOISE = 100 * float(np.finfo(float).eps)

#: An end point whose loop gain ||B~ G C~||_2 is more than this many times max(||A~||_2, the start's loop gain)
#: has gains growing without bound: J falls toward an infimum that no bounded controller attains (e.g. D12 = 0,
#: free control), reported as ``RESULTS.unbounded`` (`h2_design`).
UNBOUNDED_GAIN_GROWTH = 1e8

#: The largest |log2| of the factor by which J in the user's units differs from J of the normalised problem
#: (`normalise_units`): beyond it the squared norm cannot be represented in float64 (normal range 2^-1022..2^1024).
_LOG2_J_RANGE = 1000


def normalise_units(problems: Sequence[H2Problem]) -> tuple[tuple[H2Problem, ...], float, float]:
    """The problems in units of w and z in which [B1; D21] and [C1, D12] have largest entry about 1, and the
    factors back.

    J(G) = trace(M^T M L) scales as s_w^2 s_z^2 when the units of the disturbance w (the columns of B1, D11, D21)
    are scaled by s_w and those of the performance output z (the rows of C1, D11, D12) by s_z, while the
    optimal controller does not change. `h2_design` solves the normalised problem, so that no relative
    measure of its solver or certificate can underflow or overflow; s_w and s_z are powers of two (one
    for all the plants), so the scaling is exact.

    Arguments:
        problems: the `H2Problem` of each plant (one controller for all).

    Returns:
        (normalised problems, the factor c with J = c J_normalised, sqrt(c) = s_w s_z).

    Raises:
        ValueError: a disturbance or output matrix with entries below float64's normal range, or units in
            which J itself is outside float64's range (the message says which to rescale).
    """
    def power_of_two(name, mats):
        entries = np.concatenate([np.abs(np.asarray(m, dtype=float)).ravel() for m in mats])
        if np.any((entries > 0) & (entries < np.finfo(float).tiny)):
            raise ValueError(f"h2_design: {name} has entries below float64's normal range (|x| < 2.2e-308): "
                             "rescale it; J cannot be computed in these units")
        size = float(np.max(entries, initial=0.0))  # the largest entry: no square that could under- or overflow
        return 0 if size == 0 else int(np.round(np.log2(size)))

    a = power_of_two("the disturbance input [B1; D21] (the units of w)",
                     [m for p in problems for m in (p.B1_aug, p.D21_aug)])
    b = power_of_two("the performance output [C1, D12] (the units of z)",
                     [m for p in problems for m in (p.C1_aug, p.D12_aug)])
    if abs(2 * (a + b)) > _LOG2_J_RANGE:
        raise ValueError(f"h2_design: in these units J = ||T_zw||_2^2 is of order 2^{2 * (a + b)} (1e{2 * (a + b) * 0.30103:.0f}), "
                         "outside float64's range: rescale the disturbance w (B1, D11, D21) or the output z "
                         "(C1, D11, D12)")
    sw, sz = 2.0 ** -a, 2.0 ** -b
    out = tuple(eqx.tree_at(lambda q: (q.B1_aug, q.D21_aug, q.C1_aug, q.D12_aug), p,
                            (p.B1_aug * sw, p.D21_aug * sw, p.C1_aug * sz, p.D12_aug * sz)) for p in problems)
    return out, float(2.0 ** (2 * (a + b))), float(2.0 ** (a + b))


def _loop_gain(problems, theta) -> float:
    """max over the plants of ||B~ G C~||_2 (numpy): how far the feedback moves the plant's dynamics."""
    f = np.asarray
    return max(float(np.linalg.norm(f(p.B_aug) @ _gain(p, theta) @ f(p.C_aug), 2)) for p in problems)


def _gain_reference(problems, theta) -> float:
    """max(||A~||_2, the loop gain at theta): the scale against which `UNBOUNDED_GAIN_GROWTH` is measured."""
    return max(max(float(np.linalg.norm(np.asarray(p.A_aug), 2)) for p in problems), _loop_gain(problems, theta))


H2_DEFAULT_STARTS = 3
H2_START_SCALE = 0.1
#: A J at most this times the J of its start is zero to rounding: J >= 0 for every controller, so such a
#: point is a global minimum (plants whose disturbance a controller can keep from z, e.g. AC1).
H2_ZERO = float(np.finfo(float).eps)


def h2_design(
    plant: Plant | Sequence[Plant],
    order: int = 0,
    *,
    margin: float = 1e-3,
    max_pole_magnitude: float | None = None,
    structure: ControllerStructure | None = None,
    K0=None,
    starts: int = H2_DEFAULT_STARTS,
    seed: int = 0,
    solver: BarrierNewton | None = None,
    tol: float = 1e-6,
    record_iterates: bool = False,
    constraints=None,
    polish: BarrierNewton | None = H2_POLISH,
) -> Design:
    """A fixed-order H2 controller: minimise ||T_zw||_2 subject to the spectral constraints.

    minimise sum_i ||T_zw,i(K)||_2^2 over the free entries of K, subject to alpha(A_c,i) <= -margin (and
    every |lambda| <= max_pole_magnitude) for every plant i, by the interior point of
    `jflex.design.BarrierNewton` (exact Hessian, `h2_derivatives`) from several stabilising starts; the
    lowest end point is kept and certified by its KKT residual.

    Arguments:
        plant: a `Plant` or an `H2Problem` (e.g. the paper's LTR problem, `h2_problem_from_ltr`), or a
            list of them with the same gain shape and free parameters (one controller for all: the
            multi-model design). ``order`` and ``structure`` apply to the plants, not to a problem.
        order: the controller order, 0 <= k <= n_x (a full-order controller, k = n_x, attains the H2
            optimum, so a larger order only adds redundant states).
        margin: the stability margin (> 0): every closed-loop pole with Re lambda <= -margin.
        max_pole_magnitude: optional bound on every closed-loop |lambda|.
        structure: a `ControllerStructure` (default: every entry of K free).
        K0: a starting K (n_u + k, n_y + k); by default seeded random starts of size `H2_START_SCALE`.
        starts: the number of starts (K0, if given, is the first).
        seed: the seed of the random starts (numpy ``default_rng``).
        solver: the `BarrierNewton` to run (default ``BarrierNewton(mu0=1e-4)``).
        tol: the KKT tolerance of ``converged``.
        record_iterates: keep every barrier-Newton iterate of every start in ``stats["iterates"]``, as
            (seconds since the call began, theta) pairs: the solver runs in compiled chunks, and an
            iterate's time is its chunk's time shared evenly over the chunk's iterations (for measuring
            the time to a value; the points inside a barrier stage are feasible, not minimisers).
        constraints: the constraints as objects, in place of ``margin`` and ``max_pole_magnitude``: a
            `jflex.StabilityMargin` and optionally a `jflex.PoleBound`.
        polish: the `BarrierNewton` run from a best end point that misses the KKT test (`H2_POLISH`; None: none),
            kept if J is not higher (to `H2_POLISH_NOISE`) and its KKT residual is lower.

    Returns:
        A `jflex.Design` (``h2_norm`` the norm, not its square; for several plants the square root of
        the sum of the squared norms). A J zero to rounding (at most `H2_ZERO` times its start's J, by both Lyapunov
        solvers) is a global minimum (J >= 0): converged, and no further start is run. ``converged`` False
        with ``result`` saying why: no start could be stabilised
        (``no_stabilising_start``: no controller of this order with the margin was found), or the end
        point is not a KKT point within ``tol``.

    The design runs in the units of w and z of `normalise_units` (the controller does not depend on them; J,
    its check and the multipliers are reported in the plant's units), so that the result does not change with
    the units and no relative measure under- or overflows. An end point whose loop gain grew more than
    `UNBOUNDED_GAIN_GROWTH` times from its start is not certified (``RESULTS.unbounded``: J falls toward an
    infimum no bounded controller attains, e.g. D12 = 0).

    Not jit-compatible: a host loop over starts and solver chunks (each compiled once per plant shape).

    Raises:
        ValueError: bad plant, order, margin or structure, an H2 norm infinite for every controller of
            the structure (D11 + D12 D_K D21 = 0 unsolvable), or units of w and z in which J is outside
            float64's range.
    """
    t0 = time.perf_counter()
    problems, scale, _ = normalise_units(_check_plants(plant, order, structure))
    margin, max_pole_magnitude = SpectralConstraints.from_options(constraints, margin, max_pole_magnitude, 1e-3)
    margin = check_option("margin", margin, lower=0.0, strict_lower=True)
    starts = check_option("starts", starts, lower=1, integer=True)
    tol = check_option("tol", tol, lower=0.0, strict_lower=True)
    if max_pole_magnitude is not None:
        max_pole_magnitude = check_option("max_pole_magnitude", max_pole_magnitude, lower=0.0, strict_lower=True)
    first = problems[0]
    constraints = SpectralConstraints(margin, max_pole_magnitude)
    solver = BarrierNewton(mu0=1e-4) if solver is None else solver

    if first.n_parameters == 0:
        # D11 + D12 D_K D21 = 0 (and the structure) leave one controller: it is the design, if it meets the margin.
        theta = jnp.zeros(0)
        stats = dict(runs=[dict(stabilised=_abscissa(problems, theta) <= -margin)], starts=1, tol=float(tol),
                     note="no free parameter: D11 + D12 D_K D21 = 0 and the structure fix the controller")
        if not stats["runs"][0]["stabilised"] or not _inside_bound(problems, theta, max_pole_magnitude):
            return _not_stabilised(first, 0, t0, margin, max_pole_magnitude, stats)
        return _finalise_h2(problems, theta, constraints, tol, 0, t0, margin, stats, scale=scale)

    runs, iterations, best = [], 0, None
    trace = [] if record_iterates else None
    for theta, ok in _starts(problems, K0, starts, seed, margin, max_pole_magnitude):
        record = dict(stabilised=bool(ok))
        if ok:
            J0 = _cost(problems, theta)
            reference = _gain_reference(problems, theta)
            if J0 == 0.0:
                # N N^T = 0 (the disturbance does not enter the loop): J = 0 for every stabilising
                # controller, so this start is a global minimum.
                record.update(cost=0.0, iterations=0)
                best = (0.0, theta, 0.0, reference, 1.0)
            else:
                st, J, feasible = _run(problems, theta, solver, solver.mu0 * J0, constraints,
                                       on_chunk=None if trace is None else functools.partial(_record, trace, t0))
                growth = _loop_gain(problems, st.G) / reference
                record.update(cost=J * scale if feasible else float("inf"), iterations=int(st.iterations),
                              loop_gain_growth=growth)
                iterations += int(st.iterations)
                if feasible and np.isfinite(J) and (best is None or J < best[0]):
                    best = (J, st.G, H2_ZERO * J0, reference, growth)
        runs.append(record)
        if best is not None and best[0] <= best[2] and best[4] <= UNBOUNDED_GAIN_GROWTH:
            break  # zero to rounding with bounded gains: a global minimum, no further start can do better
    stats = dict(runs=runs, starts=len(runs), tol=float(tol))
    if trace is not None:
        stats["iterates"] = trace
    if best is None:
        return _not_stabilised(first, iterations, t0, margin, max_pole_magnitude, stats)
    design = _finalise_h2(problems, best[1], constraints, tol, iterations, t0, margin, stats, zero=best[2],
                          reference=best[3], scale=scale)
    if design.result != RESULTS.not_stationary or polish is None:
        return design
    # The end point misses the KKT test: a run of ``polish`` from it (the same interior point at the smallest
    # barrier weights), kept if J is not higher than its rounding allows and the residual is lower.
    J = best[0]
    st, J_polished, feasible = _run(problems, best[1], polish, polish.mu0 * J, constraints)
    record = dict(iterations=int(st.iterations), cost_before=J * scale, cost_after=J_polished * scale,
                  kkt_before=design.kkt)
    # J's rounding: H2_POLISH_NOISE relative, or the disagreement of the two Lyapunov solvers where larger
    rounding = max(H2_POLISH_NOISE * J, abs(design.cost_check["cost"] - design.cost_check["cost_sign"]) / scale)
    if feasible and J_polished <= J + rounding:
        polished = _finalise_h2(problems, st.G, constraints, tol, iterations + int(st.iterations), t0, margin,
                                dict(stats, polish=dict(record, kept=True)), zero=best[2], reference=best[3],
                                scale=scale)
        if polished.kkt < design.kkt:
            return polished
    return dataclasses.replace(design, stats=dict(design.stats, polish=dict(record, kept=False)))


def _run(problems, theta, solver: BarrierNewton, mu0: float, constraints: SpectralConstraints, on_chunk=None):
    """One `BarrierNewton` run of `h2_design` from theta at the first barrier weight mu0: (final state, J at its
    end, whether the end point meets the constraints for every plant)."""
    st = barrier_newton_host(_h2_model_factory(float(constraints.margin), constraints.max_pole_magnitude),
                             (problems, theta), theta, jnp.asarray(mu0), tuple(solver.options().items()),
                             on_chunk=on_chunk)
    feasible = all(bool(constraints.is_feasible(_poles(p, st.G))) for p in problems)
    return st, _cost(problems, st.G), feasible


def _record(trace, t0, began, thetas, ran):
    """`barrier_newton_host`'s on_chunk for ``record_iterates``: the chunk's iterates, timed."""
    ran = np.asarray(ran)
    thetas = np.asarray(thetas)[ran]
    end = time.perf_counter()
    for i, theta in enumerate(thetas):
        trace.append((began - t0 + (i + 1) / len(thetas) * (end - began), theta))


def _not_stabilised(first, iterations, t0, margin, max_pole_magnitude, stats):
    nan, inf = float("nan"), float("inf")
    if first.structure is not None:
        fixed = int(np.sum(np.asarray(first.structure.free))) - first.n_parameters
        if fixed > 0:
            stats = dict(stats, note=(
                f"D11 + D12 D_K D21 = 0 (a finite H2 norm) fixes {fixed} free entr{'y' if fixed == 1 else 'ies'} "
                "of D_K (D_K = 0 where D12 has full column rank and D21 full row rank): no controller of order "
                f"{first.structure.order} with that D_K was brought inside the margin"))
    return Design(cost=inf, h2_norm=inf, controller=(), theta=None, G=None, kkt=inf, stationarity=nan,
                  complementarity=nan, multipliers={}, active=(), converged=False,
                  result=RESULTS.no_stabilising_start, iterations=int(iterations), wall_time_s=time.perf_counter() - t0,
                  spectral_abscissa=nan, max_pole=nan, margin=float(margin), max_pole_magnitude=max_pole_magnitude,
                  method="barrier-newton", stats=stats, structure=first.structure)


def _starts(problems, K0, starts, seed, margin, max_pole_magnitude):
    """(theta, stabilised) for each start: K0 (if given) and seeded normal draws of size `H2_START_SCALE`,
    each moved inside the margin by shift continuation."""
    first = problems[0]
    rng = np.random.default_rng(seed)
    candidates = []
    if K0 is not None:
        K0 = np.asarray(K0, dtype=float)
        if K0.shape != first.n_gains:
            raise ValueError(f"K0 must have shape {first.n_gains}, got {K0.shape}")
        if not np.all(np.isfinite(K0)):
            raise ValueError("K0 must be finite (it has NaN or infinite entries)")
        theta0 = np.asarray(first.parameters(-K0))
        moved = float(np.max(np.abs(_gain(first, theta0) + K0)))
        if moved > 1e-12 * max(1.0, float(np.max(np.abs(K0)))):
            warnings.warn(f"h2_design: K0 is not an admissible gain (the structure's fixed entries, or D11 + D12 D_K "
                          f"D21 = 0 for a finite H2 norm): starting from its projection, which moves an entry by "
                          f"{moved:.3g}", UserWarning, stacklevel=4)
        candidates.append(theta0)
    while len(candidates) < starts:
        candidates.append(H2_START_SCALE * rng.normal(size=first.n_parameters))
    for theta in candidates:
        theta, ok = _stabilise_theta(problems, jnp.asarray(theta), -margin * (1 + 1e-2) - 1e-6)
        yield theta, bool(ok and _inside_bound(problems, theta, max_pole_magnitude))


def h2_starts(
    plant: Plant | Sequence[Plant],
    order: int = 0,
    *,
    margin: float = 1e-3,
    max_pole_magnitude: float | None = None,
    structure: ControllerStructure | None = None,
    K0=None,
    starts: int = H2_DEFAULT_STARTS,
    seed: int = 0,
) -> list[tuple[np.ndarray, bool]]:
    """The starting points of `h2_design` (same arguments): a list of (theta, stabilised).

    Each start (K0 if given, then seeded normal draws of size `H2_START_SCALE`) is moved inside the
    margin by the shift continuation of `jflex.design.stabilising_start`; ``stabilised`` says whether
    it got there. For other solvers started where `h2_design` starts (``problem.gain(theta)`` is G = -K).
    """
    problems = _check_plants(plant, order, structure)
    margin = check_option("margin", margin, lower=0.0, strict_lower=True)
    starts = check_option("starts", starts, lower=1, integer=True)
    return [(np.asarray(t), ok) for t, ok in _starts(problems, K0, starts, seed, margin, max_pole_magnitude)]


def _check_plants(plant, order, structure):
    """The `H2Problem` of each plant given (a `Plant`, an `H2Problem`, or a non-empty sequence of either)."""
    if isinstance(plant, LTRProblem):
        raise ValueError("h2_design got an LTRProblem: give jflex.design.h2_problem_from_ltr(problem), or call "
                         "jflex.design_compensator(problem)")
    plants = (plant,) if isinstance(plant, (Plant, H2Problem)) else tuple(plant) if isinstance(
        plant, (list, tuple)) else None
    if not plants or not all(isinstance(p, (Plant, H2Problem)) for p in plants):
        raise ValueError(f"h2_design needs a jflex.Plant, a jflex.design.H2Problem or a non-empty list of them, got "
                         f"{type(plant).__name__}")
    if structure is not None and any(isinstance(p, H2Problem) for p in plants):
        raise ValueError("h2_design: an H2Problem carries its structure; structure= is for a Plant")
    problems = tuple(p if isinstance(p, H2Problem) else h2_problem(p, order, structure=structure) for p in plants)
    shapes = {(p.n_gains, p.n_parameters) for p in problems}
    if len(shapes) != 1 or any(not np.allclose(p.basis, problems[0].basis) for p in problems):
        raise ValueError("h2_design: the plants must have the same n_u, n_y and the same free parameters")
    return problems


def _inside_bound(problems, theta, bound):
    if bound is None:
        return True
    return all(float(np.max(np.abs(_poles(p, theta)))) < bound
               for p in problems)


def _finalise_h2(problems, theta, constraints, tol, iterations, t0, margin, stats, zero=0.0, reference=None,
                 scale=1.0):
    """The `Design` at theta: independent cost check and the KKT certificate in theta (of the problems in
    normalised units, `normalise_units`; J, its check and the multipliers reported times ``scale``, in the
    user's units). A J (by both Lyapunov solvers) at most ``zero`` is a global minimum (`H2_ZERO`), if the
    gains are bounded: a loop gain more than `UNBOUNDED_GAIN_GROWTH` times ``reference`` is an unattained
    infimum (``RESULTS.unbounded``)."""
    first = problems[0]
    theta = jnp.asarray(theta)
    J, J_sign, grad = (np.asarray(x) for x in _evaluate(problems, theta))
    J, J_sign = float(J), float(J_sign)
    active = []
    poles = [_poles(p, theta) for p in problems]
    alpha = max(float(np.max(ev.real)) for ev in poles)
    for p in problems:
        for name, gc, value in constraints.active_gradients(p, _gain(p, theta)):
            active.append((f"{name}" if len(problems) == 1 else f"{name}[{len(active)}]",
                           np.asarray(p.basis).T @ gc, value))
    growth = 1.0 if reference is None or reference == 0 else _loop_gain(problems, theta) / reference
    stats = dict(stats, units_scale=scale, loop_gain_growth=growth)
    if growth > UNBOUNDED_GAIN_GROWTH:
        # J fell while the gains grew without bound: no bounded controller attains the infimum, so neither the
        # zero test nor the KKT residual (near-stationary along the escaping ray) certifies anything.
        kkt = kkt_from_gradients(np.asarray(theta), grad, J, active) if J > 0 else dict(
            kkt=float("nan"), stationarity=float("nan"), complementarity=float("nan"), multipliers={})
        converged, result = False, RESULTS.unbounded
    else:
        if J <= zero and abs(J_sign) <= zero:
            # J >= 0 everywhere: a stabilising point with J = 0 (to rounding) is a global minimum (the relative
            # KKT measure is undefined there; it is reported as 0).
            kkt = dict(kkt=0.0, stationarity=0.0, complementarity=0.0, multipliers={})
            stats = dict(stats, note=ZERO_NOTE)
            trustworthy = True
        else:
            kkt = kkt_from_gradients(np.asarray(theta), grad, J, active)
            trustworthy = cost_confirmed(J, J_sign)
        # the end point is feasible: every start is stabilised and every accepted step keeps the constraints
        converged, result = verdict(True, trustworthy, kkt["kkt"], tol)
    G = _gain(first, theta)
    K = -G
    controller = tuple(np.asarray(x) for x in first.structure.split(K, xp=np)) if first.structure is not None else ()
    poles = np.concatenate(poles)
    multipliers = {k: v * scale for k, v in kkt["multipliers"].items()}
    return Design(cost=J * scale, h2_norm=float(np.sqrt(J) * np.sqrt(scale)), controller=controller,
                  theta=np.asarray(theta), G=G, kkt=kkt["kkt"], stationarity=kkt["stationarity"],
                  complementarity=kkt["complementarity"], multipliers=multipliers,
                  active=tuple(kkt.get("active", ())), converged=bool(converged), result=result,
                  iterations=int(iterations), wall_time_s=time.perf_counter() - t0, spectral_abscissa=alpha,
                  max_pole=float(np.max(np.abs(poles))), margin=float(margin),
                  max_pole_magnitude=constraints.max_pole_magnitude,
                  cost_check=dict(cost=J * scale, cost_sign=J_sign * scale), method="barrier-newton", stats=stats,
                  structure=first.structure)
