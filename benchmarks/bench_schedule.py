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

One process against two (jax.distributed, issue 27 part 3): ``--processes 1,2`` starts, for each count P,
P worker processes of this script on this host (`jflex.batch.initialize_processes`, coordinator on
127.0.0.1, one CPU device per process, gloo collectives); every worker makes the first 3-point call
(compilation) and a warm one, then the schedule on each grid of ``--process-grids``; process 0 reports
the times, and the main process checks that every P gives the same costs and gains as P = 1 (bitwise).
With ``--pin`` worker i runs on core i (os.sched_setaffinity); without it the workers share the cores
this command was given (``taskset -c 0``: one core, so two processes can only show their overhead).

    XLA_FLAGS=--xla_cpu_multi_thread_eigen=false taskset -c 0 python benchmarks/bench_schedule.py \
        [--grids 7,13,31] [--grid N] [--no-scipy] [--processes 1,2] [--process-grids 7,13] [--pin] [--out DIR]

Writes DIR/bench_schedule.csv and .md (default benchmarks/results).
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import time

import numpy as np
import scipy.linalg
import scipy.optimize

import jflex
from jflex.batch import q2_grid_with_zero
from jflex.design import closed_loop, paper_ltr_problem
from jflex.report import write_csv

MARGIN, BOUND, RHO = 0.01, 1000.0, 1e-2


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


def worker(processes: int, process_id: int, port: int, grids: list[int], pin: bool) -> None:
    """One process of a P-process run: compile (3-point grid), then each grid; process 0 prints one JSON line each."""
    if pin:
        os.sched_setaffinity(0, {process_id % os.cpu_count()})
    if processes > 1:
        jflex.batch.initialize_processes(processes, process_id, f"127.0.0.1:{port}")
    model = jflex.arm_model(jflex.ArmParams.paper_mu())
    t0 = time.perf_counter()
    jflex.gain_schedule(model, q2_grid_with_zero(3))
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    jflex.gain_schedule(model, q2_grid_with_zero(3))
    warm = time.perf_counter() - t0
    for n in grids:
        t0 = time.perf_counter()
        s = jflex.gain_schedule(model, q2_grid_with_zero(n))
        t = time.perf_counter() - t0
        if jflex.batch.is_main_process():
            print(json.dumps(dict(processes=processes, grid=n, run_s=t, designs_per_s=n / t, compile_s=first - warm,
                                  certified=int(np.sum(s.converged)), cost=np.asarray(s.cost).tolist(),
                                  G=np.asarray(s.G).ravel().tolist())), flush=True)


def process_rows(counts: list[int], grids: list[int], pin: bool, timeout: float = 3000.0) -> list[dict]:
    """Rows of one process against several (`worker`), each P against P = 1 (the first count)."""
    env = dict(os.environ)
    env["XLA_FLAGS"] = " ".join(f for f in env.get("XLA_FLAGS", "").split()
                                if not f.startswith("--xla_force_host_platform_device_count"))
    found = {}
    for p in counts:
        with socket.socket() as sock:
            sock.bind(("127.0.0.1", 0))
            port = sock.getsockname()[1]
        t0 = time.perf_counter()
        procs = [subprocess.Popen([sys.executable, __file__, "--worker", f"{p},{i},{port}",
                                   "--grids", ",".join(map(str, grids))] + (["--pin"] if pin else []),
                                  env=env, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
                 for i in range(p)]
        out = [proc.communicate(timeout=timeout)[0] for proc in procs]
        if any(proc.returncode for proc in procs):
            raise RuntimeError(f"a worker failed: {[proc.returncode for proc in procs]}")
        found[p] = ([json.loads(line) for line in out[0].splitlines() if line.startswith("{")],
                    time.perf_counter() - t0)
    rows = []
    base = {r["grid"]: r for r in found[counts[0]][0]}
    for p in counts:
        for r in found[p][0]:
            b = base[r["grid"]]
            rows.append(dict(processes=p, grid=r["grid"], run_s=r["run_s"], designs_per_s=r["designs_per_s"],
                             compile_s=r["compile_s"], certified=r["certified"], speedup=b["run_s"] / r["run_s"],
                             same_as_one_process=all(np.array_equal(np.asarray(r[k], float), np.asarray(b[k], float), equal_nan=True)
                                                     for k in ("cost", "G")),
                             max_rel_cost_difference=float(np.max(np.abs(np.subtract(r["cost"], b["cost"]))
                                                                  / np.abs(b["cost"]))),
                             process_wall_s=found[p][1], pinned=pin,
                             cores=len(os.sched_getaffinity(0)) if not pin else p))
    return rows


def _table(rows: list[dict]) -> list[str]:
    keys = list(rows[0])
    lines = ["| " + " | ".join(keys) + " |", "|" + "---|" * len(keys)]
    for r in rows:
        lines.append("| " + " | ".join(f"{float(r[k]):.4g}" if isinstance(r[k], (str, float)) and not isinstance(
            r[k], bool) else str(r[k]) for k in keys) + " |")
    return lines


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--grids", default="7,13,31")
    ap.add_argument("--grid", type=int, default=None, help="one grid only (odd)")
    ap.add_argument("--no-scipy", action="store_true")
    ap.add_argument("--processes", default="1,2", help="process counts of the one-against-several rows ('' none)")
    ap.add_argument("--process-grids", default="7,13", help="grids of the one-against-several rows")
    ap.add_argument("--pin", action="store_true", help="worker i of a several-process run on core i")
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results"))
    ap.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    grids = [args.grid] if args.grid else [int(g) for g in args.grids.split(",")]
    if args.worker:
        p, i, port = (int(x) for x in args.worker.split(","))
        worker(p, i, port, grids, args.pin)
        return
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
    os.makedirs(args.out, exist_ok=True)
    write_csv(os.path.join(args.out, "bench_schedule.csv"), rows)  # before the process rows, which take long
    counts = [int(p) for p in args.processes.split(",") if p.strip()]
    prows = process_rows(counts, [int(g) for g in args.process_grids.split(",")], args.pin) if counts else []
    for r in prows:
        print(r, flush=True)
    lines = ["# bench_schedule", "", "Whole-circle gain schedule (paper_mu arm, rho 1e-2, margin 0.01, bound 1000), "
             f"on {len(os.sched_getaffinity(0))} core(s) (taskset); see the script's docstring. Seconds of wall "
             "time; compile_s is the first 3-point call less a warm one (with the persistent compilation cache "
             "as it stood), apart from jflex_s.", "", *_table(rows), ""]
    if prows:
        write_csv(os.path.join(args.out, "bench_schedule_processes.csv"), prows)
        lines += ["## One process against several (jax.distributed, 127.0.0.1, gloo)", "", *_table(prows), "",
                  "run_s: the schedule call on that grid after compilation (each process computes, the gather to "
                  "every process included); compile_s: the first 3-point call less a warm one; process_wall_s: "
                  "the whole worker run (start-up, jax.distributed, compilation, every grid); same_as_one_process: "
                  "costs and gains equal bitwise to the one-process run's. "
                  + ("Worker i pinned to core i." if args.pin else
                     f"Workers not pinned: they share the {len(os.sched_getaffinity(0))} core(s) this command was "
                     "given, so a second process can add no speed, only its overhead."), ""]
    from jflex.batch import atomic_write

    with atomic_write(os.path.join(args.out, "bench_schedule.md")) as f:
        f.write("\n".join(lines))


if __name__ == "__main__":
    main()
