"""What a user waits for: import + compilation + run of a design, in fresh processes (issue 26, part 2).

For every case, a fresh Python process (``python bench_design_time.py --worker CASE``: import and
compilation are real) in three conditions:

- empty_cache: the first process, with ``JFLEX_CACHE_DIR`` set to a new, empty directory (jflex turns on
  JAX's persistent compilation cache when it is imported);
- filled_cache: a second fresh process with the cache the first one filled;
- warm: within the second process, the same call again (its programs compiled in memory).

Measured in each process: the import of jflex (jax included: what ``import jflex`` costs a user), the set-up
(the plant or the LTR problem), the first call's wall time, and its split by JAX's monitoring events:
compile_s = the time inside '/jax/core/compile/jaxpr_trace_duration', 'jaxpr_to_mlir_module_duration' and
'backend_compile_duration' (the union of their time spans, so that a jit traced inside another one is not
counted twice) less cache_load_s = the sum of '/jax/compilation_cache/cache_retrieval_time_sec' (in jax
0.10 the backend-compile event wraps the cache look-up, so a program loaded from the cache is charged to
cache_load_s, not to compile_s); run_s = first_call_s - compile_s - cache_load_s. programs_compiled counts
the backend-compile events that were not cache hits ('/jax/compilation_cache/cache_hits'),
programs_loaded the hits. Recorded: iterations (all Newton iterations of all runs), J, the KKT residual,
converged.

Cases: he1_static, he1_first_order (``jflex.h2_design(jflex.compleib.load("HE1"), order=k)``, k = 0, 1),
paper_22_bounded, paper_13_bounded (the pinned designs of tests/test_pins_design.py: the printed subsystem
``jflex.paper_fast_subsystem()``, its LQR gain, rho = 1e-6, ``jflex.design_compensator(problem,
margin=0.01, max_pole_magnitude=1000.0)``) and paper_22_margin, paper_13_margin (the same without the bound).

The reference a user would write, for the HE1 cases, in its own fresh process: scipy BFGS (default options)
on the H2 cost of the (for k = 1 augmented) plant with the analytic gradient
(`scipy.linalg.solve_continuous_lyapunov`; inf outside the stability margin 1e-3), from K = 0 if K = 0
meets the margin, else from the first stabilised start of h2_design (`jflex.design.h2_starts(plant, k,
starts=1)`; not charged to scipy, as jflex's own call pays for its stabilisation). Timed: the import of
numpy and scipy, and the run. speed = scipy's time / jflex's time ("x scipy's speed").

    XLA_FLAGS=--xla_cpu_multi_thread_eigen=false taskset -c 1 python benchmarks/bench_design_time.py \
        [--cases he1_static,paper_22_bounded] [--quick] [--out DIR]

--quick: the HE1 cases only (about 1 min on one core). The paper cases take about 1-2 min per process
today. Writes DIR/bench_design_time.csv and .md (default benchmarks/results), the rows of this run only.
The subprocesses inherit the parent's CPU affinity and XLA_FLAGS; JAX_COMPILATION_CACHE_DIR and
JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS are removed from their environment, so that jflex's default
cache settings are measured.
"""

from __future__ import annotations

import os

os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false")

# Only the standard library at module level: the worker times ``import jflex`` itself.
import argparse
import csv
import datetime
import json
import platform
import shutil
import subprocess
import sys
import tempfile
import time

CASES = {
    "he1_static": dict(kind="h2", plant="HE1", order=0),
    "he1_first_order": dict(kind="h2", plant="HE1", order=1),
    "paper_22_bounded": dict(kind="ltr", obs=(2, 2), bound=1000.0),
    "paper_13_bounded": dict(kind="ltr", obs=(1, 3), bound=1000.0),
    "paper_22_margin": dict(kind="ltr", obs=(2, 2), bound=None),
    "paper_13_margin": dict(kind="ltr", obs=(1, 3), bound=None),
}
QUICK = ("he1_static", "he1_first_order")
MARGIN_LTR = 0.01  # the paper designs' stability margin (tests/conftest.py REPRODUCE_MARGIN)
RHO = 1e-6
MARGIN_H2 = 1e-3  # h2_design's default margin, also the scipy reference's

# Issue 26, part 2.
FRESH_S, LATER_S = 5.0, 1.5  # first design on a new plant in a fresh process; the same shape in a later process
MAX_ITERATIONS, WARM_S = 2000, 3.0  # bounded (and margin-only) paper designs, warm
PINNED_J = {(2, 2): 18.1112043, (1, 3): 18.1928137}  # the bounded KKT points (tests/test_pins_design.py)
PINNED_J_RTOL = {(2, 2): 1e-6, (1, 3): 1e-5}  # (1, 3): two certified points 4.4e-6 apart (one and two BLAS threads)
J_REL, KKT_MAX = 1e-6, 1e-6
TODAY_MARGIN_J = {(2, 2): 14.3513, (1, 3): 15.2756}  # today's margin-only J (issue: 14.35, 15.28)

EVENT_TRACE = "/jax/core/compile/jaxpr_trace_duration"
EVENT_LOWER = "/jax/core/compile/jaxpr_to_mlir_module_duration"
EVENT_BACKEND = "/jax/core/compile/backend_compile_duration"
EVENT_RETRIEVAL = "/jax/compilation_cache/cache_retrieval_time_sec"
EVENT_HIT = "/jax/compilation_cache/cache_hits"
MARK = "BENCH_DESIGN_TIME_JSON "

FIELDS = ("case", "condition", "import_s", "first_call_s", "compile_s", "cache_load_s", "programs_compiled",
          "run_s", "iterations", "J", "kkt", "converged",
          # beyond the required columns
          "setup_s", "total_s", "programs_loaded", "trace_s", "lower_s", "backend_s", "cpu_s", "wall_time_s", "target",
          "met", "message")


# --------------------------------------------------------------------------- the worker (a fresh process)


class _Events:
    """JAX's compile events of one call: durations, time spans and counts."""

    def __init__(self):
        from jax._src import monitoring

        self.reset()
        monitoring.register_event_duration_secs_listener(self._duration)
        monitoring.register_event_time_span_listener(self._span)
        monitoring.register_event_listener(self._event)

    def reset(self):
        self.durations, self.counts, self.spans = {}, {}, []

    def _duration(self, event, duration, **kwargs):
        self.durations[event] = self.durations.get(event, 0.0) + duration
        self.counts[event] = self.counts.get(event, 0) + 1

    def _span(self, event, start, end, **kwargs):
        if event in (EVENT_TRACE, EVENT_LOWER, EVENT_BACKEND):
            self.spans.append((start, end))

    def _event(self, event, **kwargs):
        self.counts[event] = self.counts.get(event, 0) + 1

    def summary(self):
        union, last = 0.0, -float("inf")
        for start, end in sorted(self.spans):
            if end > last:
                union += end - max(start, last)
                last = end
        retrieval = self.durations.get(EVENT_RETRIEVAL, 0.0)
        hits = self.counts.get(EVENT_HIT, 0)
        return dict(compile_s=max(union - retrieval, 0.0), cache_load_s=retrieval,
                    programs_compiled=self.counts.get(EVENT_BACKEND, 0) - hits, programs_loaded=hits,
                    trace_s=self.durations.get(EVENT_TRACE, 0.0), lower_s=self.durations.get(EVENT_LOWER, 0.0),
                    backend_s=self.durations.get(EVENT_BACKEND, 0.0) - retrieval)


def _setup(jflex, spec):
    """The call a user makes, as a function of no arguments (the set-up done here)."""
    if spec["kind"] == "h2":
        plant = jflex.compleib.load(spec["plant"])
        return lambda: jflex.h2_design(plant, order=spec["order"])
    s = jflex.paper_fast_subsystem()
    K = jflex.full_state_design(s).K
    problem = jflex.ltr_problem(s.A, s.B, s.C, K, spec["obs"], RHO)
    return lambda: jflex.design_compensator(problem, margin=MARGIN_LTR, max_pole_magnitude=spec["bound"])


def _timed_call(call, events):
    events.reset()
    t, c = time.perf_counter(), time.process_time()
    d = call()
    J = float(d.cost)  # the results are host values; float() waits for any that are not
    first, cpu = time.perf_counter() - t, time.process_time() - c
    out = dict(first_call_s=first, cpu_s=cpu, **events.summary())
    out["run_s"] = first - out["compile_s"] - out["cache_load_s"]
    out.update(iterations=int(d.iterations), J=J, kkt=float(d.kkt), converged=bool(d.converged),
               wall_time_s=float(d.wall_time_s), message=str(d.message))
    return out


def worker(case, warm):
    t = time.perf_counter()
    import jflex

    import_s = time.perf_counter() - t
    events = _Events()
    t = time.perf_counter()
    call = _setup(jflex, CASES[case])
    setup_s = time.perf_counter() - t
    out = dict(import_s=import_s, setup_s=setup_s, cache_dir=jflex.compilation_cache_dir(),
               first=_timed_call(call, events))
    if warm:
        out["warm"] = _timed_call(call, events)
    print(MARK + json.dumps(out), flush=True)


def scipy_worker(case):
    """The reference a user would write (module docstring), in a fresh process."""
    t = time.perf_counter()
    import numpy as np
    import scipy.linalg
    import scipy.optimize

    import_s = time.perf_counter() - t
    import jflex  # not timed: the plant's matrices and, where K = 0 does not meet the margin, the start

    spec = CASES[case]
    plant = jflex.compleib.load(spec["plant"])
    problem = jflex.design.h2_problem(plant, spec["order"])  # the augmented plant for order k > 0
    A, B, C, B1, D21, C1, D12, E, g0 = (np.asarray(getattr(problem, k)) for k in (
        "A_aug", "B_aug", "C_aug", "B1_aug", "D21_aug", "C1_aug", "D12_aug", "basis", "offset"))
    shape = problem.n_gains

    # ---- the twenty lines a user would write: J(G) = trace(M L M^T), G = -K, and its gradient
    def cost_and_gradient(theta):
        G = (g0 + E @ theta).reshape(shape)
        Ac = A - B @ G @ C
        if not np.all(np.isfinite(Ac)) or np.max(np.linalg.eigvals(Ac).real) >= -MARGIN_H2:
            return np.inf, np.zeros_like(theta)
        M, N = C1 - D12 @ G @ C, B1 - B @ G @ D21
        L = scipy.linalg.solve_continuous_lyapunov(Ac, -N @ N.T)
        S = scipy.linalg.solve_continuous_lyapunov(Ac.T, -M.T @ M)
        dG = -2.0 * (D12.T @ M @ L @ C.T + B.T @ S @ L @ C.T + B.T @ S @ N @ D21.T)
        return float(np.trace(M @ L @ M.T)), E.T @ dG.ravel()

    theta0, start = np.linalg.lstsq(E, -g0, rcond=None)[0], "K = 0"  # K = 0 where the structure allows it
    if not np.isfinite(cost_and_gradient(theta0)[0]):
        theta0, ok = jflex.design.h2_starts(plant, spec["order"], starts=1)[0]
        start = "h2_design's first stabilised start" + ("" if ok else " (not stabilised)")
    t = time.perf_counter()
    r = scipy.optimize.minimize(cost_and_gradient, np.asarray(theta0, dtype=float), jac=True, method="BFGS")
    run_s = time.perf_counter() - t
    J, g = cost_and_gradient(r.x)
    kkt = float(np.max(np.abs(r.x * g)) / J) if np.isfinite(J) else float("nan")  # interior point: |x o grad J| / J
    print(MARK + json.dumps(dict(import_s=import_s, run_s=run_s, J=J, kkt=kkt, iterations=int(r.nit),
                                 converged=bool(r.success), start=start, message=str(r.message))), flush=True)


# --------------------------------------------------------------------------- the driver


def _run(args, cache_dir, timeout):
    env = {k: v for k, v in os.environ.items()
           if k not in ("JAX_COMPILATION_CACHE_DIR", "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS")}
    env["JFLEX_CACHE_DIR"] = cache_dir
    env.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false")
    cmd = [sys.executable, os.path.abspath(__file__), *args]
    try:
        p = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return None, f"timed out after {timeout} s"
    for line in p.stdout.splitlines():
        if line.startswith(MARK):
            return json.loads(line[len(MARK):]), ""
    tail = (p.stderr or p.stdout).strip().splitlines()[-3:]
    return None, f"exit {p.returncode}: " + " | ".join(tail)


def _cache_size(path):
    files = [os.path.join(d, f) for d, _, fs in os.walk(path) for f in fs]
    return len(files), sum(os.path.getsize(f) for f in files)


def _targets(case, condition, row):
    """(target, met) of issue 26 for one row."""
    spec = CASES[case]
    checks = []  # (label, ok)
    if spec["kind"] == "h2":
        if condition == "empty_cache":
            checks.append((f"fresh process (import + set-up + call) <= {FRESH_S:g} s", row["total_s"] <= FRESH_S))
        elif condition == "filled_cache":
            checks.append((f"later process (import + set-up + call) <= {LATER_S:g} s", row["total_s"] <= LATER_S))
    else:
        obs = spec["obs"]
        if spec["bound"] is not None:
            ref = PINNED_J[obs]
            tol = PINNED_J_RTOL[obs]
            checks.append((f"J = {ref} within {tol:g} rel.", abs(row["J"] - ref) <= tol * ref))
            checks.append((f"KKT <= {KKT_MAX:g}", row["kkt"] <= KKT_MAX))
        else:
            ref = TODAY_MARGIN_J[obs]
            checks.append((f"J <= {ref} (today)", row["J"] <= ref * (1 + J_REL)))
        checks.append((f"iterations <= {MAX_ITERATIONS:,}", row["iterations"] <= MAX_ITERATIONS))
        if condition == "warm":
            checks.append((f"call <= {WARM_S:g} s", row["first_call_s"] <= WARM_S))
    if not checks:
        return "-", "-"
    failed = [label for label, ok in checks if not ok]
    met = "met" if not failed else "not met" + (": " + "; ".join(failed) if len(checks) > 1 else "")
    return "; ".join(label for label, _ in checks), met


def bench_case(case, timeout):
    """The three conditions of one case (and the scipy reference for an HE1 case): a list of rows, notes."""
    rows, notes = [], []
    with tempfile.TemporaryDirectory(prefix="jflex-bench-cache-") as cache_dir:
        first, err1 = _run(["--worker", case], cache_dir, timeout)
        n_files, n_bytes = _cache_size(cache_dir)
        second, err2 = _run(["--worker", case, "--warm"], cache_dir, timeout)
    for condition, proc, key, err in (("empty_cache", first, "first", err1), ("filled_cache", second, "first", err2),
                                      ("warm", second, "warm", err2)):
        if proc is None:
            rows.append(dict(case=case, condition=condition, message=err, met="failed"))
            continue
        r = dict(case=case, condition=condition, **proc[key])
        if condition != "warm":
            r.update(import_s=proc["import_s"], setup_s=proc["setup_s"],
                     total_s=proc["import_s"] + proc["setup_s"] + proc[key]["first_call_s"])
        r["target"], r["met"] = _targets(case, condition, r)
        rows.append(r)
    notes.append(f"{case}: the first process left {n_files} files, {n_bytes / 1e6:.1f} MB in the cache")
    if CASES[case]["kind"] == "h2":
        with tempfile.TemporaryDirectory(prefix="jflex-bench-cache-") as cache_dir:
            ref, err = _run(["--worker", "scipy:" + case], cache_dir, timeout)
        if ref is None:
            rows.append(dict(case=case, condition="scipy_bfgs", message=err, met="failed"))
        else:
            rows.append(dict(case=case, condition="scipy_bfgs", import_s=ref["import_s"], first_call_s=ref["run_s"],
                             compile_s=0.0, cache_load_s=0.0, programs_compiled=0, run_s=ref["run_s"],
                             iterations=ref["iterations"], J=ref["J"], kkt=ref["kkt"], converged=ref["converged"],
                             total_s=ref["import_s"] + ref["run_s"], target="-", met="-",
                             message=f"from {ref['start']}; {ref['message']}"))
            by = {r["condition"]: r for r in rows if r["case"] == case}
            parts = []
            for condition, jflex_key, scipy_s in (("empty_cache", "total_s", ref["import_s"] + ref["run_s"]),
                                                  ("filled_cache", "total_s", ref["import_s"] + ref["run_s"]),
                                                  ("warm", "first_call_s", ref["run_s"])):
                if by.get(condition, {}).get(jflex_key):
                    parts.append(f"{condition} {scipy_s / by[condition][jflex_key]:.3g}x")
            jw = by.get("warm", {}).get("J")
            dj = f", J(scipy)/J(jflex warm) - 1 = {ref['J'] / jw - 1:.2e}" if jw else ""
            notes.append(f"{case}: scipy BFGS from {ref['start']}: J = {ref['J']:.10g} in {ref['iterations']} "
                         f"iterations, import {ref['import_s']:.3g} s + run {ref['run_s']:.3g} s{dj}; jflex's speed "
                         f"in x scipy's (scipy time / jflex time; import + set-up + call against import + run for "
                         f"the processes, call against run warm): " + ", ".join(parts))
    return rows, notes


def _fmt(v, field):
    if v is None or v == "":
        return ""
    if field == "J":
        return f"{v:.10g}"
    if field == "kkt":
        return f"{v:.2e}"
    if isinstance(v, bool) or isinstance(v, int) or isinstance(v, str):
        return str(v)
    if isinstance(v, float):
        return f"{v:.3g}" if abs(v) < 1000 else f"{v:.0f}"
    return str(v)


TABLE = ("case", "condition", "import_s", "setup_s", "first_call_s", "compile_s", "cache_load_s", "programs_compiled",
         "programs_loaded", "run_s", "total_s", "iterations", "J", "kkt", "converged", "met")


def _git():
    try:
        here = os.path.dirname(os.path.abspath(__file__))
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=here, capture_output=True, text=True,
                                timeout=10).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=here,
                               capture_output=True, text=True, timeout=10).stdout.strip()
        return commit + (" with uncommitted changes" if dirty else "")
    except Exception:  # noqa: BLE001 - provenance only
        return "unknown"


def write_results(out, rows, notes, header):
    os.makedirs(out, exist_ok=True)
    path = os.path.join(out, "bench_design_time.csv")
    with open(path + ".tmp", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=FIELDS, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow({k: (f"{r[k]:.10g}" if k == "J" and isinstance(r.get(k), float) else r.get(k, ""))
                        for k in FIELDS})
    os.replace(path + ".tmp", path)
    lines = ["# bench_design_time: import + compilation + run of a design, in fresh processes", "", *header, "",
             "| " + " | ".join(TABLE) + " | target |", "|" + "---|" * (len(TABLE) + 1)]
    for r in rows:
        lines.append("| " + " | ".join(_fmt(r.get(k), k) for k in TABLE) + f" | {r.get('target', '')} |")
    lines += ["", "Where the compile time of the first call goes (s; trace, lower = jaxpr to MLIR, backend = XLA "
              "less cache loads; sums of the events, a jit traced inside another counted in both; cpu_s = the "
              "process's CPU time in the first call, below first_call_s where the core was shared):", "",
              "| case | condition | trace_s | lower_s | backend_s | compile_s | cache_load_s | first_call_s | cpu_s |",
              "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        if r["condition"] in ("empty_cache", "filled_cache") and "trace_s" in r:
            lines.append(f"| {r['case']} | {r['condition']} | " + " | ".join(
                _fmt(r[k], k) for k in ("trace_s", "lower_s", "backend_s", "compile_s", "cache_load_s", "first_call_s",
                                      "cpu_s")) + " |")
    lines += ["", "Notes:", ""] + [f"- {n}" for n in notes]
    lines += ["", "Messages:", ""] + [f"- {r['case']} {r['condition']}: {r.get('message', '')}" for r in rows]
    md = os.path.join(out, "bench_design_time.md")
    with open(md + ".tmp", "w") as f:
        f.write("\n".join(lines) + "\n")
    os.replace(md + ".tmp", md)
    return path, md


def print_table(rows):
    cols = [[k] + [_fmt(r.get(k), k) for r in rows] for k in TABLE]
    widths = [max(len(c) for c in col) for col in cols]
    for i in range(len(rows) + 1):
        print("  ".join(col[i].rjust(w) if j > 1 else col[i].ljust(w) for j, (col, w) in enumerate(zip(cols, widths))))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", default=",".join(CASES), help="comma-separated, of: " + ", ".join(CASES))
    ap.add_argument("--quick", action="store_true", help="the HE1 cases only")
    ap.add_argument("--out", default=os.path.join(os.path.dirname(os.path.abspath(__file__)), "results"))
    ap.add_argument("--timeout", type=float, default=900.0, help="seconds per subprocess")
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    ap.add_argument("--warm", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        if args.worker.startswith("scipy:"):
            return scipy_worker(args.worker[len("scipy:"):])
        return worker(args.worker, args.warm)
    cases = list(QUICK) if args.quick else [c.strip() for c in args.cases.split(",") if c.strip()]
    unknown = [c for c in cases if c not in CASES]
    if unknown:
        ap.error(f"unknown case(s) {unknown}; choose from {', '.join(CASES)}")
    try:
        cpus = sorted(os.sched_getaffinity(0))
    except AttributeError:
        cpus = []
    cpu_model = "unknown CPU"
    try:
        with open("/proc/cpuinfo") as f:
            cpu_model = next(line.split(":", 1)[1].strip() for line in f if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    header = [
        f"Machine: {os.cpu_count()}-core CPU ({cpu_model}), shared with other work; this run on CPU(s) {cpus}, "
        f"one XLA thread (XLA_FLAGS={os.environ.get('XLA_FLAGS')}); Python {platform.python_version()}; "
        f"{datetime.date.today().isoformat()}; git {_git()}.",
        "",
        "Conditions: empty_cache = a fresh process with JFLEX_CACHE_DIR a new empty directory; filled_cache = a "
        "second fresh process with that cache; warm = the same call again in the second process. import_s = "
        "`import jflex` (jax included); setup_s = the plant or LTR problem; total_s = import + set-up + first call; "
        "compile_s = trace + lower + backend compile (union of the event spans, less cache loads); run_s = "
        "first_call - compile - cache_load; scipy_bfgs = the reference (import of numpy/scipy, its run; its kkt "
        "is |theta o grad J| / J at its end, an interior point).",
        "",
        "Targets of issue 26 (part 2): a first design on a new plant in a fresh process within "
        f"{FRESH_S:g} s, the same plant shape in a later process within {LATER_S:g} s (import + set-up + call; "
        "checked on the HE1 rows); the bounded paper designs the pinned J (18.1112043 within 1e-6 relative, "
        f"18.1928137 within 1e-5), KKT <= 1e-6, at most {MAX_ITERATIONS:,} Newton iterations and {WARM_S:g} s warm; the "
        "margin-only designs J at or below today's (14.3513, 15.2756) in the same budget. `met` per row.",
    ]
    rows, notes = [], []
    for case in cases:
        t = time.perf_counter()
        print(f"[{case}] ...", flush=True)
        r, n = bench_case(case, args.timeout)
        rows += r
        notes += n
        print(f"[{case}] {time.perf_counter() - t:.0f} s", flush=True)
        write_results(args.out, rows, notes, header)  # after every case: a long run keeps what it measured
    print_table(rows)
    for n in notes:
        print("-", n)
    path, md = write_results(args.out, rows, notes, header)
    print(f"wrote {path} and {md}")


if __name__ == "__main__":
    main()
