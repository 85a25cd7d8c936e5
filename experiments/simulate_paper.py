"""Fig. 3-8 of the paper: the three controllers of Section 4 on both arms.

Usage: python experiments/simulate_paper.py [--out results/simulation] [--quick]

Writes the figures and simulation.json into the output folder and prints, per
arm and controller, the report's numbers (see `jflex.report`).
"""

import argparse
import json
import os

os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false")

from jflex.report import (
    simulation_section,  # noqa: E402
    to_jsonable,  # noqa: E402
)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default=os.path.join("results", "simulation"))
    parser.add_argument("--quick", action="store_true")
    args = parser.parse_args()
    section = simulation_section(args.out, quick=args.quick, progress=True)
    with open(os.path.join(args.out, "simulation.json"), "w") as fh:
        json.dump(to_jsonable(section), fh, indent=1)
    keys = ("tip_y_residual_rms", "elastic_energy_ratio", "flexible_mode_damping", "joint_rms_error_deg",
            "closed_loop_spectral_abscissa", "sampled_loop_spectral_radius")
    for arm in ("paper_mu", "stated"):
        for group in ("controllers", "controllers_paper_design"):
            for name, entry in section[arm][group].items():
                print(arm, group, name, {k: entry[k] for k in keys})
    print("figures:", ", ".join(section.get("figures", [])))


if __name__ == "__main__":
    main()
