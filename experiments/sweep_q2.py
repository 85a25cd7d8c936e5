"""Where do the q2 = 0 fast designs hold? The 361-point q2 sweep of `jflex sweep`, as a script.

    python experiments/sweep_q2.py --out results/sweep [--n-q2 361] [--quick] [--compensator G.npy]

Writes sweep_q2.csv, sweep_q2.png and sweep_q2.txt in the output folder (chunks under chunks/, resumable).
``--compensator`` loads a saved (1, 3) gain G = [N P_w] instead of running the canonical design (minutes).
"""

import argparse

import numpy as np

import jflex
from jflex.control import FastGain
from jflex.design import CompensatorStructure
from jflex.report import sweep_command


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="results/sweep")
    ap.add_argument("--n-q2", type=int, default=361)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--compensator", help="a .npy file with G (p x 6) of a (1, 3) compensator")
    args = ap.parse_args(argv)
    designs = None
    if args.compensator:
        params = jflex.ArmParams.paper_mu()
        designs = {
            "full_state": jflex.full_state_design(jflex.fast_subsystem(params, 0.0)),
            "compensator": FastGain.compensator(np.load(args.compensator), CompensatorStructure((1, 3))),
        }
    sweep_command(args.out, n_q2=args.n_q2, quick=args.quick, designs=designs)


if __name__ == "__main__":
    main()
