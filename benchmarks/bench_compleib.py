"""Fixed-order H2 design on the COMPleib plants: jflex.h2_design against the scipy script a user would write
(issues 3 and 26).

For every COMPleib plant and controller order k in (0, 1), H2 objective, stability margin 1e-3:

- jflex: the whole default call ``jflex.h2_design(plant, order=k)`` (barrier Newton, exact Hessian, its
  own 3 seeded starts, each stabilised when reached, the certificate). The first call compiles (or loads
  the programs from the persistent compilation cache, `jflex.compilation_cache_dir()`); the second,
  identical call is timed by the clock around the call (warm). compile = first call - second call.
- scipy (the reference): what a user would write in numpy/scipy: ``scipy.optimize.minimize(...,
  method="BFGS", jac=True)`` with default options on J = ||T_zw||_2^2 (`scipy.linalg.solve_continuous_lyapunov`,
  the analytic gradient, inf outside the margin alpha(A_c) < -1e-3), from K = 0 where K = 0 is in the
  controller structure and meets the margin for that plant and order, otherwise from jflex's first
  start ``jflex.design.h2_starts(plant, k, starts=1)`` (its time, ``starts_s``, is NOT charged to scipy).
  At k = 1 the augmented plant of ``h2_problem(plant, 1)`` with K = 0 has A_K = 0, a closed-loop pole at
  0, so K = 0 never meets the margin there. Timed: the check of the start and the whole minimize call.

Per problem: both H2 norms, both times, the ratio scipy_s / jflex_s, whether jflex's norm is at or below
scipy's (relative 1e-6), jflex's converged flag and KKT residual (its own and the benchmark's numpy
measure, `jflex.design.kkt_from_gradients`), scipy's iterations and message. Summary: the median ratio
over the problems both solve, how many at >= 10x, how many problems jflex has the lowest value on
(within 1e-3 of the best of the methods run), the designs beaten in value by plain BFGS, the totals.

    XLA_FLAGS=--xla_cpu_multi_thread_eigen=false python benchmarks/bench_compleib.py \
        [--plants HE1,NN2] [--orders 0,1] [--max-nx 20] [--budget-min 50] [--out DIR] [--redo] [--report]

Writes (incrementally, one CSV row per plant and order; a rerun skips the rows already there)
benchmarks/results/compleib.csv and compleib.md. --budget-min stops starting new problems (static
first, then k = 1) after that many minutes; a rerun continues. The earlier comparison (scipy BFGS and
L-BFGS-B on a barrier function from jflex's three stabilised starts, the Moerder-Calise iteration, jflex
with mu0 1e-2) is in the git history of this file.
"""

from __future__ import annotations

import os

os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false")

import argparse
import csv
import math
import signal
import time

import jax
import numpy as np
import scipy.linalg
import scipy.optimize

import jflex
from jflex.design import h2_problem, h2_starts, kkt_from_gradients
from jflex.report import write_csv

MARGIN = 1e-3
TOL = 1e-3  # "lowest value": H2 <= best (1 + TOL)
VALUE_TOL = 1e-6  # "jflex at or below scipy": H2_jflex <= H2_scipy (1 + VALUE_TOL)
ZERO_H2 = 1e-6  # H2 norms below this count as zero (plants where the norm can be driven to 0, e.g. AC1)
TARGET_RATIO, TARGET_LOWEST = 10.0, 0.97  # issue 26


class _Timeout(Exception):
    pass


# --------------------------------------------------------------------------- numpy helpers


def numpy_problem(problem):
    """The H2Problem's matrices as numpy arrays."""
    P = {k: np.asarray(getattr(problem, k)) for k in ("A_aug", "B_aug", "C_aug", "B1_aug", "D21_aug", "C1_aug",
                                                       "D12_aug", "basis", "offset")}
    P["p"], P["q"] = problem.n_gains
    return P


def gain(P, theta):
    return (P["offset"] + P["basis"] @ theta).reshape(P["p"], P["q"])


def closed_loop(P, G):
    return P["A_aug"] - P["B_aug"] @ G @ P["C_aug"]


def abscissa(P, G):
    return float(np.max(np.linalg.eigvals(closed_loop(P, G)).real))


def h2_cost(P, G):
    """J = ||T_zw||_2^2 (inf if alpha(A_c) >= 0), with scipy's Lyapunov solver."""
    Ac = closed_loop(P, G)
    if not np.all(np.isfinite(Ac)) or np.max(np.linalg.eigvals(Ac).real) >= 0:
        return np.inf
    M = P["C1_aug"] - P["D12_aug"] @ G @ P["C_aug"]
    N = P["B1_aug"] - P["B_aug"] @ G @ P["D21_aug"]
    L = scipy.linalg.solve_continuous_lyapunov(Ac, -N @ N.T)
    return float(np.trace(M @ L @ M.T))


def h2_gradient(P, G):
    """(J, dJ/dG) by the analytic formula (two Lyapunov solves)."""
    B, C, D12, D21 = P["B_aug"], P["C_aug"], P["D12_aug"], P["D21_aug"]
    Ac = closed_loop(P, G)
    M = P["C1_aug"] - D12 @ G @ C
    N = P["B1_aug"] - B @ G @ D21
    L = scipy.linalg.solve_continuous_lyapunov(Ac, -N @ N.T)
    S = scipy.linalg.solve_continuous_lyapunov(Ac.T, -M.T @ M)
    J = float(np.trace(M @ L @ M.T))
    return J, -2.0 * (D12.T @ M @ L @ C.T + B.T @ S @ L @ C.T + B.T @ S @ N @ D21.T)


def check_gradient(P, theta, h=1e-6):
    """Max relative error of the analytic gradient of J in theta against central differences."""
    g = P["basis"].T @ h2_gradient(P, gain(P, theta))[1].ravel()
    fd = np.array([(h2_cost(P, gain(P, theta + h * e)) - h2_cost(P, gain(P, theta - h * e))) / (2 * h)
                   for e in np.eye(theta.size)])
    return float(np.max(np.abs(fd - g)) / max(np.max(np.abs(g)), 1e-300))


# --------------------------------------------------------------------------- the user's scipy script


def user_start(P):
    """(theta, label) of K = 0 if the structure holds it and it meets the margin, else (None, why)."""
    E, g0 = P["basis"], P["offset"]
    theta = np.linalg.lstsq(E, -g0, rcond=None)[0] if E.shape[1] else np.zeros(0)
    if np.max(np.abs(g0 + E @ theta), initial=0.0) > 1e-12 * max(1.0, np.max(np.abs(g0), initial=0.0)):
        return None, "K = 0 not in the structure (D_K fixed by D11 + D12 D_K D21 = 0)"
    if abscissa(P, gain(P, theta)) >= -MARGIN:
        return None, "K = 0 misses the margin"
    return theta, "K = 0"


def scipy_bfgs(P, theta0, deadline):
    """scipy BFGS (default options) on J with the analytic gradient, inf outside the margin."""

    def cost_and_gradient(theta):
        if time.perf_counter() > deadline:
            raise _Timeout
        G = gain(P, theta)
        Ac = closed_loop(P, G)
        if not np.all(np.isfinite(Ac)) or np.max(np.linalg.eigvals(Ac).real) >= -MARGIN:
            return np.inf, np.zeros_like(theta)
        J, dG = h2_gradient(P, G)
        return J, P["basis"].T @ dG.ravel()

    return scipy.optimize.minimize(cost_and_gradient, np.asarray(theta0, dtype=float), jac=True, method="BFGS")


def problem_theta(P, G):
    return P["basis"].T @ (np.asarray(G).ravel() - P["offset"])


def kkt(P, theta):
    """The relative KKT residual at theta (`kkt_from_gradients`): gradient of J and of Re lambda_i + margin
    for the eigenvalues with |Re lambda_i + margin| <= 1e-2 margin (one per conjugate pair)."""
    G = gain(P, theta)
    J, gJ = h2_gradient(P, G)
    lam, U, V = scipy.linalg.eig(closed_loop(P, G), left=True, right=True)
    active = []
    for i in np.argsort(-lam.real):
        if abs(lam[i].real + MARGIN) > 1e-2 * MARGIN or lam[i].imag < 0:
            continue
        u, v = U[:, i], V[:, i]
        # d Re lambda / dG = -Re(B^T conj(u) v^T C^T / (u^H v))
        dl = -np.real(P["B_aug"].T @ np.outer(u.conj(), v) @ P["C_aug"].T / (u.conj() @ v))
        active.append((f"lambda{i}", P["basis"].T @ dl.ravel(), float(lam[i].real + MARGIN)))
    return float(kkt_from_gradients(theta, P["basis"].T @ gJ.ravel(), J, active[:4])["kkt"])


# --------------------------------------------------------------------------- one problem


def run_problem(name, order, *, method_limit, hard_limit):
    plant = jflex.compleib.load(name)
    info = jflex.compleib.info(name)
    row = dict(plant=name, order=order, nx=info["nx"], nu=info["nu"], ny=info["ny"],
               open_loop_abscissa=info["open_loop_max_real_eig"])
    try:
        problem = h2_problem(plant, order)
    except ValueError as exc:
        row.update(status="excluded: infinite H2", note=str(exc)[:300])
        return row
    P = numpy_problem(problem)
    row.update(n_theta=problem.n_parameters, offset_zero=bool(np.all(P["offset"] == 0)))
    signal.signal(signal.SIGALRM, lambda *a: (_ for _ in ()).throw(_Timeout()))
    signal.alarm(int(hard_limit))
    try:
        _run(plant, problem, P, order, row, method_limit)
    except _Timeout:
        row["status"] = f"timeout ({hard_limit:.0f} s) in {row.get('stage', '?')}"
    except Exception as exc:  # one failing plant must not end the run: the row says what failed
        row.update(status=f"error in {row.get('stage', '?')}: {type(exc).__name__}", note=str(exc)[:300])
    finally:
        signal.alarm(0)
    return row


def _h2(P, theta):
    G = gain(P, theta)
    return math.sqrt(h2_cost(P, G)) if abscissa(P, G) < -MARGIN * (1 - 1e-9) else np.inf


def _run(plant, problem, P, order, row, method_limit):
    row["stage"] = "jflex first call"
    t = time.perf_counter()
    first = jflex.h2_design(plant, order=order)
    row["jflex_first_s"] = time.perf_counter() - t
    row["stage"] = "jflex second call"
    t = time.perf_counter()
    d = jflex.h2_design(plant, order=order)
    row["jflex_s"] = time.perf_counter() - t
    row["compile_s"] = max(row["jflex_first_s"] - row["jflex_s"], 0.0)
    h2 = float(d.h2_norm) if np.isfinite(float(d.h2_norm)) else np.inf
    theta = np.asarray(d.theta, dtype=float)
    row.update(jflex_h2=h2, jflex_converged=bool(d.converged), jflex_kkt_own=float(d.kkt),
               jflex_iterations=int(d.iterations), jflex_message=str(d.message)[:200],
               jflex_same_as_first=bool(np.isclose(float(first.h2_norm), h2, rtol=1e-9, atol=0)
                                        or (np.isinf(h2) and np.isinf(float(first.h2_norm)))))
    if problem.n_parameters == 0:
        row["status"] = "no free parameter (D11 + D12 D_K D21 = 0 fixes D_K)"
        return
    row["jflex_kkt"] = kkt(P, theta) if np.isfinite(h2) else np.inf
    row["stage"] = "scipy BFGS"
    t = time.perf_counter()
    theta0, label = user_start(P)
    check_s = time.perf_counter() - t
    row["starts_s"] = 0.0
    if theta0 is None:  # the same stabilised start as jflex's first, not charged to scipy
        t = time.perf_counter()
        theta0, ok = h2_starts(plant, order, starts=1)[0]
        row["starts_s"] = time.perf_counter() - t
        label = f"h2_starts[0] ({label})" + ("" if ok else ", not stabilised")
        if not ok:
            row.update(scipy_start=label, scipy_h2=np.inf, scipy_s=check_s, status="ok",
                       scipy_message="no stabilised start")
            return
    row["scipy_start"] = label
    t = time.perf_counter()
    try:
        r = scipy_bfgs(P, theta0, t + method_limit)
        row.update(scipy_s=check_s + time.perf_counter() - t, scipy_iterations=int(r.nit),
                   scipy_message=str(r.message)[:200])
        x = r.x
    except _Timeout:
        row.update(scipy_s=check_s + time.perf_counter() - t, scipy_message=f"time limit {method_limit:.0f} s")
        x = None
    sh2 = _h2(P, x) if x is not None else np.inf
    row.update(scipy_h2=sh2, scipy_kkt=kkt(P, x) if np.isfinite(sh2) else np.inf, status="ok")


def verdicts(r):
    """(both solve, ratio, jflex <= scipy (1e-6), jflex lowest (1e-3), best) of a CSV row (strings)."""
    jh, sh = num(r.get("jflex_h2")), num(r.get("scipy_h2"))
    best = min([v for v in (jh, sh) if np.isfinite(v)], default=np.inf)
    both = bool(np.isfinite(jh) and np.isfinite(sh))
    ratio = num(r.get("scipy_s")) / num(r.get("jflex_s")) if both else np.nan
    zero = lambda v: v <= ZERO_H2  # noqa: E731
    le = bool(np.isfinite(jh) and (not np.isfinite(sh) or jh <= sh * (1 + VALUE_TOL) or (zero(jh) and zero(sh))))
    lowest = bool(np.isfinite(jh) and (jh <= best * (1 + TOL) or (zero(best) and zero(jh))))
    return both, ratio, le, lowest, best


# --------------------------------------------------------------------------- tables


COLUMNS = ("plant", "order", "status", "nx", "nu", "ny", "n_theta", "offset_zero", "open_loop_abscissa",
           "jflex_h2", "scipy_h2", "jflex_s", "scipy_s", "jflex_first_s", "compile_s", "starts_s", "scipy_start",
           "jflex_converged", "jflex_kkt_own", "jflex_kkt", "scipy_kkt", "jflex_iterations", "scipy_iterations",
           "jflex_same_as_first", "problem_s", "jflex_message", "scipy_message", "note")


def read_rows(path):
    if not os.path.exists(path):
        return []
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def num(x):
    try:
        return float(x)
    except (TypeError, ValueError):
        return np.nan


def summary(rows, selection):
    ok = [r for r in rows if r["status"] == "ok"]
    compared = [r for r in ok if np.isfinite(verdicts(r)[4])]
    both = [r for r in ok if verdicts(r)[0]]
    ratios = np.array([verdicts(r)[1] for r in both])
    med = float(np.median(ratios)) if ratios.size else np.nan
    lowest = sum(verdicts(r)[3] for r in compared)
    beaten = [r for r in compared if not verdicts(r)[2]]
    beaten_tol = [r for r in beaten if not verdicts(r)[3]]
    conv = sum(r["jflex_converged"] == "True" for r in compared)
    k0 = sum(r["order"] == "0" for r in compared)
    from_zero = sum(r.get("scipy_start") == "K = 0" for r in compared)
    tot = lambda key, rs=rows: sum(num(r.get(key)) for r in rs if np.isfinite(num(r.get(key))))  # noqa: E731
    frac = lowest / len(compared) if compared else np.nan
    lines = ["| measure | this run | target (issue 26) | |", "|---|---|---|---|",
             f"| problems compared (free parameters, a finite value) | {len(compared)} ({k0} static, "
             f"{len(compared) - k0} first order) | 101 | |",
             f"| median speed ratio scipy_s / jflex_s (warm), problems both solve | {med:.2f}x ({len(both)} problems) "
             f"| >= 10x | {'met' if med >= TARGET_RATIO else 'not met'} |",
             f"| problems at >= 10x | {int(np.sum(ratios >= 10))}/{len(both)} | | |",
             f"| problems at >= 1x (jflex faster) | {int(np.sum(ratios >= 1))}/{len(both)} | | |",
             f"| jflex lowest value (within 1e-3 of the best) | {lowest}/{len(compared)} ({frac:.1%}) | >= 97 % "
             f"| {'met' if frac >= TARGET_LOWEST else 'not met'} |",
             f"| designs beaten in value by plain BFGS (> 1e-6 rel.) | {len(beaten)} ({len(beaten_tol)} by > 1e-3) "
             f"| 0 | {'met' if not beaten else 'not met'} |",
             f"| jflex converged (KKT <= 1e-6, its flag) | {conv}/{len(compared)} | | |",
             f"| scipy started from K = 0 | {from_zero}/{len(compared)} | | |",
             f"| jflex warm total / first calls total (compile + run) / compile total (s) | {tot('jflex_s'):.1f} / "
             f"{tot('jflex_first_s'):.1f} / {tot('compile_s'):.1f} | | |",
             f"| scipy total (s); h2_starts for scipy, not charged (s) | {tot('scipy_s'):.1f}; {tot('starts_s'):.1f} "
             "| | |",
             f"| whole benchmark, compilation included (s), {len(rows)} problems run | {tot('problem_s'):.0f} "
             "| 600 (101 problems) | " + ("met" if tot('problem_s') <= 600 and len(compared) >= 101 else "not met")
             + " |"]
    notes = [f"Selection: {selection}."]
    excl = [f"{r['plant']} (k={r['order']})" for r in rows if r["status"].startswith("excluded")]
    fixed = [f"{r['plant']} (k={r['order']})" for r in rows if r["status"].startswith("no free")]
    nost = [f"{r['plant']} (k={r['order']})" for r in ok if not np.isfinite(verdicts(r)[4])]
    other = [f"{r['plant']} (k={r['order']}): {r['status']}" for r in rows
             if r["status"] != "ok" and not r["status"].startswith(("excluded", "no free"))]
    notes.append("Excluded, infinite H2 (D11 + D12 D_K D21 = 0 has no solution): " + (", ".join(excl) or "none") + ".")
    notes.append("No free parameter (not compared): " + (", ".join(fixed) or "none") + ".")
    notes.append("Neither method has a finite value (not compared): " + (", ".join(nost) or "none") + ".")
    if other:
        notes.append("Not finished: " + "; ".join(other) + ".")
    only = [f"{r['plant']} k={r['order']} ({'jflex' if np.isfinite(num(r['jflex_h2'])) else 'scipy'})"
            for r in compared if not verdicts(r)[0]]
    notes.append("Solved by one side only: " + (", ".join(only) or "none") + ".")
    notes.append("Beaten by plain BFGS: " + ("; ".join(
        f"{r['plant']} k={r['order']}: jflex {num(r['jflex_h2']):.8g} vs scipy {num(r['scipy_h2']):.8g} "
        f"({num(r['jflex_h2']) / num(r['scipy_h2']) - 1:.1e} rel.)" for r in beaten) or "none") + ".")
    slow = sorted(both, key=lambda r: verdicts(r)[1])[:5]
    notes.append("Lowest ratios: " + ", ".join(f"{r['plant']} k={r['order']} {verdicts(r)[1]:.2g}x "
                                               f"({num(r['jflex_s']):.2f} s vs {num(r['scipy_s']):.2f} s)"
                                               for r in slow) + ".")
    notes.append("Times in seconds, one CPU thread on one core. jflex_s: the whole second `jflex.h2_design(plant, "
                 "order=k)` call (warm); compile: first call - second call. scipy_s: the start check and the whole "
                 "`minimize` call; where K = 0 misses the margin (every k = 1 problem) scipy starts from "
                 "`h2_starts(plant, k, starts=1)[0]`, jflex's first start, whose time (starts_s) is not charged to "
                 "scipy. Norms below 1e-6 count as 0.")
    return "\n".join(lines), notes


def per_problem_table(rows):
    lines = ["| plant | k | n_theta | status | scipy start | jflex H2 | scipy H2 | jflex s (warm) | first call s "
             "| scipy s | ratio | jflex <= scipy | jflex lowest | converged | KKT (numpy) |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    f = lambda x, p=".6g": format(num(x), p) if np.isfinite(num(x)) else ("inf" if x not in ("", None) else "-")  # noqa
    for r in rows:
        if r["status"] == "ok":
            both, ratio, le, lowest, _ = verdicts(r)
            v = (f"{ratio:.2f}" if both else "-", "yes" if le else "**no**", "yes" if lowest else "**no**")
        else:
            v = ("-", "-", "-")
        lines.append(f"| {r['plant']} | {r['order']} | {r.get('n_theta', '')} | {r['status']} | "
                     f"{r.get('scipy_start', '')} | {f(r.get('jflex_h2'), '.8g')} | {f(r.get('scipy_h2'), '.8g')} | "
                     f"{f(r.get('jflex_s'), '.3f')} | {f(r.get('jflex_first_s'), '.2f')} | {f(r.get('scipy_s'), '.3f')} "
                     f"| {v[0]} | {v[1]} | {v[2]} | {r.get('jflex_converged', '')} | {f(r.get('jflex_kkt'), '.1e')} |")
    return "\n".join(lines)


def report(rows, out, selection):
    order = {n: i for i, n in enumerate(jflex.compleib.names())}
    rows = sorted(rows, key=lambda r: (int(r["order"]), order.get(r["plant"], 999)))
    table, notes = summary(rows, selection)
    text = ("# COMPleib fixed-order H2 benchmark: jflex.h2_design against the scipy script a user would write\n\n"
            "Margin 1e-3, CPU, one thread (`benchmarks/bench_compleib.py`; set-up in its docstring and in "
            "docs/compleib.md).\n\n" + table + "\n\n" + "\n".join(f"- {n}" for n in notes)
            + "\n\n## Per problem\n\n" + per_problem_table(rows) + "\n")
    with open(os.path.join(out, "compleib.md"), "w") as fh:
        fh.write(text)
    print(table)
    print("\n".join(f"- {n}" for n in notes))


# --------------------------------------------------------------------------- main


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--plants", default="", help="comma-separated COMPleib names (default: all 66)")
    ap.add_argument("--orders", default="0,1")
    ap.add_argument("--max-nx", type=int, default=0, help="only plants with at most this many states (0: all)")
    ap.add_argument("--budget-min", type=float, default=50.0, help="start no new problem after this many minutes")
    ap.add_argument("--method-limit", type=float, default=60.0, help="seconds for scipy on one problem")
    ap.add_argument("--hard-limit", type=float, default=180.0, help="seconds per problem, both sides")
    ap.add_argument("--out", default=os.path.join(os.path.dirname(os.path.abspath(__file__)), "results"))
    ap.add_argument("--redo", action="store_true", help="rerun the problems already in the CSV")
    ap.add_argument("--report", action="store_true", help="only rebuild the tables from the CSV")
    ap.add_argument("--check-gradient", default="HE1", help="plant for the one gradient check ('' to skip)")
    args = ap.parse_args()
    os.makedirs(args.out, exist_ok=True)
    path = os.path.join(args.out, "compleib.csv")
    names = [n for n in args.plants.split(",") if n] or list(jflex.compleib.names())
    if args.max_nx:
        names = [n for n in names if jflex.compleib.info(n)["nx"] <= args.max_nx]
    selection = ((f"plants {','.join(names)}" if args.plants else
                  f"the {len(names)} COMPleib plants (of 66)" + (f" with n_x <= {args.max_nx}" if args.max_nx else ""))
                 + f", k = {args.orders}"
                 + f"; persistent compilation cache {jflex.compilation_cache_dir()}")
    rows = [] if args.redo else read_rows(path)
    if args.report:
        report(rows, args.out, selection)
        return
    if args.check_gradient:
        pl = jflex.compleib.load(args.check_gradient)
        P = numpy_problem(h2_problem(pl, 0))
        theta = h2_starts(pl, 0, margin=MARGIN)[0][0]
        print(f"gradient check on {args.check_gradient} (k = 0): max relative error vs central differences "
              f"{check_gradient(P, theta):.2e}", flush=True)
    done = {(r["plant"], r["order"]) for r in rows if not r["status"].startswith("error")}
    t_start = time.perf_counter()
    for order in (int(k) for k in args.orders.split(",")):
        for name in names:
            if (name, str(order)) in done:
                continue
            if time.perf_counter() - t_start > 60 * args.budget_min:
                print(f"time budget spent: {name} k={order} and the rest not started", flush=True)
                break
            t = time.perf_counter()
            row = run_problem(name, order, method_limit=args.method_limit, hard_limit=args.hard_limit)
            row["problem_s"] = time.perf_counter() - t
            # every plant shape compiles its own programs: free them (LLVM "Cannot allocate memory" otherwise)
            jax.clear_caches()
            row.pop("stage", None)
            rows = [r for r in rows if (r["plant"], r["order"]) != (name, str(order))]
            rows.append({k: str("" if row.get(k) is None else row.get(k, "")) for k in COLUMNS})
            write_csv(path, rows, fieldnames=list(COLUMNS))
            print(f"{name} k={order}: {row['status']}, jflex {row.get('jflex_h2', '')} in {row.get('jflex_s', '')} s"
                  f" (first {row.get('jflex_first_s', '')}), scipy {row.get('scipy_h2', '')} in "
                  f"{row.get('scipy_s', '')} s from {row.get('scipy_start', '')} ({row['problem_s']:.0f} s)", flush=True)
    report(read_rows(path), args.out, selection)


if __name__ == "__main__":
    main()
