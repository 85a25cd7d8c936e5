"""Batched design over q2: jflex's gain schedule (one compiled call) against a Python loop of a scipy reference.

Each of the n q2 values gets its own LQR target K*(q2) and LTR problem (eq. 24-27)
and is optimised from the same warm start with the same interior-point schedule
(phi_mu = J + mu log trace X_m, mu from 1e-2 J0 down by 0.2 per stage) for a fixed
budget of Newton / quasi-Newton work:

- jflex: `jflex._multimodel.gain_schedule` (trust-region Newton with the exact
  Hessian from JAX, sharded over the devices, ``lax.map`` inside a device);
- reference: per q2, scipy.optimize.minimize (L-BFGS-B) on each stage's phi_mu
  with the analytic gradients (eq. 22c for J, the adjoint Lyapunov equation for
  the barrier) and scipy.linalg.solve_continuous_lyapunov, in a Python loop.

Reported: designs per second, the costs each reaches, and how many elements
converged (relative stationarity <= 1e-6). Compile time apart.

    python benchmarks/bench_batched_design.py [--n 64] [--reference-n 8] [--iterations 200]

The reference loop is timed on ``--reference-n`` of the q2 values (its time per
design is then multiplied out; say so in the table).
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np
import scipy.linalg
import scipy.optimize
from bench_sweep import write_tables

import jflex
from jflex._compensator import CompensatorStructure, ltr_problem
from jflex._multimodel import gain_schedule
from jflex._optimise import stabilising_start
from jflex._sweep import CompensatorController


def scipy_reference_design(problem, G0, *, margin=0.01, mu0=1e-2, mu_factor=0.2, mu_final=1e-10, maxiter=200):
    """Interior-point design with scipy L-BFGS-B per barrier stage (analytic gradients)."""
    At, Bt, Ct = (np.asarray(m) for m in (problem.A_aug, problem.B_aug, problem.C_aug))
    Q, R, X0 = (np.asarray(m) for m in (problem.Q, problem.R, problem.X0))
    n = At.shape[0]
    shape = G0.shape

    def phi(g, mu):
        G = g.reshape(shape)
        Ac = At - Bt @ G @ Ct
        if np.max(np.linalg.eigvals(Ac).real) >= -margin:
            return 1e300, np.zeros_like(g)
        Qt = Q + Ct.T @ G.T @ R @ G @ Ct
        L = scipy.linalg.solve_continuous_lyapunov(Ac, -X0)
        S = scipy.linalg.solve_continuous_lyapunov(Ac.T, -Qt)
        J = np.trace(Qt @ L)
        gJ = 2 * (R @ G @ Ct @ L @ Ct.T - Bt.T @ S @ L @ Ct.T)
        Am = Ac + margin * np.eye(n)
        X = scipy.linalg.solve_continuous_lyapunov(Am, -np.eye(n))
        Y = scipy.linalg.solve_continuous_lyapunov(Am.T, -np.eye(n))
        tr = np.trace(X)
        gB = -2 * Bt.T @ Y @ X @ Ct.T / tr
        return J + mu * np.log(tr), (gJ + mu * gB).ravel()

    g = np.asarray(G0, dtype=float).ravel()
    J0 = phi(g, 0.0)[0]
    mu = mu0 * J0
    evaluations = 0
    while True:
        res = scipy.optimize.minimize(phi, g, args=(mu,), jac=True, method="L-BFGS-B",
                                      options={"maxiter": maxiter, "gtol": 1e-12})
        evaluations += res.nfev
        g = res.x
        f = res.fun
        if mu * mu_factor < mu_final * abs(f):
            break
        mu *= mu_factor
    G = g.reshape(shape)
    Ac = At - Bt @ G @ Ct
    L = scipy.linalg.solve_continuous_lyapunov(Ac, -X0)
    Qt = Q + Ct.T @ G.T @ R @ G @ Ct
    J = np.trace(Qt @ L)
    S = scipy.linalg.solve_continuous_lyapunov(Ac.T, -Qt)
    gJ = 2 * (R @ G @ Ct @ L @ Ct.T - Bt.T @ S @ L @ Ct.T)
    return G, J, float(np.linalg.norm(G * gJ) / J), evaluations


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=64)
    ap.add_argument("--reference-n", type=int, default=8)
    ap.add_argument("--iterations", type=int, default=200, help="Newton iterations (jflex) / L-BFGS-B iterations "
                                                                 "per stage (reference)")
    args = ap.parse_args(argv)
    params = jflex.ArmParams.paper_mu()
    model = jflex.arm_model(params)
    plant0 = jflex.fast_subsystem(model, 0.0)
    K0 = jflex.full_state_design(plant0).K
    problem0 = ltr_problem(plant0.A, plant0.B, plant0.C, K0, (1, 3), 1e-6)
    G0, _ = stabilising_start(problem0, target_abscissa=-0.05)
    start = CompensatorController(G0, CompensatorStructure((1, 3)))
    grid = np.linspace(-np.pi / 3, np.pi / 3, args.n)

    t = time.perf_counter()
    gain_schedule(model, grid, start, max_iterations=1)  # compile (+ one iteration per element)
    compile_s = time.perf_counter() - t
    t = time.perf_counter()
    sched = gain_schedule(model, grid, start, max_iterations=args.iterations)
    jflex_s = time.perf_counter() - t

    ref_idx = np.linspace(0, args.n - 1, min(args.reference_n, args.n)).round().astype(int)
    ref_costs, ref_stat = [], []
    t = time.perf_counter()
    for i in ref_idx:
        plant = jflex.fast_subsystem(model, float(grid[i]))
        K = jflex.full_state_design(plant).K
        pr = ltr_problem(plant.A, plant.B, plant.C, K, (1, 3), 1e-6)
        _, J, stat, _ = scipy_reference_design(pr, np.asarray(G0), maxiter=args.iterations)
        ref_costs.append(J)
        ref_stat.append(stat)
    ref_s_per = (time.perf_counter() - t) / len(ref_idx)
    ratio = np.asarray(sched.cost)[ref_idx] / np.asarray(ref_costs)
    rows = [dict(
        n_q2=args.n, device=jax.devices()[0].platform, n_devices=len(jax.devices()), jflex_compile_s=compile_s,
        jflex_run_s=jflex_s, jflex_designs_per_s=args.n / jflex_s, reference_s_per_design=ref_s_per,
        reference_designs_per_s=1 / ref_s_per, speedup=ref_s_per * args.n / jflex_s,
        jflex_converged=f"{int(np.sum(sched.converged))}/{args.n}",
        reference_converged=f"{int(np.sum(np.asarray(ref_stat) <= 1e-6))}/{len(ref_idx)}",
        median_cost_ratio_jflex_over_ref=float(np.median(ratio)), max_cost_ratio=float(np.max(ratio)),
    )]
    write_tables("bench_batched_design", rows, notes=[
        f"q2: {args.n} values in [-60, 60] deg; start: stabilising_start at q2 = 0 for every element.",
        f"jflex: gain_schedule, at most {args.iterations} trust-region Newton iterations in all; compile time: a first "
        "call with the same shapes and a 1-iteration budget (the budget is a traced argument, no recompilation).",
        f"reference: scipy L-BFGS-B per barrier stage (at most {args.iterations} iterations each), timed on "
        f"{len(ref_idx)} of the q2 values, throughput per design extrapolated.",
        "cost ratio < 1: jflex reached a lower J than the reference on the same element.",
    ])


if __name__ == "__main__":
    main()
