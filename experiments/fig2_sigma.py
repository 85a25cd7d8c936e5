"""Fig. 2a/2b of the paper: return-difference singular values, full state vs compensators.

    python experiments/fig2_sigma.py [out_dir] [--quick]

Runs the `paper_fast_design` section (both obs_indices, canonical margin
problem and the bandwidth-bounded variant), writes it as JSON and draws the
two figures.
"""

import json
import os
import sys

from jflex.report import paper_fast_design_section, write_fig2


def main():
    args = [a for a in sys.argv[1:] if not a.startswith("--")]
    out = args[0] if args else "results/fig2"
    section = paper_fast_design_section(quick="--quick" in sys.argv)
    os.makedirs(out, exist_ok=True)
    with open(os.path.join(out, "paper_fast_design.json"), "w") as f:
        json.dump(section, f, indent=1, default=str)
    for path in write_fig2(out, section):
        print("wrote", path)
    for c in section["compensators"]:
        print(c["obs_indices"], c.get("max_pole_magnitude"), "J", c["cost"], "kkt", c["kkt"],
              "damping", c.get("damping"), "sigma_min", c.get("sigma_min"), "at", c.get("sigma_min_frequency"),
              "GM", c.get("gain_margin_db"), "PM", c.get("phase_margin_deg"), "|", c["message"])


if __name__ == "__main__":
    main()
