"""Compensator optimisers on the paper problem from the same 16 stabilising starts (issue 5, Speed).

jflex methods (barrier-newton: the default call, which runs `jflex.design.solvers.DEFAULT_PORTFOLIO`
from 5 starts (the given start and 4 perturbations of it) and polishes the best end point; the
portfolio from the one start; each of the portfolio's runs alone; optax L-BFGS; optax Adam;
Moerder-Calise), each run start by start through `design_compensator`, against a
plain scipy reference: BFGS with scipy.linalg.solve_continuous_lyapunov and
the analytic gradients of eq. (22c) and of the barrier, on the same barrier function as
jflex's barrier-newton (mu log trace X_margin) and jflex's barrier-weight schedule
(`BarrierNewton`'s mu_factor and mu_final) from mu0 = 1e-2 J0: the schedule of the "at mu0 1e-2 J0"
rows; jflex's default first weight is 1e-4 J0 (`BarrierNewton().mu0`).

Timing, the same for both sides (issue 26): the whole run is the clock around the call
(``design_compensator`` with its iterates recorded, or the whole scipy schedule); jflex's compile time
is its first call on start 0 minus the second call on it. "Time to scipy's J" comes from an iterate
history on both sides: jflex's recorded iterates (``record_iterates=True``: each compiled chunk's wall
time spread evenly over its iterations) and scipy's BFGS callback (the time of every iteration); J is
evaluated afterwards, outside the timed runs. The target is the reference's final J from the same
start; the reference's own time to it comes from its history too. Both the ratio to that value and the
whole-run ratio are printed, side by side.

How this differs from benchmarks/bench_compleib.py, whose reference is the script a user would write:
there scipy runs plain BFGS on J (inf outside the margin, no barrier, no schedule) from K = 0 where it
stabilises, and both sides are timed only by the clock around the whole call (no time to a value).
Here the reference is a barrier method with jflex's barrier and schedule, from jflex's stabilised starts.

Success = a feasible point with relative KKT residual <= 1e-6 (`kkt_residual`, the same measure for every
method); every final point also gets the Moerder-Calise fixed-point test.

    python benchmarks/bench_optimisers.py [--starts 16] [--obs 2,2] [--quick] [--methods SUBSTR] [--out DIR]

Writes DIR/bench_optimisers.{csv,md} (DIR: benchmarks/results), bench_optimisers_per_start.csv (the cost
reached from every start: the multistart table) and bench_optimisers_costs.png; caches the
starts in optimiser_starts_<obs>.npz.
"""

from __future__ import annotations

import argparse
import os
import time

import jax.numpy as jnp
import numpy as np
import scipy.linalg
import scipy.optimize

import jflex
from jflex.design import (
    BarrierNewton,
    closed_loop,
    design_compensator,
    full_state_design,
    kkt_residual,
    ltr_cost,
    ltr_problem,
    perturbed_starts,
    stabilising_start,
)
from jflex.design.solvers import moerder_calise_fixed_point_test
from jflex.batch import atomic_write, fingerprint
from jflex.report import write_csv

MARGIN = 0.01


def make_starts(problem, n, seed=0, cache=None):
    """n stabilising starts: the default start (stabilising_start from G = 0) and n - 1 seeded log-normal
    perturbations of it (`jflex.perturbed_starts`, the multi-start of the default design_compensator call).

    The starts are cached in ``cache`` (an .npz path) when given, so that the benchmark and the
    multistart experiment use the same starts and a rerun does not rebuild them.
    """
    key = fingerprint(problem, seed)  # the starts belong to this problem and seed
    if cache and os.path.exists(cache):
        try:
            with np.load(cache) as data:
                stored = {k: data[k] for k in data.files}
            if (str(stored.get("problem")) == key and stored["starts"].shape[0] >= n
                    and np.all(np.isfinite(stored["starts"]))):
                return stored["starts"][:n]
            print(f"{cache} holds starts of another problem, seed or count: rebuilding", flush=True)
        except Exception as exc:  # truncated or garbage file
            print(f"{cache} is unreadable ({type(exc).__name__}): rebuilding", flush=True)
    t = time.perf_counter()
    base, ok = stabilising_start(problem)
    starts = np.asarray(perturbed_starts(problem, base, n, seed=seed))
    print(f"{len(starts)} starts (default start stabilised={ok}) in {time.perf_counter() - t:.1f} s", flush=True)
    if cache:
        os.makedirs(os.path.dirname(cache), exist_ok=True)
        with atomic_write(cache, "wb") as f:
            np.savez(f, starts=starts, seed=seed, problem=key)
    return starts


REFERENCE_MU0 = 1e-2  # relative to J at the start: the "at mu0 1e-2 J0" rows' schedule


def scipy_reference(problem, G0, mu0=REFERENCE_MU0, mu_factor=None, mu_final=None, maxiter=200):
    """scipy BFGS on J + mu log trace X_margin (scipy Lyapunov solves, analytic gradients), jflex's mu schedule.

    mu_factor and mu_final default to `BarrierNewton`'s. Returns (G, iterations, history): history holds
    (seconds since the call began, G) after every BFGS iteration (scipy's callback), as jflex's recorded
    iterates do.

    (L-BFGS-B was tried first: its first trial step leaves the feasible set and its line search does not
    recover from the 1e30 returned there, so every stage ended after one iteration at the start cost.)
    """
    mu_factor = BarrierNewton().mu_factor if mu_factor is None else mu_factor
    mu_final = BarrierNewton().mu_final if mu_final is None else mu_final
    t0 = time.perf_counter()
    At, Bt, Ct, Q, R, X0 = (np.asarray(m) for m in (problem.A_aug, problem.B_aug, problem.C_aug, problem.Q,
                                                    problem.R, problem.X0))
    n = At.shape[0]
    eye = np.eye(n)
    scale = np.abs(G0) + 1e-3 * np.abs(G0).max()

    def phi(x, mu):
        G = (x * scale.ravel()).reshape(G0.shape)
        Ac = At - Bt @ G @ Ct
        if np.max(np.linalg.eigvals(Ac).real) >= -MARGIN:
            return 1e30, np.zeros_like(x)
        Qt = Q + Ct.T @ G.T @ R @ G @ Ct
        S = scipy.linalg.solve_continuous_lyapunov(Ac.T, -Qt)
        L = scipy.linalg.solve_continuous_lyapunov(Ac, -X0)
        J = np.trace(S @ X0)
        gJ = 2 * (R @ G @ Ct @ L @ Ct.T - Bt.T @ S @ L @ Ct.T)
        M = Ac + MARGIN * eye
        X = scipy.linalg.solve_continuous_lyapunov(M, -eye)
        Y = scipy.linalg.solve_continuous_lyapunov(M.T, -eye)
        tr = np.trace(X)
        gB = -2 * Bt.T @ Y @ X @ Ct.T / tr
        return J + mu * np.log(tr), ((gJ + mu * gB) * scale).ravel()

    x = (G0 / scale).ravel()  # x * scale is exactly G0
    mu = mu0 * phi(x, 0.0)[0]
    iterations = 0
    history = []

    def callback(xk):  # the time of every iteration; J is evaluated afterwards
        history.append((time.perf_counter() - t0, (np.array(xk) * scale.ravel()).reshape(G0.shape)))

    while True:
        r = scipy.optimize.minimize(phi, x, args=(mu,), jac=True, method="BFGS", callback=callback,
                                    options=dict(maxiter=maxiter, gtol=1e-12))
        x, iterations = r.x, iterations + r.nit
        if mu * mu_factor < mu_final * abs(r.fun):
            break
        mu *= mu_factor
    G = (x * scale.ravel()).reshape(G0.shape)
    history.append((time.perf_counter() - t0, G))  # the end point (also when no iteration was taken)
    return G, iterations, history


def assess(problem, G):
    """(J, relative KKT residual, success, Moerder-Calise fixed-point change) at G, the same measure for every method."""
    G = jnp.asarray(G)
    alpha = float(np.max(np.linalg.eigvals(np.asarray(closed_loop(problem, G))).real))
    if not (np.all(np.isfinite(np.asarray(G))) and alpha <= -MARGIN * (1 - 1e-9)):
        return np.inf, np.inf, False, np.inf
    J = float(ltr_cost(problem, G, check=False))
    kkt = kkt_residual(problem, G, margin=MARGIN)["kkt"]
    return J, kkt, kkt <= 1e-6, moerder_calise_fixed_point_test(problem, G, margin=MARGIN)


def plot_costs(path, per_start, methods):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(9, 4))
    for i, m in enumerate(methods):
        J = np.array([r["cost"] for r in per_start if r["method"] == m])
        J = J[np.isfinite(J)]
        ax.scatter(J, np.full(J.size, i) + np.linspace(-0.15, 0.15, J.size), s=18)
    ax.set_yticks(range(len(methods)), methods)
    ax.set_xscale("log")
    ax.set_xlabel("final cost J (eq. 21, log scale), lower is better")
    ax.set_title("Optimisers from the same stabilising starts (one dot per start)")
    ax.grid(True, axis="x", alpha=0.3)
    fig.tight_layout()
    with atomic_write(path, "wb") as f:
        fig.savefig(f, format="png", dpi=120)
    plt.close(fig)


def time_to_cost(problem, iterates, target):
    """Seconds after which an iterate first has J <= target (J of eq. 21 at the problem's rho), or nan."""
    for t, G in iterates:
        if float(ltr_cost(problem, jnp.asarray(G), check=False)) <= target * (1 + 1e-9):
            return t
    return float("nan")


def run_methods(problem, starts, methods, *, scipy_maxiter, label="paper"):
    """Every method from every start, then the scipy reference; one dict per (method, start)."""
    per_start = []
    reference = []
    for i, G0 in enumerate(starts):
        t = time.perf_counter()
        G, it, history = scipy_reference(problem, G0, maxiter=scipy_maxiter)
        run_s = time.perf_counter() - t
        J, kkt, ok, mc = assess(problem, G)
        # its own time to its final J, from its history (the same measure as jflex's below)
        reach = time_to_cost(problem, history, J) if np.isfinite(J) else float("nan")
        reference.append(dict(problem=label, method="scipy BFGS (reference)", start=i, cost=J, kkt=kkt, success=ok,
                              mc_fixed_point=mc, run_s=run_s, iterations=it, compile_s=0.0,
                              t_to_scipy_cost=reach, recorded=True))
        print(reference[-1], flush=True)
    for name, (method, kw) in methods.items():
        # First call on start 0 compiles; the second call on the same start is the run time. Both sides are
        # timed by the clock around the call.
        record = method == "barrier-newton"  # the methods that can keep their iterates
        t = time.perf_counter()
        design_compensator(problem, method, starts[0], record_iterates=record, **kw)
        first = time.perf_counter() - t
        for i, G0 in enumerate(starts):
            t = time.perf_counter()
            d = design_compensator(problem, method, G0, record_iterates=record, **kw)
            run_s = time.perf_counter() - t
            if i == 0:
                compile_s = max(first - run_s, 0.0)
            J, kkt, ok, mc = assess(problem, d.G)
            reach = (time_to_cost(problem, d.history["iterates"], reference[i]["cost"]) if record
                     else float("nan"))
            per_start.append(dict(problem=label, method=f"jflex {name}", start=i, cost=J, kkt=kkt, success=ok,
                                  mc_fixed_point=mc, run_s=run_s, iterations=d.iterations,
                                  compile_s=compile_s, t_to_scipy_cost=reach, recorded=record))
            print(per_start[-1], flush=True)
    return per_start + reference


def summarise(per_start):
    """One row per method: times, costs, success; speed-ups against the reference of the same start."""
    names = list(dict.fromkeys(r["method"] for r in per_start))
    ref = {(r["problem"], r["start"]): r for r in per_start if r["method"].startswith("scipy")}
    rows = []
    for m in names:
        rs = [r for r in per_start if r["method"] == m]
        costs = np.array([r["cost"] for r in rs])
        reach = np.array([r["t_to_scipy_cost"] for r in rs])
        # both times from an iterate history, to the same value: the reference's final J from that start
        speed = np.array([ref[(r["problem"], r["start"])]["t_to_scipy_cost"] / r["t_to_scipy_cost"] for r in rs])
        whole = np.array([ref[(r["problem"], r["start"])]["run_s"] / r["run_s"] for r in rs])
        reached = np.isfinite(reach)
        rows.append(dict(
            method=m, starts=len(rs), compile_s=rs[0]["compile_s"], recorded=rs[0]["recorded"],
            run_s_median=float(np.median([r["run_s"] for r in rs])),
            iterations_mean=float(np.mean([r["iterations"] for r in rs])), cost_best=float(np.min(costs)),
            cost_median=float(np.median(costs)), kkt_best=float(min(r["kkt"] for r in rs)),
            success_rate=float(np.mean([r["success"] for r in rs])),
            at_most_scipy_cost=float(np.mean([r["cost"] <= ref[(r["problem"], r["start"])]["cost"] * (1 + 1e-9)
                                              for r in rs])),
            mc_fixed_point_rate=float(np.mean([r["mc_fixed_point"] < 1e-6 for r in rs])),
            reached_scipy_cost=float(np.mean(reached)),
            t_to_scipy_cost_median=float(np.median(reach[reached])) if reached.any() else float("nan"),
            speedup_to_scipy_cost_median=float(np.median(speed[reached])) if reached.any() else float("nan"),
            speedup_whole_run_median=float(np.median(whole)),
        ))
    return rows


def write_optimiser_tables(out, stem, per_start, rows, caption):
    write_csv(os.path.join(out, f"{stem}_per_start.csv"), per_start)
    write_csv(os.path.join(out, f"{stem}.csv"), rows)
    lines = [caption, "",
             "| method | compile (s) | run per start, median (s) | iterations (mean) "
             "| best J | median J | best KKT | success | J <= scipy | reaches scipy's J | time to scipy's J, median (s) "
             "| speed-up to scipy's J, median | speed-up, whole run, median | MC fixed point |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        reach = "-" if np.isnan(r["t_to_scipy_cost_median"]) else f"{r['t_to_scipy_cost_median']:.3g}"
        speed = "-" if np.isnan(r["speedup_to_scipy_cost_median"]) else f"{r['speedup_to_scipy_cost_median']:.1f}x"
        share = f"{r['reached_scipy_cost']:.0%}" if r["recorded"] else "-"
        lines.append(f"| {r['method']} | {r['compile_s']:.1f} | {r['run_s_median']:.2f} | "
                     f"{r['iterations_mean']:.0f} | {r['cost_best']:.6g} | "
                     f"{r['cost_median']:.6g} | {r['kkt_best']:.1e} | {r['success_rate']:.0%} | "
                     f"{r['at_most_scipy_cost']:.0%} | {share} | {reach} | {speed} | "
                     f"{r['speedup_whole_run_median']:.2f}x | {r['mc_fixed_point_rate']:.0%} |")
    default = rows[0]
    lines += ["", f"Headline ({default['method']}): {default['speedup_to_scipy_cost_median']:.1f}x to scipy's J, "
              f"{default['speedup_whole_run_median']:.2f}x over the whole run (medians over the starts)."]
    text = "\n".join(lines) + "\n"
    with atomic_write(os.path.join(out, f"{stem}.md")) as f:
        f.write(text)
    print(text)


def random_subsystems(n, seed=1):
    """n seeded random fast subsystems: the paper_mu arm with payload x U(0.5, 2), EI x U(0.5, 2),
    at q2 ~ U(-60, 60) deg, each in its own time scale (`jflex.fast_subsystem`)."""
    rng = np.random.default_rng(seed)
    nominal = jflex.ArmParams.paper_mu()
    out = []
    for _ in range(n):
        payload, ei, q2 = rng.uniform(0.5, 2.0), rng.uniform(0.5, 2.0), rng.uniform(-np.pi / 3, np.pi / 3)
        params = nominal.replace(payload_mass=payload * float(nominal.payload_mass)).scale_stiffness(ei)
        out.append((dict(payload_factor=payload, stiffness_scale=ei, q2=q2),
                    jflex.fast_subsystem(jflex.arm_model(params), q2)))
    return out


CAPTION_NOTES = ("Success: feasible with relative KKT residual <= 1e-6. J <= scipy: share of starts where the method "
                 "ends at most at the reference's cost from the same start. Time to scipy's J: wall time (from the "
                 "call, compile excluded) until the method's iterate first has J at most the reference's final J "
                 "from the same start (barrier-newton methods record their iterates; J evaluated afterwards); "
                 "speed-up to scipy's J: the reference's own time to its final J (from its BFGS callback history) over "
                 "that time; speed-up, whole run: the reference's whole run over the method's (clock around each call), "
                 "per start. MC fixed point: one "
                 "Moerder-Calise step from the final point moves J by < 1e-6 relative.")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--starts", type=int, default=16)
    ap.add_argument("--obs", default="2,2")
    ap.add_argument("--random", type=int, default=0, help="also run N seeded random fast subsystems (issue 4)")
    ap.add_argument("--skip-paper", action="store_true", help="only the random subsystems")
    ap.add_argument("--quick", action="store_true", help="small iteration budgets (smoke run)")
    ap.add_argument("--methods", default="", help="only the jflex methods whose label contains this string")
    ap.add_argument("--out", default=os.path.join(os.path.dirname(os.path.abspath(__file__)), "results"))
    args = ap.parse_args()
    obs = tuple(int(c) for c in args.obs.split(","))
    out = args.out
    os.makedirs(out, exist_ok=True)
    q = args.quick
    newton = dict(max_iterations=200, max_inner=20) if q else dict(max_iterations=1500, max_inner=60)
    # label: (method, options); the label names the row in the tables.
    methods = {
        "barrier-newton (default: 5 starts x portfolio + polish)": ("barrier-newton", dict(
            newton, rho_continuation="portfolio", starts=5, polish=True)),
        "barrier-newton (portfolio, one start)": ("barrier-newton", dict(newton, rho_continuation="portfolio")),
        "barrier-newton + rho continuation": ("barrier-newton", dict(newton, rho_continuation=True)),
        "barrier-newton + rho continuation at mu0 1e-2 J0": ("barrier-newton", dict(newton, rho_continuation=True,
                                                                                    mu0=1e-2)),
        "barrier-newton": ("barrier-newton", newton),
        "barrier-newton at mu0 1e-2 J0": ("barrier-newton", dict(newton, mu0=1e-2)),
        "lbfgs": ("lbfgs", dict(steps_per_stage=20 if q else 100)),
        "adam": ("adam", dict(steps_per_stage=50 if q else 500)),
        "moerder-calise": ("moerder-calise", dict(max_iterations=50 if q else 500)),
    }
    methods = {k: v for k, v in methods.items() if args.methods in k}
    scipy_maxiter = 50 if q else 200
    if not args.skip_paper:
        s = jflex.paper_fast_subsystem()
        problem = ltr_problem(s.A, s.B, s.C, full_state_design(s).K, obs, 1e-6)
        starts = make_starts(problem, args.starts, cache=os.path.join(out, f"optimiser_starts_{obs[0]}{obs[1]}.npz"))
        per_start = run_methods(problem, starts, methods, scipy_maxiter=scipy_maxiter)
        rows = summarise(per_start)
        plot_costs(os.path.join(out, "bench_optimisers_costs.png"), per_start, [r["method"] for r in rows])
        write_optimiser_tables(out, "bench_optimisers", per_start, rows,
                     f"Compensator optimisers, paper problem obs_indices {obs}, rho 1e-6, margin 0.01, "
                     f"{len(starts)} stabilising starts (the default start and log-normal perturbations of it), "
                     f"CPU, one thread{' (quick budgets)' if q else ''}. " + CAPTION_NOTES)
    if args.random:
        per_start, info = [], []
        subset = {k: v for k, v in methods.items() if v[0] in ("barrier-newton", "moerder-calise")}
        for k, (meta, plant) in enumerate(random_subsystems(args.random)):
            problem = ltr_problem(plant.A, plant.B, plant.C, full_state_design(plant).K, obs, 1e-6)
            G0, ok = stabilising_start(problem)
            info.append(dict(meta, stabilised=ok))
            print(f"random subsystem {k}: {meta}, stabilised={ok}", flush=True)
            if not ok:
                continue
            per_start.extend(run_methods(problem, np.asarray(G0)[None], subset, scipy_maxiter=scipy_maxiter,
                                         label=f"random{k}"))
        rows = summarise(per_start)
        write_optimiser_tables(out, "bench_optimisers_random", per_start, rows,
                     f"Compensator optimisers on {args.random} seeded random fast subsystems (paper_mu arm, payload "
                     f"and EI x U(0.5, 2), q2 ~ U(-60, 60) deg; obs_indices {obs}, rho 1e-6, margin 0.01), one "
                     f"stabilising start each (stabilising_start from G = 0; {sum(i['stabilised'] for i in info)} "
                     f"of {len(info)} stabilised), CPU, one thread{' (quick budgets)' if q else ''}; the statistics "
                     "run over the subsystems. " + CAPTION_NOTES)


if __name__ == "__main__":
    main()
