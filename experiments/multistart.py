"""Multistart study of the compensator design: cost reached from many stabilising starts (issue 5, part 3).

    python experiments/multistart.py [--starts 16] [--obs 2,2] [--bound 1000] [--max-iterations 1500]

Runs the default `design_compensator` (interior point, trust-region Newton) from
each of the benchmark's stabilising starts (`benchmarks/bench_optimisers.py`,
cached in benchmarks/results/optimiser_starts_<obs>.npz) one start at a time;
prints a table of the final costs, KKT residuals, abscissae and pole sizes and a
text histogram of the costs; saves results/multistart_<obs>[_bound<B>].csv.
"""

import argparse
import os
import sys

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, "..", "benchmarks"))

from bench_optimisers import assess, make_starts  # noqa: E402

import jflex  # noqa: E402
from jflex.report import write_csv  # noqa: E402


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--starts", type=int, default=16)
    ap.add_argument("--obs", default="2,2")
    ap.add_argument("--bound", type=float, default=None, help="max closed-loop pole magnitude")
    ap.add_argument("--max-iterations", type=int, default=1500)
    args = ap.parse_args()
    obs = tuple(int(c) for c in args.obs.split(","))
    s = jflex.paper_fast_subsystem()
    problem = jflex.ltr_problem(s.A, s.B, s.C, jflex.full_state_design(s).K, obs, 1e-6)
    cache = os.path.join(HERE, "..", "benchmarks", "results", f"optimiser_starts_{obs[0]}{obs[1]}.npz")
    starts = make_starts(problem, args.starts, cache=cache)
    rows = []
    for i, G0 in enumerate(starts):
        d = jflex.design_compensator(problem, None, G0, max_pole_magnitude=args.bound,
                                     max_iterations=args.max_iterations)
        J, kkt, ok, mc = assess(problem, d.G)
        rows.append(dict(start=i, cost=J, kkt=kkt, converged=ok, mc_fixed_point=mc, abscissa=d.spectral_abscissa,
                         max_pole=d.max_pole, max_gain=float(np.abs(np.asarray(d.G)).max()), wall_time_s=d.wall_time_s))
        print(rows[-1], flush=True)
    rows.sort(key=lambda r: r["cost"])
    print(f"{'start':>5} {'J':>12} {'KKT':>9} {'abscissa':>10} {'max|pole|':>10} {'max|G|':>9}")
    for r in rows:
        print(f"{r['start']:5d} {r['cost']:12.6g} {r['kkt']:9.1e} {r['abscissa']:10.4g} {r['max_pole']:10.4g} "
              f"{r['max_gain']:9.2e}")
    costs = np.array([r["cost"] for r in rows if np.isfinite(r["cost"])])
    if costs.size:
        hist, edges = np.histogram(costs, bins=min(10, costs.size))
        print("histogram of J:")
        for h, a, b in zip(hist, edges[:-1], edges[1:]):
            print(f"  [{a:9.4g}, {b:9.4g}) {'#' * h}")
    out = os.path.join(HERE, "results")
    os.makedirs(out, exist_ok=True)
    tag = f"{obs[0]}{obs[1]}" + ("" if args.bound is None else f"_bound{args.bound:g}")
    write_csv(os.path.join(out, f"multistart_{tag}.csv"), rows)


if __name__ == "__main__":
    main()
