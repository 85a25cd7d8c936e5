"""Choose the forward algorithm of ``jflex.solve_lyapunov`` by measurement.

Solves A X + X A^T + Q = 0 for random stable A (n = 8..24), single and batched
(vmap over 64 systems), with the candidate algorithms:

- ``kron``  : Kronecker system (A (x) I + I (x) A) vec X = -vec Q, LU + one refinement step (jflex default);
- ``sign``  : matrix-sign-function Newton iteration with determinant scaling (+ one refinement);
- ``eig``   : eigen-decomposition A = V diag(l) V^-1 (CPU/GPU via LAPACK eig; inaccurate for non-normal A);
- ``schur`` : Bartels-Stewart on the complex Schur form (jax.scipy.linalg.schur, CPU only);
- ``scipy`` : scipy.linalg.solve_continuous_lyapunov (reference, one system at a time in a Python loop).

Compile time is reported apart from run time (median of repeated calls of the
compiled function; best of 7, as the machine is shared). A second table gives the relative residual
||A X + X A^T + Q||_F / ||Q||_F near the stability boundary (spectral abscissa
-1e-2 ... -1e-8 for |lambda| ~ 100, non-normal A), which is where the
compensator optimiser operates.

Run: python benchmarks/bench_lyapunov.py  (writes benchmarks/results/bench_lyapunov.{csv,md})
"""

from __future__ import annotations

import os
import pathlib
import time

os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import scipy.linalg as sl  # noqa: E402

import jflex  # noqa: E402,F401  (enables float64)
from jflex.report import write_csv  # noqa: E402

RESULTS = pathlib.Path(__file__).parent / "results"
SIZES = (8, 12, 16, 24)
BATCH = 64
REPEATS = 7


def _lyap_eig(A, Q):
    lam, V = jnp.linalg.eig(A)
    Vinv = jnp.linalg.inv(V)
    Qt = Vinv @ Q.astype(V.dtype) @ Vinv.T
    Xt = -Qt / (lam[:, None] + lam[None, :])
    return jnp.real(V @ Xt @ V.T)


def _lyap_schur(A, Q):
    T, U = jax.scipy.linalg.schur(A.astype(jnp.complex128), output="complex")
    n = A.shape[0]
    C = -(U.conj().T @ Q @ U)
    eye = jnp.eye(n, dtype=T.dtype)
    # T Y + Y T^H = C, T upper triangular: columns from last to first.
    def body(i, Y):
        j = n - 1 - i
        rhs = C[:, j] - Y @ jnp.where(jnp.arange(n) > j, T[j, :].conj(), 0.0)
        y = jax.scipy.linalg.solve_triangular(T + T[j, j].conj() * eye, rhs, lower=False)
        return Y.at[:, j].set(y)
    Y = jax.lax.fori_loop(0, n, body, jnp.zeros((n, n), T.dtype))
    return jnp.real(U @ Y @ U.conj().T)


CANDIDATES = {
    # jflex's two forward methods through the public solver (check=False: no stability test).
    "kron": lambda A, Q: jflex.solve_lyapunov(A, Q, check=False, method="kron"),
    "sign": lambda A, Q: jflex.solve_lyapunov(A, Q, check=False, method="sign"),
    "eig": _lyap_eig,
    "schur": _lyap_schur,
}


def random_stable(rng, n, abscissa=-0.5, scale=1.0, nonnormal=0.0):
    M = rng.standard_normal((n, n))
    M = M - np.max(np.linalg.eigvals(M).real) * np.eye(n) + abscissa * np.eye(n)
    if nonnormal:
        S = np.eye(n) + nonnormal * np.triu(rng.standard_normal((n, n)), 1)
        M = S @ M @ np.linalg.inv(S)
        M = M - (np.max(np.linalg.eigvals(M).real) - abscissa) * np.eye(n)
    return scale * M


def near_boundary(rng, n, abscissa, condition=1e3):
    """A with n/2 complex pairs -a +- j w (w in [10, 100]), the slowest at `abscissa`, and a
    similarity of condition number about `condition` (like a compensator closed loop)."""
    k = n // 2
    w = np.sort(rng.uniform(10.0, 100.0, k))
    a = rng.uniform(0.05, 0.3, k) * w
    a[0] = -abscissa
    D = np.zeros((n, n))
    for i in range(k):
        D[2 * i:2 * i + 2, 2 * i:2 * i + 2] = [[-a[i], w[i]], [-w[i], -a[i]]]
    U, _, Vt = np.linalg.svd(rng.standard_normal((n, n)))
    S = U @ np.diag(np.logspace(0, np.log10(condition), n)) @ Vt
    return S @ D @ np.linalg.inv(S)


def _time(fn, *args):
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    compile_s = time.perf_counter() - t0
    runs = []
    for _ in range(REPEATS):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        runs.append(time.perf_counter() - t0)
    return compile_s, float(np.min(runs))


def residual(A, Q, X):
    return float(np.linalg.norm(A @ X + X @ A.T + Q) / np.linalg.norm(Q))


def backward_error(A, Q, X):
    """||A X + X A^T + Q||_F / (2 ||A||_F ||X||_F + ||Q||_F): rounding level for a backward-stable solver."""
    R = A @ X + X @ A.T + Q
    return float(np.linalg.norm(R) / (2 * np.linalg.norm(A) * np.linalg.norm(X) + np.linalg.norm(Q)))


def main():
    rng = np.random.default_rng(0)
    rows = []
    for n in SIZES:
        As = np.stack([random_stable(rng, n) for _ in range(BATCH)])
        Qs = np.stack([(lambda G: G @ G.T)(rng.standard_normal((n, n))) for _ in range(BATCH)])
        for name, fn in CANDIDATES.items():
            single = jax.jit(fn)
            batched = jax.jit(jax.vmap(fn))
            c1, t1 = _time(single, As[0], Qs[0])
            cb, tb = _time(batched, As, Qs)
            X = np.asarray(batched(As, Qs))
            res = max(residual(A, Q, Xi) for A, Q, Xi in zip(As, Qs, X))
            rows.append(dict(n=n, method=name, compile_s=c1 + cb, single_us=1e6 * t1,
                             batch64_us=1e6 * tb, max_rel_residual=res))
        t0 = time.perf_counter()
        sl.solve_continuous_lyapunov(As[0], -Qs[0])
        t1 = time.perf_counter() - t0
        t0 = time.perf_counter()
        Xs = [sl.solve_continuous_lyapunov(A, -Q) for A, Q in zip(As, Qs)]
        tb = time.perf_counter() - t0
        res = max(residual(A, Q, Xi) for A, Q, Xi in zip(As, Qs, Xs))
        rows.append(dict(n=n, method="scipy", compile_s=0.0, single_us=1e6 * t1, batch64_us=1e6 * tb,
                         max_rel_residual=res))
        # the public function (kron + custom_linear_solve wrapper, check=False)
        pub = jax.jit(lambda A, Q: jflex.solve_lyapunov(A, Q, check=False))
        c1, t1 = _time(pub, As[0], Qs[0])
        rows.append(dict(n=n, method="jflex.solve_lyapunov", compile_s=c1, single_us=1e6 * t1,
                         batch64_us=float("nan"), max_rel_residual=residual(As[0], Qs[0], np.asarray(pub(As[0], Qs[0])))))

    # accuracy near the stability boundary: n = 12, |lambda| in [10, 100], cond(S) = 1e3
    boundary_rows = []
    n = 12
    jitted = {name: jax.jit(fn) for name, fn in CANDIDATES.items()}
    for abscissa in (-1e-1, -1e-2, -1e-4, -1e-6, -1e-8):
        A = near_boundary(rng, n, abscissa)
        Q = np.eye(n)
        row = dict(abscissa=float(np.max(np.linalg.eigvals(A).real)))
        sols = {name: np.asarray(fn(A, Q)) for name, fn in jitted.items()}
        sols["scipy"] = sl.solve_continuous_lyapunov(A, -Q)
        for name, X in sols.items():
            row[name] = residual(A, Q, X)
            row[name + "_backward"] = backward_error(A, Q, X)
        boundary_rows.append(row)

    RESULTS.mkdir(exist_ok=True)
    write_csv(RESULTS / "bench_lyapunov.csv", rows)
    write_csv(RESULTS / "bench_lyapunov_boundary.csv", boundary_rows)
    lines = [
        f"Lyapunov solve, CPU ({jax.devices()[0].device_kind}), one thread; batch = vmap over {BATCH} systems "
        "(scipy: Python loop). Run time = best of 7 calls after compilation (shared machine).",
        "",
        "| n | method | compile (s) | single (us) | batch of 64 (us) | max rel. residual |",
        "|---|---|---|---|---|---|",
    ]
    lines += [f"| {r['n']} | {r['method']} | {r['compile_s']:.2f} | {r['single_us']:.1f} | {r['batch64_us']:.1f} | "
              f"{r['max_rel_residual']:.1e} |" for r in rows]
    names = (*CANDIDATES, "scipy")
    lines += ["", "Near the stability boundary (n = 12, 6 complex pairs, |lambda| in [10, 100], eigenvector "
              "condition ~1e3, Q = I). Each cell: ||A X + X A^T + Q|| / ||Q||  /  backward error "
              "||A X + X A^T + Q|| / (2 ||A|| ||X|| + ||Q||). ||X|| grows as 1/|abscissa|, so the first "
              "number grows too for every solver; the second is rounding level for a backward-stable one.", "",
              "| spectral abscissa | " + " | ".join(names) + " |",
              "|---|" + "---|" * len(names)]
    lines += [f"| {r['abscissa']:.1e} | " + " | ".join(f"{r[k]:.1e} / {r[k + '_backward']:.1e}" for k in names)
              + " |" for r in boundary_rows]
    text = "\n".join(lines)
    (RESULTS / "bench_lyapunov.md").write_text(text + "\n")
    print(text)


if __name__ == "__main__":
    main()
