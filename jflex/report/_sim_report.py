"""The ``simulation`` section of report.json and Fig. 3-8 (paper Section 4).

`simulation_section` runs the three controllers of Section 4 (slow, composite
full-state, composite output feedback) on both arms (``paper_mu``: EI scaled to
the paper's mu = 0.0503; ``stated``: the stated EI = 1 N m^2), with the fast
design computed from the model's own fast subsystem at q2 = 0 (``controllers``,
used by the figures) and with the design computed from the paper's printed
H'22s, H'21s (``controllers_paper_design``: applied to the jflex model this is a
mismatch, the model does not reproduce the printed matrices). On the paper_mu
arm it adds a faster manoeuvre (T = 1 s), because the paper's smooth 4 s
manoeuvre leaves residual vibrations too small to see.

`write_figures` draws fig3 ... fig8 (joint angles with the reference, tip x and y
with the target) plus the extra figures; `simulation_markdown` renders the
section for report.md.
"""

from __future__ import annotations

import os
import time

import jax
import numpy as np

from ..control import (
    SIMULATION_COMPENSATOR,
    FastGain,
    ReferenceTrajectory,
    fast_design,
    paper_controllers,
)
from ..model import (
    ArmParams,
    arm_model,
    fast_subsystem,
    paper_fast_subsystem,
    two_time_scale,
)
from ..model import paper as _paper
from ..sim import linearised_loop, simulate, simulation_metrics
from ._io import save_figure

CONTROLLERS = ("slow", "composite_full_state", "composite_output")
LABELS = {
    "slow": "slow control",
    "composite_full_state": "composite, full-state fast feedback",
    "composite_output": "composite, output fast feedback",
}
#: Duration of the extra, faster manoeuvre (s).
FAST_MANOEUVRE_T = 1.0


def _progress(iterable, enabled, total=None, desc=None):
    if not enabled:
        return iterable
    try:
        from tqdm.auto import tqdm
    except ImportError:  # pragma: no cover
        return iterable
    return tqdm(iterable, total=total, desc=desc)


def _design(system, quick: bool) -> dict[str, FastGain]:
    budget = dict(max_iterations=100, max_inner=20) if quick else dict(max_iterations=400, max_inner=40)
    return fast_design(system, **budget)


def default_designs(quick: bool = False, params: ArmParams | None = None) -> dict[str, dict[str, FastGain]]:
    """The fast designs of the simulation section, keyed "model" and "paper".

    "model": LQR and LTR compensator on the model's fast subsystem at q2 = 0 (the
    same for both arms: scaling EI leaves the tau-scale fast subsystem unchanged);
    "paper": the same on the printed H'22s, H'21s (`paper_fast_subsystem`).

    Arguments:
        quick: reduced iteration budgets for the compensator design.
        params: the arm whose fast subsystem gives the "model" design (default paper_mu).

    Returns:
        {"model": gains, "paper": gains}, each the {"full_state": FastGain,
        "compensator": FastGain} of `jflex.fast_design`.
    """
    params = ArmParams.paper_mu() if params is None else params
    model = arm_model(params)
    return {
        "model": _design(fast_subsystem(model, 0.0), quick),
        "paper": _design(paper_fast_subsystem(), quick),
    }


def _tip_target(reference: ReferenceTrajectory, model):
    from ..model import rigid_tip_position

    return np.asarray(rigid_tip_position(model, reference.qf))


def _jsonable_metrics(metrics: dict) -> dict:
    return {k: (np.asarray(v).tolist() if isinstance(v, np.ndarray) else v) for k, v in metrics.items()}


def run_controller(params, controller, t_final, reference, dt_control=_paper.CONTROL_PERIOD):
    """One run with its metrics and the linearised-loop numbers.

    Returns:
        (result, entry) with the report keys of the issue plus the sampled-loop check.
    """
    model = arm_model(params)
    t0 = time.perf_counter()
    result = simulate(model, controller, t_final=t_final, dt_control=dt_control)
    jax.block_until_ready(result.ts)
    wall = time.perf_counter() - t0
    metrics = simulation_metrics(result, manoeuvre_time=float(reference.duration), target=_tip_target(reference, model))
    loop = linearised_loop(model, controller, dt_control=dt_control)
    entry = {
        "tip_y_residual_rms": metrics["tip_y_residual_rms"],
        "tip_y_elastic_rms": metrics["tip_y_elastic_rms"],
        "elastic_energy_ratio": metrics["elastic_energy_ratio"],
        "flexible_mode_damping": loop.flexible_damping.tolist(),
        "tip_y_peak_after_T": metrics["tip_y_peak_after_T"],
        "joint_rms_error": metrics["joint_rms_error"].tolist(),
        "max_torque": metrics["max_torque"].tolist(),
        "steps": metrics["steps"],
        "wall_time_s": wall,
        # beyond the list: units, the linearised loop and the integration checks
        "joint_rms_error_deg": metrics["joint_rms_error_deg"].tolist(),
        "flexible_mode_frequencies_rad_s": loop.flexible_frequencies.tolist(),
        "closed_loop_spectral_abscissa": loop.spectral_abscissa,
        "sampled_loop_spectral_radius": loop.sampled_spectral_radius,
        "sampled_loop_stable": bool(loop.sampled_spectral_radius < 1.0),
        "along_path": path_stability(model, controller, dt_control=dt_control),
        "energy_balance_error": metrics["energy_balance_error"],
        "rejected_steps": metrics["rejected_steps"],
        "solver_success": metrics["success"],
    }
    return result, entry


def path_stability(params, controller, n_points: int = 5, dt_control=_paper.CONTROL_PERIOD) -> dict:
    """The loop linearised at rest at configurations along the manoeuvre (q1 = 0, q2 from q_d(0) to q_d(T)).

    The controller's gains are kept and its reference is replaced by one at rest
    at each configuration (so that the configuration is an equilibrium).

    Returns:
        dict with ``q2`` (rad), ``spectral_abscissa`` (1/s, continuous loop) and
        ``sampled_spectral_radius`` (ZOH loop at dt_control) at each point, and their maxima.
    """
    import dataclasses

    import jax.numpy as jnp

    slow = getattr(controller, "slow", controller)
    q0, qf = np.asarray(slow.reference.q0), np.asarray(slow.reference.qf)
    alphas, radii, q2s = [], [], []
    for s in np.linspace(0.0, 1.0, n_points):
        q = q0 + s * (qf - q0)
        at_rest = dataclasses.replace(slow, reference=ReferenceTrajectory(q0=q, qf=q, duration=1.0))
        ctrl = at_rest if controller is slow else dataclasses.replace(controller, slow=at_rest)
        loop = linearised_loop(params, ctrl, dt_control=dt_control, t=2.0, theta=jnp.concatenate([jnp.asarray(q), jnp.zeros(4)]))
        alphas.append(loop.spectral_abscissa)
        radii.append(loop.sampled_spectral_radius)
        q2s.append(float(q[1]))
    return {
        "q2": q2s,
        "spectral_abscissa": alphas,
        "sampled_spectral_radius": radii,
        "max_spectral_abscissa": float(np.max(alphas)),
        "max_sampled_spectral_radius": float(np.max(radii)),
    }


def _joint_difference_deg(a, b):
    return np.degrees(np.sqrt(np.mean((np.asarray(a.q) - np.asarray(b.q)) ** 2, axis=0))).tolist()


def _wrong_way(result):
    """The tip's wrong-way start: min over the first 40 % of the run of the tip's y rise."""
    ts = np.asarray(result.ts)
    early = ts <= 0.4 * ts[-1]
    dy = np.asarray(result.tip)[early, 1] - np.asarray(result.tip)[0, 1]
    dy_rigid = np.asarray(result.rigid_tip)[early, 1] - np.asarray(result.rigid_tip)[0, 1]
    i = int(np.argmin(dy))
    return {
        "tip_y_min_rise_m": float(dy[i]),
        "at_time_s": float(ts[early][i]),
        "rigid_tip_y_rise_at_that_time_m": float(dy_rigid[i]),
        "rigid_tip_y_min_rise_m": float(np.min(dy_rigid)),
    }


def simulation_section(
    out_dir: str | None,
    quick: bool = False,
    progress: bool = True,
    designs: dict[str, dict[str, FastGain]] | None = None,
    t_final: float = 8.0,
) -> dict:
    """Run the Section-4 simulations on both arms, write the figures, return the report section.

    Arguments:
        out_dir: where to write the figures (None: no figures).
        quick: a reduced run for smoke use (t_final 5 s, no paper-design runs on
            the stated arm, no fast manoeuvre, reduced design budgets).
        progress: show a tqdm progress bar over the runs.
        designs: precomputed fast designs {"model": ..., "paper": ...} (default:
            `default_designs`).
        t_final: end time, s (8 s in the paper's figures).

    Returns:
        The ``simulation`` dict: one entry per arm (``paper_mu``, ``stated``),
        each with ``controllers`` (model design) and ``controllers_paper_design``
        holding, per controller, the issue's report keys; plus the manoeuvre,
        the solver, the figures written and the wrong-way tip start.
    """
    t_start = time.perf_counter()
    if quick:
        t_final = min(t_final, 5.0)
    if designs is None:
        designs = default_designs(quick=quick)
    reference = ReferenceTrajectory()
    arms = {"paper_mu": ArmParams.paper_mu(), "stated": ArmParams()}
    jobs = []
    for arm in arms:
        for source in ("model", "paper"):
            if quick and source == "paper" and arm == "stated":
                continue
            for name in CONTROLLERS:
                if source == "paper" and name == "slow":
                    continue  # the slow control does not depend on the fast design
                jobs.append((arm, source, name, reference))
    if not quick:
        fast_reference = ReferenceTrajectory(duration=FAST_MANOEUVRE_T)
        jobs += [("paper_mu", "fast_manoeuvre", name, fast_reference) for name in CONTROLLERS]

    section: dict = {
        "t_final": t_final,
        "dt_control": _paper.CONTROL_PERIOD,
        "solver": "Runge-Kutta-Merson 4(3) (jflex.Merson), adaptive, rtol 1e-9, atol 1e-11, one solve per 1 ms interval",
        "manoeuvre": {
            "q0": list(_paper.MANOEUVRE_Q0),
            "qf": list(_paper.MANOEUVRE_QF),
            "T": _paper.MANOEUVRE_T,
            "velocity_profile": "(Delta/T)(1 - cos(2 pi t/T)); the printed (pi/2)[1 + sin(2 pi t/T - pi/2)] "
            "integrates to 2 pi, not the commanded pi/2",
        },
        "fast_designs": {},
        "compensator_options": {k: list(v) if isinstance(v, tuple) else v for k, v in SIMULATION_COMPENSATOR.items()},
        "compensator_choice": "rho = 1e-2 (paper: 1e-6), obs_indices (1, 3), every fast-loop pole within "
        "|lambda| <= 1000 (tau): every rho = 1e-6 design tried destabilises the full arm somewhere on the "
        "manoeuvre (spectral abscissa +0.39 1/s at q2 = 0 for (1, 3), up to +15 1/s at q2 = -pi/2 for (2, 2))",
        "quick": quick,
    }
    for source, gains in designs.items():
        compensator = gains.get("compensator")
        section["fast_designs"][source] = {
            "K_f": np.asarray(gains["full_state"].K).tolist(),
            "has_compensator": compensator is not None,
            "N": None if compensator is None else np.asarray(compensator.N).tolist(),
            "P_w": None if compensator is None else np.asarray(compensator.P_w).tolist(),
        }
    for arm, params in arms.items():
        model = arm_model(params)
        section[arm] = {
            "mu": float(two_time_scale(model, 0.0).mu),
            "flexural_rigidity": np.asarray(params.flexural_rigidities).tolist(),
            "controllers": {},
            "controllers_paper_design": {},
        }
    results = {}
    for arm, source, name, ref in _progress(jobs, progress, total=len(jobs), desc="simulation"):
        params = arms[arm]
        design = designs["paper" if source == "paper" else "model"]
        controllers = paper_controllers(params, design=design, reference=ref)
        if name not in controllers:
            continue
        result, entry = run_controller(params, controllers[name], t_final, ref)
        results[(arm, source, name)] = result
        if source == "fast_manoeuvre":
            section[arm].setdefault("fast_manoeuvre", {"T": FAST_MANOEUVRE_T, "controllers": {}})
            section[arm]["fast_manoeuvre"]["controllers"][name] = entry
        elif source == "paper":
            section[arm]["controllers_paper_design"][name] = entry
        else:
            section[arm]["controllers"][name] = entry
    for arm in arms:
        slow = results.get((arm, "model", "slow"))
        if slow is None:
            continue
        for key in ("composite_full_state", "composite_output"):
            other = results.get((arm, "model", key))
            if other is not None:
                section[arm]["controllers"][key]["joint_rms_difference_from_slow_deg"] = _joint_difference_deg(other, slow)
        section[arm]["tip_wrong_way_start_slow"] = _wrong_way(slow)
    if out_dir is not None:
        section["figures"] = write_figures(out_dir, results)
    section["wall_time_s"] = time.perf_counter() - t_start
    return section


# --------------------------------------------------------------------------- figures


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _joints_figure(path, result, title):
    plt = _plt()
    ts = np.asarray(result.ts)
    fig, axes = plt.subplots(2, 1, figsize=(7, 5), sharex=True)
    for i, ax in enumerate(axes):
        ax.plot(ts, np.degrees(np.asarray(result.q)[:, i]), label=f"q{i + 1}")
        ax.plot(ts, np.degrees(np.asarray(result.q_d)[:, i]), "--", label=f"q{i + 1}, reference")
        ax.set_ylabel(f"joint {i + 1} angle (deg)")
        ax.legend(loc="best")
        ax.grid(alpha=0.3)
    axes[-1].set_xlabel("time (s)")
    fig.suptitle(title)
    save_figure(fig, path)


def _tip_figure(path, result, target, title):
    plt = _plt()
    ts = np.asarray(result.ts)
    tip = np.asarray(result.tip)
    fig, axes = plt.subplots(2, 1, figsize=(7, 5), sharex=True)
    for i, (ax, axis) in enumerate(zip(axes, "xy")):
        ax.plot(ts, tip[:, i], label=f"tip {axis}")
        ax.axhline(target[i], color="k", ls="--", lw=0.8, label=f"target {axis}")
        ax.set_ylabel(f"tip {axis} (m)")
        ax.legend(loc="best")
        ax.grid(alpha=0.3)
    axes[-1].set_xlabel("time (s)")
    fig.suptitle(title)
    save_figure(fig, path)


def _comparison_figure(path, runs, quantity, ylabel, title, log_after=None):
    """Overlay of one quantity for several runs; with ``log_after`` = T a second panel shows
    |quantity| over [T, t_final] on a log scale (the residual vibration)."""
    plt = _plt()
    if log_after is None:
        fig, ax = plt.subplots(figsize=(7, 4))
        axes = [ax]
    else:
        fig, axes = plt.subplots(2, 1, figsize=(7, 7))
    for label, result in runs:
        ts = np.asarray(result.ts)
        y = quantity(result)
        axes[0].plot(ts, y, label=label, lw=1)
        if log_after is not None:
            keep = ts >= log_after
            axes[1].semilogy(ts[keep], np.abs(y[keep]) + 1e-16, label=label, lw=0.8)
    axes[0].set_ylabel(ylabel)
    axes[0].set_title(title)
    if log_after is not None:
        axes[1].set_ylabel(f"|{ylabel}|, t >= {log_after:g} s")
    for ax in axes:
        ax.set_xlabel("time (s)")
        ax.grid(alpha=0.3)
        ax.legend(loc="best")
    save_figure(fig, path)


def write_figures(out_dir: str, results: dict) -> list[str]:
    """Fig. 3-8 (paper_mu arm, model design) and the extra figures; returns the file names."""
    os.makedirs(out_dir, exist_ok=True)
    written = []
    numbering = {"slow": (3, 4, "slow"), "composite_full_state": (5, 6, "composite_full"),
                 "composite_output": (7, 8, "composite_output")}
    model = None
    for name, (fj, ft, tag) in numbering.items():
        result = results.get(("paper_mu", "model", name))
        if result is None:
            continue
        model = result.model
        target = _tip_target(ReferenceTrajectory(), model)
        joints = f"fig{fj}_joints_{tag}.png"
        tip = f"fig{ft}_tip_{tag}.png"
        _joints_figure(os.path.join(out_dir, joints), result, f"Fig. {fj}: joints, {LABELS[name]} (paper_mu arm)")
        _tip_figure(os.path.join(out_dir, tip), result, target, f"Fig. {ft}: tip, {LABELS[name]} (paper_mu arm)")
        written += [joints, tip]

    def elastic_y(r):
        return np.asarray(r.tip)[:, 1] - np.asarray(r.rigid_tip)[:, 1]

    for arm, source, fname, title, T in (
        ("paper_mu", "model", "fig_tip_y_elastic_paper_mu.png", "paper_mu arm, T = 4 s: elastic part of tip y",
         _paper.MANOEUVRE_T),
        ("paper_mu", "fast_manoeuvre", "fig_tip_y_elastic_fast_manoeuvre.png",
         f"paper_mu arm, faster manoeuvre T = {FAST_MANOEUVRE_T:g} s (not in the paper): elastic part of tip y",
         FAST_MANOEUVRE_T),
        ("stated", "model", "fig_tip_y_elastic_stated.png", "stated arm (EI = 1), T = 4 s: elastic part of tip y",
         _paper.MANOEUVRE_T),
    ):
        runs = [(LABELS[n], results[(arm, source, n)]) for n in CONTROLLERS if (arm, source, n) in results]
        if runs:
            _comparison_figure(os.path.join(out_dir, fname), runs, elastic_y,
                               "tip y minus rigid-arm tip y (m)", title, log_after=T)
            written.append(fname)
    for arm, source, fname, title in (
        ("stated", "model", "fig_tip_y_stated.png", "stated arm (EI = 1), T = 4 s: tip y (target 0)"),
        ("paper_mu", "fast_manoeuvre", "fig_tip_y_fast_manoeuvre.png",
         f"paper_mu arm, faster manoeuvre T = {FAST_MANOEUVRE_T:g} s: tip y (target 0)"),
    ):
        runs = [(LABELS[n], results[(arm, source, n)]) for n in CONTROLLERS if (arm, source, n) in results]
        if runs:
            _comparison_figure(os.path.join(out_dir, fname), runs, lambda r: np.asarray(r.tip)[:, 1], "tip y (m)", title)
            written.append(fname)
    # the wrong-way (non-minimum-phase) start of the tip under slow control, zoomed
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for ax, arm in zip(axes, ("paper_mu", "stated")):
        r = results.get((arm, "model", "slow"))
        if r is None:
            continue
        ts = np.asarray(r.ts)
        keep = ts <= (1.0 if arm == "paper_mu" else 2.5)
        ax.plot(ts[keep], 1e3 * (np.asarray(r.tip)[keep, 1] - np.asarray(r.tip)[0, 1]), label="tip y rise")
        ax.plot(ts[keep], 1e3 * (np.asarray(r.rigid_tip)[keep, 1] - np.asarray(r.rigid_tip)[0, 1]), "--",
                label="rigid-arm tip y rise (same joints)")
        ax.axhline(0, color="k", lw=0.6)
        ax.set_xlabel("time (s)")
        ax.set_ylabel("tip y - tip y(0) (mm)")
        ax.set_title(f"{arm} arm, slow control: wrong-way start")
        ax.grid(alpha=0.3)
        ax.legend(loc="best")
    written.append(save_figure(fig, os.path.join(out_dir, "fig_tip_wrong_way_start.png")))
    return written


# --------------------------------------------------------------------------- markdown


def _fmt(x, digits=3):
    if isinstance(x, (list, tuple)):
        return "(" + ", ".join(_fmt(v, digits) for v in x) + ")"
    if isinstance(x, bool):
        return "yes" if x else "NO"
    if isinstance(x, (int, np.integer)):
        return str(int(x))
    if x is None:
        return "-"
    return f"{x:.{digits}g}"


def _table(entries: dict) -> list[str]:
    keys = [
        ("tip_y_residual_rms", "tip y residual RMS after T (m)"),
        ("tip_y_elastic_rms", "elastic tip y RMS after T (m)"),
        ("elastic_energy_ratio", "elastic energy t_final / T"),
        ("flexible_mode_damping", "flexible-mode damping (linearised)"),
        ("flexible_mode_frequencies_rad_s", "their frequencies (rad/s)"),
        ("tip_y_peak_after_T", "tip y peak after T (m)"),
        ("joint_rms_error_deg", "joint RMS error (deg)"),
        ("max_torque", "max torque (N m)"),
        ("sampled_loop_spectral_radius", "sampled loop (1 ms) spectral radius"),
        ("steps", "solver steps"),
        ("wall_time_s", "wall time (s)"),
    ]
    names = [n for n in CONTROLLERS if n in entries]
    lines = ["| quantity | " + " | ".join(LABELS[n] for n in names) + " |", "|---" * (len(names) + 1) + "|"]
    for key, label in keys:
        lines.append(f"| {label} | " + " | ".join(_fmt(entries[n].get(key)) for n in names) + " |")
    return lines


def simulation_markdown(section: dict) -> str:
    """The simulation part of report.md: figures and tables, paper statements beside jflex's numbers."""
    lines = ["## Closed-loop simulations (Section 4, Fig. 3-8)", ""]
    lines.append(
        f"Manoeuvre q_d from (0, -pi/2) to (0, 0) rad in T = {section['manoeuvre']['T']:g} s, "
        f"control sampled every {1e3 * section['dt_control']:g} ms with zero-order hold, simulated to "
        f"t_final = {section['t_final']:g} s with the Runge-Kutta-Merson method. The velocity profile is "
        "(pi/(2T))(1 - cos(2 pi t/T)): the printed one integrates to 2 pi instead of pi/2."
    )
    lines.append("")
    for arm, title in (("paper_mu", "paper_mu arm (EI scaled so that mu = 0.0503)"),
                       ("stated", "stated arm (EI = 1 N m^2)")):
        if arm not in section:
            continue
        entry = section[arm]
        lines += [f"### {title}: mu = {entry['mu']:.4g}", "", "Fast design from the model's own fast subsystem (q2 = 0):", ""]
        lines += _table(entry["controllers"]) + [""]
        if entry.get("controllers_paper_design"):
            lines += ["Fast design from the paper's printed H'22s, H'21s (a mismatch on this model):", ""]
            lines += _table(entry["controllers_paper_design"]) + [""]
        if "fast_manoeuvre" in entry:
            lines += [f"Faster manoeuvre, T = {entry['fast_manoeuvre']['T']:g} s (not in the paper):", ""]
            lines += _table(entry["fast_manoeuvre"]["controllers"]) + [""]
        ww = entry.get("tip_wrong_way_start_slow")
        if ww:
            lines.append(
                f"Wrong-way (non-minimum-phase) start under slow control: the tip's y first falls by "
                f"{1e3 * -ww['tip_y_min_rise_m']:.3g} mm (at t = {ww['at_time_s']:.3g} s) while the rigid arm's tip "
                f"at the same joint angles has risen by {1e3 * ww['rigid_tip_y_rise_at_that_time_m']:.3g} mm."
            )
            lines.append("")
    lines.append("Paper: slow control leaves the tip vibrating (Fig. 3-4); the full-state fast control makes the "
                 "vibration die out without appreciably changing the joint motion (Fig. 5-6); the output feedback "
                 "is still satisfactory (Fig. 7-8).")
    lines.append("")
    for fig in section.get("figures", []):
        lines.append(f"![{fig}]({fig})")
        lines.append("")
    return "\n".join(lines)
