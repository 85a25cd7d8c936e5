"""Fly the gain-scheduled compensator (issue 27, part 2) beside the q2 = 0 and multi-model compensators.

    python experiments/fly_schedule.py [--out results/fly_schedule] [--docs docs] [--n 25] [--refine 3]
                                       [--no-nudge] [--no-carry] [--schedule S.npz] [--schedule-option key=value ...]

On the paper_mu arm, for the paper's manoeuvre (q2 from -90 to 0 deg in 4 s) and a folded one (q2 from -150 to
+150 deg in 4 s), both run to 8 s with the 1 ms zero-order hold, this flies

- ``slow``: the slow control alone (the reference);
- ``q2=0``: the composite output control with the q2 = 0 compensator (`jflex.fast_design`);
- ``multi-model``: the composite output control with `jflex.multi_model_design` over q2 in {-60, -30, 0, 30, 60}
  deg (rho 1e-2, its own stabilising start);
- ``scheduled``: the composite output control with `jflex.ScheduledGain` of `jflex.gain_schedule` over n values
  of q2 on [-pi, pi] (warm-started from the q2 = 0 compensator; rho 1e-2, the pole bound 1000, each start the
  neighbour's gain nudged inside the constraints (``nudge=True``), each element kept on its neighbour's branch
  (``carry_branch=True``), and ``refine`` levels of midpoints inserted
  where the interpolant does not keep half the margin), interpolated at the measured q2 at every sample;
- ``scheduled LQR``: the composite full-state control with the schedule's full-state LQR gains K*(q2).

For each it reports the largest spectral radius of the sampled-data loop linearised at rest along the path
(`jflex.linearised_loop` at PATH_POINTS configurations; < 1: stable there), the elastic energy ratio, the tip's
residual RMS after the manoeuvre and the joint RMS error (`jflex.simulation_metrics`); and, for the scheduled
compensator, the frozen fast loop A~ - B~ G(q2) C~ with the interpolated gain on a FINE_STEP_DEG grid along each
manoeuvre's q2 range. Writes fly_schedule.csv,
fly_schedule.md and fly_schedule.png into ``--docs``, and the schedule (schedule.npz) into ``--out``.
"""

from __future__ import annotations

import argparse
import inspect
import io
import os
import time

os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false")

import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

import jflex  # noqa: E402
from jflex.batch import atomic_write  # noqa: E402
from jflex.report import write_csv  # noqa: E402

STRUCTURE = jflex.CompensatorStructure((1, 3))
RHO = 1e-2  # the simulations' compensator weight (jflex.control.SIMULATION_COMPENSATOR)
PATH_POINTS = 13
FINE_STEP_DEG = 0.25
SCENARIOS = {
    "paper (-90 -> 0 deg)": jflex.Scenario.paper(),
    "folded (-150 -> +150 deg)": jflex.Scenario((0.0, np.deg2rad(-150.0)), (0.0, np.deg2rad(150.0)), 4.0),
}


def _parse_options(items):
    out = {}
    for item in items:
        key, _, value = item.partition("=")
        try:
            out[key] = float(value) if value.lower() not in ("true", "false") else value.lower() == "true"
        except ValueError:
            out[key] = value
    return out


def design_schedule(params, grid, start, extra):
    """`jflex.gain_schedule` over ``grid`` from ``start``, with the options this jflex's version takes."""
    parameters = inspect.signature(jflex.gain_schedule).parameters
    options = {"rho": RHO}
    if "max_pole_magnitude" in parameters:
        options["max_pole_magnitude"] = 1000.0
    options.update(extra)
    for key in ("refine", "nudge", "carry_branch"):
        if key in options and key not in parameters:
            options.pop(key)
    if "start" in parameters:
        options["start"] = start
    t0 = time.perf_counter()
    schedule = jflex.gain_schedule(params, grid, **options)
    options.pop("start", None)
    return schedule, options, time.perf_counter() - t0


def _schedule_gain(say, q2, gains, structure):
    """`jflex.ScheduledGain` from arrays, periodic where the grid covers the circle; where its gains at -pi and pi
    differ (two branches meet there), not periodic, and said so."""
    try:
        return jflex.ScheduledGain(q2_grid=q2, gains=gains, structure=structure)
    except ValueError as error:
        say(f"not periodic ({error})")
        return jflex.ScheduledGain(q2_grid=q2, gains=gains, structure=structure, periodic=False)


def frozen_check(params, gain):
    """(q2 in deg, spectral abscissa of the frozen fast loop A~ - B~ G(q2) C~) at the nodes and midway between them."""
    q = np.asarray(gain.q2)
    between = np.sort(np.concatenate([q, 0.5 * (q[1:] + q[:-1])]))
    abscissa = [float(np.max(np.linalg.eigvals(np.asarray(gain.at(x).closed_loop(jflex.fast_subsystem(params, x)))).real))
                for x in between]
    return np.degrees(between), np.asarray(abscissa)


def fine_check(params, gain, q2_from_deg, q2_to_deg):
    """(q2 in deg, spectral abscissa of the frozen fast loop with ``gain.at(q2)``) every FINE_STEP_DEG on a range."""
    lo, hi = sorted((q2_from_deg, q2_to_deg))
    where = np.arange(lo, hi + 1e-9, FINE_STEP_DEG)
    abscissa = [float(np.max(np.linalg.eigvals(np.asarray(
        gain.at(np.deg2rad(x)).closed_loop(jflex.fast_subsystem(params, np.deg2rad(x))))).real)) for x in where]
    return where, np.asarray(abscissa)


def path_radius(params, scenario, gain):
    """(largest sampled-loop spectral radius along the path, the q2 where it is, all of them)."""
    radii, q2s = [], []
    for s in np.linspace(0.0, 1.0, PATH_POINTS):
        q = np.asarray(scenario.q_start) + s * (np.asarray(scenario.q_end) - np.asarray(scenario.q_start))
        at_rest = jflex.Scenario(q, q, 1.0, t_final=2.0)
        controllers = at_rest.controllers(params, {} if gain is None else gain)
        name = "slow" if gain is None else [k for k in controllers if k != "slow"][0]
        loop = jflex.linearised_loop(params, controllers[name], theta=np.concatenate([q, np.zeros(4)]))
        radii.append(loop.sampled_spectral_radius)
        q2s.append(q[1])
    radii = np.asarray(radii)
    return float(radii.max()), float(np.degrees(q2s[int(np.argmax(radii))])), radii


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="results/fly_schedule")
    ap.add_argument("--docs", default="docs")
    ap.add_argument("--n", type=int, default=25, help="schedule grid points on [-pi, pi]")
    ap.add_argument("--refine", type=int, default=3, help="gain_schedule(refine=): levels of midpoint refinement")
    ap.add_argument("--no-nudge", action="store_true", help="gain_schedule(nudge=False): the old starts")
    ap.add_argument("--no-carry", action="store_true", help="gain_schedule(carry_branch=False): the face's points")
    ap.add_argument("--schedule", help="a schedule.npz of an earlier run (q2, G, K_full, converged)")
    ap.add_argument("--schedule-option", action="append", default=[], help="key=value for jflex.gain_schedule")
    args = ap.parse_args(argv)
    os.makedirs(args.out, exist_ok=True)
    os.makedirs(args.docs, exist_ok=True)
    params = jflex.ArmParams.paper_mu()
    log = []

    def say(line):
        print(line, flush=True)
        log.append(line)

    t0 = time.perf_counter()
    nominal = jflex.fast_design(jflex.fast_subsystem(params, 0.0))
    say(f"q2 = 0 designs (jflex.fast_design): {time.perf_counter() - t0:.0f} s")
    t0 = time.perf_counter()
    multi = jflex.multi_model_design(params, np.deg2rad([-60.0, -30.0, 0.0, 30.0, 60.0]), None, structure=STRUCTURE,
                                     rho=RHO)
    say(f"multi-model design: converged {multi.converged}, stable on the 361-point q2 grid "
        f"{multi.stats['stable_on_check_grid']}, {time.perf_counter() - t0:.0f} s")

    if args.schedule:
        data = np.load(args.schedule)
        q2, G, K_full, converged = data["q2"], data["G"], data["K_full"], data["converged"]
        source = f"loaded from {args.schedule} ({str(data['source'])})"
    else:
        grid = np.linspace(-np.pi, np.pi, args.n)
        extra = {"refine": args.refine, "nudge": not args.no_nudge, "carry_branch": not args.no_carry,
                 **_parse_options(args.schedule_option)}
        schedule, options, seconds = design_schedule(params, grid, nominal["compensator"], extra)
        q2, G, converged = np.asarray(schedule.q2), np.asarray(schedule.G), np.asarray(schedule.converged, bool)
        K_full = np.stack([np.asarray(schedule.stats[i]["K_full"]) for i in range(schedule.batch_size)])
        source = (f"jflex.gain_schedule(paper_mu, {args.n} q2 on [-pi, pi], warm start: the q2 = 0 compensator, "
                  f"{options}), {q2.size} elements, {seconds:.0f} s")
        starts = [schedule.stats[i]["start"] for i in range(schedule.batch_size)]
        say("starts: " + ", ".join(f"{k} {starts.count(k)}" for k in sorted(set(starts))))
        cont = jflex.batch.continuity_of(schedule)
        say(f"continuity: {int(cont.switch.sum())} branch switches, {int(cont.interpolable.sum())} of "
            f"{cont.jump.size} intervals interpolable; not interpolable at q2 (deg) "
            f"{[(round(float(np.degrees(a)), 2), round(float(np.degrees(b)), 2)) for a, b in zip(cont.q2_left[~cont.interpolable], cont.q2_right[~cont.interpolable])]}")
        with atomic_write(os.path.join(args.out, "schedule.npz"), "wb") as f:
            np.savez(f, q2=q2, G=G, K_full=K_full, converged=converged, source=source)
        say("\n".join(schedule.messages()))
    say(f"schedule: {source}; {int(converged.sum())} of {q2.size} elements certified (converged)")
    finite = np.all(np.isfinite(G.reshape(q2.size, -1)), axis=1)
    if not finite.all():
        say(f"elements without a gain (dropped): q2 = {np.round(np.degrees(q2[~finite]), 1).tolist()} deg")
    scheduled = _schedule_gain(say, q2[finite], G[finite], STRUCTURE)
    scheduled_lqr = _schedule_gain(say, q2, K_full, None)
    say(f"scheduled compensator periodic across +-pi: {scheduled.periodic}")
    where, abscissa = frozen_check(params, scheduled)
    bad = abscissa >= 0
    say(f"frozen fast loop of the scheduled compensator at the nodes and midpoints: unstable at {int(bad.sum())} of "
        f"{abscissa.size} (q2 = {np.round(where[bad], 1).tolist()} deg; abscissa up to {abscissa.max():.4g})")
    t0 = time.perf_counter()
    switched, report = jflex.switch_where_unstable(params, scheduled)
    say(f"jflex.switch_where_unstable: {sum(r['switch_at'] is not None for r in report)} of {len(report)} intervals "
        f"switch instead of interpolating ({time.perf_counter() - t0:.0f} s):")
    for r in report:
        if r["switch_at"] is not None:
            say(f"  {np.degrees(r['q2_from']):+.2f}..{np.degrees(r['q2_to']):+.2f} deg at {np.degrees(r['switch_at']):+.3f}: "
                f"largest abscissa on its samples {r['worst_abscissa']:.3g} (interpolated {r['interpolated_abscissa']:.3g})")
    for scenario_name, scenario in SCENARIOS.items():
        for label, gain in (("scheduled compensator", scheduled), ("switched compensator", switched)):
            where, abscissa = fine_check(params, gain, *np.degrees([float(scenario.q_start[1]), float(scenario.q_end[1])]))
            bad = abscissa >= 0
            say(f"{scenario_name}: frozen fast loop of the {label} every {FINE_STEP_DEG} deg: stable at "
                f"{int((~bad).sum())} of {abscissa.size}, abscissa at most {abscissa.max():.4g} "
                f"(at {where[np.argmax(abscissa)]:+.2f} deg)"
                + (f"; unstable at q2 = {np.round(where[bad], 2).tolist()[:20]} deg" if bad.any() else ""))
    gains = {"slow": None, "q2=0": nominal["compensator"], "multi-model": jflex.fast_gain(multi),
             "scheduled": scheduled, "scheduled, switched": switched, "scheduled LQR": scheduled_lqr}

    rows, runs = [], {}
    for scenario_name, scenario in SCENARIOS.items():
        for name, gain in gains.items():
            controllers = scenario.controllers(params, gain if gain is not None else {})
            ctrl = controllers["slow" if gain is None else [k for k in controllers if k != "slow"][0]]
            t0 = time.perf_counter()
            run = jflex.simulate(params, ctrl, t_final=scenario.t_final)
            m = jflex.simulation_metrics(run, manoeuvre_time=float(scenario.T))
            radius, where, radii = path_radius(params, scenario, gain)
            runs[scenario_name, name] = (run, radii)
            row = {"manoeuvre": scenario_name, "controller": name,
                   "path_sampled_radius_max": radius, "at_q2_deg": where, "path_stable": bool(radius < 1.0),
                   "elastic_energy_ratio": m["elastic_energy_ratio"], "tip_y_residual_rms_m": m["tip_y_residual_rms"],
                   "joint_rms_error_deg_q1": float(m["joint_rms_error_deg"][0]),
                   "joint_rms_error_deg_q2": float(m["joint_rms_error_deg"][1]), "simulation_success": m["success"]}
            rows.append(row)
            say(f"{scenario_name:26s} {name:14s} radius {radius:.6f} at {where:+.0f} deg, energy ratio "
                f"{row['elastic_energy_ratio']:.3g}, tip residual {row['tip_y_residual_rms_m']:.3g} m, joint RMS "
                f"({row['joint_rms_error_deg_q1']:.3g}, {row['joint_rms_error_deg_q2']:.3g}) deg, success "
                f"{row['simulation_success']} ({time.perf_counter() - t0:.0f} s)")

    write_csv(os.path.join(args.docs, "fly_schedule.csv"), rows)
    _figure(os.path.join(args.docs, "fly_schedule.png"), runs)
    lines = ["| manoeuvre | controller | max sampled-loop radius along the path (at q2) | elastic energy ratio | "
             "tip residual RMS (m) | joint RMS error (deg) | run finite |", "|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['manoeuvre']} | {r['controller']} | {r['path_sampled_radius_max']:.6f} "
                     f"({r['at_q2_deg']:+.0f} deg){'' if r['path_stable'] else ' UNSTABLE'} | "
                     f"{r['elastic_energy_ratio']:.3g} | {r['tip_y_residual_rms_m']:.3g} | "
                     f"{r['joint_rms_error_deg_q1']:.3g}, {r['joint_rms_error_deg_q2']:.3g} | "
                     f"{r['simulation_success']} |")
    with atomic_write(os.path.join(args.out, "fly_schedule_table.md")) as f:
        f.write("\n".join(lines) + "\n\n" + "\n".join(log) + "\n")
    print("\n".join(lines))


def _figure(path, runs):
    names = sorted({k[0] for k in runs}, key=list(SCENARIOS).index)
    fig, axes = plt.subplots(2, len(names), figsize=(6 * len(names), 7), squeeze=False)
    for j, scenario_name in enumerate(names):
        for (s, name), (run, radii) in runs.items():
            if s != scenario_name:
                continue
            ts, tip, rigid = np.asarray(run.ts), np.asarray(run.tip), np.asarray(run.rigid_tip)
            axes[0, j].plot(ts, tip[:, 1] - rigid[:, 1], label=name, lw=0.8)
            scenario = SCENARIOS[scenario_name]
            q2 = np.degrees(np.linspace(float(scenario.q_start[1]), float(scenario.q_end[1]), PATH_POINTS))
            axes[1, j].plot(q2, radii, marker="o", ms=3, label=name)
        axes[0, j].set(title=scenario_name, xlabel="t (s)", ylabel="elastic tip deflection in y (m)")
        axes[0, j].set_ylim(-0.01, 0.01)
        axes[1, j].axhline(1.0, color="k", lw=0.5)
        axes[1, j].set(xlabel="q2 of the path (deg)", ylabel="sampled-loop spectral radius at rest")
        axes[1, j].set_ylim(0.99, 1.01)
        axes[0, j].legend(fontsize=7)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=120)
    plt.close(fig)
    with atomic_write(path, "wb") as f:
        f.write(buf.getvalue())


if __name__ == "__main__":
    main()
