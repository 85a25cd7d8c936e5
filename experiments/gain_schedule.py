"""Gain scheduling and multi-model design of the fast compensator over q2 (issue 4, section 2).

    python experiments/gain_schedule.py --out results/gain_schedule [--n 25] [--start G.npy] [--iterations 3000]

1. the q2 = 0 compensator (``--start``: a saved G of a (1, 3) design; default: the
   canonical `design_compensator` run, minutes);
2. `gain_schedule` over n values of q2 in [-90, 90] deg warm-started from it: gains
   against q2 (gain_schedule.png), the q2 where an element did not converge listed;
3. `multi_model_design` over q2 in {-60, -30, 0, 30, 60} deg (sum of the LTR costs),
   from its own stabilising start (the q2 = 0 design does not meet the margin at
   +-30 deg and beyond), checked on 361 values of q2; the sweep plot compares it
   with the single-point design (multi_model_sweep.png), and gain_schedule.txt lists
   the multi-model design's cost at each design configuration;
4. the gain schedule again, warm-started from the multi-model design
   (gain_schedule_from_multi_model.png).
"""

import argparse
import os

import numpy as np

import jflex
from jflex.batch import (
    gain_schedule,
    multi_model_design,
    nominal_designs,
    q2_grid_with_zero,
    sweep,
)
from jflex.control import FastGain, fast_gain
from jflex.design import CompensatorStructure
from jflex.report import plot_gain_schedule, plot_sweep, summarise_sweep


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="results/gain_schedule")
    ap.add_argument("--n", type=int, default=25)
    ap.add_argument("--start")
    ap.add_argument("--iterations", type=int, default=3000)
    args = ap.parse_args(argv)
    os.makedirs(args.out, exist_ok=True)
    params = jflex.ArmParams.paper_mu()
    if args.start:
        start = FastGain.compensator(np.load(args.start), CompensatorStructure((1, 3)))
    else:
        start = nominal_designs(params, progress=True)["compensator"]
    start = fast_gain(start)
    np.save(os.path.join(args.out, "G_q2_0.npy"), np.asarray(start.G))

    schedule = gain_schedule(params, np.linspace(-np.pi / 2, np.pi / 2, args.n), start, max_iterations=args.iterations)
    plot_gain_schedule(os.path.join(args.out, "gain_schedule.png"), schedule)
    lines = schedule.messages()
    lines.append(f"not converged at q2 (deg): {np.round(np.degrees(schedule.q2[~schedule.converged]), 1).tolist()}")

    design_q2 = np.deg2rad([-60.0, -30.0, 0.0, 30.0, 60.0])
    multi = multi_model_design(params, design_q2, None, structure=start.structure, max_iterations=args.iterations)
    lines.append(f"multi-model over q2 = {np.round(np.degrees(design_q2), 1).tolist()} deg: costs "
                 f"{np.round(multi.stats['costs'], 3).tolist()}, {multi.iterations} iterations, converged {multi.converged}, "
                 f"KKT {multi.kkt:.2e}, {multi.wall_time_s:.1f} s, "
                 f"stable on the 361-point grid: {multi.stats['stable_on_check_grid']}")
    # The gain schedule again, warm-started from the multi-model design (it meets the margin on a wider range).
    wide = gain_schedule(params, np.linspace(-np.pi / 2, np.pi / 2, args.n), multi,
                         max_iterations=args.iterations)
    plot_gain_schedule(os.path.join(args.out, "gain_schedule_from_multi_model.png"), wide,
                       title="Gain schedule warm-started from the multi-model design")
    lines.append("gain schedule from the multi-model design:")
    lines.extend(wide.messages())
    lines.append(f"not converged at q2 (deg): {np.round(np.degrees(wide.q2[~wide.converged]), 1).tolist()}; "
                 f"J: {np.round(np.asarray(wide.cost), 2).tolist()}")
    grid = q2_grid_with_zero(361)
    single = sweep(params, grid, start)
    results = {"single-point (q2 = 0)": single}
    if multi.stats["check"] is not None:
        results["multi-model"] = multi.stats["check"]
        lines.append(summarise_sweep("multi-model", multi.stats["check"]))
    lines.append(summarise_sweep("single-point", single))
    plot_sweep(os.path.join(args.out, "multi_model_sweep.png"), results,
               title="Compensator over q2: q2 = 0 design vs multi-model design")
    with open(os.path.join(args.out, "gain_schedule.txt"), "w") as f:
        f.write("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
