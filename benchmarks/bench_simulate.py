"""Closed-loop simulation speed: jflex.simulate (one jit, lax.scan of diffeqsolves) vs a scipy loop.

The workload is the paper's manoeuvre on the paper_mu arm under the composite
full-state controller (model design), 8 s at a 1 ms control period (8000
intervals), rtol 1e-9 / atol 1e-11.

- jflex: `jflex.simulate` with the Merson solver; compile time (first call minus a
  warm call) reported apart from the run time (best of the warm calls).
- batch: the same run vmapped over a batch of controller gains (K_f scaled by
  factors in [0.5, 1.5]), reported as runs per second.
- reference: scipy.integrate.solve_ivp (RK45, same tolerances) called once per
  control interval on the *same* jitted right-hand side (`jax.jit` of
  `jflex.accelerations` plus the work integrand), with the same jitted controller
  sample between intervals. The scipy loop is timed on the first
  ``--scipy-seconds`` of the run and extrapolated linearly to 8 s (the per-interval
  cost is steady once the manoeuvre has started); the table says so.
- rhs: one evaluation of the right-hand side inside compiled code (single state and
  a vmapped batch), the closed-form dynamics the simulator uses beside the
  autodiff-of-kinematics reference, to show where the time goes.

Usage: python benchmarks/bench_simulate.py [--batch 256] [--batch-t-final 8.0] [--scipy-seconds 0.5]
Writes benchmarks/results/bench_simulate.csv and .md.
"""

from __future__ import annotations

import argparse
import os
import platform
import time

os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import scipy.integrate  # noqa: E402

import jflex  # noqa: E402
from jflex.control import fast_design, paper_controllers  # noqa: E402
from jflex.report import write_csv  # noqa: E402
from jflex.sim import simulate  # noqa: E402

RTOL, ATOL = 1e-9, 1e-11
DT = 1e-3


def _block(x):
    return jax.block_until_ready(x)


def bench_jflex(model, controller, t_final, repeats):
    run = lambda: simulate(model, controller, t_final=t_final, rtol=RTOL, atol=ATOL, save_every=10)  # noqa: E731
    t0 = time.perf_counter()
    result = _block(run())
    first = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        result = _block(run())
        times.append(time.perf_counter() - t0)
    return result, first - min(times), min(times)


def bench_batch(model, controller, batch, t_final):
    factors = jnp.linspace(0.5, 1.5, batch)

    def one(f):
        c = type(controller)(controller.slow, controller.fast.K * f, zs_rate=controller.zs_rate)
        return simulate(model, c, t_final=t_final, rtol=RTOL, atol=ATOL, save_every=100).theta[-1]

    fn = jax.jit(jax.vmap(one))
    t0 = time.perf_counter()
    _block(fn.lower(factors).compile())
    compile_time = time.perf_counter() - t0
    t0 = time.perf_counter()
    out = _block(fn(factors))
    run_time = time.perf_counter() - t0
    return out, compile_time, run_time


def bench_rhs(model, batch, n_evals=2000):
    """Cost of one right-hand-side evaluation inside compiled code (a fori_loop of n_evals
    dependent calls, so dispatch is excluded), single and vmapped over `batch` states:
    the closed-form dynamics (`jflex.model.accelerations`; its argument checks run at trace time
    only) vs the autodiff-of-kinematics reference."""
    rng = np.random.default_rng(0)
    y1 = jnp.asarray(np.r_[0.1, -1.2, 0.01 * rng.normal(size=4), rng.normal(size=6), 0.0])
    ys = y1 + 0.01 * jnp.asarray(rng.normal(size=(batch, y1.size)))
    u = jnp.array([0.3, -0.2])
    out = {}
    for name, acc in (("closed form", jflex.model.accelerations),
                      ("autodiff reference", jflex.model.accelerations_autodiff)):
        def field(y, acc=acc):
            return jnp.concatenate([y[6:12], acc(model, y[:6], y[6:12], u), (u @ y[6:8])[None]])

        def loop(y, field=field):
            return jax.lax.fori_loop(0, n_evals, lambda i, yy: yy + 1e-9 * field(yy), y)

        for label, fn, arg in (("1", jax.jit(loop), y1), (str(batch), jax.jit(jax.vmap(loop)), ys)):
            _block(fn(arg))
            t0 = time.perf_counter()
            _block(fn(arg))
            out[(name, label)] = (time.perf_counter() - t0) / n_evals
    return out


def bench_scipy(model, controller, seconds):
    law = controller.discretise(model, DT)
    # The same right-hand side as jflex.simulate's: (theta_dot, theta_ddot, power u . q_dot).
    n = jflex.model.N_COORDINATES
    rhs = jax.jit(lambda y, u: jnp.concatenate(
        [y[n:2 * n], jflex.accelerations(model, y[:n], y[n:2 * n], u), (u @ y[n:n + jflex.model.N_JOINTS])[None]]))
    sample = jax.jit(lambda t, y, w: law.sample(model, t, y[:6], y[6:12], w))
    theta0 = jnp.concatenate([controller.slow.reference.q0, jnp.zeros(4)])
    y = np.concatenate([np.asarray(theta0), np.zeros(7)])
    w = law.init_state(model)
    # warm up the two jitted functions (their compilation is not part of the loop's time)
    sig, _ = sample(jnp.asarray(0.0), jnp.asarray(y), w)
    _block(rhs(jnp.asarray(y), sig.u))
    n = int(round(seconds / DT))
    evaluations = 0
    t0 = time.perf_counter()
    for k in range(n):
        t = k * DT
        sig, w = sample(jnp.asarray(t), jnp.asarray(y), w)
        u = sig.u
        sol = scipy.integrate.solve_ivp(
            lambda _t, yy: np.asarray(rhs(jnp.asarray(yy), u)), (t, t + DT), y, method="RK45", rtol=RTOL, atol=ATOL
        )
        evaluations += sol.nfev
        y = sol.y[:, -1]
    elapsed = time.perf_counter() - t0
    return y, elapsed, n, evaluations


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--batch-t-final", type=float, default=8.0)
    parser.add_argument("--scipy-seconds", type=float, default=0.5)
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results"))
    args = parser.parse_args(argv)

    t_final = 8.0
    model = jflex.arm_model(jflex.ArmParams.paper_mu())
    design = fast_design(jflex.fast_subsystem(model, 0.0), compensator=False)
    controller = paper_controllers(model, design=design)["composite_full_state"]

    rhs = bench_rhs(model, args.batch)
    for (name, label), seconds in rhs.items():
        print(f"RHS {name}, batch {label}: {seconds * 1e6:.2f} us per evaluation ({seconds * 1e6 / int(label):.3f} us per state)")

    result, compile_single, run_single = bench_jflex(model, controller, t_final, args.repeats)
    steps = int(result.steps)
    print(f"jflex single: compile {compile_single:.2f} s, run {run_single:.3f} s, {steps} steps")

    y_scipy, scipy_elapsed, scipy_intervals, nfev = bench_scipy(model, controller, args.scipy_seconds)
    scipy_full = scipy_elapsed * (t_final / DT) / scipy_intervals
    # accuracy: jflex's state at the end of the scipy stretch (a short separate run) vs scipy's
    check = simulate(model, controller, t_final=args.scipy_seconds, rtol=RTOL, atol=ATOL)
    deviation = float(np.max(np.abs(np.asarray(check.theta[-1]) - y_scipy[:6])))
    print(f"scipy loop: {scipy_elapsed:.2f} s for {scipy_intervals} intervals ({nfev} RHS calls) "
          f"-> {scipy_full:.1f} s extrapolated to 8 s; max |theta| difference at {args.scipy_seconds} s: {deviation:.2e}")

    _, compile_batch, run_batch = bench_batch(model, controller, args.batch, args.batch_t_final)
    runs_per_s = args.batch / run_batch * (args.batch_t_final / t_final)
    print(f"jflex vmap x{args.batch}: compile {compile_batch:.2f} s, run {run_batch:.2f} s "
          f"({args.batch_t_final:g} s each) -> {runs_per_s:.3f} (8 s) runs/s")

    scipy_runs_per_s = 1.0 / scipy_full
    rows = [
        dict(case="scipy solve_ivp loop (RK45), 1 run", compile_s="", run_s=f"{scipy_full:.2f}",
             runs_per_s=f"{scipy_runs_per_s:.4f}", speedup="1",
             note=f"timed on the first {args.scipy_seconds:g} s ({scipy_intervals} intervals), extrapolated"),
        dict(case="jflex.simulate (Merson), 1 run", compile_s=f"{compile_single:.2f}", run_s=f"{run_single:.3f}",
             runs_per_s=f"{1 / run_single:.4f}", speedup=f"{scipy_full / run_single:.1f}",
             note=f"{steps} solver steps; target >= 10x"),
        dict(case=f"jflex.simulate under vmap, {args.batch} runs", compile_s=f"{compile_batch:.2f}",
             run_s=f"{run_batch:.2f}", runs_per_s=f"{runs_per_s:.4f}",
             speedup=f"{runs_per_s / scipy_runs_per_s:.1f}",
             note=f"{args.batch_t_final:g} s each (throughput scaled to 8 s runs); target >= 50x"),
    ]
    os.makedirs(args.out, exist_ok=True)
    csv_path = os.path.join(args.out, "bench_simulate.csv")
    write_csv(csv_path, rows)
    header = "| case | compile (s) | run (s) | runs/s | speed-up vs scipy | note |"
    lines = [
        "# Closed-loop simulation: jflex vs scipy loop",
        "",
        f"paper_mu arm, composite full-state control, 8 s (8000 intervals of 1 ms), rtol {RTOL:g}, atol {ATOL:g}. "
        f"Machine: {platform.machine()}, {os.cpu_count()} CPUs, jax {jax.__version__}, XLA_FLAGS={os.environ.get('XLA_FLAGS')}. "
        f"scipy deviation from jflex at {args.scipy_seconds:g} s: {deviation:.1e} rad.",
        "",
        header,
        "|---|---|---|---|---|---|",
    ]
    lines += [f"| {r['case']} | {r['compile_s']} | {r['run_s']} | {r['runs_per_s']} | {r['speedup']} | {r['note']} |" for r in rows]
    lines += [
        "",
        "Right-hand side alone (inside compiled code, dispatch excluded): one evaluation of eq. (1) solved for the accelerations.",
        "",
        "| dynamics | states per call | us per call | us per state |",
        "|---|---|---|---|",
    ]
    lines += [f"| {name} | {label} | {s * 1e6:.2f} | {s * 1e6 / int(label):.3f} |" for (name, label), s in rhs.items()]
    md_path = os.path.join(args.out, "bench_simulate.md")
    with open(md_path, "w") as fh:
        fh.write("\n".join(lines) + "\n")
    print("\n".join(lines[4:]))
    print(f"wrote {csv_path} and {md_path}")


if __name__ == "__main__":
    main()
