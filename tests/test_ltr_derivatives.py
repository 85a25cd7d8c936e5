"""Closed-form derivatives of the LTR cost and the log-trace barrier (jflex.design).

The reference for every number is ``jax.value_and_grad`` / ``jax.hessian`` through
`jflex.solve_lyapunov` (implicit differentiation, tested against finite differences in
test_linalg.py and test_compensator.py): the closed forms must agree with it to rounding.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_compensator import paper_problem_and_start

from jflex.design import ltr_cost
from jflex.design.derivatives import (
    EIGENVECTOR_CONDITION_LIMIT,
    REFINEMENT_TOLERANCE,
    eig_solve_stacked,
    eigenvector_condition,
    shifted_factor,
    cost_derivatives,
    derivatives,
    eigen_factor,
    log_trace_derivatives,
)
from jflex.design.solvers import autodiff_model, barrier_objective, spectral_barrier, Objective, phi_model

MARGIN = 0.01


@pytest.fixture(scope="session")
def problem_and_start():
    return paper_problem_and_start((2, 2))


def _rel(a, b):
    return float(jnp.max(jnp.abs(a - b)) / jnp.max(jnp.abs(b)))


SOLVERS = ["eig", "kron"]


@pytest.mark.parametrize("solver", SOLVERS)
@pytest.mark.parametrize("shift", [0.0, MARGIN])
def test_cost_derivatives_equal_autodiff(problem_and_start, shift, solver):
    problem, G = problem_and_start
    J, g, H = jax.jit(lambda G: cost_derivatives(problem, G, shift=shift, solver=solver))(G)
    f = lambda G: ltr_cost(problem, G, shift=shift, check=False)  # noqa: E731
    assert abs(float(J) - float(f(G))) <= 1e-12 * float(f(G))
    assert _rel(g, jax.grad(f)(G)) < 1e-10
    assert _rel(H, jax.hessian(f)(G).reshape(G.size, G.size)) < 1e-10


@pytest.mark.parametrize("solver", SOLVERS)
@pytest.mark.parametrize("shift", [MARGIN, -0.5])
def test_log_trace_derivatives_equal_autodiff(problem_and_start, shift, solver):
    # shift = margin: the interior-point barrier; shift = -c: the stabilising start's function.
    problem, G = problem_and_start
    b, g, H = jax.jit(lambda G: log_trace_derivatives(problem, G, shift=shift, solver=solver))(G)
    f = lambda G: spectral_barrier(problem, G, shift, None)  # noqa: E731
    assert abs(float(b) - float(f(G))) <= 1e-12 * abs(float(f(G)))
    assert _rel(g, jax.grad(f)(G)) < 1e-10
    assert _rel(H, jax.hessian(f)(G).reshape(G.size, G.size)) < 1e-10


def _max_pole(problem, G):
    return float(np.max(np.abs(np.linalg.eigvals(np.asarray(problem.A_aug - problem.B_aug @ G @ problem.C_aug)))))


@pytest.mark.parametrize("bounded", [False, True])
@pytest.mark.parametrize("formulation", ["margin", "shifted"])
def test_phi_model_equals_autodiff_of_phi(problem_and_start, formulation, bounded):
    # The optimiser's model is the exact (value, gradient, Hessian) of barrier_objective, and inf where infeasible;
    # bounded: with the pole-magnitude barrier at 1.2 times the start's largest |pole|.
    problem, G = problem_and_start
    bound = 1.2 * _max_pole(problem, G) if bounded else None
    obj = Objective(problem, G)
    mu = 1e-2 * float(ltr_cost(problem, G, check=False))
    closed = jax.jit(phi_model(obj, formulation, MARGIN, bound))
    auto = jax.jit(autodiff_model(lambda G, mu: barrier_objective(obj, G, mu, formulation, MARGIN, bound)))
    for a, b in zip(closed(G, mu), auto(G, mu)):
        assert _rel(a, b) < 1e-10
    # A gain that destabilises the loop (10x the start, sign flipped) has phi = inf.
    assert not np.isfinite(float(closed(-10.0 * G, mu)[0]))
    if bounded:
        # With the bound below the start's largest |pole|, the start itself is infeasible.
        tight = jax.jit(phi_model(obj, formulation, MARGIN, 0.9 * _max_pole(problem, G)))
        assert not np.isfinite(float(tight(G, mu)[0]))


@pytest.mark.parametrize("factor", [1.05, 3.0])
def test_cayley_barrier_derivatives_equal_autodiff(problem_and_start, factor):
    # The closed form of the pole-magnitude barrier log trace X_r of the Cayley transform of A_c / r,
    # at r just above the start's largest |pole| (1.05: near the bound) and well above it, against
    # jax.hessian through solve_lyapunov of the explicitly formed transform (which is also the
    # "kron" fallback of this term, so only "eig" is compared here).
    solver = "eig"
    from jflex import solve_lyapunov

    problem, G = problem_and_start
    r = factor * _max_pole(problem, G)
    eye = jnp.eye(problem.A_aug.shape[0])

    def f(G):
        M = (problem.A_aug - problem.B_aug @ G @ problem.C_aug) / r
        return jnp.log(jnp.trace(solve_lyapunov(jnp.linalg.solve(M - eye, M + eye), eye, check=False)))

    (b, g, H), = jax.jit(lambda G: derivatives(problem, G, (("cayley_log_trace", r),), solver=solver))(G)
    assert abs(float(b) - float(f(G))) <= 1e-12 * abs(float(f(G)))
    assert _rel(g, jax.grad(f)(G)) < 1e-10
    assert _rel(H, jax.hessian(f)(G).reshape(G.size, G.size)) < 1e-9


def _eig_solve(factor, Q, *, shift=0.0, transpose=False, refine=2):
    """One equation A_s X + X A_s^T + Q = 0 (transposed if asked), A_s = A + shift I, by the library's
    stacked eigen-basis solve: (X, its relative residual)."""
    lam, As = shifted_factor(factor, shift)
    X, residual, _ = eig_solve_stacked(factor.V, factor.Vinv, Q[None], lam[None], As[None],
                                        transpose=transpose, refine=refine)
    return X[0], residual


def test_eig_solve_residual_and_condition():
    # A random stable 12 x 12 loop: both equations solved to rounding (relative residual ~ 1e-16).
    rng = np.random.default_rng(3)
    M = rng.normal(size=(12, 12))
    A = jnp.asarray(M - (np.max(np.linalg.eigvals(M).real) + 0.5) * np.eye(12))
    Q = jnp.asarray(rng.normal(size=(12, 12)))
    Q = Q @ Q.T
    factor = eigen_factor(A)
    for transpose in (False, True):
        X, r = _eig_solve(factor, Q, shift=0.1, transpose=transpose)
        As = (A + 0.1 * jnp.eye(12)).T if transpose else A + 0.1 * jnp.eye(12)
        assert float(r) < 1e-14
        assert float(jnp.max(jnp.abs(As @ X + X @ As.T + Q))) < 1e-12 * float(jnp.max(jnp.abs(Q)))
    # A nearly defective matrix (a Jordan block split by 1e-12): the eigenvector matrix has a
    # condition number of about 1 / 1e-12, above the limit at which "auto" falls back to Kronecker.
    J = jnp.asarray([[-1.0, 1.0], [0.0, -1.0 - 1e-12]])
    assert float(eigenvector_condition(eigen_factor(J))) > EIGENVECTOR_CONDITION_LIMIT


def test_eig_solve_refines_only_above_rounding():
    # The refinement stops once the relative residual is at most REFINEMENT_TOLERANCE (4 eps): a solve
    # already there is returned unrefined (bitwise the refine=0 solution), one above it is refined
    # until it is below. Loops A = S diag(lam) S^-1 with eigenvector matrices S of condition 1e2.
    rng = np.random.default_rng(5)
    tol = REFINEMENT_TOLERANCE
    refined, unrefined = 0, 0
    for _ in range(6):
        S = (np.linalg.qr(rng.normal(size=(12, 12)))[0] @ np.diag(np.logspace(0, -2, 12))
             @ np.linalg.qr(rng.normal(size=(12, 12)))[0])
        factor = eigen_factor(jnp.asarray(S @ np.diag(-np.linspace(0.5, 3, 12)) @ np.linalg.inv(S)))
        X0, r0 = _eig_solve(factor, jnp.eye(12), refine=0)
        X, r = _eig_solve(factor, jnp.eye(12))
        assert float(r) <= tol
        if float(r0) <= tol:
            unrefined += 1
            assert bool(jnp.all(X == X0))
        else:
            refined += 1
            assert float(r) < float(r0)
    assert refined >= 1 and unrefined >= 1, (refined, unrefined)


def test_auto_solver_falls_back_to_kronecker(problem_and_start, monkeypatch):
    # White-box on purpose: the only test that reaches into the module (its eigen-basis terms), to make
    # the two branches of "auto" tell apart.
    import jflex.design._ltr_derivatives as ltr_derivatives

    # An eigen-basis cost term made wrong (doubled) and every residual counted as inaccurate (tolerance
    # below zero): "auto" must return the Kronecker numbers, "eig" the wrong ones.
    # `derivatives` is compiled and cached: the patches are seen by its uncompiled function only.
    problem, G = problem_and_start
    terms = (("cost", 0.0), ("log_trace", MARGIN))
    uncompiled = derivatives.__wrapped__
    kron = uncompiled(problem, G, terms, solver="kron")
    real = ltr_derivatives._EIG_TERMS["cost"]
    monkeypatch.setitem(ltr_derivatives._EIG_TERMS, "cost", real._replace(value=lambda prep, X: 2.0 * real.value(prep, X)))
    monkeypatch.setattr(ltr_derivatives, "EIGEN_RESIDUAL_TOLERANCE", -1.0)
    auto = uncompiled(problem, G, terms, solver="auto")
    eig = uncompiled(problem, G, terms, solver="eig")
    for a, b in zip(jax.tree_util.tree_leaves(auto), jax.tree_util.tree_leaves(kron)):
        assert _rel(a, b) < 1e-10
    assert abs(float(eig[0][0]) / float(kron[0][0]) - 2.0) < 1e-10
    with pytest.raises(ValueError, match="solver must be one of"):
        derivatives(problem, G, terms, solver="schur")


def test_eager_calls_do_not_recompile(problem_and_start, count_compiles):
    # Called outside jit, the eigen-basis derivatives (a refinement while_loop and the Kronecker
    # fallback cond, on fresh closures) were traced and compiled again at every call: about 1 s and
    # 9 MB each (measured: 300 calls of cost_derivatives grew the process from 0.6 to 3.2 GB). A
    # second call with new values of the same shapes must compile nothing.
    problem, G = problem_and_start
    cost_derivatives(problem, G)
    log_trace_derivatives(problem, G, shift=MARGIN)
    gains = [jnp.asarray(np.asarray(G) * scale) for scale in (1.0 + 1e-9, 1.0 - 1e-9)]
    with count_compiles() as compiled:
        for Gs in gains:
            jax.block_until_ready(cost_derivatives(problem, Gs))
            jax.block_until_ready(log_trace_derivatives(problem, Gs, shift=MARGIN))
    assert compiled == []


def test_stabilising_function_near_zero_gain(problem_and_start):
    # Next to G = 0 the augmented loop is nearly defective (P0 is nilpotent, the plant undamped): the
    # eigen basis is ill-conditioned there, and "auto" must still give the derivatives of the
    # stabilising start's function log trace X_c (c = 0.05 above the abscissa) to 1e-8 relative.
    problem, G = problem_and_start
    G_small = 1e-3 * G
    factor = eigen_factor(problem.A_aug - problem.B_aug @ G_small @ problem.C_aug)
    c = float(jnp.max(factor.lam.real)) + 0.05
    b, g, H = jax.jit(lambda G: log_trace_derivatives(problem, G, shift=-c))(G_small)
    f = lambda G: spectral_barrier(problem, G, -c, None)  # noqa: E731
    assert abs(float(b) - float(f(G_small))) <= 1e-10 * abs(float(f(G_small)))
    assert _rel(g, jax.grad(f)(G_small)) < 1e-8
    assert _rel(H, jax.hessian(f)(G_small).reshape(G.size, G.size)) < 1e-8
