"""The ``tuning`` section of report.json: the fast gains tuned through the simulation (`jflex.tune`).

`tuning_section` tunes the LTR compensator's G = [N P_w] (the start: the
``composite_output`` controller of `jflex reproduce`'s simulation section) on
both arms, on the paper's manoeuvre plus a faster one, and checks the result on
held-out manoeuvres (other start angles and durations, a heavier payload)
that the optimiser never sees. Every reported tip number is recomputed with
`jflex.simulate`'s default solver (adaptive Merson, rtol 1e-9) and
`jflex.simulation_metrics` (the report's definitions), not with the fixed-step
simulation inside the cost; both are written so that they can be compared.

`scipy_reference` is the alternative a researcher would try first: the same
objective minimised by ``scipy.optimize.minimize`` (L-BFGS-B) with
finite-difference gradients over a scipy-integrated loop (``solve_ivp`` per
control interval), timed in the same run as jflex's tuning to the same cost.
"""

from __future__ import annotations

import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from ..control import paper_controllers
from ..model import ArmParams, arm_model, rigid_tip_position
from ..model import paper as _paper
from ..sim import simulate, simulation_metrics
from ..tuning import (
    CostSettings,
    Scenario,
    objective_value_and_grad,
    tune,
    tuning_problem,
)
from ._io import save_figure

#: The iteration budgets of `tuning_section` (L-BFGS iterations), full and quick.
ITERATIONS = {"paper_mu": 10, "stated": 10}
QUICK_ITERATIONS = {"paper_mu": 3, "stated": 2}
#: Duration of the faster tuning manoeuvre (the simulation section's fast manoeuvre), s.
FAST_T = 1.0


def training_scenarios(t_final: float = 8.0) -> list[Scenario]:
    """The tuning manoeuvres: the paper's (T = 4 s) and the same motion in T = 1 s, both run to t_final."""
    return [Scenario.paper(t_final), Scenario(_paper.MANOEUVRE_Q0, _paper.MANOEUVRE_QF, FAST_T, t_final)]


def held_out_scenarios(params: ArmParams, t_final: float = 8.0) -> dict[str, Scenario]:
    """Manoeuvres the tuning never sees, by name: other start and end angles, other durations, a heavier payload."""
    return {
        "other_angles_T4": Scenario((0.5, -1.2), (-0.3, 0.4), 4.0, t_final),
        "paper_angles_T2": Scenario(_paper.MANOEUVRE_Q0, _paper.MANOEUVRE_QF, 2.0, t_final),
        "other_angles_T1.5": Scenario((-0.4, 0.3), (0.4, -1.0), 1.5, t_final),
        "payload_0.3kg_paper": Scenario.paper(t_final, params=params.replace(payload_mass=0.3)),
    }


def _progress_bar(enabled, total, desc):
    if not enabled:
        return None
    try:
        from tqdm.auto import tqdm
    except ImportError:  # pragma: no cover
        return None
    return tqdm(total=total, desc=desc)


def reference_metrics(params: ArmParams, controller, scenario: Scenario) -> dict:
    """`jflex.simulation_metrics` of the scenario under the controller, default (adaptive Merson) solver."""
    arm = params if scenario.params is None else scenario.params
    model = arm_model(arm)
    ctrl = _with_reference(controller, scenario)
    result = simulate(model, ctrl, t_final=scenario.t_final)
    metrics = simulation_metrics(result, manoeuvre_time=float(scenario.T),
                                 target=np.asarray(rigid_tip_position(model, scenario.q_end)))
    return {
        "tip_y_residual_rms": metrics["tip_y_residual_rms"],
        "tip_y_elastic_rms": metrics["tip_y_elastic_rms"],
        "elastic_energy_ratio": metrics["elastic_energy_ratio"],
        "tip_y_peak_after_T": metrics["tip_y_peak_after_T"],
        "max_torque": metrics["max_torque"].tolist(),
        "solver_success": metrics["success"],
    }, result


def _with_reference(controller, scenario):
    import dataclasses

    slow = dataclasses.replace(controller.slow, reference=scenario.reference())
    return dataclasses.replace(controller, slow=slow)


def _gains(controller) -> dict:
    fast = controller.fast
    if fast.is_compensator:
        return {"N": np.asarray(fast.N).tolist(), "P_w": np.asarray(fast.P_w).tolist()}
    return {"K_f": np.asarray(fast.K).tolist()}


def tune_arm(params: ArmParams, controller0, train, held_out: dict, iterations: int, progress: bool, label: str,
             keep_runs: bool = False, optimiser: str = "lbfgs"):
    """Tune on one arm and recompute every tip number with the reference solver.

    Returns:
        (entry, runs, result): the report entry, with ``keep_runs`` the reference
        runs {(scenario name, "before" | "after"): SimulationResult} for figures,
        and the `jflex.TuningResult`.
    """
    bar = _progress_bar(progress, iterations, f"tuning ({label})")
    times = []
    t0 = time.perf_counter()

    def callback(i, F, g):
        times.append(time.perf_counter() - t0)
        if bar is not None:
            bar.update(1)
            bar.set_postfix(F=f"{F:.4g}", grad=f"{g:.2g}")

    result = tune(params, controller0, train, held_out=list(held_out.values()), iterations=iterations,
                  callback=callback, optimiser=optimiser)
    wall = time.perf_counter() - t0
    if bar is not None:
        bar.close()
    names = {"paper_manoeuvre": train[0], **{f"train_T{float(s.T):g}": s for s in train[1:]}}
    entry = {
        "scenarios": {name: s.describe() for name, s in names.items()},
        "held_out_scenarios": {name: s.describe() for name, s in held_out.items()},
        "cost_before": np.asarray(result.cost_before).tolist(),
        "cost_after": np.asarray(result.cost_after).tolist(),
        "held_out_cost_before": dict(zip(held_out, np.asarray(result.held_out_before).tolist(), strict=True)),
        "held_out_cost_after": dict(zip(held_out, np.asarray(result.held_out_after).tolist(), strict=True)),
        "converged": result.converged,
        "message": result.message,
        "iterations": result.iterations,
        "evaluations": result.evaluations,
        "objective_history": np.asarray(result.objective_history).tolist(),
        "iteration_wall_times_s": times,
        "grad_norm": result.grad_norm,
        "stability_before_per_s": np.asarray(result.stability_before).tolist(),
        "stability_after_per_s": np.asarray(result.stability_after).tolist(),
        "stable_after": bool(result.stable),
        "tuned_gains": _gains(result.controller),
        "start_gains": _gains(result.controller0),
        "relative_change_max": float(np.max(np.abs(np.asarray(result.delta)))),
        "wall_time_s": wall,
    }
    runs = {}
    reference = {}
    for name, s in {**names, **held_out}.items():
        reference[name] = {}
        for when, ctrl in (("before", result.controller0), ("after", result.controller)):
            metrics, run = reference_metrics(params, ctrl, s)
            reference[name][when] = metrics
            if keep_runs:
                runs[(name, when)] = run
    entry["reference_solver"] = reference
    paper = reference["paper_manoeuvre"]
    entry["tip_y_residual_rms_before"] = paper["before"]["tip_y_residual_rms"]
    entry["tip_y_residual_rms_after"] = paper["after"]["tip_y_residual_rms"]
    entry["held_out"] = {name: {"tip_y_residual_rms_before": reference[name]["before"]["tip_y_residual_rms"],
                                "tip_y_residual_rms_after": reference[name]["after"]["tip_y_residual_rms"],
                                "tip_y_elastic_rms_before": reference[name]["before"]["tip_y_elastic_rms"],
                                "tip_y_elastic_rms_after": reference[name]["after"]["tip_y_elastic_rms"]}
                         for name in held_out}
    # the fixed-step cost against the reference solver, on the paper's manoeuvre (the tip_error objective)
    entry["fixed_step_vs_adaptive_tip_rms"] = {
        "fixed_step_before": float(np.sqrt(result.cost_before[0])),
        "adaptive_before": paper["before"]["tip_y_residual_rms"],
        "fixed_step_after": float(np.sqrt(result.cost_after[0])),
        "adaptive_after": paper["after"]["tip_y_residual_rms"],
    }
    return entry, runs, result


# --------------------------------------------------------------------------- scipy reference


def scipy_loop_simulation(params: ArmParams, controller, scenario: Scenario, dt=_paper.CONTROL_PERIOD,
                          rtol: float = 1e-9, atol: float = 1e-11):
    """The sampled-data loop integrated by ``scipy.integrate.solve_ivp`` (RK45), one call per control interval.

    The right-hand side and the controller's sample are jflex's own, jitted (as in
    benchmarks/bench_simulate.py); only the integration is scipy's.

    Returns:
        (ts, theta, theta_dot, u_f) numpy arrays at the sampling instants.
    """
    import scipy.integrate

    from ..model import N_COORDINATES, N_JOINTS, accelerations, tip_position

    model = arm_model(params if scenario.params is None else scenario.params)
    ctrl = _with_reference(controller, scenario)
    law = ctrl.discretise(model, dt)
    n = N_COORDINATES
    rhs = jax.jit(lambda y, u: jnp.concatenate([y[n:], accelerations(model, y[:n], y[n:], u)]))
    sample = jax.jit(lambda t, y, w: law.sample(model, t, y[:n], y[n:], w))
    y = np.concatenate([np.asarray(scenario.q_start), np.zeros(4), np.zeros(n)])
    w = law.init_state(model)
    steps = round(scenario.t_final / dt)
    ys, ufs = [y], []
    for k in range(steps):
        t = k * dt
        sig, w = sample(jnp.asarray(t), jnp.asarray(y), w)
        u = sig.u
        ufs.append(np.asarray(sig.u_f))
        sol = scipy.integrate.solve_ivp(lambda _t, yy, u=u: np.asarray(rhs(jnp.asarray(yy), u)), (t, t + dt), y,
                                        method="RK45", rtol=rtol, atol=atol)
        y = sol.y[:, -1]
        ys.append(y)
    ys = np.asarray(ys)
    ts = np.arange(steps + 1) * dt
    tips = np.asarray(jax.vmap(lambda th: tip_position(model, th))(jnp.asarray(ys[:, :n])))
    rigid = np.asarray(jax.vmap(lambda th: tip_position(model, th.at[N_JOINTS:].set(0.0)))(jnp.asarray(ys[:, :n])))
    return ts, ys, np.asarray(ufs), tips, rigid, model


def scipy_objective(params: ArmParams, controller0, scenarios, settings: CostSettings):
    """F(delta) of `jflex.tune` with the simulation part over `scipy_loop_simulation` (numpy in, float out).

    The cost J_s is the tip_error objective (the only one implemented here) with
    the torque term; the stability penalty is jflex's (jitted linearisation: it is
    not the expensive part and has no scipy counterpart).
    """
    if settings.objective != "tip_error":
        raise ValueError("the scipy reference implements the tip_error objective only")
    problem = tuning_problem(params, controller0, scenarios, settings)
    gain0 = np.asarray(controller0.fast.gain)
    from ..tuning import path_decay_rates

    rates = jax.jit(lambda p, c, qs, qe: jnp.max(path_decay_rates(p, c, qs, qe, settings)))

    def F(x):
        ctrl = problem.controller(jnp.asarray(x.reshape(gain0.shape)))
        logs, penalty = [], 0.0
        for s in scenarios:
            arm = params if s.params is None else s.params
            ts, _, u_f, tips, _, model = scipy_loop_simulation(arm, ctrl, s, settings.dt_control)
            after = ts >= float(s.T) - 1e-12
            target = float(rigid_tip_position(model, s.q_end)[1])
            J = np.mean((tips[after, 1] - target) ** 2) + settings.torque_weight * np.mean(np.sum(u_f**2, axis=1))
            logs.append(np.log(J))
            worst = float(rates(arm, ctrl, s.q_start, s.q_end))
            penalty += settings.stability_weight * max(worst + settings.stability_margin, 0.0) ** 2
        return float(np.mean(logs) + penalty)

    return F


def scipy_reference(params: ArmParams, controller0, scenarios, *, scipy_iterations: int = 0,
                    jflex_iterations: int = 10, fd_step: float = 1e-6, settings: CostSettings | None = None,
                    optimiser: str = "lbfgs") -> dict:
    """jflex's tuning against scipy L-BFGS-B with finite differences over the scipy loop, to the same cost.

    Both minimise the same F from delta = 0. jflex runs `jflex.tune` with ``optimiser`` for
    ``jflex_iterations``. scipy: one evaluation of F over the scipy loop is timed
    in the same run; with ``scipy_iterations`` > 0, scipy L-BFGS-B (forward
    differences, step ``fd_step`` in delta: the default 1e-8 drowns in the
    adaptive solver's noise) also runs that many iterations and jflex's time to
    scipy's final F is measured. With ``scipy_iterations`` = 0 (the default: on
    2 shared cores one scipy iteration of the 24-parameter problem takes tens of
    minutes) scipy's time to jflex's final F is *estimated* as
    (jflex's F-and-gradient evaluations) x (parameters + 1) x (one scipy
    evaluation): for ``optimiser="lbfgs"`` L-BFGS-B with exact finite differences would
    follow the same path, and noise in the differences can only make it slower; for Adam the
    estimate assumes scipy needs as many evaluations as Adam did.

    Returns:
        dict with both sides' F, wall times (jflex's compile apart), evaluations,
        the time ratio and whether it is measured or estimated.
    """
    settings = CostSettings() if settings is None else settings
    F = scipy_objective(params, controller0, scenarios, settings)
    n = int(np.size(controller0.fast.gain))
    t0 = time.perf_counter()
    F0 = F(np.zeros(n))
    one_scipy_eval = time.perf_counter() - t0
    scipy_out = {"method": "L-BFGS-B, 2-point finite differences", "fd_step": fd_step,
                 "integrator": "solve_ivp RK45 per 1 ms interval, rtol 1e-9, atol 1e-11",
                 "one_evaluation_s": one_scipy_eval, "F_start": float(F0)}
    scipy_F = None
    if scipy_iterations > 0:
        import scipy.optimize

        evals = [0]

        def counted(x):
            evals[0] += 1
            return F(x)

        t0 = time.perf_counter()
        res = scipy.optimize.minimize(counted, np.zeros(n), method="L-BFGS-B", jac="2-point",
                                      options={"maxiter": scipy_iterations, "eps": fd_step})
        scipy_F = float(res.fun)
        scipy_out.update(iterations=int(res.nit), evaluations=evals[0], F_final=scipy_F,
                         wall_time_s=time.perf_counter() - t0, message=str(res.message))

    problem = tuning_problem(params, controller0, scenarios, settings)
    t0 = time.perf_counter()
    jax.block_until_ready(objective_value_and_grad(problem, jnp.zeros_like(controller0.fast.gain)))
    compile_and_first = time.perf_counter() - t0
    t0 = time.perf_counter()
    jax.block_until_ready(objective_value_and_grad(problem, jnp.zeros_like(controller0.fast.gain)))
    one_gradient = time.perf_counter() - t0
    history = []
    t0 = time.perf_counter()

    def callback(i, Fi, g):
        history.append((time.perf_counter() - t0, Fi))

    result = tune(params, controller0, scenarios, iterations=jflex_iterations, callback=callback,
                  optimiser=optimiser, objective=settings.objective, torque_weight=settings.torque_weight,
                  dt_control=settings.dt_control, stability_margin=settings.stability_margin,
                  stability_weight=settings.stability_weight, path_points=settings.path_points)
    jflex_wall = time.perf_counter() - t0 + one_gradient  # the start's F and gradient included
    out = {
        "problem": {"scenarios": [s.describe() for s in scenarios], "parameters": n, "objective": settings.objective},
        "F_start": float(F0),
        "scipy": scipy_out,
        "jflex": {"method": f"optax {optimiser} (jflex.tune), gradients through diffrax", "F_history": [Fi for _, Fi in history],
                  "F_final": float(np.nanmin(np.asarray(result.objective_history))), "one_gradient_s": one_gradient,
                  "compile_and_first_gradient_s": compile_and_first, "wall_time_s": jflex_wall,
                  "evaluations": result.evaluations},
    }
    if scipy_F is not None:
        reached = [t for t, Fi in history if Fi <= scipy_F]
        jflex_time = (reached[0] + one_gradient) if reached else None
        out["to_same_F"] = "measured: jflex's time to scipy's final F"
        out["jflex"]["time_to_same_F_s"] = jflex_time
        out["scipy"]["time_to_same_F_s"] = scipy_out["wall_time_s"]
    else:
        out["to_same_F"] = ("estimated: scipy's time to jflex's final F = jflex's evaluations x (parameters + 1) x "
                            "one scipy evaluation (timed in this run)")
        out["jflex"]["time_to_same_F_s"] = jflex_wall
        out["scipy"]["time_to_same_F_s"] = result.evaluations * (n + 1) * one_scipy_eval
    jt, st = out["jflex"]["time_to_same_F_s"], out["scipy"]["time_to_same_F_s"]
    out["time_ratio_to_same_F"] = st / jt if jt else None
    out["time_ratio_to_same_F_with_compile"] = st / (jt + compile_and_first - one_gradient) if jt else None
    return out


# --------------------------------------------------------------------------- the section


def tuning_section(out_dir: str | None, quick: bool = False, progress: bool = True, designs=None,
                   scipy: bool = False, optimiser: str = "lbfgs", iterations: dict | None = None) -> dict:
    """Tune the LTR design on both arms, check it on held-out manoeuvres, write the figures.

    Arguments:
        out_dir: where to write the figures (None: none).
        quick: a smoke run (t_final 5 s, two held-out manoeuvres, a few iterations).
        progress: tqdm progress bars.
        designs: the simulation section's fast designs (`jflex.report.default_designs`);
            default computed here.
        scipy: also run `scipy_reference` (minutes; needs scipy).
        optimiser: `jflex.tune`'s optimiser ("lbfgs" or "adam").
        iterations: {arm: budget} (default `ITERATIONS`, `QUICK_ITERATIONS` when quick).

    Returns:
        The ``tuning`` dict: per arm ``tip_y_residual_rms_before``/``_after`` (paper's
        manoeuvre, reference solver), ``held_out`` (the same per held-out
        manoeuvre), the costs, the tuned gains and the optimiser's record.
    """
    from ._sim_report import default_designs

    t_start = time.perf_counter()
    t_final = 5.0 if quick else 8.0
    if designs is None:
        designs = default_designs(quick=quick)
    budgets = iterations or (QUICK_ITERATIONS if quick else ITERATIONS)
    section: dict = {
        "start": "LTR compensator (the simulation section's composite_output, model design)",
        "objective": "tip_error: mean over [T, t_final] of (tip y - target y)^2; F = mean log J_s + "
                     "1e4 * (violation of log|z|/h <= -0.01 1/s along each path)^2",
        "optimiser": ("optax L-BFGS (zoom line search)" if optimiser == "lbfgs" else "optax Adam, step 0.02")
        + ", delta relative to the start's gains",
        "simulation_in_cost": "Merson, one fixed step per 1 ms interval (diffrax ConstantStepSize)",
        "reference_solver": "jflex.simulate default: adaptive Merson, rtol 1e-9, atol 1e-11",
        "t_final": t_final,
        "quick": quick,
    }
    runs_all = {}
    for arm, params in (("paper_mu", ArmParams.paper_mu()), ("stated", ArmParams())):
        controller0 = paper_controllers(params, design=designs["model"])["composite_output"]
        held = held_out_scenarios(params, t_final)
        if quick:
            held = {k: held[k] for k in ("paper_angles_T2", "payload_0.3kg_paper")}
        train = training_scenarios(t_final)
        entry, runs, _ = tune_arm(params, controller0, train, held, budgets[arm], progress, arm,
                                  keep_runs=out_dir is not None, optimiser=optimiser)
        entry["mu"] = float(jnp.asarray(_mu(params)))
        section[arm] = entry
        runs_all[arm] = runs
    if scipy:
        params = ArmParams.paper_mu()
        controller0 = paper_controllers(params, design=designs["model"])["composite_output"]
        short = [Scenario(_paper.MANOEUVRE_Q0, _paper.MANOEUVRE_QF, 0.5, 1.0)]
        section["scipy_reference"] = scipy_reference(params, controller0, short, jflex_iterations=5,
                                                     optimiser=optimiser)
    # the identification section of the other half of the issue goes beside this one (report.json "identification")
    if out_dir is not None:
        section["figures"] = write_tuning_figures(out_dir, section, runs_all)
    section["wall_time_s"] = time.perf_counter() - t_start
    return section


def _mu(params):
    from ..model import two_time_scale

    return two_time_scale(arm_model(params), 0.0).mu


# --------------------------------------------------------------------------- figures and markdown


def write_tuning_figures(out_dir: str, section: dict, runs: dict) -> list[str]:
    """Tip y before/after on the paper's manoeuvre (both arms), held-out bars, objective histories."""
    from ._sim_report import _plt

    plt = _plt()
    os.makedirs(out_dir, exist_ok=True)
    written = []
    for arm, arm_runs in runs.items():
        if ("paper_manoeuvre", "before") not in arm_runs:
            continue
        fig, axes = plt.subplots(2, 1, figsize=(7, 6))
        T = _paper.MANOEUVRE_T
        for when, style in (("before", "-"), ("after", "--")):
            r = arm_runs[("paper_manoeuvre", when)]
            ts = np.asarray(r.ts)
            target = float(rigid_tip_position(r.model, jnp.asarray(_paper.MANOEUVRE_QF))[1])
            err = np.asarray(r.tip)[:, 1] - target
            label = f"{'LTR start' if when == 'before' else 'tuned'}"
            axes[0].plot(ts, err, style, lw=1, label=label)
            keep = ts >= T
            axes[1].semilogy(ts[keep], np.abs(err[keep]) + 1e-16, style, lw=0.8, label=label)
        axes[0].set_ylabel("tip y - target (m)")
        axes[1].set_ylabel(f"|tip y - target|, t >= {T:g} s")
        axes[0].set_title(f"{arm} arm, paper's manoeuvre: before and after tuning")
        for ax in axes:
            ax.set_xlabel("time (s)")
            ax.grid(alpha=0.3)
            ax.legend(loc="best")
        written.append(save_figure(fig, os.path.join(out_dir, f"fig_tuning_tip_{arm}.png")))
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for ax, arm in zip(axes, ("paper_mu", "stated"), strict=True):
        entry = section.get(arm)
        if entry is None:
            continue
        names = ["paper_manoeuvre"] + list(entry["held_out"])
        before = [entry["reference_solver"][n]["before"]["tip_y_residual_rms"] for n in names]
        after = [entry["reference_solver"][n]["after"]["tip_y_residual_rms"] for n in names]
        x = np.arange(len(names))
        ax.bar(x - 0.2, before, 0.4, label="LTR start")
        ax.bar(x + 0.2, after, 0.4, label="tuned")
        ax.set_xticks(x, [n.replace("_", "\n") for n in names], fontsize=7)
        ax.set_yscale("log")
        ax.set_ylabel("tip y residual RMS after T (m)")
        ax.set_title(f"{arm}: paper's manoeuvre (tuned on) and held-out")
        ax.legend(loc="best")
        ax.grid(alpha=0.3, axis="y")
    written.append(save_figure(fig, os.path.join(out_dir, "fig_tuning_held_out.png")))
    fig, ax = plt.subplots(figsize=(7, 4))
    for arm in ("paper_mu", "stated"):
        if arm in section:
            ax.plot(section[arm]["objective_history"], "o-", label=arm)
    if "scipy_reference" in section:
        ax.plot(section["scipy_reference"]["jflex"]["F_history"], "s-", label="short problem, jflex")
    ax.set_xlabel("iteration")
    ax.set_ylabel("F = mean log J_s + penalty")
    ax.grid(alpha=0.3)
    ax.legend(loc="best")
    written.append(save_figure(fig, os.path.join(out_dir, "fig_tuning_history.png")))
    return written


def _g(x):
    return "-" if x is None else f"{x:.3g}"


def tuning_markdown(section: dict) -> str:
    """The tuning part of report.md."""
    lines = ["## Tuning the fast gains through the simulation (jflex.tune)", ""]
    lines.append(f"Start: {section['start']}. Objective: {section['objective']}. Optimiser: {section['optimiser']}. "
                 f"Cost simulation: {section['simulation_in_cost']}; reported tip numbers: {section['reference_solver']}.")
    lines.append("")
    for arm in ("paper_mu", "stated"):
        entry = section.get(arm)
        if entry is None:
            continue
        record = (f"{entry['message']}; {entry['iterations']} iterations, {entry['evaluations']} evaluations, "
                  f"{entry['wall_time_s']:.0f} s; worst linearised decay rate along the paths "
                  f"{_g(max(entry['stability_before_per_s']))} -> {_g(max(entry['stability_after_per_s']))} 1/s.")
        lines += [f"### {arm} arm (mu = {entry['mu']:.4g})", "", record, "",
                  "| manoeuvre | tip y residual RMS before (m) | after (m) | ratio | elastic tip y RMS before | after |",
                  "|---|---|---|---|---|---|"]
        names = ["paper_manoeuvre"] + [n for n in entry["reference_solver"] if n.startswith("train_")] + list(entry["held_out"])
        for n in names:
            b = entry["reference_solver"][n]["before"]
            a = entry["reference_solver"][n]["after"]
            tag = " (held out)" if n in entry["held_out"] else " (tuned on)"
            lines.append(f"| {n}{tag} | {_g(b['tip_y_residual_rms'])} | {_g(a['tip_y_residual_rms'])} | "
                         f"{_g(a['tip_y_residual_rms'] / b['tip_y_residual_rms'])} | {_g(b['tip_y_elastic_rms'])} | "
                         f"{_g(a['tip_y_elastic_rms'])} |")
        lines.append("")
    ref = section.get("scipy_reference")
    if ref:
        text = (f"Short problem ({ref['problem']['parameters']} parameters, one manoeuvre T = 0.5 s run to 1 s): "
                f"jflex ({ref['jflex'].get('method', 'optax lbfgs')}) took F from {ref['F_start']:.4g} to {ref['jflex']['F_final']:.4g} in "
                f"{ref['jflex']['time_to_same_F_s']:.0f} s ({ref['jflex']['evaluations']} evaluations; compile "
                f"{ref['jflex']['compile_and_first_gradient_s']:.0f} s apart); scipy L-BFGS-B with finite differences "
                f"over a solve_ivp loop: one evaluation {ref['scipy']['one_evaluation_s']:.1f} s, to the same F "
                f"{ref['scipy']['time_to_same_F_s']:.0f} s ({ref['to_same_F']}): {_g(ref['time_ratio_to_same_F'])}x "
                f"({_g(ref['time_ratio_to_same_F_with_compile'])}x with jflex's compile); not like for like: scipy's "
                "adaptive RK45 at rtol 1e-9 against jflex's one fixed Merson step per control interval.")
        lines += ["### Against scipy with finite differences", "", text, ""]
    for fig in section.get("figures", []):
        lines += [f"![{fig}]({fig})", ""]
    return "\n".join(lines)
