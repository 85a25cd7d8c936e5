"""Sweep throughput: the 361-point q2 sweep with jflex (one vmapped call) against a scipy / python-control loop.

Both compute the same numbers per q2 for a fixed q2 = 0 design: closed-loop
eigenvalues, plant-mode damping ratios, spectral abscissa, min over frequency of
sigma_min(I + L(jw)) (same log grid, then a bounded scalar minimisation in
log w around the grid minimum) and its frequency. The reference uses
python-control for the loop's frequency response (``StateSpace.__call__``),
numpy for eigenvalues and SVDs and scipy.optimize.minimize_scalar for the
refinement; the plant matrices at each q2 are given to it precomputed (its time
excludes the model), jflex's time includes the model. Compile time is reported
apart; run times (jflex and reference) are the best of a few repeats.

    python benchmarks/bench_sweep.py [--n-q2 361] [--repeats 3] [--reference-repeats 2] [--no-compensator]

Writes benchmarks/results/bench_sweep.{csv,md}.
"""

from __future__ import annotations

import argparse
import os
import time

import control
import jax
import jax.numpy as jnp
import numpy as np
import scipy.optimize

import jflex
from jflex.batch import (
    DEFAULT_FREQUENCIES,
    q2_grid_with_zero,
    sweep,
)
from jflex.control import FastGain
from jflex.design import CompensatorStructure, ltr_problem

RESULTS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results")


def reference_point(A, B, C, controller, omegas):
    """One q2 with scipy / python-control / numpy (the same quantities as jflex.batch)."""
    if not controller.is_compensator:
        K = np.asarray(controller.K)
        A_cl = A - B @ K
        A_L, B_L, C_L = A, B, K
    else:
        G = np.asarray(controller.G)
        A_aug, B_aug, C_aug = (np.asarray(m) for m in controller.structure.augment(A, B, C))
        A_cl = A_aug - B_aug @ G @ C_aug
        A_L, B_L, C_L = (np.asarray(m) for m in controller.loop_state_space(jflex.FastSubsystem(A, B, C)))
    ev, V = np.linalg.eig(A_cl)
    n = A.shape[0]
    share = np.sum(np.abs(V[:n]) ** 2, axis=0) / np.sum(np.abs(V) ** 2, axis=0)
    score = np.where(ev.imag > 0, share, share - 2)
    modes = ev[np.argsort(-score)[: n // 2]]
    modes = modes[np.argsort(np.abs(modes))]
    damping = -modes.real / np.abs(modes)
    loop = control.ss(A_L, B_L, C_L, np.zeros((C_L.shape[0], B_L.shape[1])))
    m = B_L.shape[1]

    def sigma(w):
        resp = np.atleast_3d(loop(1j * np.atleast_1d(w)))  # (m, m, k)
        T = np.eye(m)[:, :, None] + resp
        return np.linalg.svd(np.moveaxis(T, 2, 0), compute_uv=False)[:, -1]

    s = sigma(omegas)
    i = int(np.argmin(s))
    lo, hi = np.log(omegas[max(i - 1, 0)]), np.log(omegas[min(i + 1, omegas.size - 1)])
    opt = scipy.optimize.minimize_scalar(lambda lw: float(sigma(np.exp(lw))[0]), bounds=(lo, hi), method="bounded",
                                         options={"xatol": 1e-9})
    s_min, w_min = (opt.fun, np.exp(opt.x)) if opt.fun < s[i] else (s[i], omegas[i])
    return dict(spectral_abscissa=ev.real.max(), damping=damping, sigma_min=s_min, sigma_min_frequency=w_min)


def time_best(fn, repeats):
    best = np.inf
    for _ in range(repeats):
        t = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t)
    return best, out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n-q2", type=int, default=361)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--reference-repeats", type=int, default=2)
    ap.add_argument("--no-compensator", action="store_true")
    args = ap.parse_args(argv)

    params = jflex.ArmParams.paper_mu()
    model = jflex.arm_model(params)
    grid = q2_grid_with_zero(args.n_q2)
    plant0 = jflex.fast_subsystem(model, 0.0)
    lqr0 = jflex.full_state_design(plant0)
    designs = {"full_state": FastGain.full_state(lqr0.K)}
    if not args.no_compensator:
        from jflex.design import stabilising_start

        problem = ltr_problem(plant0.A, plant0.B, plant0.C, lqr0.K, (1, 3), 1e-6)
        G, ok = stabilising_start(problem, target_abscissa=-0.05)
        designs["compensator"] = FastGain.compensator(G, CompensatorStructure((1, 3)))
    plants = jax.jit(jax.vmap(lambda q: jflex.fast_subsystem(model, q)))(jnp.asarray(grid))
    plants = [tuple(np.asarray(m[i]) for m in plants) for i in range(grid.size)]

    rows = []
    for name, controller in designs.items():
        t = time.perf_counter()
        first = sweep(model, grid, controller)
        first_s = time.perf_counter() - t
        run_s, res = time_best(lambda: sweep(model, grid, controller), args.repeats)
        ref_s, ref = time_best(lambda: [reference_point(*p, controller, DEFAULT_FREQUENCIES) for p in plants],
                               args.reference_repeats)
        d_sigma = max(abs(r["sigma_min"] - s) / s for r, s in zip(ref, res.sigma_min))
        d_damp = max(np.max(np.abs(r["damping"] - d)) for r, d in zip(ref, res.damping))
        d_absc = max(abs(r["spectral_abscissa"] - a) for r, a in zip(ref, res.spectral_abscissa))
        rows.append(dict(
            design=name, n_q2=grid.size, device=jax.devices()[0].platform, jflex_compile_s=first_s - run_s,
            jflex_run_s=run_s, jflex_configs_per_s=grid.size / run_s, reference_s=ref_s,
            reference_configs_per_s=grid.size / ref_s, speedup=ref_s / run_s, max_rel_diff_sigma_min=d_sigma,
            max_abs_diff_damping=d_damp, max_abs_diff_abscissa=d_absc,
            modal_fallbacks=int(np.sum(res.modal_fallback)),
        ))
        print(f"{name}: done", flush=True)
    write_tables("bench_sweep", rows, notes=[
        f"q2 grid: {args.n_q2} values on [-pi, pi]; frequency grid {DEFAULT_FREQUENCIES.size} log-spaced points "
        f"{DEFAULT_FREQUENCIES[0]:g}..{DEFAULT_FREQUENCIES[-1]:g} rad/tau, then local refinement.",
        "jflex: one vmapped call (model included), best of repeats; compile = first call - best run. sigma_min on "
        "the grid and in the refinement from the closed loop's modal form (1 / sigma_max of (I + L)^-1, one "
        "eigendecomposition per q2), checked by a direct solve at the minimiser; modal_fallbacks = points "
        "recomputed by direct solves because the eigenvector basis was ill-conditioned.",
        "reference: python loop, python-control StateSpace frequency response + numpy SVD + scipy "
        f"minimize_scalar(bounded); plant matrices precomputed (model excluded); best of {args.reference_repeats}.",
        "compensator: a (1,3) compensator from stabilising_start (timing does not depend on which G).",
    ])


def write_tables(stem: str, rows: list[dict], notes=()) -> None:
    """Print a table and save it as CSV and Markdown under benchmarks/results/."""
    os.makedirs(RESULTS, exist_ok=True)
    cols = list(rows[0])

    def fmt(v):
        if isinstance(v, float):
            return f"{v:.3g}"
        return str(v)

    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    lines += ["| " + " | ".join(fmt(r[c]) for c in cols) + " |" for r in rows]
    md = "\n".join(lines) + "\n" + "".join(f"\n- {n}" for n in notes) + "\n"
    print(md)
    with open(os.path.join(RESULTS, stem + ".md"), "w") as f:
        f.write(md)
    with open(os.path.join(RESULTS, stem + ".csv"), "w") as f:
        f.write(",".join(cols) + "\n")
        for r in rows:
            f.write(",".join(repr(r[c]) if isinstance(r[c], float) else str(r[c]) for c in cols) + "\n")


if __name__ == "__main__":
    main()
