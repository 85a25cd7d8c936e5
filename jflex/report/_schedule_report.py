"""The gain schedule over the whole q2 circle: its figures, files and the body of ``jflex schedule``.

`schedule_command` designs the schedule (`jflex.gain_schedule`), sweeps the closed loop of every element
at its own q2 and the q2 = 0 and multi-model designs over the same grid (`jflex.sweep`), and writes
``schedule.csv`` (one row per element), ``schedule.json`` (the summary and every element),
``schedule.png`` (J, sigma_min, the minimum damping and the gains against q2), ``schedule_sweep.png``
(the three sweeps in one plot, `plot_sweep`) and ``schedule.md``.
"""

from __future__ import annotations

import json
import os
import time

import equinox as eqx
import jax
import numpy as np

from ..batch import (
    agree,
    is_main_process,
    atomic_write,
    continuity_of,
    gain_schedule,
    multi_model_design,
    q2_grid_with_zero,
    sweep,
)
from ..control import FastGain
from ..design import result_name
from ..model import ArmParams
from ._io import save_figure, to_jsonable, write_csv
from ._sweep_report import plot_sweep

#: The design configurations of the multi-model compensator beside the schedule (deg).
MULTI_MODEL_Q2_DEG = (-60.0, -30.0, 0.0, 30.0, 60.0)
#: The grid of ``jflex schedule --quick``.
QUICK_GRID = 9

SCHEDULE_CSV_COLUMNS = ("q2_deg", "converged", "result", "cost", "kkt", "spectral_abscissa", "max_pole", "start",
                        "start_from_q2_deg", "iterations", "lqr_stable", "sigma_min", "min_damping", "jump_next",
                        "switch_next", "midpoint_abscissa_next", "interpolable_next")


def _concat(results):
    return jax.tree_util.tree_map(lambda *xs: np.concatenate([np.asarray(x) for x in xs]), *results)


def element_sweep(params, schedule):
    """The closed loop of each element of a schedule at its own q2 (`jflex.sweep` of one point each), as one
    `jflex.batch.SweepResult` over the schedule's grid; elements with no finite design or an unstable loop
    get the sweep of a stable element with nan values and ``stable`` False."""
    q2 = np.asarray(schedule.q2)
    parts, missing = [], []
    for i in range(q2.size):
        d = schedule[i]
        try:
            parts.append(sweep(params, [float(q2[i])], d, nominal_q2=float(q2[i])))
        except ValueError:  # not stable at its own q2 (no design)
            parts.append(None)
            missing.append(i)
    good = next((p for p in parts if p is not None), None)
    if good is None:
        return None
    blank = jax.tree_util.tree_map(lambda x: np.where(np.issubdtype(np.asarray(x).dtype, np.bool_), False,
                                                      np.full_like(np.asarray(x), np.nan)), good)
    out = [p if p is not None else blank for p in parts]
    return eqx.tree_at(lambda r: r.q2, _concat(out), q2)


def plot_schedule(path: str, schedule, element_sweep_result=None, *, title: str | None = None) -> str:
    """J, sigma_min, the minimum damping and the gains of a schedule against q2 (deg).

    Branch switches (`jflex.batch.continuity_of`) are marked by dashed lines, non-certified elements by red
    crosses, intervals that are not interpolable shaded.

    Arguments:
        path: the PNG file.
        schedule: a `jflex.gain_schedule` result.
        element_sweep_result: `element_sweep` of it (for sigma_min and the damping), or None.
        title: optional figure title.

    Returns:
        The path.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    q = np.degrees(np.asarray(schedule.q2))
    order = np.argsort(q)
    ok = np.asarray(schedule.converged)
    cont = continuity_of(schedule)
    fig, axes = plt.subplots(5, 1, figsize=(9, 13), sharex=True)
    axes[0].semilogy(q[order], np.asarray(schedule.cost)[order], ".-")
    axes[0].plot(q[~ok], np.asarray(schedule.cost)[~ok], "rx", label="not certified")
    axes[0].set_ylabel("J (eq. 21)")
    if element_sweep_result is not None:
        axes[1].plot(q[order], np.asarray(element_sweep_result.sigma_min)[order], ".-")
        axes[2].plot(q[order], np.asarray(element_sweep_result.min_damping)[order], ".-")
    axes[1].set_ylabel(r"min$_\omega\ \sigma_{min}(I + L)$")
    axes[2].set_ylabel("min damping ratio")
    N, P_w = schedule.N, schedule.P_w
    for ax, gains, name in ((axes[3], N, "N"), (axes[4], P_w, "P_w")):
        flat = gains.reshape(gains.shape[0], -1)
        for j in range(flat.shape[1]):
            ax.plot(q[order], flat[order, j], lw=1)
        ax.set_yscale("symlog", linthresh=1.0)
        ax.set_ylabel(f"{name} entries")
    for k in range(cont.jump.size):
        a, b = np.degrees(cont.q2_left[k]), np.degrees(cont.q2_right[k])
        if b < a:  # the wrap-around interval: nothing to shade inside the axis
            continue
        for ax in axes:
            if cont.switch[k]:
                ax.axvline((a + b) / 2, color="k", ls="--", lw=0.8)
            elif not cont.interpolable[k]:
                ax.axvspan(a, b, color="orange", alpha=0.15, lw=0)
    axes[0].legend(loc="best", fontsize="small")
    for ax in axes:
        ax.grid(True, alpha=0.3)
    axes[-1].set_xlabel("q2 (deg)")
    axes[0].set_title(title or "Gain schedule over the q2 circle (dashed: branch switch; shaded: not interpolable)")
    save_figure(fig, path)
    return path


def schedule_rows(schedule, element_sweep_result=None) -> list[dict]:
    """One row per element with the columns `SCHEDULE_CSV_COLUMNS` and the gains g_i_j."""
    rows = []
    for i in range(schedule.batch_size):
        d, st = schedule[i], schedule.stats[i]
        row = dict(q2_deg=float(np.degrees(schedule.q2[i])), converged=d.converged, result=result_name(d.result),
                   cost=d.cost, kkt=d.kkt, spectral_abscissa=d.spectral_abscissa, max_pole=d.max_pole,
                   start=st["start"], start_from_q2_deg=float(np.degrees(st["start_from_q2"])),
                   iterations=d.iterations, lqr_stable=st["lqr_stable"],
                   sigma_min=np.nan if element_sweep_result is None else float(element_sweep_result.sigma_min[i]),
                   min_damping=np.nan if element_sweep_result is None else float(element_sweep_result.min_damping[i]),
                   jump_next=st["jump_next"], switch_next=st["switch_next"],
                   midpoint_abscissa_next=st["midpoint_abscissa_next"], interpolable_next=st["interpolable_next"])
        for (a, b), g in np.ndenumerate(np.asarray(d.G)):
            row[f"g_{a}_{b}"] = float(g)
        rows.append({k: (repr(v) if isinstance(v, float) else v) for k, v in row.items()})
    return rows


def schedule_summary(schedule, sweeps: dict, wall_time_s: float) -> dict:
    """The numbers of schedule.json / schedule.md: certified elements, starts, branch switches, where the
    gains are not interpolable, the stable ranges of the three sweeps."""
    q = np.degrees(np.asarray(schedule.q2))
    ok = np.asarray(schedule.converged)
    cont = continuity_of(schedule)
    starts = {}
    for st in schedule.stats:
        starts[st["start"]] = starts.get(st["start"], 0) + 1
    not_certified = [dict(q2_deg=float(q[i]), result=result_name(schedule[i].result), kkt=float(schedule.kkt[i]))
                     for i in np.flatnonzero(~ok)]
    not_interp = [(float(np.degrees(cont.q2_left[k])), float(np.degrees(cont.q2_right[k])))
                  for k in np.flatnonzero(~cont.interpolable)]
    stable = {name: int(np.sum(np.asarray(res.stable))) for name, res in sweeps.items() if res is not None}
    finite = np.asarray(schedule.cost)[np.isfinite(schedule.cost)]
    return dict(n=int(q.size), certified=int(ok.sum()), not_certified=not_certified, starts=starts,
                branch_switches=cont.switches(), not_interpolable=not_interp,
                interpolable=int(np.sum(cont.interpolable)), intervals=int(cont.jump.size),
                cost_range=[float(np.min(finite)), float(np.max(finite))] if finite.size else [np.nan, np.nan],
                stable_points=stable, wall_time_s=float(wall_time_s), rho=float(schedule.rho),
                margin=float(schedule.margin), max_pole_magnitude=schedule.max_pole_magnitude)


def schedule_markdown(summary: dict) -> str:
    """schedule.md: what the run gave, in a few lines."""
    s = summary
    lines = [f"# Gain schedule over the q2 circle ({s['n']} values of q2)", "",
             f"Problem: rho = {s['rho']:g}, margin {s['margin']:g}, poles within {s['max_pole_magnitude']} "
             f"(fast time scale). Wall time {s['wall_time_s']:.0f} s.", "",
             f"- certified (KKT <= tol, feasible, J confirmed): **{s['certified']} of {s['n']}**",
             "- starts: " + ", ".join(f"{k} {v}" for k, v in sorted(s["starts"].items())),
             f"- J (finite) from {s['cost_range'][0]:.4g} to {s['cost_range'][1]:.4g}",
             f"- branch switches: {len(s['branch_switches'])}"
             + "".join(f"\n  - between {b['q2_left_deg']:.1f} and {b['q2_right_deg']:.1f} deg: jump {b['jump']:.2f}, "
                       f"J {b['cost_left']:.4g} | {b['cost_right']:.4g}" for b in s["branch_switches"]),
             f"- interpolable intervals (no switch, the midpoint interpolant keeps half the margin): "
             f"{s['interpolable']} of {s['intervals']}",
             "- stable grid points: " + ", ".join(f"{k} {v} of {s['n']}" for k, v in s["stable_points"].items())]
    if s["not_certified"]:
        lines.append("- not certified: " + "; ".join(f"{e['q2_deg']:.1f} deg ({e['result']}, KKT {e['kkt']:.1e})"
                                                    for e in s["not_certified"]))
    lines += ["", "![schedule](schedule.png)", "", "![sweeps](schedule_sweep.png)", ""]
    return "\n".join(lines)


def schedule_command(out_dir: str, n_grid: int = 361, quick: bool = False, progress: bool = True, *,
                     params: ArmParams | None = None, multi_model: bool = True) -> dict:
    """The body of ``jflex schedule --out DIR``: the schedule, its sweeps, figures and files.

    Arguments:
        out_dir: the output folder (created by process 0, which alone writes in a multi-process run).
        n_grid: odd number of q2 values on [-pi, pi] (`jflex.batch.q2_grid_with_zero`).
        quick: `QUICK_GRID` values and a short multi-model run (smoke use).
        progress: print progress (process 0 only).
        params: the arm (default `ArmParams.paper_mu()`).
        multi_model: also design and sweep the multi-model compensator (`MULTI_MODEL_Q2_DEG`).

    Returns:
        dict with the paths ``csv``, ``json``, ``markdown``, ``plots``, the ``schedule`` and the ``summary``.
    """
    t0 = time.perf_counter()
    progress = progress and is_main_process()  # one process reports (each computes the same)
    params = ArmParams.paper_mu() if params is None else params
    grid = q2_grid_with_zero(min(n_grid, QUICK_GRID) if quick else n_grid)
    schedule = gain_schedule(params, grid, progress=progress)
    if progress:
        print(f"sweeping the {grid.size} elements at their own q2 ...", flush=True)
    own = element_sweep(params, schedule)
    anchor = int(np.argmin(np.abs(grid)))
    sweeps = {"gain schedule": own,
              "q2 = 0 design": sweep(params, grid, FastGain.compensator(schedule.G[anchor], schedule.structure))}
    if multi_model:
        if progress:
            print("designing the multi-model compensator ...", flush=True)
        multi = multi_model_design(params, np.deg2rad(MULTI_MODEL_Q2_DEG), None, rho=float(schedule.rho),
                                   check_grid_q2=[], **(dict(max_iterations=30) if quick else {}))
        try:
            sweeps["multi-model"] = sweep(params, grid, multi)
        except ValueError:
            sweeps["multi-model"] = None
    wall = time.perf_counter() - t0
    summary = schedule_summary(schedule, sweeps, wall)

    def write():
        os.makedirs(out_dir, exist_ok=True)
        csv_path = write_csv(os.path.join(out_dir, "schedule.csv"), schedule_rows(schedule, own))
        plots = [plot_schedule(os.path.join(out_dir, "schedule.png"), schedule, own),
                 plot_sweep(os.path.join(out_dir, "schedule_sweep.png"), {k: v for k, v in sweeps.items() if v is not None},
                            title="Schedule (each element at its q2), q2 = 0 and multi-model designs (shaded: unstable)")]
        elements = [dict(q2=float(schedule.q2[i]), message=m, **{k: v for k, v in schedule.stats[i].items()})
                    for i, m in enumerate(schedule.messages())]
        json_path = os.path.join(out_dir, "schedule.json")
        with atomic_write(json_path) as f:
            json.dump(to_jsonable(dict(summary=summary, elements=elements, G=np.asarray(schedule.G),
                                       cost=np.asarray(schedule.cost), kkt=np.asarray(schedule.kkt))), f, indent=1)
        md_path = os.path.join(out_dir, "schedule.md")
        with atomic_write(md_path) as f:
            f.write(schedule_markdown(summary))
        return csv_path, plots, json_path, md_path

    # process 0 writes (a multi-process run computes on every process): jflex.batch.agree
    paths = agree(write)
    csv_path, plots, json_path, md_path = paths if paths is not None else (None, [], None, None)
    if progress and is_main_process():
        print(f"{summary['certified']} of {summary['n']} elements certified; "
              f"{len(summary['branch_switches'])} branch switches", flush=True)
    return dict(csv=csv_path, json=json_path, markdown=md_path, plots=plots, schedule=schedule, summary=summary)
