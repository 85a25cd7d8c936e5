"""The active-set phase of the bounded design, traced leg by leg (README, fixed-order compensator).

`jflex.design_compensator` with a pole-magnitude bound ends with an active-set
phase (`jflex.design.constraints.face_newton`): trust-region Newton on the face where
the active spectral constraints hold with equality, with the exact Hessian of
the Lagrangian. This script makes the design without that phase
(``active_set=False``), checks the constraints' first and second derivatives
against central differences there, and then runs the face method in legs of
``--every`` iterations, printing after each leg J, the KKT residual
(`jflex.kkt_residual`, by autodiff), the least-squares multipliers, the extreme
eigenvalues of the reduced Hessian of the Lagrangian and max |G|. Each leg
restarts the trust radius, so the path differs a little from that of one call.
With ``--out DIR`` it writes DIR/active_set_check.csv.

    python experiments/active_set_check.py [--obs 2 2] [--iterations 4000] [--every 250] [--out DIR]
"""

from __future__ import annotations

import argparse
import os
import time

import jax
import numpy as np

import jflex
from jflex.design import closed_loop
from jflex.design.constraints import (
    face_point,
    reduce_to_face,
    constraint_values,
    face_constraints,
    face_newton,
)
from jflex.design.derivatives import eigen_factor
from jflex.report import BOUNDED_POLE_MAGNITUDE, CANONICAL, write_csv

jax.config.update("jax_enable_x64", True)

BOTH = ("margin", "pole_magnitude")


def check_derivatives(problem, G, margin, bound, seed=0, step=1e-5):
    """Largest relative errors (first, second) of the constraints' directional derivatives against central differences.

    The relative step 1e-5 keeps the second difference (about 1e-8 here) well above the
    eigenvalues' rounding (eps |A_c|, about 1e-10 at |G| ~ 1e6).
    """
    E = np.random.default_rng(seed).standard_normal(G.shape) * step
    cons = face_constraints(problem, G, eigen_factor(closed_loop(problem, G)), margin, bound, BOTH)
    plus, centre, minus = (np.asarray(constraint_values(problem, G * (1 + s * E), margin, bound, BOTH))
                           for s in (1, 0, -1))
    x = E.ravel()
    first = [abs(x @ np.asarray(cons.jacobian)[:, i] - (plus[i] - minus[i]) / 2) / abs(x @ np.asarray(cons.jacobian)[:, i])
             for i in range(2)]
    second = [abs(x @ np.asarray(cons.hessians)[i] @ x - (plus[i] - 2 * centre[i] + minus[i]))
              / abs(x @ np.asarray(cons.hessians)[i] @ x) for i in range(2)]
    return max(first), max(second)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--obs", type=int, nargs=2, default=(2, 2))
    ap.add_argument("--iterations", type=int, default=4000)
    ap.add_argument("--every", type=int, default=250)
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    system = jflex.paper_fast_subsystem()
    lqr = jflex.full_state_design(system)
    problem = jflex.ltr_problem(system.A, system.B, system.C, lqr.K, tuple(args.obs), CANONICAL["rho"])
    margin, bound = CANONICAL["margin"], BOUNDED_POLE_MAGNITUDE
    t0 = time.perf_counter()
    design = jflex.design_compensator(problem, margin=margin, max_pole_magnitude=bound, active_set=False)
    print(f"design_compensator(active_set=False): J {design.cost:.8g}, KKT {design.kkt:.2e}, "
          f"active {list(design.multipliers)}, {time.perf_counter() - t0:.1f} s")
    G = np.asarray(design.G)
    first, second = check_derivatives(problem, G, margin, bound)
    print(f"constraint derivatives against central differences: largest relative error {first:.1e} (first), "
          f"{second:.1e} (second)")
    rows, done, finished = [], 0, False
    while True:
        point = face_point(problem, jax.numpy.asarray(G), margin, bound, BOTH)
        red = reduce_to_face(point)
        kkt = jflex.kkt_residual(problem, G, margin=margin, max_pole_magnitude=bound)
        ev = np.linalg.eigvalsh(np.asarray(red.H))
        nu = np.asarray(red.nu)
        rows.append(dict(iteration=done, J=float(point.J), kkt=kkt["kkt"], nu_margin=nu[0], nu_bound=nu[1],
                         reduced_hessian_min=ev[0], reduced_hessian_max=ev[-1], max_abs_G=float(np.abs(G).max()),
                         seconds=time.perf_counter() - t0))
        print(f"{done:5d}  J {float(point.J):.10g}  KKT {kkt['kkt']:.2e}  nu {nu[0]:+.4f} {nu[1]:.4f}  "
              f"reduced Hessian {ev[0]:+.2e} .. {ev[-1]:.2e}  max|G| {np.abs(G).max():.4e}", flush=True)
        if finished or done >= args.iterations:
            break
        leg = face_newton(problem, G, margin=margin, max_pole_magnitude=bound, active=BOTH,
                          max_iterations=min(args.every, args.iterations - done))
        G = np.asarray(leg.G)
        done += leg.iterations
        if leg.converged or leg.stalled or leg.iterations == 0:
            print(f"face method {'converged' if leg.converged else 'stopped'} after {done} iterations "
                  f"(eigenvalue conditions {leg.eigenvalue_condition})")
            finished = True
    if args.out:
        os.makedirs(args.out, exist_ok=True)
        path = os.path.join(args.out, "active_set_check.csv")
        write_csv(path, rows)
        print("wrote", path)


if __name__ == "__main__":
    main()
