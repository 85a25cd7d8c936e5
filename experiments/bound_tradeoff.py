"""The LTR cost against a bandwidth bound: KKT points of the bounded problem for growing bounds (README).

The canonical problem (margin only) seems to hold no minimiser in the valleys
the optimiser finds: J keeps falling while the gains and the fastest pole grow
without bound. With every closed-loop pole within |lambda| <= R the minimiser
exists, and `jflex.design_compensator` (its active-set phase) reaches a KKT
point. This script traces that point as R grows, for both structures: the
default bounded call at the first R, then each next R warm-started from the
last point. It prints, per R, J, the KKT residual, the multipliers of the margin
and of the bound (each summed over its constraints, one eigenvalue or a pair; a
positive bound multiplier: J falls if the bound is relaxed), max |G| and the design's
robustness (plant-mode damping, sigma_min, margins), and writes
DIR/bound_tradeoff.csv and DIR/bound_tradeoff.png.

    python experiments/bound_tradeoff.py [--bounds 1e3 2e3 5e3 1e4 2e4 5e4] [--out docs]
"""

from __future__ import annotations

import argparse
import os
import time

import jax
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

import jflex  # noqa: E402
from jflex.design.constraints import DEFECTIVE_CONDITION, FACE_TOLERANCE, SINGLE_CONSTRAINTS
from jflex.design.constraints import ACTIVE_SET_MAX_ITERATIONS, BOUND_CONSTRAINTS
from jflex.report import (  # noqa: E402
    CANONICAL,
    compensator_entry,
    write_csv,  # noqa: E402
)

jax.config.update("jax_enable_x64", True)


def _how_it_ended(design, last):
    """Why the phase's last round ended, in a few words."""
    if design.converged:
        return "KKT point"
    if not last:
        return "no active-set round"
    if "error" in last:
        return "no cluster: " + last["error"]
    # Only an eigenvalue-held constraint can be non-smooth; the pair clusters are smooth by construction.
    cond = {k: v for k, v in last.get("eigenvalue_condition", {}).items() if k in SINGLE_CONSTRAINTS}
    worst = max(cond, key=cond.get) if cond else None
    if last["stalled"] and worst is not None and cond[worst] > DEFECTIVE_CONDITION:
        return f"stalled: the {worst} eigenvalue about to coalesce (condition {cond[worst]:.0e})"
    if last["stalled"]:
        return "stalled"
    if last["iterations"] >= ACTIVE_SET_MAX_ITERATIONS:
        return "iteration limit"
    if last["stationarity"] <= FACE_TOLERANCE and min(last["multipliers"].values()) < 0:
        return "stationary with a negative multiplier"
    return "rounds exhausted"


def trace_bounds(system, obs, bounds, margin):
    """One row per bound: the KKT point for that bound, warm-started from the previous one."""
    lqr = jflex.full_state_design(system)
    problem = jflex.ltr_problem(system.A, system.B, system.C, lqr.K, obs, CANONICAL["rho"])
    structure = jflex.CompensatorStructure(obs)
    rows, G = [], None
    for R in bounds:
        t0 = time.perf_counter()
        d = jflex.design_compensator(problem, None, G, margin=margin, max_pole_magnitude=R)
        e = compensator_entry(system, d, structure)
        last = d.history["active_set"]["rounds"][-1] if d.history.get("active_set", {}).get("rounds") else {}
        rows.append(dict(
            obs=f"({obs[0]},{obs[1]})", bound=R, J=d.cost, kkt=d.kkt, converged=d.converged,
            faces="+".join(last.get("active", [])),
            nu_margin=sum(v for k, v in last.get("multipliers", {}).items() if k not in BOUND_CONSTRAINTS),
            nu_bound=sum(v for k, v in last.get("multipliers", {}).items() if k in BOUND_CONSTRAINTS),
            max_abs_G=float(np.abs(np.asarray(d.G)).max()), max_pole=d.max_pole,
            damping=" ".join(f"{x:.3f}" for x in e.get("damping", [])), sigma_min=e.get("sigma_min", np.nan),
            sigma_min_frequency=e.get("sigma_min_frequency", np.nan),
            gm_low_db=e.get("gain_margin_db", [np.nan, np.nan])[0], gm_high_db=e.get("gain_margin_db", [np.nan] * 2)[1],
            pm_deg=e.get("phase_margin_deg", np.nan), end=_how_it_ended(d, last),
            phase_rounds=len(d.history.get("active_set", {}).get("rounds", [])),
            last_round_iterations=last.get("iterations", 0), seconds=time.perf_counter() - t0,
        ))
        r = rows[-1]
        print(f"{r['obs']}  R {R:8.0f}  J {r['J']:.8g}  KKT {r['kkt']:.2e}  {'converged' if r['converged'] else 'NOT converged'}"
              f"  faces {r['faces']}  nu margin {r['nu_margin']:.4g} bound {r['nu_bound']:.4g}  max|G| {r['max_abs_G']:.3e}"
              f"  damping {r['damping']}  sigma_min {r['sigma_min']:.3f} at {r['sigma_min_frequency']:.3g}"
              f"  GM {r['gm_low_db']:.2f}/{r['gm_high_db']:+.2f} dB  PM {r['pm_deg']:.1f}  {r['end']}  {r['seconds']:.1f} s", flush=True)
        G = d.G if np.isfinite(d.cost) else G
    return rows


def plot(rows, path):
    """J and sigma_min against the bound; open markers where the design did not converge (KKT > 1e-6)."""
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 4))
    for (obs, colour) in zip(sorted({r["obs"] for r in rows}), ("C0", "C1")):
        rs = [r for r in rows if r["obs"] == obs]
        R = np.array([float(r["bound"]) for r in rs])
        done = np.array([str(r["converged"]) == "True" for r in rs])
        for ax, key in ((ax1, "J"), (ax2, "sigma_min")):
            y = np.array([float(r[key]) for r in rs])
            ax.semilogx(R, y, "-", color=colour, label=f"{obs}")
            ax.semilogx(R[done], y[done], "o", color=colour)
            ax.semilogx(R[~done], y[~done], "o", mfc="none", color=colour)
    ax1.set_ylabel("J at the end point")
    ax2.axhline(0.65, color="k", ls=":", label="paper (0.65)")
    ax2.set_ylabel("min singular value of I + L")
    for ax in (ax1, ax2):
        ax.set_xlabel("bound R on |lambda| (rad / fast time unit)")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend()
    fig.suptitle("LTR compensator, rho = 1e-6, margin 0.01, poles within R "
                 "(filled: KKT point to 1e-6; open: not converged)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bounds", type=float, nargs="+", default=[1e3, 2e3, 5e3, 1e4, 2e4, 5e4])
    ap.add_argument("--obs", type=str, nargs="+", default=["13", "22"], help="structures, e.g. 13 22")
    ap.add_argument("--out", default=None)
    ap.add_argument("--replot", action="store_true", help="only redraw OUT/bound_tradeoff.png from its CSV")
    args = ap.parse_args(argv)
    if args.replot:
        import csv

        with open(os.path.join(args.out, "bound_tradeoff.csv")) as f:
            plot(list(csv.DictReader(f)), os.path.join(args.out, "bound_tradeoff.png"))
        return
    system = jflex.paper_fast_subsystem()
    rows = []
    for o in args.obs:
        rows += trace_bounds(system, (int(o[0]), int(o[1])), sorted(args.bounds), CANONICAL["margin"])
    if args.out:
        os.makedirs(args.out, exist_ok=True)
        write_csv(os.path.join(args.out, "bound_tradeoff.csv"), rows)
        plot(rows, os.path.join(args.out, "bound_tradeoff.png"))
        print("wrote", os.path.join(args.out, "bound_tradeoff.csv"), "and bound_tradeoff.png")


if __name__ == "__main__":
    main()
