"""Tuning the LTR compensator through the simulation on both arms, checked on held-out manoeuvres and against scipy.

What it does (`jflex.report.tuning_section`, the same code as ``jflex tune``):

- paper_mu arm (mu = 0.0503), from the LTR design (`jflex reproduce`'s composite
  output controller): `jflex.tune` (Adam, 8 iterations; --optimiser lbfgs for L-BFGS) on the paper's
  manoeuvre and the same motion in T = 1 s, both 8 s long; the tip's residual
  vibration before and after on those and on four held-out manoeuvres (other
  start and end angles, T = 2 and 1.5 s, a 0.3 kg payload instead of 0.1 kg);
- the stated arm (EI = 1 N m^2, mu = 2.1): the same tuning, whatever it reaches;
- every tip number recomputed with the default adaptive solver
  (`jflex.simulate`, rtol 1e-9) and `jflex.simulation_metrics`, beside the
  fixed-step cost the optimiser sees (``fixed_step_vs_adaptive_tip_rms``);
- scipy L-BFGS-B with finite-difference gradients over a solve_ivp loop, on a
  short problem: one scipy evaluation timed in the same run, scipy's time to
  jflex's final F estimated from it (`jflex.report.scipy_reference`; a measured
  scipy run of the 24-parameter problem takes tens of minutes on 2 shared cores).

Usage: python experiments/tune_paper.py [--out docs/tuning] [--quick] [--no-scipy]
Writes report.json, report.md (the tuning section) and the figures into --out.
"""

from __future__ import annotations

import argparse
import json
import os
import time

os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false")
os.environ.setdefault("MPLBACKEND", "Agg")

from jflex.report import to_jsonable, tuning_markdown, tuning_section  # noqa: E402


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "..", "docs", "tuning"))
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--no-scipy", action="store_true")
    parser.add_argument("--optimiser", default="adam", choices=("adam", "lbfgs"),
                        help="adam (default here: one compiled program; L-BFGS compiles its line search apart)")
    parser.add_argument("--iterations", type=int, default=8)
    args = parser.parse_args(argv)
    t0 = time.perf_counter()
    section = tuning_section(args.out, quick=args.quick, scipy=not args.no_scipy, optimiser=args.optimiser,
                             iterations={"paper_mu": args.iterations, "stated": args.iterations})
    with open(os.path.join(args.out, "report.json"), "w") as f:
        json.dump(to_jsonable({"tuning": section}), f, indent=2)
    with open(os.path.join(args.out, "report.md"), "w") as f:
        f.write(tuning_markdown(section) + "\n")
    for arm in ("paper_mu", "stated"):
        e = section[arm]
        print(f"{arm}: {e['message']}")
        print(f"  paper's manoeuvre tip_y_residual_rms {e['tip_y_residual_rms_before']:.4g} -> "
              f"{e['tip_y_residual_rms_after']:.4g} m (reference solver); fixed-step cost's "
              f"{e['fixed_step_vs_adaptive_tip_rms']['fixed_step_before']:.4g} -> "
              f"{e['fixed_step_vs_adaptive_tip_rms']['fixed_step_after']:.4g}")
        for name, h in e["held_out"].items():
            print(f"  held out {name}: {h['tip_y_residual_rms_before']:.4g} -> {h['tip_y_residual_rms_after']:.4g} m "
                  f"(elastic {h['tip_y_elastic_rms_before']:.3g} -> {h['tip_y_elastic_rms_after']:.3g})")
        print(f"  decay rate along the paths {max(e['stability_before_per_s']):.4g} -> "
              f"{max(e['stability_after_per_s']):.4g} 1/s; {e['wall_time_s']:.0f} s")
    if "scipy_reference" in section:
        r = section["scipy_reference"]
        print(f"short problem: jflex F {r['F_start']:.4f} -> {r['jflex']['F_final']:.4f} in "
              f"{r['jflex']['time_to_same_F_s']:.1f} s (+ {r['jflex']['compile_and_first_gradient_s']:.1f} s compile and "
              f"first gradient); scipy one evaluation {r['scipy']['one_evaluation_s']:.1f} s, to the same F "
              f"{r['scipy']['time_to_same_F_s']:.0f} s ({r['to_same_F']}); ratio {r['time_ratio_to_same_F']:.0f} "
              f"({r['time_ratio_to_same_F_with_compile']:.0f} with compile)")
    print(f"wrote {args.out} in {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
