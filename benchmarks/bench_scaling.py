"""How the time of a sweep and of a batched design grows with the batch size (1 to 4096).

Runs unchanged on CPU or GPU (whatever ``jax.devices()`` gives; the batch is
sharded over all of them). For each batch size: the first call (compile + run)
and the best of repeats of the compiled call, and the time per element.

    python benchmarks/bench_scaling.py [--sweep-sizes 1,4,16,64,256,1024,4096] [--design-sizes 1,4,16,64,256,1024,4096]
                                       [--design-iterations 10] [--repeats 2]

Writes benchmarks/results/bench_scaling.{csv,md}.
"""

from __future__ import annotations

import argparse
import time

import jax
import numpy as np
from bench_sweep import write_tables

import jflex
from jflex.batch import gain_schedule, sweep
from jflex.control import FastGain
from jflex.design import CompensatorStructure, ltr_problem, stabilising_start


def timed(fn, repeats):
    t = time.perf_counter()
    fn()
    first = time.perf_counter() - t
    best = np.inf
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t)
    return first, best


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sweep-sizes", default="1,4,16,64,256,1024,4096")
    ap.add_argument("--design-sizes", default="1,4,16,64,256,1024,4096")
    ap.add_argument("--design-iterations", type=int, default=10)
    ap.add_argument("--repeats", type=int, default=2)
    args = ap.parse_args(argv)
    model = jflex.arm_model(jflex.ArmParams.paper_mu())
    plant0 = jflex.fast_subsystem(model, 0.0)
    lqr0 = jflex.full_state_design(plant0)
    rng = np.random.default_rng(0)
    device = f"{jax.devices()[0].platform} x{len(jax.devices())}"
    rows = []
    for n in [int(x) for x in args.sweep_sizes.split(",") if x]:
        grid = rng.uniform(-np.pi, np.pi, n)
        grid[0] = 0.0
        first, best = timed(lambda: sweep(model, grid, lqr0), args.repeats)
        rows.append(dict(task="sweep (full state)", batch=n, device=device, first_call_s=first, run_s=best,
                         per_element_ms=1e3 * best / n))
        print(rows[-1], flush=True)
    sizes = [int(x) for x in args.design_sizes.split(",") if x]
    if sizes:
        problem0 = ltr_problem(plant0.A, plant0.B, plant0.C, lqr0.K, (1, 3), 1e-6)
        G0, _ = stabilising_start(problem0, target_abscissa=-0.05)
        start = FastGain.compensator(G0, CompensatorStructure((1, 3)))
        for n in sizes:
            grid = np.linspace(-np.pi / 3, np.pi / 3, n) if n > 1 else np.zeros(1)
            first, best = timed(lambda: gain_schedule(model, grid, start, max_iterations=args.design_iterations),
                                max(1, args.repeats - 1))
            rows.append(dict(task=f"gain schedule ({args.design_iterations} Newton it.)", batch=n, device=device,
                             first_call_s=first, run_s=best, per_element_ms=1e3 * best / n))
            print(rows[-1], flush=True)
    write_tables("bench_scaling", rows, notes=[
        "first_call_s includes compilation (a new batch size compiles again); run_s is the best compiled call.",
        "sweep: 241 frequencies + 40 golden-section steps per element; gain schedule: lax.map inside each device.",
    ])


if __name__ == "__main__":
    main()
