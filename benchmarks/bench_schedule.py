"""The whole-circle gain schedule (issue 27): jflex.gain_schedule against a scipy loop over the same elements.

jflex: ``jflex.gain_schedule(ArmParams.paper_mu(), q2_grid_with_zero(N))`` (the bounded problem: rho = 1e-2,
margin 0.01, poles within 1000; continuation from q2 = 0 both ways, the two elements of a step in one
compiled call, then the active-set phase and the certificate per element). Compile time apart from run
time: a first call on a 3-point grid (compiles every program: the problem and element kernels, the face
Newton of each active set met) less a second, warm call on the same grid; then each grid warm.

scipy: the loop a user would write for the same elements: along the same continuation order (q2 = 0,
then +-step, ...), scipy.optimize.minimize(method="SLSQP") on J(G) of eq. (21) with its analytic gradient
(J = tr(Q~ L), A_c L + L A_c^T + X0 = 0 and the adjoint A_c^T P + P A_c + Q~ = 0 by
scipy.linalg.solve_continuous_lyapunov; dJ/dG = 2 (R G C~ L C~^T - B~^T P L C~^T)) subject to
alpha(A_c) <= -margin and max |lambda(A_c)| <= bound (numpy eigenvalues, gradients by SLSQP's finite
differences), from the neighbour's scipy result, else `jflex.stabilising_start` at that q2 (not
charged); q2 = 0 starts from jflex's q2 = 0 start design. Recorded per grid: wall time, designs per second,
how many elements each certifies (jflex: its certificate; scipy: feasible with J within 1e-6 of jflex's
or lower) and the median J ratio scipy / jflex.

    XLA_FLAGS=--xla_cpu_multi_thread_eigen=false taskset -c 1 python benchmarks/bench_schedule.py \
        [--grids 31,91,361] [--grid N] [--no-scipy] [--out DIR]

Writes DIR/bench_schedule.csv and .md (default benchmarks/results).

One process against two (jax.distributed): not measured here yet; that row belongs in `PROCESS_ROWS` below
(issue 27, part 3).
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np
import scipy.linalg
import scipy.optimize

import jflex
from jflex.batch import q2_grid_with_zero
from jflex.design import closed_loop, paper_ltr_problem
from jflex.report import write_csv

MARGIN, BOUND, RHO = 0.01, 1000.0, 1e-2
#: One process against two (jax.distributed, issue 27 part 3): rows to add here when measured.
PROCESS_ROWS: list[dict] = []


def scipy_element(problem, G0, maxiter=500):
    A, B, C = (np.asarray(x) for x in (problem.A_aug, problem.B_aug, problem.C_aug))
    Q, R, X0 = (np.asarray(x) for x in (problem.Q, problem.R, problem.X0))
    shape = G0.shape

    def ac(g):
        return A - B @ g.reshape(shape) @ C

    def f(g):
        G = g.reshape(shape)
        Ac = ac(g)
        if np.max(np.linalg.eigvals(Ac).real) >= 0:
            return 1e30, np.zeros_like(g)
        L = scipy.linalg.solve_continuous_lyapunov(Ac, -X0)
        Qt = Q + C.T @ G.T @ R @ G @ C
        P = scipy.linalg.solve_continuous_lyapunov(Ac.T, -Qt)
        grad = 2 * (R @ G @ C @ L @ C.T - B.T @ P @ L @ C.T)
        return float(np.trace(Qt @ L)), grad.ravel()

    cons = [dict(type="ineq", fun=lambda g: -MARGIN - np.max(np.linalg.eigvals(ac(g)).real)),
            dict(type="ineq", fun=lambda g: 1.0 - np.max(np.abs(np.linalg.eigvals(ac(g)))) / BOUND)]
    res = scipy.optimize.minimize(f, np.asarray(G0).ravel(), jac=True, method="SLSQP", constraints=cons,
                                  options=dict(maxiter=maxiter, ftol=1e-12))
    G = res.x.reshape(shape)
    ev = np.linalg.eigvals(ac(res.x))
    feasible = bool(ev.real.max() <= -MARGIN * (1 - 1e-6) and np.abs(ev).max() <= BOUND * (1 + 1e-6))
    return G, (f(res.x)[0] if feasible else np.inf), feasible


def scipy_schedule(model, grid, G_start):
    order = np.argsort(grid)
    pos = int(np.argmin(np.abs(grid[order])))
    problems = {i: paper_ltr_problem(jflex.fast_subsystem(model, float(grid[i])), (1, 3), RHO) for i in range(grid.size)}
    G, J = {}, {}
    t_run = 0.0
    for step in range(max(pos, grid.size - 1 - pos) + 1):
        members = [(order[pos], None)] if step == 0 else [
            (order[p], order[p - d]) for p, d in ((pos + step, 1), (pos - step, -1)) if 0 <= p < grid.size]
        for i, nb in members:
            G0 = G_start if nb is None else G[nb]
            ev = np.linalg.eigvals(np.asarray(closed_loop(problems[i], G0)))
            if not (ev.real.max() < -MARGIN and np.abs(ev).max() < BOUND):
                G0 = np.asarray(jflex.stabilising_start(problems[i], G0, target_abscissa=-1.2 * MARGIN)[0])
            t0 = time.perf_counter()
            G[i], J[i], _ = scipy_element(problems[i], G0)
            t_run += time.perf_counter() - t0
    return np.array([J[i] for i in range(grid.size)]), t_run


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--grids", default="31,91,361")
    ap.add_argument("--grid", type=int, default=None, help="one grid only (odd)")
    ap.add_argument("--no-scipy", action="store_true")
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results"))
    args = ap.parse_args()
    grids = [args.grid] if args.grid else [int(g) for g in args.grids.split(",")]
    params = jflex.ArmParams.paper_mu()
    model = jflex.arm_model(params)
    t0 = time.perf_counter()
    jflex.gain_schedule(model, q2_grid_with_zero(3))
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    small = jflex.gain_schedule(model, q2_grid_with_zero(3))
    warm = time.perf_counter() - t0
    compile_s = first - warm
    print(f"compile (first 3-point call less a warm one): {compile_s:.1f} s", flush=True)
    rows = []
    for n in grids:
        grid = q2_grid_with_zero(n)
        t0 = time.perf_counter()
        s = jflex.gain_schedule(model, grid, progress=True)
        t_j = time.perf_counter() - t0
        row = dict(grid=n, jflex_s=t_j, jflex_designs_per_s=n / t_j, jflex_certified=int(np.sum(s.converged)),
                   compile_s=compile_s)
        if not args.no_scipy:
            anchor = int(np.argmin(np.abs(grid)))
            J_s, t_s = scipy_schedule(model, grid, np.asarray(small.G[1]))
            ok = np.isfinite(J_s) & (J_s <= np.asarray(s.cost) * (1 + 1e-6))
            ratio = J_s / np.asarray(s.cost)
            row.update(scipy_s=t_s, scipy_designs_per_s=n / t_s, scipy_at_or_below_jflex=int(ok.sum()),
                       scipy_feasible=int(np.isfinite(J_s).sum()),
                       median_J_ratio_scipy_over_jflex=float(np.median(ratio[np.isfinite(ratio)])),
                       speed_x_scipy=t_s / t_j, q2_zero_J_jflex=float(s.cost[anchor]), q2_zero_J_scipy=float(J_s[anchor]))
        rows.append({k: (repr(float(v)) if isinstance(v, (float, np.floating)) else v) for k, v in row.items()})
        print(row, flush=True)
    rows += PROCESS_ROWS
    os.makedirs(args.out, exist_ok=True)
    write_csv(os.path.join(args.out, "bench_schedule.csv"), rows)
    keys = list(rows[0])
    lines = ["# bench_schedule", "", "Whole-circle gain schedule (paper_mu arm, rho 1e-2, margin 0.01, bound 1000), "
             "one core (taskset); see the script's docstring.", "", "| " + " | ".join(keys) + " |",
             "|" + "---|" * len(keys)]
    for r in rows:
        lines.append("| " + " | ".join(f"{float(r[k]):.4g}" if isinstance(r[k], str) else str(r[k]) for k in keys) + " |")
    lines += ["", "One process against two (jax.distributed): not measured yet (issue 27, part 3).", ""]
    from jflex.batch import atomic_write

    with atomic_write(os.path.join(args.out, "bench_schedule.md")) as f:
        f.write("\n".join(lines))


if __name__ == "__main__":
    main()
