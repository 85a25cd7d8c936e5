"""One process against two: the q2 sweep of the full-state q2 = 0 design on JAX's multi-process runtime.

Each run starts P processes on this host (``jflex.batch.initialize_processes``, coordinator on 127.0.0.1,
one CPU device per process, gloo collectives); every process builds the model and the LQR, sweeps the
grid once (compilation) and then ``--repeats`` times; process 0 reports the best time of the sweep call
(the sharded computation and the gather to every process) and the time to the end of the first call
(start-up, compilation). With ``--pin`` process i runs on core i (``os.sched_setaffinity``), so two
processes use two cores; without it they share the cores the machine gives them. Two processes cannot
be faster than the cores they run on allow: on a 2-core machine shared with other work, the numbers
say little about a cluster.

    python benchmarks/bench_distributed.py [--n-q2 20001] [--processes 1,2] [--repeats 3] [--pin]

Writes benchmarks/results/bench_distributed.{csv,md}.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import time

RESULTS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results")


def worker(processes: int, process_id: int, port: int, n_q2: int, repeats: int, pin: bool) -> None:
    if pin:
        os.sched_setaffinity(0, {process_id % os.cpu_count()})
    t0 = time.perf_counter()
    import jflex

    if processes > 1:
        jflex.batch.initialize_processes(processes, process_id, f"127.0.0.1:{port}")
    import jax
    import numpy as np

    model = jflex.arm_model(jflex.ArmParams.paper_mu())
    lqr = jflex.full_state_design(jflex.fast_subsystem(model, 0.0))
    grid = np.linspace(-np.pi, np.pi, n_q2)
    first = jflex.sweep(model, grid, lqr)
    t_first = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        result = jflex.sweep(model, grid, lqr)
        times.append(time.perf_counter() - t)
    same = bool(np.array_equal(np.asarray(result.sigma_min), np.asarray(first.sigma_min)))
    if jflex.batch.is_main_process():
        print(json.dumps({"processes": processes, "devices": len(jax.devices()), "n_q2": n_q2,
                          "first_call_s": t_first, "sweep_s": min(times), "configs_per_s": n_q2 / min(times),
                          "repeat_equal": same, "sigma_min_sum": float(np.nansum(result.sigma_min))}), flush=True)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def run(processes: int, n_q2: int, repeats: int, pin: bool, timeout: float) -> dict:
    port = _free_port()
    env = dict(os.environ)
    env["XLA_FLAGS"] = " ".join(f for f in env.get("XLA_FLAGS", "").split()
                                if not f.startswith("--xla_force_host_platform_device_count"))
    procs = [subprocess.Popen([sys.executable, __file__, "--worker", f"{processes},{i},{port}", "--n-q2", str(n_q2),
                               "--repeats", str(repeats)] + (["--pin"] if pin else []),
                              env=env, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
             for i in range(processes)]
    out = [p.communicate(timeout=timeout)[0] for p in procs]
    if any(p.returncode for p in procs):
        raise RuntimeError(f"a worker failed: {[p.returncode for p in procs]}")
    return json.loads([line for line in out[0].splitlines() if line.startswith("{")][-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n-q2", type=int, default=20001)
    parser.add_argument("--processes", default="1,2")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--pin", action="store_true", help="process i on core i")
    parser.add_argument("--timeout", type=float, default=600.0)
    parser.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        processes, process_id, port = (int(x) for x in args.worker.split(","))
        worker(processes, process_id, port, args.n_q2, args.repeats, args.pin)
        return
    rows = [run(int(p), args.n_q2, args.repeats, args.pin, args.timeout) for p in args.processes.split(",")]
    base = rows[0]["sweep_s"]
    for row in rows:
        row["speedup"] = base / row["sweep_s"]
        row["same_as_first_row"] = row["sigma_min_sum"] == rows[0]["sigma_min_sum"]
        row["pinned"] = args.pin
        row["cpu_count"] = os.cpu_count()
    os.makedirs(RESULTS, exist_ok=True)
    from jflex.batch import atomic_write
    from jflex.report import write_csv

    cols = ["processes", "devices", "n_q2", "first_call_s", "sweep_s", "configs_per_s", "speedup", "repeat_equal",
            "same_as_first_row", "pinned", "cpu_count"]
    write_csv(os.path.join(RESULTS, "bench_distributed.csv"), [{k: r[k] for k in cols} for r in rows], cols)
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for r in rows:
        lines.append("| " + " | ".join(f"{r[k]:.3g}" if isinstance(r[k], float) else str(r[k]) for k in cols) + " |")
    lines += ["", f"- full-state q2 = 0 design swept over {args.n_q2} values of q2 (`jflex.sweep`, no chunks); "
              f"sweep_s = best of {args.repeats} calls after the first (compile excluded; the gather to every "
              "process included); first_call_s = process start to the end of the first call (import, "
              "jax.distributed start-up, compilation).",
              "- one CPU device per process, gloo collectives, coordinator on 127.0.0.1; "
              + ("process i pinned to core i." if args.pin
                 else "processes not pinned (they share the cores this command was given)."),
              "- same_as_first_row: the sum of sigma_min over the grid equal (bitwise) to the one-process run's."]
    with atomic_write(os.path.join(RESULTS, "bench_distributed.md")) as f:
        f.write("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
