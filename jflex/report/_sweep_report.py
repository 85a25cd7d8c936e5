"""Sweep and gain-schedule output: the sweep CSV, their figures, and the body of ``jflex sweep``."""

from __future__ import annotations

import csv
import os

import numpy as np

from ..batch import (
    agree,
    atomic_write,
    is_main_process,
    SWEEP_CSV_COLUMNS,
    SweepResult,
    nominal_designs,
    q2_grid_with_zero,
    sweep,
)
from ..model import ArmParams
from ._io import save_figure, write_csv

# --------------------------------------------------------------------------- writers


def write_sweep_csv(path: str, results: list[SweepResult]) -> str:
    """Write one row per (grid point, design) with the columns `SWEEP_CSV_COLUMNS` (atomically; floats as repr)."""
    rows = [{k: (repr(v) if isinstance(v, float) else v) for k, v in row.items()}
            for result in results for row in result.rows()]
    return write_csv(path, rows, list(SWEEP_CSV_COLUMNS))


def read_sweep_csv(path: str) -> dict[str, dict[str, np.ndarray]]:
    """Read a `write_sweep_csv` file back: {design: {column: array}}."""
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    out: dict[str, dict[str, list]] = {}
    for row in rows:
        d = out.setdefault(row["design"], {k: [] for k in SWEEP_CSV_COLUMNS if k != "design"})
        for k in d:
            d[k].append(row[k] == "True" if k == "stable" else float(row[k]))
    return {name: {k: np.asarray(v) for k, v in cols.items()} for name, cols in out.items()}


def _unstable_spans(q2, stable):
    """Contiguous [start, end] intervals of q2 (sorted) where stable is False, widened by half a grid step."""
    order = np.argsort(q2)
    q, s = np.asarray(q2)[order], np.asarray(stable)[order]
    step = np.min(np.diff(q)) / 2 if q.size > 1 else 0.01
    spans, start = [], None
    for i, ok in enumerate(s):
        if not ok and start is None:
            start = q[i]
        if start is not None and (ok or i == q.size - 1):
            end = q[i - 1] if ok else q[i]
            spans.append((start - step, end + step))
            start = None
    return spans


def plot_sweep(path: str, results: dict[str, SweepResult], *, title: str | None = None) -> str:
    """Damping, sigma_min and spectral abscissa against q2 for several designs; unstable regions shaded.

    Arguments:
        path: the PNG file to write.
        results: {label: SweepResult over a q2 grid}.
        title: optional figure title.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(3, 1, figsize=(8, 9), sharex=True)
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for k, (label, res) in enumerate(results.items()):
        colour = colours[k % len(colours)]
        q = np.degrees(np.asarray(res.q2).ravel())
        order = np.argsort(q)
        for ax, field in zip(axes, ("min_damping", "sigma_min", "spectral_abscissa")):
            ax.plot(q[order], np.asarray(getattr(res, field)).ravel()[order], color=colour, label=label)
        for lo, hi in _unstable_spans(q, np.asarray(res.stable).ravel()):
            for ax in axes:
                ax.axvspan(lo, hi, color=colour, alpha=0.15, lw=0)
    axes[0].set_ylabel("min plant-mode damping ratio")
    axes[1].set_ylabel(r"min$_\omega\ \sigma_{min}(I + L(j\omega))$")
    axes[2].set_ylabel("spectral abscissa (1/tau)")
    axes[2].axhline(0.0, color="k", lw=0.8)
    axes[1].axhline(1.0, color="k", lw=0.5, ls=":")
    axes[2].set_xlabel("q2 (deg)")
    axes[0].legend(loc="best", fontsize="small")
    for ax in axes:
        ax.grid(True, alpha=0.3)
    axes[0].set_title(title or "Fixed q2 = 0 designs over q2 (shaded: closed loop unstable)")
    save_figure(fig, path)
    return path


def sweep_command(
    out_dir: str,
    n_q2: int = 361,
    quick: bool = False,
    progress: bool = True,
    *,
    params: ArmParams | None = None,
    designs: dict | None = None,
    chunk_size: int = 64,
) -> dict:
    """The body of ``jflex sweep --out DIR``: the q2 = 0 designs swept over q2 in [-pi, pi].

    Writes ``DIR/sweep_q2.csv`` (one row per (q2, design), columns
    `SWEEP_CSV_COLUMNS`), ``DIR/sweep_q2.png`` (damping, sigma_min and spectral
    abscissa against q2, unstable regions shaded) and ``DIR/sweep_q2.txt`` (a
    summary). The sweeps run chunk by chunk under ``DIR/chunks`` and resume. In a
    multi-process run (`jflex.batch.initialize_processes`) every process calls it,
    the sweeps are shared over all their devices, and process 0 writes the files.

    Arguments:
        out_dir: the output folder (created).
        n_q2: odd number of q2 values (q2 = 0 among them).
        quick: 61 values of q2 instead of n_q2 (a smoke run).
        progress: print progress.
        params: the arm (default `ArmParams.paper_mu()`).
        designs: {"full_state": ..., "compensator": ...} to sweep instead of
            designing them (`nominal_designs`), e.g. a cached compensator.
        chunk_size: q2 values per resumable chunk.

    Returns:
        dict with the paths ``csv``, ``plot``, ``summary`` and the `SweepResult`s.
    """
    os.makedirs(out_dir, exist_ok=True)
    params = ArmParams.paper_mu() if params is None else params
    if quick:
        n_q2 = min(n_q2, 61)
    grid = q2_grid_with_zero(n_q2)
    designs = nominal_designs(params, progress=progress) if designs is None else designs
    results = {}
    for name in ("full_state", "compensator"):
        if name not in designs:
            continue
        if progress:
            print(f"sweeping the {name} design over {grid.size} values of q2", flush=True)
        results[name] = sweep(params, grid, designs[name], out_dir=os.path.join(out_dir, "chunks"), chunk_size=chunk_size,
                              progress=progress)
    csv_path, plot_path, summary_path = (os.path.join(out_dir, f"sweep_q2.{ext}") for ext in ("csv", "png", "txt"))
    lines = [summarise_sweep(name, res) for name, res in results.items()]

    def write():  # process 0 of a multi-process run writes; every process gets its error, if any
        write_sweep_csv(csv_path, list(results.values()))
        plot_sweep(plot_path, results)
        with atomic_write(summary_path) as f:
            f.write("\n".join(lines) + "\n")

    agree(write)
    if progress and is_main_process():
        print("\n".join(lines))
    return {"csv": csv_path, "plot": plot_path, "summary": summary_path, "results": results}


def summarise_sweep(name: str, res: SweepResult) -> str:
    """A few lines: where the design is stable, and its worst damping and sigma_min over the stable q2."""
    q = np.degrees(np.asarray(res.q2).ravel())
    stable = np.asarray(res.stable).ravel()
    i0 = int(np.argmin(np.abs(q)))
    parts = [f"{name}: at q2 = 0 min damping {float(res.min_damping.ravel()[i0]):.3f}, "
             f"sigma_min {float(res.sigma_min.ravel()[i0]):.3f} at {float(res.sigma_min_frequency.ravel()[i0]):.3g} rad/tau"]
    # The connected stable interval around q2 = 0.
    lo = hi = i0
    order = np.argsort(q)
    qs, ss = q[order], stable[order]
    j0 = int(np.searchsorted(qs, q[i0]))
    if ss[j0]:
        lo = hi = j0
        while lo > 0 and ss[lo - 1]:
            lo -= 1
        while hi < qs.size - 1 and ss[hi + 1]:
            hi += 1
        parts.append(f"  stable for q2 in [{qs[lo]:.1f}, {qs[hi]:.1f}] deg around 0; "
                     f"{int((~stable).sum())} of {stable.size} grid points unstable")
    else:
        parts.append("  unstable at q2 = 0")
    if stable.any():
        sig = np.asarray(res.sigma_min).ravel()
        dmp = np.asarray(res.min_damping).ravel()
        k = int(np.argmin(np.where(stable, sig, np.inf)))
        m = int(np.argmin(np.where(stable, dmp, np.inf)))
        parts.append(f"  over the stable points: smallest sigma_min {sig[k]:.3f} at q2 = {q[k]:.1f} deg, "
                     f"smallest damping {dmp[m]:.3f} at q2 = {q[m]:.1f} deg")
    return "\n".join(parts)


def plot_gain_schedule(path: str, schedule, *, title: str | None = None) -> str:
    """The compensator gains N, P_w and the full-state gains against q2 (symlog axes); non-converged q2 marked."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    q = np.degrees(np.asarray(schedule.q2))
    ok = np.asarray(schedule.converged)
    fig, axes = plt.subplots(3, 1, figsize=(8, 10), sharex=True)
    p = schedule.structure.order
    for name, gains, ax in (("N", schedule.N, axes[0]), ("P_w", schedule.P_w, axes[1])):
        for i in range(p):
            for j in range(gains.shape[2]):
                ax.plot(q, gains[:, i, j], lw=1)
        ax.set_yscale("symlog", linthresh=1.0)
        ax.set_ylabel(f"{name} entries")
    K = np.stack([np.asarray(st["K_full"]) for st in schedule.stats])
    for i in range(K.shape[1]):
        for j in range(K.shape[2]):
            axes[2].plot(q, K[:, i, j], lw=1)
    axes[2].set_ylabel("full-state K entries")
    for ax in axes:
        for qi in q[~ok]:
            ax.axvline(qi, color="r", alpha=0.3, lw=2)
        ax.grid(True, alpha=0.3)
    axes[2].set_xlabel("q2 (deg)")
    axes[0].set_title(title or "Gain schedule over q2 (red: element did not converge)")
    save_figure(fig, path)
    return path
