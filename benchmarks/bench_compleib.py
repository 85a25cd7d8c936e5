"""Fixed-order H2 design on the COMPleib plants: jflex.h2_design against the scipy reference (issue 3).

For every COMPleib plant and order k in (0, 1) (static output feedback and first order), H2 objective
with the stability margin 1e-3, from the same seeded stabilised starts (`jflex.design.h2_starts`, the
three starts h2_design itself uses):

- jflex h2_design: the default call (barrier Newton, exact Hessian, 3 starts). The first call on a
  plant shape compiles; the second, identical call is timed (run time = its ``wall_time_s``, which
  includes the stabilisation of the starts); compile = first call - second call.
- jflex h2_design, mu0 1e-2: the same solver (`jflex.design.BarrierNewton`) with a larger first
  barrier weight (no recompilation).
- jflex Moerder-Calise: G <- `jflex.design.derivatives.h2_moerder_calise_gain`(G) with step halving when J rises or
  the margin is violated (only where D21 = 0, the map's static LQ case).
- scipy BFGS and scipy L-BFGS-B: the reference a Python user would write, in numpy/scipy only: the
  barrier function phi = J + mu log trace X_margin with `scipy.linalg.solve_continuous_lyapunov` and
  the analytic gradients, mu = 1e-4 J0 / 100^s for 4 stages, each warm-started, at most 500 iterations
  a stage; (time, J) at every callback. The time of h2_starts (the stabilisation the reference is
  given) is added to the reference's times, so both sides pay for their starts.

Per (plant, order): stabilised starts, the H2 norm, the relative KKT residual (one measure for every
method: `jflex.design.kkt_from_gradients` with numpy gradients of J and of the real parts of the
eigenvalues within 1e-2 of the margin), run time, time to the scipy BFGS value and to the best value
(within 1e-3 relative; for jflex from its recorded iterates, ``h2_design(record_iterates=True)``: the
first feasible iterate within the tolerance, its time shared evenly within its compiled chunk),
iterations. Summary:
the number of problems where each method finds the lowest value (within 1e-3 relative), the
performance profile and the total times.

    XLA_FLAGS=--xla_cpu_multi_thread_eigen=false python benchmarks/bench_compleib.py \
        [--plants HE1,NN2] [--orders 0,1] [--quick] [--budget-min 50] [--out DIR] [--redo] [--report]

Writes (incrementally, one CSV row per plant and order; a rerun skips the rows already there)
benchmarks/results/compleib.csv, compleib.md and compleib_profile.png. Runtime: about 25 s per
problem on one idle core, most of it jflex's compilation (once per plant shape); the full set
(66 plants x 2 orders) takes about an hour: --budget-min stops starting new problems (static first,
then k = 1) after that many minutes, and a rerun continues.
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
from jflex.design import BarrierNewton, h2_problem, h2_starts, kkt_from_gradients
from jflex.design.derivatives import h2_moerder_calise_gain
from jflex.report import write_csv

MARGIN = 1e-3
TOL = 1e-3  # "finds the lowest value": J_method <= best (1 + TOL), on the H2 norm
ZERO_H2 = 1e-6  # H2 norms below this count as zero (plants where the H2 norm can be driven to 0, e.g. AC1)
METHODS = ("jflex", "jflex_mu2", "mc", "bfgs", "lbfgsb")
LABELS = {"jflex": "jflex h2_design (default)", "jflex_mu2": "jflex h2_design, mu0 1e-2",
          "mc": "jflex Moerder-Calise iteration (D21 = 0)", "bfgs": "scipy BFGS (reference)",
          "lbfgsb": "scipy L-BFGS-B"}
MC_LIMIT = 5.0  # seconds for the Moerder-Calise iteration (all starts) on one problem: it converges linearly
FIELDS = ("stabilised", "h2", "kkt", "run_s", "t_ref_s", "t_best_s", "iterations", "note")


class _Timeout(Exception):
    pass


# --------------------------------------------------------------------------- the numpy reference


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


def barrier(P, theta, mu):
    """(phi, grad phi in theta, J): phi = J + mu log trace X_m, (A_c + margin I) X + X (.)^T + I = 0;
    (inf, 0, inf) where alpha(A_c) >= -margin."""
    G = gain(P, theta)
    Ac = closed_loop(P, G)
    if not np.all(np.isfinite(Ac)) or np.max(np.linalg.eigvals(Ac).real) >= -MARGIN:
        return np.inf, np.zeros_like(theta), np.inf
    J, gJ = h2_gradient(P, G)
    As = Ac + MARGIN * np.eye(Ac.shape[0])
    eye = np.eye(Ac.shape[0])
    X = scipy.linalg.solve_continuous_lyapunov(As, -eye)
    Sm = scipy.linalg.solve_continuous_lyapunov(As.T, -eye)
    tr = float(np.trace(X))
    gb = -2.0 * P["B_aug"].T @ Sm @ X @ P["C_aug"].T / tr
    return J + mu * math.log(tr), P["basis"].T @ (gJ + mu * gb).ravel(), J


def check_gradient(P, theta, mu=1e-3, h=1e-6):
    """Max relative error of the analytic gradient of phi against central differences."""
    _, g, _ = barrier(P, theta, mu)
    fd = np.array([(barrier(P, theta + h * e, mu)[0] - barrier(P, theta - h * e, mu)[0]) / (2 * h)
                   for e in np.eye(theta.size)])
    return float(np.max(np.abs(fd - g)) / max(np.max(np.abs(g)), 1e-300))


def scipy_reference(P, theta0, method, clock, history, deadline, *, stages=4, maxiter=500):
    """The barrier schedule mu = 1e-4 J0 / 100^s, s < stages, each stage scipy `method` warm-started.

    ``clock()`` is the benchmark's running time; every callback appends (clock(), J) to ``history``.
    Returns (theta, iterations, note)."""
    cache = {}

    def fun(x, mu):
        if time.perf_counter() > deadline:
            raise _Timeout
        f, g, J = barrier(P, x, mu)
        cache[x.tobytes()] = J
        if not np.isfinite(f):
            return (np.inf if method == "BFGS" else 1e30), g
        return f, g

    def callback(x):
        J = cache.get(x.tobytes())
        history.append((clock(), h2_cost(P, gain(P, x)) if J is None else J))

    x = np.asarray(theta0, dtype=float)
    J0 = h2_cost(P, gain(P, x))
    history.append((clock(), J0))
    options = (dict(maxiter=maxiter, gtol=1e-10) if method == "BFGS"
               else dict(maxiter=maxiter, gtol=1e-10, ftol=1e-15))
    iterations, note = 0, ""
    for s in range(stages):
        mu = 1e-4 * J0 / 100.0 ** s
        try:
            r = scipy.optimize.minimize(fun, x, args=(mu,), jac=True, method=method, callback=callback,
                                        options=options)
        except _Timeout:
            note = f"time limit in stage {s + 1}"
            break
        iterations += int(r.nit)
        if np.isfinite(barrier(P, r.x, mu)[0]):
            x = r.x
        if not r.success:
            note = f"stage {s + 1}: {r.message}"
    return x, iterations, note


def moerder_calise(problem, P, theta0, clock, history, deadline, *, maxiter=500):
    """G <- G + s (map(G) - G), s = 1 halved (at most 30 times) until J falls and the margin holds.
    Returns (theta, iterations, note)."""
    step = jax.jit(lambda G: h2_moerder_calise_gain(problem, G))  # the problem as constants (its D21 test is on values)
    G = gain(P, theta0)
    J = h2_cost(P, G)
    history.append((clock(), J))
    note = ""
    for it in range(maxiter):
        if time.perf_counter() > deadline:
            return problem_theta(P, G), it, "time limit"
        target = np.asarray(step(jax.numpy.asarray(G)))
        if not np.all(np.isfinite(target)):
            return problem_theta(P, G), it, "map not finite (C L C^T or D12^T D12 singular)"
        s = 1.0
        for _ in range(30):
            Gn = G + s * (target - G)
            if abscissa(P, Gn) < -MARGIN:
                Jn = h2_cost(P, Gn)
                if Jn <= J:
                    break
            s *= 0.5
        else:
            return problem_theta(P, G), it, "no decrease along the map's step"
        done = abs(J - Jn) <= 1e-12 * J
        G, J = Gn, Jn
        history.append((clock(), J))
        if done:
            return problem_theta(P, G), it + 1, note
    return problem_theta(P, G), maxiter, "iteration limit"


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


def first_time(history, target):
    """The first time in ``history`` [(t, J)] with J <= target, or nan."""
    for t, J in history:
        if J <= target:
            return t
    return float("nan")


def run_problem(name, order, *, method_limit, hard_limit, quick):
    """One CSV row: every method on plant ``name`` with a controller of ``order``."""
    plant = jflex.compleib.load(name)
    info = jflex.compleib.info(name)
    row = dict(plant=name, order=order, nx=info["nx"], nu=info["nu"], ny=info["ny"],
               open_loop_abscissa=info["open_loop_max_real_eig"])
    try:
        problem = h2_problem(plant, order)
    except ValueError as exc:
        row.update(status="excluded: infinite H2", note=str(exc))
        return row
    P = numpy_problem(problem)
    row.update(n_theta=problem.n_parameters, d21_zero=bool(np.all(P["D21_aug"] == 0)))
    signal.signal(signal.SIGALRM, lambda *a: (_ for _ in ()).throw(_Timeout()))
    signal.alarm(int(hard_limit))
    results = {}
    try:
        return _run_methods(plant, problem, P, order, row, method_limit, quick, results)
    except _Timeout:
        # keep what finished; the status names the method that ran out of time
        row.update(status=f"timeout ({hard_limit:.0f} s) in {row.get('stage', '?')}")
        return _finish(row, {m: results.get(m) for m in METHODS}) if results.get("jflex") else row
    except Exception as exc:  # one failing plant must not end the run: the row says what failed
        row.update(status=f"error: {type(exc).__name__}", note=str(exc)[:300])
        return row
    finally:
        signal.alarm(0)


def _run_methods(plant, problem, P, order, row, method_limit, quick, results):
    row["stage"] = "jflex h2_design (first call: compile + run)"
    t = time.perf_counter()
    first = jflex.h2_design(plant, order, margin=MARGIN)
    first_s = time.perf_counter() - t
    row["stage"] = "jflex h2_design (second call)"
    d = jflex.h2_design(plant, order, margin=MARGIN, record_iterates=True)
    row.update(compile_s=max(first_s - d.wall_time_s, 0.0), jflex_converged=bool(d.converged),
               jflex_kkt_own=d.kkt, jflex_message=d.message)

    def jflex_result(des):
        runs = des.stats.get("runs", [])
        stab = sum(bool(r.get("stabilised")) for r in runs)
        h2 = float(des.h2_norm) if np.isfinite(des.h2_norm) else np.inf
        k = kkt(P, np.asarray(des.theta)) if np.isfinite(h2) else np.inf
        # (time, J) of every recorded iterate (J and feasibility by numpy/scipy, after the timed call), then
        # the end point at the end of the call.
        history = [(t, h2_cost(P, gain(P, th))) for t, th in des.stats.get("iterates", [])
                   if abscissa(P, gain(P, th)) < -MARGIN * (1 - 1e-9)]
        return dict(stabilised=stab, h2=h2, kkt=k, run_s=des.wall_time_s, iterations=des.iterations,
                    note="" if des.converged else des.message, history=history + [(des.wall_time_s, h2 ** 2)])

    results["jflex"] = jflex_result(d)
    if problem.n_parameters == 0:
        row.update(status="no free parameter (D11 + D12 D_K D21 = 0 fixes D_K)")
        for m in METHODS[1:]:
            results[m] = None
        return _finish(row, results)
    row["stage"] = LABELS["jflex_mu2"]
    results["jflex_mu2"] = jflex_result(jflex.h2_design(plant, order, margin=MARGIN, solver=BarrierNewton(mu0=1e-2),
                                                        record_iterates=True))

    t = time.perf_counter()
    starts = h2_starts(plant, order, margin=MARGIN)
    starts_s = time.perf_counter() - t
    row["starts_s"] = starts_s
    for m in ("mc", "bfgs", "lbfgsb"):
        row["stage"] = LABELS[m]
        if m == "mc" and not row["d21_zero"]:
            results[m] = None
            continue
        t0 = time.perf_counter()
        deadline = t0 + (min(method_limit, MC_LIMIT) if m == "mc" else method_limit)
        clock = lambda: starts_s + time.perf_counter() - t0  # noqa: E731
        history, best, iterations, notes, stab = [], None, 0, [], 0
        for theta0, ok in starts:
            if not ok:
                continue
            stab += 1
            if m == "mc":
                theta, it, note = moerder_calise(problem, P, theta0, clock, history, deadline,
                                                 maxiter=100 if quick else 200)
            else:
                theta, it, note = scipy_reference(P, theta0, "BFGS" if m == "bfgs" else "L-BFGS-B", clock, history,
                                                  deadline, maxiter=100 if quick else 500)
            iterations += it
            if note:
                notes.append(note)
            J = h2_cost(P, gain(P, theta)) if abscissa(P, gain(P, theta)) < -MARGIN * (1 - 1e-9) else np.inf
            if best is None or J < best[0]:
                best = (J, theta)
        run_s = clock()
        if best is None or not np.isfinite(best[0]):
            results[m] = dict(stabilised=stab, h2=np.inf, kkt=np.inf, run_s=run_s, iterations=iterations,
                              note="; ".join(dict.fromkeys(notes)) or "no stabilised start", history=history)
        else:
            results[m] = dict(stabilised=stab, h2=math.sqrt(best[0]), kkt=kkt(P, best[1]), run_s=run_s,
                              iterations=iterations, note="; ".join(dict.fromkeys(notes)), history=history)
    row["status"] = "ok"
    return _finish(row, results)


def _finish(row, results):
    finite = [r["h2"] for r in results.values() if r is not None and np.isfinite(r["h2"])]
    best = min(finite) if finite else np.inf
    row["best_h2"] = best
    ref = results.get("bfgs")
    ref_J = ref["h2"] ** 2 if ref is not None and np.isfinite(ref["h2"]) else np.nan
    for m in METHODS:
        r = results.get(m)
        if r is None:
            for f in FIELDS:
                row[f"{m}_{f}"] = ""
            continue
        hist = r.pop("history")
        # times to a value: within TOL relative on the H2 norm, i.e. J <= value^2 (1 + TOL)^2
        r["t_best_s"] = first_time(hist, best ** 2 * (1 + TOL) ** 2) if np.isfinite(best) else np.nan
        r["t_ref_s"] = first_time(hist, ref_J * (1 + TOL) ** 2) if np.isfinite(ref_J) else np.nan
        for f in FIELDS:
            row[f"{m}_{f}"] = r[f]
    return row


# --------------------------------------------------------------------------- tables and profile


def columns():
    return (["plant", "order", "status", "nx", "nu", "ny", "n_theta", "d21_zero", "open_loop_abscissa", "best_h2",
             "compile_s", "starts_s", "jflex_converged", "jflex_kkt_own"]
            + [f"{m}_{f}" for m in METHODS for f in FIELDS] + ["jflex_message", "note"])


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


def solved(r, m):
    """(H2 of method m, within TOL of the best?) on a compared row; None if m did not run there."""
    h2 = num(r.get(f"{m}_h2"))
    if r.get(f"{m}_h2", "") == "":
        return None
    best = num(r["best_h2"])
    return h2, bool(np.isfinite(h2) and (h2 <= best * (1 + TOL) or (best <= ZERO_H2 and h2 <= ZERO_H2)))


def time_to_best(r, m):
    """The method's time to the best value: its recorded time, or (where only the zero floor makes it reach the
    best) its run time, an upper bound; inf where it does not reach it."""
    s = solved(r, m)
    if s is None or not s[1]:
        return np.inf
    t = num(r.get(f"{m}_t_best_s"))
    return t if np.isfinite(t) else num(r[f"{m}_run_s"])


def compared_rows(rows):
    """The rows compared: free parameters and a finite value found by some method."""
    return [r for r in rows if r["status"] == "ok" and np.isfinite(num(r["best_h2"]))]


def summary(rows):
    compared = compared_rows(rows)
    lines = ["| method | problems run | stabilised | finds the lowest (1e-3 rel.) | KKT <= 1e-6 | total run (s) "
             "| median run (s) | median run-time ratio scipy BFGS / method | reaches scipy BFGS's value "
             "| median speed-up to it vs scipy BFGS | >= 10x faster to it |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for m in METHODS:
        rs = [r for r in compared if solved(r, m) is not None]
        if not rs:
            continue
        lowest = sum(solved(r, m)[1] for r in rs)
        stab = sum(np.isfinite(num(r[f"{m}_h2"])) for r in rs)
        kk = sum(num(r[f"{m}_kkt"]) <= 1e-6 for r in rs)
        runs = np.array([num(r[f"{m}_run_s"]) for r in rs])
        speed = []
        for r in rs:
            tr, tm = num(r["bfgs_t_ref_s"]), num(r[f"{m}_t_ref_s"])
            if np.isfinite(tr) and np.isfinite(tm) and tm > 0:
                speed.append(tr / tm)
        reach = sum(np.isfinite(num(r[f"{m}_t_ref_s"])) for r in rs)
        med = f"{np.median(speed):.1f}x" if speed and m != "bfgs" else "-"
        fast = f"{sum(s >= 10 for s in speed)}/{len(speed)}" if speed and m != "bfgs" else "-"
        ratio = [num(r["bfgs_run_s"]) / num(r[f"{m}_run_s"]) for r in rs if num(r[f"{m}_run_s"]) > 0]
        ratio = f"{np.median(ratio):.2g}x" if ratio and m != "bfgs" else "-"
        lines.append(f"| {LABELS[m]} | {len(rs)} | {stab} | {lowest}/{len(rs)} ({lowest / len(rs):.0%}) | {kk} | "
                     f"{runs.sum():.1f} | {np.median(runs):.3g} | {ratio} | {reach}/{len(rs)} | {med} | {fast} |")
    comp = sum(num(r["compile_s"]) for r in rows if np.isfinite(num(r.get("compile_s"))))
    excluded = [f"{r['plant']} (k={r['order']})" for r in rows if r["status"].startswith("excluded")]
    fixed = [f"{r['plant']} (k={r['order']})" for r in rows if r["status"].startswith("no free")]
    other = [f"{r['plant']} (k={r['order']}): {r['status']}" for r in rows
             if r["status"] != "ok" and not r["status"].startswith(("excluded", "no free"))]
    unstab = [f"{r['plant']} (k={r['order']})" for r in rows if r["status"] == "ok" and not np.isfinite(num(r["best_h2"]))]
    fixed_unstab = [f"{r['plant']} (k={r['order']})" for r in rows
                    if r["status"].startswith("no free") and not np.isfinite(num(r["jflex_h2"]))]
    notes = [f"Problems compared: {len(compared)} (plant, order) pairs with free parameters "
             f"({sum(r['order'] == '0' for r in compared)} static, {sum(r['order'] == '1' for r in compared)} "
             f"first order). jflex compile time, total over the problems: {comp:.0f} s (once per plant shape; "
             "not in the run times).",
             "Excluded, infinite H2 (D11 + D12 D_K D21 = 0 unsolvable): " + (", ".join(excluded) or "none") + ".",
             "No free parameter (the one controller evaluated, not compared): " + (", ".join(fixed) or "none") + ".",
             ]
    notes.append("No start stabilised (h2_starts: shift continuation from the 3 seeded starts; every method starts "
                 "there, so none has a value; not in the counts): " + (", ".join(unstab) or "none") + ".")
    if fixed_unstab:
        notes.append("Of the no-free-parameter problems, the one controller does not meet the margin (inf): "
                     + ", ".join(fixed_unstab) + ".")
    if other:
        notes.append("Not finished: " + "; ".join(other) + ".")
    misses = [f"{r['plant']} k={r['order']}: jflex {num(r['jflex_h2']):.6g} vs best {num(r['best_h2']):.6g} ("
              + ", ".join(LABELS[m] for m in METHODS if solved(r, m) is not None and solved(r, m)[1]) + ")"
              for r in compared if not solved(r, "jflex")[1]]
    notes.append("jflex h2_design (default) above the lowest value: " + ("; ".join(misses) or "none") + ".")
    notes.append(f"H2 norms below {ZERO_H2:g} count as 0 (the lowest value where the norm can be driven to 0).")
    notes.append("Times in seconds on one CPU thread. jflex run time = the second identical h2_design call "
                 "(stabilisation of the starts included); its time to a value is that of its first recorded "
                 "iterate within the tolerance (`record_iterates=True`: an iterate's time is its compiled chunk's "
                 "time shared evenly over the chunk's iterations). The references' times include h2_starts (the stabilisation they are given) and come "
                 "from their callback histories. Speed-up to scipy BFGS's value: scipy BFGS's time to its own final "
                 "value (within 1e-3) over the method's time to it, on the problems where the method reaches it.")
    return "\n".join(lines), notes


def per_plant_table(rows):
    lines = ["| plant | k | n_theta | status | best H2 | " + " | ".join(
        f"{m}: H2 / KKT / s" for m in METHODS) + " |", "|---|---|---|---|---|" + "---|" * len(METHODS)]
    for r in rows:
        cells = []
        for m in METHODS:
            s = solved(r, m) if r["status"] == "ok" or (m == "jflex" and r.get("jflex_h2")) else None
            if r.get(f"{m}_h2", "") == "":
                cells.append("-")
                continue
            h2 = num(r[f"{m}_h2"])
            mark = "**" if s is not None and s[1] else ""
            cells.append(f"{mark}{h2:.5g}{mark} / {num(r[f'{m}_kkt']):.0e} / {num(r[f'{m}_run_s']):.2f}"
                         if np.isfinite(h2) else f"inf / - / {num(r[f'{m}_run_s']):.2f}")
        lines.append(f"| {r['plant']} | {r['order']} | {r.get('n_theta', '')} | {r['status']} | "
                     f"{num(r.get('best_h2')):.5g} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def profile(rows, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    compared = compared_rows(rows)
    if not compared:
        return
    times = {m: [] for m in METHODS}
    for r in compared:
        t = {m: time_to_best(r, m) for m in METHODS}
        ran = [m for m in METHODS if r.get(f"{m}_h2", "") != ""]
        tmin = min(t[m] for m in ran) if any(np.isfinite(t[m]) for m in ran) else np.nan
        for m in ran:
            times[m].append(t[m] / tmin if np.isfinite(t[m]) and tmin > 0 else np.inf)
    fig, ax = plt.subplots(figsize=(7, 4.2))
    taus = np.logspace(0, 4, 400)
    for m in METHODS:
        ratios = np.array(times[m])
        if ratios.size == 0:
            continue
        ax.step(taus, [np.mean(ratios <= tau) for tau in taus], where="post",
                label=f"{LABELS[m]} ({ratios.size} problems)")
    ax.set_xscale("log")
    ax.set_xlabel("tau (time to the best value within 1e-3, over the fastest method's)")
    ax.set_ylabel("fraction of problems")
    ax.set_ylim(0, 1.02)
    orders = " and ".join(sorted({r["order"] for r in compared}))
    ax.set_title(f"COMPleib H2, k = {orders}, margin 1e-3: performance profile ({len(compared)} problems)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def report(rows, out):
    order = {n: i for i, n in enumerate(jflex.compleib.names())}
    rows = sorted(rows, key=lambda r: (int(r["order"]), order.get(r["plant"], 999)))
    table, notes = summary(rows)
    text = ("# COMPleib fixed-order H2 benchmark\n\nMargin 1e-3, the three seeded stabilised starts of "
            "h2_design for every method, CPU, one thread (`benchmarks/bench_compleib.py`).\n\n" + table + "\n\n"
            + "\n".join(f"- {n}" for n in notes) + "\n\n## Per problem\n\nH2 norm (bold: within 1e-3 of the "
            "lowest), KKT residual, run time (s).\n\n" + per_plant_table(rows) + "\n")
    with open(os.path.join(out, "compleib.md"), "w") as f:
        f.write(text)
    profile(rows, os.path.join(out, "compleib_profile.png"))
    print(table)
    print("\n".join(f"- {n}" for n in notes))


# --------------------------------------------------------------------------- main


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--plants", default="", help="comma-separated COMPleib names (default: all 66)")
    ap.add_argument("--orders", default="0,1")
    ap.add_argument("--quick", action="store_true", help="100 iterations a stage for the references (smoke run)")
    ap.add_argument("--budget-min", type=float, default=50.0, help="start no new problem after this many minutes")
    ap.add_argument("--method-limit", type=float, default=20.0, help="seconds per reference method and problem")
    ap.add_argument("--hard-limit", type=float, default=240.0, help="seconds per problem, all methods")
    ap.add_argument("--out", default=os.path.join(os.path.dirname(os.path.abspath(__file__)), "results"))
    ap.add_argument("--redo", action="store_true", help="rerun the problems already in the CSV")
    ap.add_argument("--report", action="store_true", help="only rebuild the tables and the figure from the CSV")
    ap.add_argument("--check-gradient", default="HE1", help="plant for the one gradient check ('' to skip)")
    args = ap.parse_args()
    os.makedirs(args.out, exist_ok=True)
    path = os.path.join(args.out, "compleib.csv")
    rows = [] if args.redo else read_rows(path)
    if args.report:
        report(rows, args.out)
        return
    if args.check_gradient:
        P = numpy_problem(h2_problem(jflex.compleib.load(args.check_gradient), 0))
        theta = h2_starts(jflex.compleib.load(args.check_gradient), 0, margin=MARGIN)[0][0]
        print(f"gradient check on {args.check_gradient} (k = 0): max relative error vs central differences "
              f"{check_gradient(P, theta):.2e}", flush=True)
    done = {(r["plant"], r["order"]) for r in rows if not r["status"].startswith("error")}
    names = [n for n in args.plants.split(",") if n] or list(jflex.compleib.names())
    t_start = time.perf_counter()
    for order in (int(k) for k in args.orders.split(",")):
        for name in names:
            if (name, str(order)) in done:
                continue
            if time.perf_counter() - t_start > 60 * args.budget_min:
                print(f"time budget spent: {name} k={order} and the rest not started", flush=True)
                break
            t = time.perf_counter()
            row = run_problem(name, order, method_limit=args.method_limit, hard_limit=args.hard_limit,
                              quick=args.quick)
            # Every plant shape compiles its own programs and none is reused by a later plant: without this
            # the executables of a hundred shapes exhaust the process's memory mappings (LLVM "Cannot
            # allocate memory").
            jax.clear_caches()
            row = {k: ("" if v is None else v) for k, v in row.items()}
            rows = [r for r in rows if (r["plant"], r["order"]) != (name, str(order))]
            rows.append({k: str(row.get(k, "")) for k in columns()})
            write_csv(path, rows, fieldnames=columns())
            print(f"{name} k={order}: {row['status']}, best H2 {row.get('best_h2', '')}, "
                  + ", ".join(f"{m} {row.get(f'{m}_h2', '')}" for m in METHODS)
                  + f" ({time.perf_counter() - t:.0f} s)", flush=True)
    report(read_rows(path), args.out)


if __name__ == "__main__":
    main()
