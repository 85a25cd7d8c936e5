"""Batched design over q2: jflex's gain schedule (one compiled call) against a Python loop of a scipy reference.

Each of the n q2 values gets its own LQR target K*(q2) and LTR problem (eq. 24-27)
and is optimised from the same warm start (the stabilising start at q2 = 0):

- jflex: `jflex.batch.gain_schedule` (interior-point trust-region Newton
  with the exact Hessian from JAX, sharded over the devices, ``lax.map`` inside
  a device), for a fixed budget of Newton iterations;
- reference: per q2, the scipy reference of `bench_optimisers.scipy_reference`
  (BFGS per barrier stage on the same barrier function and mu schedule, with
  scipy.linalg.solve_continuous_lyapunov and the analytic gradients), in a
  Python loop.

Reported: designs per second for the fixed budget, the costs each reaches, how
many elements converged (relative stationarity <= 1e-6), and the time jflex
needs until every timed element is at or below the reference's final cost
(the smallest budget of a ladder 1, 2, 3, 5, ..., 100, 105, ..., 200, 250, 300, 500, 1000 iterations that gets
there, each budget a separate timed call). Compile time apart.

    python benchmarks/bench_batched_design.py [--n 64] [--reference-n 8] [--iterations 30]

The reference loop is timed on ``--reference-n`` of the q2 values (its time per
design is then multiplied out; say so in the table).
"""

from __future__ import annotations

import argparse
import time

import jax
import numpy as np
from bench_optimisers import assess, scipy_reference
from bench_sweep import time_best, write_tables

import jflex
from jflex.batch import gain_schedule
from jflex.control import FastGain
from jflex.design import CompensatorStructure, ltr_problem, stabilising_start

BUDGET_LADDER = (1, 2, 3, 5, 10, 20, 30, 50, 75, *range(100, 201, 5), 250, 300, 500, 1000)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=64)
    ap.add_argument("--reference-n", type=int, default=8)
    ap.add_argument("--iterations", type=int, default=30, help="Newton iterations in all (jflex)")
    ap.add_argument("--reference-maxiter", type=int, default=200, help="BFGS iterations per barrier stage (reference)")
    ap.add_argument("--repeats", type=int, default=2, help="timed repeats of each call and of the reference loop (best kept)")
    args = ap.parse_args(argv)
    params = jflex.ArmParams.paper_mu()
    model = jflex.arm_model(params)
    plant0 = jflex.fast_subsystem(model, 0.0)
    K0 = jflex.full_state_design(plant0).K
    problem0 = ltr_problem(plant0.A, plant0.B, plant0.C, K0, (1, 3), 1e-6)
    G0, _ = stabilising_start(problem0, target_abscissa=-0.05)
    start = FastGain.compensator(G0, CompensatorStructure((1, 3)))
    grid = np.linspace(-np.pi / 3, np.pi / 3, args.n)

    t = time.perf_counter()
    gain_schedule(model, grid, start, max_iterations=1)  # compile (+ one iteration per element)
    compile_s = time.perf_counter() - t
    jflex_s, sched = time_best(lambda: gain_schedule(model, grid, start, max_iterations=args.iterations), args.repeats)

    ref_idx = np.linspace(0, args.n - 1, min(args.reference_n, args.n)).round().astype(int)
    problems = []
    for i in ref_idx:
        plant = jflex.fast_subsystem(model, float(grid[i]))
        K = jflex.full_state_design(plant).K
        problems.append(ltr_problem(plant.A, plant.B, plant.C, K, (1, 3), 1e-6))
    ref_s, ref_gains = time_best(lambda: [scipy_reference(pr, np.asarray(G0), maxiter=args.reference_maxiter)[0]
                                          for pr in problems], args.repeats)
    ref_s_per = ref_s / len(ref_idx)
    assessed = [assess(pr, G) for pr, G in zip(problems, ref_gains)]  # (J, KKT, success, MC test) each
    ref_costs = np.array([a[0] for a in assessed])
    ref_stat = [a[1] for a in assessed]
    reach_s, reach_budget, ladder = float("nan"), None, []
    for budget in BUDGET_LADDER:
        elapsed, trial = time_best(lambda: gain_schedule(model, grid, start, max_iterations=budget), args.repeats)
        below = np.asarray(trial.cost)[ref_idx] <= ref_costs * (1 + 1e-9)
        print(f"budget {budget}: {elapsed:.2f} s, {int(below.sum())}/{len(ref_idx)} at or below the reference", flush=True)
        ladder.append(f"{budget}: {elapsed:.1f} s, {int(below.sum())}/{len(ref_idx)}")
        if below.all():
            reach_s, reach_budget = elapsed, budget
            break
    ratio = np.asarray(sched.cost)[ref_idx] / np.asarray(ref_costs)
    rows = [dict(
        n_q2=args.n, device=jax.devices()[0].platform, n_devices=len(jax.devices()), jflex_compile_s=compile_s,
        jflex_run_s=jflex_s, jflex_designs_per_s=args.n / jflex_s, reference_s_per_design=ref_s_per,
        reference_designs_per_s=1 / ref_s_per, speedup=ref_s_per * args.n / jflex_s,
        jflex_converged=f"{int(np.sum(sched.converged))}/{args.n}",
        reference_converged=f"{int(np.sum(np.asarray(ref_stat) <= 1e-6))}/{len(ref_idx)}",
        median_cost_ratio_jflex_over_ref=float(np.median(ratio)), max_cost_ratio=float(np.max(ratio)),
        budget_to_reference_cost=reach_budget, jflex_s_to_reference_cost=reach_s,
        speedup_to_reference_cost=ref_s_per * args.n / reach_s,
    )]
    write_tables("bench_batched_design", rows, notes=[
        f"q2: {args.n} values in [-60, 60] deg; start: stabilising_start at q2 = 0 for every element.",
        f"jflex: gain_schedule, at most {args.iterations} trust-region Newton iterations in all; compile time: a first "
        "call with the same shapes and a 1-iteration budget (the budget is a traced argument, no recompilation).",
        f"reference: scipy BFGS per barrier stage (bench_optimisers.scipy_reference, at most "
        f"{args.reference_maxiter} iterations each), run to its end, timed on {len(ref_idx)} of the q2 values, "
        f"throughput per design extrapolated; every wall time is the best of {args.repeats} runs (jflex and the reference).",
        "to reference cost: the smallest budget of the ladder " + ", ".join(map(str, BUDGET_LADDER)) + " at which "
        "every timed element's J is at most the reference's final J there; its wall time for all n elements; "
        "speed-up = the reference loop's extrapolated time for n designs over it.",
        "cost ratio < 1: jflex reached a lower J than the reference on the same element.",
        "ladder (budget: wall time for all n elements, timed elements at or below the reference's J): "
        + "; ".join(ladder) + ".",
    ])


if __name__ == "__main__":
    main()
