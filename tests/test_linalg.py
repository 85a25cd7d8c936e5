"""Tests of jflex.linalg: Lyapunov, CARE/LQR, their implicit derivatives, helpers.

Independent references: scipy.linalg (solve_continuous_lyapunov, solve_continuous_are),
python-control (control.lyap, control.lqr), central finite differences, and identities.
"""

import control
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg as sl

from jflex.linalg import (
    is_stable,
    lqr,
    modal_damping,
    riccati_residual,
    solve_care,
    solve_lyapunov,
    spectral_abscissa,
)

SIZES = (2, 8, 16, 24)


def _random_stable(rng, n, abscissa=-0.3):
    M = rng.standard_normal((n, n))
    return M - (np.max(np.linalg.eigvals(M).real) - abscissa) * np.eye(n)


def _spd(rng, n):
    G = rng.standard_normal((n, n))
    return G @ G.T + 0.1 * np.eye(n)


@pytest.fixture(scope="session")
def systems():
    """Random stable A, SPD Q, B (n x 2 or so), SPD R for each size.

    Drawn from their own seeded generator, not the session ``rng``: the draw must not
    depend on which tests ran before (the test order changes with the suite).
    """
    rng = np.random.default_rng(1)
    out = {}
    for n in SIZES:
        m = max(1, n // 4)
        out[n] = dict(A=_random_stable(rng, n), Q=_spd(rng, n), B=rng.standard_normal((n, m)), R=_spd(rng, m))
    return out


def _rel(a, b):
    return np.max(np.abs(np.asarray(a) - np.asarray(b))) / np.max(np.abs(np.asarray(b)))


# --------------------------------------------------------------------------- Lyapunov


@pytest.mark.parametrize("n", SIZES)
def test_lyapunov_residual_and_references(systems, n):
    """Residual ||A X + X A^T + Q|| / ||Q|| < 1e-10; X equals scipy's and control.lyap's to 1e-9."""
    A, Q = systems[n]["A"], systems[n]["Q"]
    X = np.asarray(solve_lyapunov(A, Q))
    assert np.linalg.norm(A @ X + X @ A.T + Q) / np.linalg.norm(Q) < 1e-10
    assert _rel(X, sl.solve_continuous_lyapunov(A, -Q)) < 1e-9
    assert _rel(X, control.lyap(A, Q)) < 1e-9  # control.lyap solves A X + X A^T + Q = 0


@pytest.mark.parametrize("n", (8, 24))
def test_lyapunov_sign_method_agrees(systems, n):
    """The sign-function forward algorithm gives scipy's solution to 1e-9."""
    A, Q = systems[n]["A"], systems[n]["Q"]
    X = solve_lyapunov(A, Q, method="sign")
    assert _rel(X, sl.solve_continuous_lyapunov(A, -Q)) < 1e-9


def test_lyapunov_nonsymmetric_rhs(systems, rng):
    """A non-symmetric Q (as in the adjoint equations) is solved exactly as scipy does."""
    A = systems[8]["A"]
    Q = rng.standard_normal((8, 8))
    assert _rel(solve_lyapunov(A, Q), sl.solve_continuous_lyapunov(A, -Q)) < 1e-9


def _lyap_objective(A0, Q0, dA, dQ, W):
    def f(g):
        X = solve_lyapunov(A0 + g[0] * dA, Q0 + g[1] * dQ)
        return jnp.sum(W * X) + jnp.trace(X @ X)

    return f


@pytest.fixture(scope="session")
def lyap_problem(systems):
    n = 8
    A0, Q0 = systems[n]["A"], systems[n]["Q"]
    rng = np.random.default_rng(2)
    dA, dQ, W = (rng.standard_normal((n, n)) for _ in range(3))
    # Scale the direction so that A0 + g dA stays well inside the stable region for |g| <= 0.1
    # (||0.1 dA||_2 = a tenth of A0's distance to instability): the finite differences then
    # measure the derivative, not the blow-up of X near the boundary.
    distance = -np.max(np.linalg.eigvals(A0).real)
    dA *= distance / np.linalg.norm(dA, 2)
    return _lyap_objective(A0, Q0, dA, dQ, W), np.array([0.05, -0.1])


def test_lyapunov_gradient_vs_finite_differences(lyap_problem):
    """jax.grad (reverse mode: adjoint Lyapunov solve) equals central differences to 1e-6 relative."""
    f, g0 = lyap_problem
    grad = np.asarray(jax.grad(f)(g0))
    h = 1e-5
    fd = np.array([(f(g0 + h * e) - f(g0 - h * e)) / (2 * h) for e in np.eye(2)])
    assert _rel(grad, fd) < 1e-6


def test_lyapunov_hessian_vs_finite_differences(lyap_problem):
    """jax.hessian (forward over reverse) equals central differences of jax.grad to 1e-6 relative."""
    f, g0 = lyap_problem
    H = np.asarray(jax.hessian(f)(g0))
    grad = jax.grad(f)
    h = 1e-5
    fd = np.stack([(grad(g0 + h * e) - grad(g0 - h * e)) / (2 * h) for e in np.eye(2)])
    assert _rel(H, fd) < 1e-6
    assert np.allclose(H, H.T, rtol=1e-10, atol=0)


def test_lyapunov_hvp_in_A_vs_finite_differences(systems, rng):
    """Hessian-vector product jvp(grad) w.r.t. the full matrix A equals central differences of the gradient."""
    A0, Q0 = systems[8]["A"], systems[8]["Q"]
    V = rng.standard_normal(A0.shape)

    def f(A):
        return jnp.trace(solve_lyapunov(A, Q0) @ Q0)

    grad = jax.jit(jax.grad(f))
    _, hvp = jax.jvp(grad, (jnp.asarray(A0),), (jnp.asarray(V),))
    h = 1e-5
    fd = (grad(A0 + h * V) - grad(A0 - h * V)) / (2 * h)
    assert _rel(hvp, fd) < 1e-6


def test_lyapunov_vmap_equals_loop(rng):
    """vmap over a batch of 5 systems gives the per-system solutions (to rounding, 1e-12)."""
    As = np.stack([_random_stable(rng, 6) for _ in range(5)])
    Qs = np.stack([_spd(rng, 6) for _ in range(5)])
    batched = jax.vmap(solve_lyapunov)(As, Qs)
    for A, Q, X in zip(As, Qs, batched):
        assert _rel(X, solve_lyapunov(A, Q)) < 1e-12


@pytest.mark.parametrize(
    "A_shape, Q_shape, match",
    [((3, 4), (3, 3), "A must be square"), ((3, 3), (4, 4), "Q must have the shape"), ((3,), (3, 3), "2-D")],
)
def test_lyapunov_shape_errors(A_shape, Q_shape, match):
    with pytest.raises(ValueError, match=match):
        solve_lyapunov(np.ones(A_shape), np.ones(Q_shape))


def test_lyapunov_unstable_eager_raises_with_abscissa():
    """A = diag(-1, 0.5): spectral abscissa 0.5 is named in the error."""
    with pytest.raises(ValueError, match=r"not stable \(spectral abscissa 0.5"):
        solve_lyapunov(np.diag([-1.0, 0.5]), np.eye(2))


def test_lyapunov_unstable_traced_raises():
    """Under jit, and under vmap with one unstable member, the result is an error, not NaN."""
    with pytest.raises(Exception, match="not stable"):
        jax.block_until_ready(jax.jit(solve_lyapunov)(np.diag([-1.0, 0.5]), np.eye(2)))
    As = np.stack([-np.eye(2), np.diag([-1.0, 0.5])])
    with pytest.raises(Exception, match="not stable"):
        jax.block_until_ready(jax.vmap(solve_lyapunov)(As, np.stack([np.eye(2)] * 2)))


def test_lyapunov_check_false_solves_linear_equation():
    """check=False on an unstable (but solvable) A returns the solution of the linear equation:
    for A = diag(1, 2), Q = I, X = diag(-1/2, -1/4)."""
    X = jax.jit(lambda A, Q: solve_lyapunov(A, Q, check=False))(np.diag([1.0, 2.0]), np.eye(2))
    np.testing.assert_allclose(X, np.diag([-0.5, -0.25]), rtol=1e-14, atol=1e-15)


# --------------------------------------------------------------------------- CARE / LQR


@pytest.mark.parametrize("n", SIZES)
def test_care_residual_and_references(systems, n):
    """Riccati residual < 1e-10 relative; P equals scipy's, K equals control.lqr's, to 1e-9."""
    s = systems[n]
    K, P = lqr(s["A"], s["B"], s["Q"], s["R"])
    assert float(riccati_residual(s["A"], s["B"], s["Q"], s["R"], P)) < 1e-10
    assert _rel(P, sl.solve_continuous_are(s["A"], s["B"], s["Q"], s["R"])) < 1e-9
    K_control, _, _ = control.lqr(s["A"], s["B"], s["Q"], s["R"])
    assert _rel(K, K_control) < 1e-9


def test_care_unstable_open_loop_undamped():
    """An undamped oscillator pair plus an unstable real mode: scipy's stabilising solution is found."""
    A = np.array([[0.0, 1.0, 0.0], [-4.0, 0.0, 0.0], [0.0, 0.0, 0.5]])
    B = np.array([[0.0], [1.0], [1.0]])
    Q, R = np.diag([1.0, 0.0, 1.0]), np.eye(1)
    P = solve_care(A, B, Q, R)
    assert _rel(P, sl.solve_continuous_are(A, B, Q, R)) < 1e-9


def test_eager_solves_do_not_recompile(systems, count_compiles):
    """A second eager call with new values of the same shapes compiles nothing.

    solve_care's sign iteration is a `lax.while_loop`; called eagerly on a fresh closure it was
    traced and compiled again at every call (0.2 s each, and the process grew), until
    `_linalg._matrix_sign` was compiled once. Same check for the two Lyapunov methods.
    """
    s = systems[8]
    A_cl = s["A"] - s["B"] @ lqr(s["A"], s["B"], s["Q"], s["R"])[0]
    for method in ("kron", "sign"):
        solve_lyapunov(A_cl, s["Q"], method=method)
    inputs = [(np.asarray(s["Q"]) * scale, np.asarray(A_cl) * scale) for scale in (1.0 + 1e-9, 1.0 - 1e-9)]
    with count_compiles() as compiled:
        for Q, A in inputs:
            jax.block_until_ready(lqr(s["A"], s["B"], Q, s["R"]))
            for method in ("kron", "sign"):
                jax.block_until_ready(solve_lyapunov(A, s["Q"], method=method))
    assert compiled == []


@pytest.fixture(scope="session")
def lqr_problem(systems, rng):
    s = systems[8]
    dA, dQ, W = rng.standard_normal((8, 8)), rng.standard_normal((8, 8)), rng.standard_normal((2, 8))
    dQ = dQ + dQ.T
    dB, dR = rng.standard_normal((8, 2)), np.array([[0.3, 0.1], [0.1, -0.2]])

    def f(g):
        K, P = lqr(s["A"] + g[0] * dA, s["B"] + g[1] * dB, s["Q"] + g[2] * dQ, s["R"] + g[3] * dR)
        return jnp.sum(W * K) + jnp.trace(P)

    return f, np.array([0.02, -0.03, 0.01, 0.05])


def test_lqr_gradient_vs_finite_differences(lqr_problem):
    """jax.grad of a function of (K, P) w.r.t. perturbations of A, B, Q, R equals central differences (1e-6)."""
    f, g0 = lqr_problem
    grad = np.asarray(jax.grad(f)(g0))
    h = 1e-5
    fd = np.array([(f(g0 + h * e) - f(g0 - h * e)) / (2 * h) for e in np.eye(4)])
    assert _rel(grad, fd) < 1e-6


def test_lqr_hvp_vs_finite_differences(lqr_problem, rng):
    """Hessian-vector product jvp(grad) equals central differences of jax.grad (1e-6 relative)."""
    f, g0 = lqr_problem
    v = rng.standard_normal(4)
    grad = jax.jit(jax.grad(f))
    _, hvp = jax.jvp(grad, (jnp.asarray(g0),), (jnp.asarray(v),))
    h = 1e-5
    fd = (grad(g0 + h * v) - grad(g0 - h * v)) / (2 * h)
    assert _rel(hvp, fd) < 1e-6


def test_lqr_vmap_equals_loop(rng):
    """vmap of lqr over 4 systems equals the loop (to 1e-12)."""
    As = np.stack([_random_stable(rng, 6, abscissa=0.5) for _ in range(4)])  # open-loop unstable
    Bs = rng.standard_normal((4, 6, 2))
    Q, R = np.eye(6), np.eye(2)
    Ks, Ps = jax.vmap(lqr, in_axes=(0, 0, None, None))(As, Bs, Q, R)
    for A, B, K, P in zip(As, Bs, Ks, Ps):
        K1, P1 = lqr(A, B, Q, R)
        assert _rel(K, K1) < 1e-12 and _rel(P, P1) < 1e-12


@pytest.mark.parametrize(
    "shapes, match",
    [
        (((3, 3), (4, 1), (3, 3), (1, 1)), "B must have 3 rows"),
        (((3, 3), (3, 1), (2, 2), (1, 1)), "Q must have the shape"),
        (((3, 3), (3, 1), (3, 3), (2, 2)), r"R must be \(1, 1\)"),
        (((3, 2), (3, 1), (3, 3), (1, 1)), "A must be square"),
    ],
)
def test_care_shape_errors(shapes, match):
    with pytest.raises(ValueError, match=match):
        lqr(*(np.ones(s) for s in shapes))


def test_care_not_stabilisable_raises():
    """B = 0 with an unstable A has no stabilising solution: eager ValueError, traced runtime error."""
    A, B, Q, R = np.diag([1.0, -1.0]), np.zeros((2, 1)), np.eye(2), np.eye(1)
    with pytest.raises(ValueError, match="did not find a stabilising solution"):
        solve_care(A, B, Q, R)
    with pytest.raises(Exception, match="did not find a stabilising solution"):
        jax.block_until_ready(jax.jit(solve_care)(A, B, Q, R))


# --------------------------------------------------------------------------- helpers


def test_spectral_abscissa_and_gradient(systems, rng):
    """Equals numpy's max Re(eig); its gradient equals central differences (simple rightmost eigenvalue)."""
    A = systems[8]["A"]
    assert abs(float(spectral_abscissa(A)) - np.max(np.linalg.eigvals(A).real)) < 1e-12
    assert bool(is_stable(A)) and not bool(is_stable(A, margin=0.31))  # abscissa is -0.3 by construction
    V = rng.standard_normal(A.shape)
    d = float(jnp.sum(jax.grad(spectral_abscissa)(A) * V))
    h = 1e-6
    fd = (np.max(np.linalg.eigvals(A + h * V).real) - np.max(np.linalg.eigvals(A - h * V).real)) / (2 * h)
    assert abs(d - fd) < 1e-6 * max(1.0, abs(fd))


def test_modal_damping_recovers_pairs():
    """Eigenvalues -z w +- j w sqrt(1 - z^2), given shuffled, give back (z, w) sorted by w."""
    zeta = np.array([0.3, 0.05, 0.7])
    omega = np.array([50.0, 2.0, 10.0])
    upper = -zeta * omega + 1j * omega * np.sqrt(1 - zeta**2)
    ev = np.concatenate([upper, upper.conj()])[[0, 4, 2, 1, 5, 3]]
    damping, freq = modal_damping(ev)
    order = np.argsort(omega)
    np.testing.assert_allclose(freq, omega[order], rtol=1e-14)
    np.testing.assert_allclose(damping, zeta[order], rtol=1e-13)


def test_modal_damping_rejects_real_eigenvalues():
    with pytest.raises(ValueError, match="complex-conjugate pairs"):
        modal_damping(np.array([-1.0, -2.0, -1 + 2j, -1 - 2j]))
