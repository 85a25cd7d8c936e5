"""Tuning through the simulation: the cost of a gradient, against the forward run and scipy finite differences.

The workload: the paper_mu arm under the LTR composite output controller (the
compensator design of `jflex.fast_design`, reduced budget 100 / 20), the
tip_error cost of `jflex.tune` (one fixed Merson step per 1 ms interval).

- forward / gradient: `jflex.tuning.scenario_cost` on the paper's manoeuvre,
  8 s = 8000 control intervals, and its gradient with respect to the
  compensator gain G (24 entries) by reverse mode through diffrax
  (RecursiveCheckpointAdjoint in each interval, lax.scan over the intervals).
  Compile time apart from run time (best of ``--repeats`` warm calls); peak
  memory as XLA's compiled temporary buffers (``memory_analysis()``), the
  working memory of the program beyond its inputs and outputs.
- vmapped gradient: dF/d delta of `jflex.tune`'s objective over 16 scenarios
  (start angles, durations, payloads; 8 s each), stability penalty included.
- scipy finite differences: the same cost over a scipy loop (``solve_ivp``
  RK45, rtol 1e-9, one call per interval, jflex's jitted right-hand side and
  controller sample), timed on the first ``--scipy-seconds`` and extrapolated
  linearly to 8 s; one forward-difference gradient is (24 + 1) such runs.
  Not like for like: jflex's cost takes one fixed Merson step per interval,
  the scipy loop adaptive RK45 steps to rtol 1e-9 / atol 1e-11 in each, so
  the ratios to scipy include the difference in integration work and
  accuracy, not only the gradient method (the table's notes say so).
- to the same cost: experiments/tune_paper.py (`jflex.report.scipy_reference`).

Usage: python benchmarks/bench_tune.py [--repeats 2] [--scipy-seconds 0.5]
Writes benchmarks/results/bench_tune.csv and .md.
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

import jflex  # noqa: E402
from jflex.batch import atomic_write  # noqa: E402
from jflex.report import scipy_loop_simulation, write_csv  # noqa: E402
from jflex.tuning import (  # noqa: E402
    CostSettings,
    Scenario,
    objective_value_and_grad,
    scenario_cost,
    tuning_problem,
)


def _timed(fn, *args, repeats=2):
    """(compile s, best warm run s, result): compile = lower+compile time, run = best warm call."""
    jitted = jax.jit(fn)
    t0 = time.perf_counter()
    compiled = jitted.lower(*args).compile()
    compile_s = time.perf_counter() - t0
    out = jax.block_until_ready(compiled(*args))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = jax.block_until_ready(compiled(*args))
        times.append(time.perf_counter() - t0)
    return compile_s, min(times), out, compiled.memory_analysis()


def sixteen_scenarios(params):
    rng = np.random.default_rng(16)
    out = []
    for i in range(16):
        q0 = rng.uniform(-1.0, 1.0, 2)
        qf = q0 + rng.uniform(-1.2, 1.2, 2)
        T = float(rng.choice([1.0, 2.0, 4.0]))
        payload = float(rng.choice([0.1, 0.2, 0.3]))
        out.append(Scenario(q0, qf, T, 8.0, params=params.replace(payload_mass=payload) if i % 2 else None))
    return out


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--scipy-seconds", type=float, default=0.5)
    parser.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results"))
    args = parser.parse_args(argv)

    params = jflex.ArmParams.paper_mu()
    model = jflex.arm_model(params)
    t0 = time.perf_counter()
    gains = jflex.fast_design(jflex.fast_subsystem(model, 0.0), max_iterations=100, max_inner=20)
    controller = jflex.paper_controllers(params, design=gains)["composite_output"]
    print(f"LTR design: {time.perf_counter() - t0:.1f} s", flush=True)
    settings = CostSettings()
    s = Scenario.paper()
    G0 = controller.fast.gain
    n_par = int(G0.size)

    def forward(G):
        return scenario_cost(params, eqx_gain(controller, G), s.q_start, s.q_end, s.T, s.t_final, settings)[0]

    rows = []
    c_f, r_f, J, mem_f = _timed(forward, G0, repeats=args.repeats)
    print(f"forward 8000 intervals: compile {c_f:.1f} s, run {r_f:.3f} s, J = {float(J):.4g}, "
          f"temp {mem_f.temp_size_in_bytes / 1e6:.1f} MB", flush=True)
    c_g, r_g, grad, mem_g = _timed(jax.grad(forward), G0, repeats=args.repeats)
    print(f"gradient 8000 intervals: compile {c_g:.1f} s, run {r_g:.3f} s ({r_g / r_f:.2f}x forward), "
          f"temp {mem_g.temp_size_in_bytes / 1e6:.1f} MB", flush=True)
    rows.append(dict(case="forward, 1 scenario (8000 intervals)", compile_s=f"{c_f:.1f}", run_s=f"{r_f:.3f}",
                     temp_MB=f"{mem_f.temp_size_in_bytes / 1e6:.1f}", note="scenario_cost"))
    rows.append(dict(case="gradient (reverse mode), 1 scenario", compile_s=f"{c_g:.1f}", run_s=f"{r_g:.3f}",
                     temp_MB=f"{mem_g.temp_size_in_bytes / 1e6:.1f}",
                     note=f"{r_g / r_f:.2f}x the forward run; d J / d G, {n_par} entries"))

    problem = tuning_problem(params, controller, sixteen_scenarios(params), settings)
    delta0 = jnp.zeros_like(G0)
    c_v, r_v, (_, g16), mem_v = _timed(lambda d: objective_value_and_grad(problem, d), delta0, repeats=1)
    print(f"vmapped gradient, 16 scenarios: compile {c_v:.1f} s, run {r_v:.2f} s "
          f"({r_v / 16:.3f} s per scenario), temp {mem_v.temp_size_in_bytes / 1e6:.1f} MB", flush=True)
    rows.append(dict(case="vmapped gradient of F, 16 scenarios", compile_s=f"{c_v:.1f}", run_s=f"{r_v:.2f}",
                     temp_MB=f"{mem_v.temp_size_in_bytes / 1e6:.1f}",
                     note=f"{r_v / 16:.3f} s per scenario, stability penalty (3 path points each) included"))

    # scipy: one run on a short stretch, extrapolated to 8 s
    # (the paper's reference over the first stretch: q_d of T = 4 s; the stretch Scenario needs T < t_final)
    stretch = Scenario(s.q_start, s.q_end, args.scipy_seconds / 2, args.scipy_seconds)
    t0 = time.perf_counter()
    scipy_loop_simulation(params, controller, stretch)
    first = time.perf_counter() - t0  # includes jitting the right-hand side and the sample
    t0 = time.perf_counter()
    scipy_loop_simulation(params, controller, stretch)
    stretch_s = time.perf_counter() - t0
    scipy_run = stretch_s * 8.0 / args.scipy_seconds
    scipy_fd = scipy_run * (n_par + 1)
    print(f"scipy loop: {stretch_s:.2f} s for {args.scipy_seconds:g} s (first call {first:.1f} s) -> {scipy_run:.1f} s "
          f"per 8 s run, one FD gradient {scipy_fd:.0f} s ({n_par + 1} runs; adaptive RK45 at rtol 1e-9 against "
          f"jflex's fixed-step Merson: not like for like)", flush=True)
    rows.append(dict(case="scipy solve_ivp loop, forward, 1 scenario", compile_s="", run_s=f"{scipy_run:.1f}",
                     temp_MB="", note=f"timed on {args.scipy_seconds:g} s, extrapolated to 8 s; adaptive RK45, "
                                      f"rtol 1e-9 / atol 1e-11 (jflex: one fixed Merson step per interval)"))
    rows.append(dict(case="scipy finite-difference gradient, 1 scenario", compile_s="", run_s=f"{scipy_fd:.0f}",
                     temp_MB="", note=f"({n_par} + 1) forward runs (extrapolated); {scipy_fd / r_g:.0f}x jflex's gradient "
                                      f"(fixed-step Merson against adaptive RK45 at rtol 1e-9: not like for like)"))
    rows.append(dict(case="scipy finite-difference gradient, 16 scenarios", compile_s="", run_s=f"{16 * scipy_fd:.0f}",
                     temp_MB="", note=f"16 x the above (extrapolated); {16 * scipy_fd / r_v:.0f}x jflex's vmapped gradient "
                                      f"(the same fixed-step against adaptive integration)"))

    os.makedirs(args.out, exist_ok=True)
    write_csv(os.path.join(args.out, "bench_tune.csv"), rows)
    lines = [
        "# Tuning through the simulation: gradient cost, memory, scipy finite differences",
        "",
        f"paper_mu arm, LTR composite output control (G: {n_par} entries), tip_error cost, Merson with one fixed "
        f"step per 1 ms interval. Machine: {platform.machine()}, {os.cpu_count()} CPUs, jax {jax.__version__}, "
        f"XLA_FLAGS={os.environ.get('XLA_FLAGS')}. Memory: XLA's temporary buffers of the compiled program. "
        "The scipy rows integrate each interval with adaptive RK45 at rtol 1e-9 / atol 1e-11, jflex's cost with "
        "one fixed Merson step: the ratios to scipy compare different integration work, not like with like.",
        "",
        "| case | compile (s) | run (s) | temp memory (MB) | note |",
        "|---|---|---|---|---|",
    ]
    lines += [f"| {r['case']} | {r['compile_s']} | {r['run_s']} | {r['temp_MB']} | {r['note']} |" for r in rows]
    lines += ["", f"|dJ/dG| = {float(jnp.linalg.norm(grad)):.3e}; |dF/d delta| (16 scenarios) = "
              f"{float(jnp.linalg.norm(g16)):.3e}.", ""]
    with atomic_write(os.path.join(args.out, "bench_tune.md")) as f:
        f.write("\n".join(lines))
    print("\n".join(lines))


def eqx_gain(controller, G):
    import equinox as eqx

    return eqx.tree_at(lambda c: c.fast.gain, controller, G)


if __name__ == "__main__":
    main()
