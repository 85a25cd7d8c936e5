"""The fixed-order compensator and its LTR design problem (paper eq. 17-27).

The compensator of order p in observer canonical form (eq. 17)

    u_t = -H0 w,          w' = P0 w + u_p,          u_p = P_w u_t - N y,

closes the loop y = C x around the fast subsystem x' = A x + B u_t. With the
augmented state x~ = (x, w), output y~ = (y, -u_t) = (C x, H0 w) and input
u~ = u_p the design becomes the static output feedback u~ = -G y~,
G = [N P_w], of the augmented system (A~, B~, C~) of eq. (20).

The loop-transfer-recovery cost (eq. 24-27) weighs y1 = K* x - H0 w, the gap
between the full-state return vector and the compensator's, with

    Q = [[K*^T K*, -K*^T H0], [-H0^T K*, H0^T H0]],  R = rho I,
    X0~ = diag(B B^T, 0),

and J(G) = trace(S X0~) = trace((Q + C~^T G^T R G C~) L), where (eq. 22a, 22b)

    A_c^T S + S A_c + Q + C~^T G^T R G C~ = 0,   A_c L + L A_c^T + X0~ = 0,

for the closed loop A_c = A~ - B~ G C~ (eq. 23), which must be stable.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from ..linalg import lqr, solve_lyapunov
from ._lqr import paper_lqr_weights
from ..validation import as_matrix, as_square, check_option, is_concrete


class CompensatorStructure(eqx.Module):
    """Observer canonical structure of the compensator (paper eq. 17-19).

    Attributes:
        obs_indices: the observability indices (l_1, ..., l_m), one per plant
            input (m = 2 here), positive integers summing to the order p. The
            paper prints l_1 < l_2 with p = 4, i.e. (1, 3); (2, 2) is the other
            p = 4 choice.
    """

    obs_indices: tuple[int, ...] = eqx.field(static=True, default=(1, 3))

    def __check_init__(self):
        idx = self.obs_indices
        if not isinstance(idx, tuple) or len(idx) == 0:
            raise ValueError(f"obs_indices must be a non-empty tuple of positive ints, got {idx!r}")
        for li in idx:
            if isinstance(li, bool) or not isinstance(li, (int, np.integer)) or li < 1:
                raise ValueError(f"obs_indices must be positive ints, got {idx!r}")

    def __init__(self, obs_indices=(1, 3)):
        self.obs_indices = tuple(int(i) if isinstance(i, (int, np.integer)) and not isinstance(i, bool) else i
                                 for i in obs_indices)

    @property
    def order(self) -> int:
        """The compensator order p = sum of the observability indices."""
        return int(sum(self.obs_indices))

    @property
    def n_inputs(self) -> int:
        """The number m of plant inputs (blocks of the structure)."""
        return len(self.obs_indices)

    def H0(self) -> Float[Array, "m p"]:
        """H0 = block diag[(0, ..., 0, 1) of length l_i] (eq. 18): u_t = -H0 w reads the last state of each block."""
        H0 = np.zeros((self.n_inputs, self.order))
        end = np.cumsum(self.obs_indices) - 1
        H0[np.arange(self.n_inputs), end] = 1.0
        return jnp.asarray(H0)

    def P0(self) -> Float[Array, "p p"]:
        """P0 = block diag[P0_i] (eq. 19), each l_i x l_i block with ones below the diagonal (a shift)."""
        P0 = np.zeros((self.order, self.order))
        start = 0
        for li in self.obs_indices:
            for j in range(1, li):
                P0[start + j, start + j - 1] = 1.0
            start += li
        return jnp.asarray(P0)

    def augment(self, A, B, C) -> tuple[Float[Array, "n n"], Float[Array, "n p"], Float[Array, "q n"]]:
        """The augmented system (A~, B~, C~) of eq. (20d, 20e).

        Arguments:
            A: plant state matrix (s, s).
            B: plant input matrix (s, m), m = len(obs_indices).
            C: plant output matrix (r, s).

        Returns:
            A~ = [[A, -B H0], [0, P0]] (s+p, s+p), B~ = [[0], [I]] (s+p, p),
            C~ = [[C, 0], [0, H0]] (r+m, s+p).
        """
        A, B, C = _check_plant(A, B, C)
        if B.shape[1] != self.n_inputs:
            raise ValueError(
                f"B has {B.shape[1]} inputs but obs_indices {self.obs_indices} has {self.n_inputs} blocks"
            )
        s, p, r, m = A.shape[0], self.order, C.shape[0], self.n_inputs
        H0, P0 = self.H0(), self.P0()
        A_aug = jnp.block([[A, -B @ H0], [jnp.zeros((p, s)), P0]])
        B_aug = jnp.concatenate([jnp.zeros((s, p)), jnp.eye(p)], axis=0)
        C_aug = jnp.block([[C, jnp.zeros((r, p))], [jnp.zeros((m, s)), H0]])
        return A_aug, B_aug, C_aug

    def split(self, G: Float[ArrayLike, "p q"]) -> tuple[Float[Array, "p r"], Float[Array, "p m"]]:
        """Split G = [N P_w] (eq. 20e) into N (p x r) and P_w (p x m)."""
        G = jnp.asarray(G)
        if G.ndim != 2 or G.shape[0] != self.order or G.shape[1] <= self.n_inputs:
            raise ValueError(f"G must be ({self.order}, r + {self.n_inputs}), got shape {G.shape}")
        return G[:, : G.shape[1] - self.n_inputs], G[:, G.shape[1] - self.n_inputs:]

    def join(self, N: Float[ArrayLike, "p r"], P_w: Float[ArrayLike, "p m"]) -> Float[Array, "p q"]:
        """G = [N P_w] from its two blocks."""
        N, P_w = jnp.asarray(N, dtype=jnp.float64), jnp.asarray(P_w, dtype=jnp.float64)
        if N.ndim != 2 or N.shape[0] != self.order:
            raise ValueError(f"N must have {self.order} rows, got shape {N.shape}")
        if P_w.shape != (self.order, self.n_inputs):
            raise ValueError(f"P_w must be ({self.order}, {self.n_inputs}), got shape {P_w.shape}")
        return jnp.concatenate([N, P_w], axis=1)

    def compensator_matrices(self, G) -> tuple[Float[Array, "p p"], Float[Array, "p r"], Float[Array, "m p"]]:
        """The compensator as a state-space system from y to u_t.

        w' = (P0 - P_w H0) w - N y and u_t = -H0 w (eq. 17), returned as
        (F, N_in, H_out) with w' = F w + N_in y, u_t = H_out w.
        """
        N, P_w = self.split(G)
        H0 = self.H0()
        return self.P0() - P_w @ H0, -N, -H0


def _check_plant(A, B, C):
    A = as_square("A", A)
    B = as_matrix("B", B)
    C = as_matrix("C", C)
    if B.shape[0] != A.shape[0]:
        raise ValueError(f"B must have {A.shape[0]} rows like A, got shape {B.shape}")
    if C.shape[1] != A.shape[0]:
        raise ValueError(f"C must have {A.shape[0]} columns like A, got shape {C.shape}")
    return A, B, C


class LTRProblem(eqx.Module):
    """The LTR design problem of eq. (20-27) for a fixed structure and rho.

    Attributes:
        A_aug, B_aug, C_aug: the augmented system (A~, B~, C~) of eq. (20).
        Q: the state weight of eq. (26), (s+p, s+p).
        R: rho I, (p, p).
        X0: the initial-state covariance diag(B B^T, 0) of eq. (27).
        A, B, C: the plant (fast subsystem) itself, kept for the robustness analysis.
        K_full: the full-state gain K* (m, s), u = -K* x.
        rho: the control weight.
        structure: the `CompensatorStructure` (static).
    """

    A_aug: Float[Array, "n n"]
    B_aug: Float[Array, "n p"]
    C_aug: Float[Array, "q n"]
    Q: Float[Array, "n n"]
    R: Float[Array, "p p"]
    X0: Float[Array, "n n"]
    A: Float[Array, "s s"]
    B: Float[Array, "s m"]
    C: Float[Array, "r s"]
    K_full: Float[Array, "m s"]
    rho: Float[Array, ""]
    structure: CompensatorStructure = eqx.field(static=True)

    @property
    def n_gains(self) -> tuple[int, int]:
        """The shape (p, r + m) of G."""
        return self.B_aug.shape[1], self.C_aug.shape[0]


def ltr_problem(
    A: Float[ArrayLike, "s s"],
    B: Float[ArrayLike, "s m"],
    C: Float[ArrayLike, "r s"],
    K_full: Float[ArrayLike, "m s"],
    obs_indices: tuple[int, ...] = (1, 3),
    rho: float = 1e-6,
) -> LTRProblem:
    """Build the LTR problem of eq. (24-27) for the plant (A, B, C) and the full-state gain K*.

    Arguments:
        A, B, C: the fast subsystem (eq. 14b, 16b).
        K_full: K* = [K_Pf K_Df] of the full-state design (u = -K* x), shape (m, s).
        obs_indices: the observability indices of the compensator (positive, sum = p).
        rho: the control weight, R = rho I (> 0); the paper uses 1e-6.

    Returns:
        The `LTRProblem` pytree.
    """
    A, B, C = _check_plant(A, B, C)
    K_full = as_matrix("K_full", K_full)
    if K_full.shape != (B.shape[1], A.shape[0]):
        raise ValueError(f"K_full must be ({B.shape[1]}, {A.shape[0]}) for B {B.shape}, got {K_full.shape}")
    if is_concrete(rho):
        check_option("rho", rho, lower=0.0, strict_lower=True)
    structure = CompensatorStructure(tuple(obs_indices))
    A_aug, B_aug, C_aug = structure.augment(A, B, C)
    H0 = structure.H0()
    s, p = A.shape[0], structure.order
    y1 = jnp.concatenate([K_full, -H0], axis=1)  # y1 = K* x - H0 w (eq. 24)
    Q = y1.T @ y1  # eq. (26)
    R = rho * jnp.eye(p)
    X0 = jnp.zeros((s + p, s + p)).at[:s, :s].set(B @ B.T)  # eq. (27)
    return LTRProblem(A_aug, B_aug, C_aug, Q, R, X0, A, B, C, K_full, jnp.asarray(rho, dtype=jnp.float64), structure)


def paper_ltr_problem(
    system,
    obs_indices: tuple[int, ...] = (1, 3),
    rho: float = 1e-6,
    *,
    K_full: Float[ArrayLike, "m s"] | None = None,
    check: bool = True,
) -> LTRProblem:
    """The paper's chain from a fast subsystem to its LTR problem: K* by the LQR of eq. (15), then eq. (24-27).

    Arguments:
        system: the fast subsystem (A, B, C) (a `FastSubsystem`).
        obs_indices: the compensator's observability indices.
        rho: the LTR control weight (eq. 26); the paper's 1e-6 by default.
        K_full: the full-state gain K*, if already designed; by default the LQR gain
            with the paper's weights (`paper_lqr_weights`), as `full_state_design` computes it.
        check: passed to `jflex.lqr` (False under ``vmap`` where the caller flags failures itself).

    Returns:
        The `LTRProblem`; its ``K_full`` is K*.
    """
    if K_full is None:
        Q, R = paper_lqr_weights()
        K_full, _ = lqr(jnp.asarray(system.A, dtype=jnp.float64), jnp.asarray(system.B, dtype=jnp.float64), Q, R,
                        check=check)
    return ltr_problem(system.A, system.B, system.C, K_full, obs_indices, rho)


def _check_gain(problem: LTRProblem, G) -> Float[Array, "p q"]:
    G = jnp.asarray(G, dtype=jnp.float64)
    if G.shape != problem.n_gains:
        raise ValueError(f"G must have shape {problem.n_gains} ([N P_w]), got {G.shape}")
    return G


def closed_loop(problem: LTRProblem, G: Float[ArrayLike, "p q"]) -> Float[Array, "n n"]:
    """A_c = A~ - B~ G C~ (eq. 23)."""
    G = _check_gain(problem, G)
    return problem.A_aug - problem.B_aug @ G @ problem.C_aug


def lyapunov_pair(
    problem: LTRProblem, G: Float[ArrayLike, "p q"], *, shift: float = 0.0, check: bool = True, method: str = "kron"
) -> tuple[Float[Array, "n n"], Float[Array, "n n"]]:
    """S and L of eq. (22a, 22b) for the loop A_c + shift I.

    Arguments:
        problem: the `LTRProblem`.
        G: the gain [N P_w].
        shift: a prescribed degree of stability delta (A_c + delta I), 0 for the paper's cost.
        check: passed to `solve_lyapunov` (raise if the shifted loop is unstable).
        method: the Lyapunov forward algorithm ("kron" or "sign").

    Returns:
        (S, L).
    """
    G = _check_gain(problem, G)
    n = problem.A_aug.shape[0]
    Ac = closed_loop(problem, G) + shift * jnp.eye(n)
    Qt = problem.Q + problem.C_aug.T @ G.T @ problem.R @ G @ problem.C_aug
    S = solve_lyapunov(Ac.T, Qt, check=check, method=method)
    L = solve_lyapunov(Ac, problem.X0, check=check, method=method)
    return S, L


def ltr_cost(
    problem: LTRProblem, G: Float[ArrayLike, "p q"], *, shift: float = 0.0, check: bool = True, method: str = "kron"
) -> Float[Array, ""]:
    """J(G) = trace((Q + C~^T G^T R G C~) L) of eq. (21-22).

    Differentiable (forward and reverse, hence Hessians) through `solve_lyapunov`.

    Arguments:
        problem: the `LTRProblem`.
        G: the gain [N P_w], shape (p, r + m).
        shift: prescribed degree of stability delta: J of the loop A_c + delta I
            (0, the default, is the paper's cost).
        check: raise if the (shifted) closed loop is unstable (concrete input),
            or an equinox runtime error under jit; ``False`` returns the
            solution of the linear equations whatever the spectrum.
        method: Lyapunov forward algorithm, "kron" or "sign".

    Returns:
        The scalar cost.
    """
    G = _check_gain(problem, G)
    n = problem.A_aug.shape[0]
    Ac = closed_loop(problem, G) + shift * jnp.eye(n)
    Qt = problem.Q + problem.C_aug.T @ G.T @ problem.R @ G @ problem.C_aug
    L = solve_lyapunov(Ac, problem.X0, check=check, method=method)
    return jnp.trace(Qt @ L)


def ltr_gradient(
    problem: LTRProblem, G: Float[ArrayLike, "p q"], *, shift: float = 0.0, check: bool = True
) -> Float[Array, "p q"]:
    """The analytic gradient of eq. (22c): dJ/dG = 2 (R G C~ L C~^T - B~^T S L C~^T).

    Arguments:
        problem: the `LTRProblem`.
        G: the gain [N P_w].
        shift: as in `ltr_cost`.
        check: as in `ltr_cost`.

    Returns:
        dJ/dG, shape of G.
    """
    G = _check_gain(problem, G)
    S, L = lyapunov_pair(problem, G, shift=shift, check=check)
    Ct = problem.C_aug
    return 2.0 * (problem.R @ G @ Ct @ L @ Ct.T - problem.B_aug.T @ S @ L @ Ct.T)


def moerder_calise_gain(problem: LTRProblem, G: Float[ArrayLike, "p q"], *, shift: float = 0.0) -> Float[Array, "p q"]:
    """The gain that solves eq. (22c) for S and L frozen at G: R^-1 B~^T S L C~^T (C~ L C~^T)^-1.

    The fixed point of G -> moerder_calise_gain(G) is a stationary point of J
    (Moerder and Calise, 1985).
    """
    G = _check_gain(problem, G)
    S, L = lyapunov_pair(problem, G, shift=shift, check=False)
    Ct = problem.C_aug
    rhs = problem.B_aug.T @ S @ L @ Ct.T
    M = Ct @ L @ Ct.T
    return jnp.linalg.solve(problem.R, jnp.linalg.solve(M.T, rhs.T).T)


def cost_check(problem: LTRProblem, G: Float[ArrayLike, "p q"], *, shift: float = 0.0) -> dict:
    """An independent check of J(G): a second Lyapunov algorithm and the equation's residual.

    The cost is recomputed with the matrix-sign-function solver and from the
    other Lyapunov equation (trace(S X0~), eq. 21); the relative residuals of
    eq. (22a, 22b) are returned with it. A trustworthy cost has both values
    equal to many digits and residuals near machine precision (the trap of
    NOTES.md: a near-singular solve once returned a negative cost).

    Returns:
        dict with ``cost`` (kron, trace((Q + ...) L)), ``cost_sign`` (sign
        function, same formula), ``cost_dual`` (trace(S X0~)), ``residual_L``,
        ``residual_S`` (relative Frobenius residuals), ``spectral_abscissa``.
    """
    G = _check_gain(problem, G)
    n = problem.A_aug.shape[0]
    Ac = closed_loop(problem, G) + shift * jnp.eye(n)
    Qt = problem.Q + problem.C_aug.T @ G.T @ problem.R @ G @ problem.C_aug
    S, L = lyapunov_pair(problem, G, shift=shift, check=False)
    L2 = solve_lyapunov(Ac, problem.X0, check=False, method="sign")

    def rel(res, *terms):
        return float(jnp.linalg.norm(res) / sum(jnp.linalg.norm(t) for t in terms))

    return dict(
        cost=float(jnp.trace(Qt @ L)),
        cost_sign=float(jnp.trace(Qt @ L2)),
        cost_dual=float(jnp.trace(S @ problem.X0)),
        residual_L=rel(Ac @ L + L @ Ac.T + problem.X0, Ac @ L, L @ Ac.T, problem.X0),
        residual_S=rel(Ac.T @ S + S @ Ac + Qt, Ac.T @ S, S @ Ac, Qt),
        spectral_abscissa=float(jnp.max(jnp.real(jnp.linalg.eigvals(Ac - shift * jnp.eye(n))))),
    )
