"""The result of a compensator design: a pytree with a status (`RESULTS`), statistics and a KKT certificate.

`RESULTS` says how a design ended (like optimistix's RESULTS): a feasible KKT point of the canonical
problem (paper Section 3, eq. 21-23, with the optional pole bound) within the tolerance, or why not.
The solvers and strategies record what they did as data (``events``: (kind, dict) pairs); the prose is
made by `design_message` from the status, the certificate and those events, so the report and the
command line can phrase them without the solver.
"""

from __future__ import annotations

from typing import Any

import equinox as eqx
import numpy as np


class RESULTS(eqx.Enumeration):
    """How a design ended (`CompensatorDesign.result`); ``RESULTS[r]`` is the sentence."""

    successful = "converged: a feasible KKT point within the tolerance, with a confirmed cost"
    not_stationary = "NOT converged: the relative KKT residual is above the tolerance"
    infeasible = "infeasible: the end point violates the spectral constraints"
    untrustworthy_cost = "cost not trustworthy: the independent Lyapunov solves of J disagree"
    no_stabilising_start = "no stabilising controller found: no start could be brought inside the margin"


#: Why one solver run stopped (``stats["runs"][i]["result"]``, `jflex.design.iterative_solve`).
class RUN_RESULTS(eqx.Enumeration):
    successful = "the solver's stopping test was met"
    max_steps_reached = "iteration limit reached"
    trust_region_collapsed = "the trust region collapsed"
    nonfinite = "the objective became non-finite"


class CompensatorDesign(eqx.Module):
    """Result of `design_compensator` (and of `jflex.design.solve`).

    Attributes:
        N, P_w: the compensator gains (p x r, p x m) of eq. (17c).
        G: [N P_w].
        result: a `RESULTS` item (``RESULTS[result]`` in words); ``converged`` is result == successful.
        cost: J(G) of eq. (21) with the paper's X0~ (unshifted, for every formulation),
            checked by an independent Lyapunov solve (see ``cost_check``).
        grad_norm: the relative KKT residual of `kkt_residual`: stationarity
            |G o (grad J + nu grad c)| / J and complementarity nu |c| / J
            (|G o grad J| / J when no constraint is near its bound).
        stationarity: |G o grad J| / J.
        complementarity: sum nu_i |c_i| / J at the multipliers of ``grad_norm``.
        iterations: iterations of all runs.
        wall_time_s: wall-clock time of the call (including compilation).
        converged: whether grad_norm <= tol with a feasible G and a confirmed cost.
        method, formulation, stability_margin, max_pole_magnitude, rho.
        spectral_abscissa: max Re lambda(A_c).
        max_pole: max |lambda(A_c)|.
        multipliers: the KKT multipliers of the active constraints.
        cost_check: the independent check of the cost (two solvers, residuals).
        history: what the strategies recorded (``runs``, ``best_run``, ``polish``, ``active_set``,
            ``continuation``, ``iterates`` ...; see `design_compensator`).
        stats: statistics: ``iterations``, ``runs`` (number of solver runs), ``tol``, ``active`` (the
            constraints the certificate considered).
        events: what was done, as data ((kind, dict) pairs), for `design_message`.
        structure: the problem's `CompensatorStructure` (so that the design alone
            defines the controller, e.g. for `jflex.sweep`).
    """

    N: Any
    P_w: Any
    G: Any
    cost: float
    grad_norm: float
    stationarity: float
    complementarity: float
    iterations: int
    wall_time_s: float
    converged: bool
    method: str
    formulation: str
    stability_margin: float
    max_pole_magnitude: Any
    rho: float
    spectral_abscissa: float
    max_pole: float
    multipliers: dict
    cost_check: dict
    result: RESULTS = eqx.field(default_factory=lambda: RESULTS.successful)
    history: Any = None
    stats: dict = eqx.field(default_factory=dict)
    events: tuple = ()
    structure: Any = eqx.field(static=True, default=None)

    @property
    def message(self) -> str:
        """`design_message` of this design."""
        return design_message(self)


# --------------------------------------------------------------------------- words


def _word_of(formulation):
    return "J of the shifted loop" if formulation == "shifted" else "J"


def _status_text(d: CompensatorDesign) -> list[str]:
    s = d.stats
    parts = []
    if d.result == RESULTS.infeasible:
        parts.append(f"infeasible: spectral abscissa {d.spectral_abscissa:.4g} (margin {d.stability_margin}), "
                     f"max |pole| {d.max_pole:.4g}")
        return parts
    if d.result == RESULTS.untrustworthy_cost:
        c = d.cost_check
        parts.append(f"cost not trustworthy: kron {c['cost']:.10g} vs sign {c['cost_sign']:.10g}, "
                     f"residual {c['residual_L']:.2e}")
    word = "converged" if d.converged else "NOT converged"
    parts.append(f"{word}: relative KKT residual {d.grad_norm:.2e} (tol {s.get('tol', 1e-6):.0e}), "
                 f"active {s.get('active') or 'none'}")
    return parts


def _describe_round(r):
    """One round of the active-set phase in words."""
    if "error" in r:
        return f"face of {', '.join(r['active'])} not run: {r['error']}"
    text = f"face of {', '.join(r['active'])}: {r['iterations']} iterations, stationarity {r['stationarity']:.2e}"
    negative = [name for name, nu in r["multipliers"].items() if nu < 0]
    if r["stationarity"] <= r.get("face_tolerance", 1e-7) and negative:
        return text + f" with a negative multiplier ({', '.join(negative)}: released)"
    singles = {k: v for k, v in r["eigenvalue_condition"].items() if k in ("margin", "pole_magnitude")}
    if r["stalled"] and not singles:
        return text + " (trust region collapsed)"
    if r["stalled"]:
        worst = max(singles, key=singles.get)
        cond = singles[worst]
        text += " (trust region collapsed"
        if cond > r.get("defective_condition", 1e4):
            text += (f"; the eigenvalue of the {worst} constraint has condition number {cond:.1e}: it is about to "
                     "coalesce with another, where that constraint is not smooth")
        text += ")"
    return text


def _describe_run(e):
    if e.get("rho_continuation") is None:
        return e["method"]
    return ("with" if e["rho_continuation"] else "without") + f" rho continuation, mu0 {e['mu0']:g} J0"


def describe_event(kind: str, e: dict, formulation: str = "margin") -> list[str]:
    """The sentences of one event of `CompensatorDesign.events`."""
    word = _word_of(formulation)
    if kind == "start":
        return ["start: stabilising_start from G = 0"]
    if kind == "missing_starts":
        return [f"only {e['found']} of the {e['wanted']} perturbed starts were found "
                f"(4 x {e['wanted'] + 1} perturbations tried)"]
    if kind == "best_of":
        runs, costs, best = e["runs"], e["costs"], e["best"]
        if e["starts"] == 1:
            return [f"best of {len(runs)} runs from the same start: "
                    + "; ".join(f"{_describe_run(r)}: {word} {c:.6g}" for r, c in zip(runs, costs))
                    + f"; kept run {best + 1}"]
        lowest = [min(c for r, c in zip(runs, costs) if r["start"] == i) for i in range(e["starts"])]
        return [f"best of {len(runs)} runs ({e['per_start']} from each of {e['starts']} starts: the start and "
                f"{e['starts'] - 1} seeded log-normal perturbations of it, seed {e['seed']}): lowest "
                f"{word} per start " + ", ".join(f"{c:.6g}" for c in lowest)
                + f"; kept start {runs[best]['start']} (0: the given start; {_describe_run(runs[best])})"]
    if kind == "continuation":
        return ["rho continuation " + ", ".join(f"{s['rho']:g} (J {s['cost']:.4g})" for s in e["stages"])]
    if kind == "run":
        out = []
        if e["result"] == "trust_region_collapsed":
            out.append(f"stopped: trust region collapsed at barrier weight mu = {e['final_mu']:.2e} "
                       "(the quadratic model no longer predicts the barrier near the margin)")
        if e.get("max_steps_reached"):
            out.append("iteration limit reached")
        return out
    if kind == "polish":
        out = [f"polish ({e['iterations']} iterations at mu0 {e['mu0']:g} J, {e['max_inner']} per "
               f"stage): {word} {e['cost_before']:.6g} -> {e['cost_after']:.6g}" + ("" if e["kept"] else ", not kept")]
        if e["kept"]:
            for k, sub in e.get("events", ()):
                out.extend(describe_event(k, sub, formulation))
        return out
    if kind == "active_set":
        if not e["rounds"] and "cost_before" not in e:
            return [f"active-set phase: no constraint within {e.get('active_tol', 1e-2):g} of its bound, not run"]
        return ["active-set phase: " + "; then ".join(_describe_round(r) for r in e["rounds"])
                + f"; J {e['cost_before']:.8g} -> {e['cost_after']:.8g}" + ("" if e["kept"] else ", not kept")]
    return [f"{kind}: {e}"]


def design_message(design: CompensatorDesign) -> str:
    """What happened, in words: the status with its KKT certificate, then each event of the design."""
    parts = _status_text(design)
    for kind, e in design.events:
        parts.extend(describe_event(kind, e, design.formulation))
    return "; ".join(parts)


def run_result_name(stalled: bool, max_steps: bool, finite: bool = True) -> str:
    """The `RUN_RESULTS` name of a run's end."""
    if not finite:
        return "nonfinite"
    if stalled:
        return "trust_region_collapsed"
    if max_steps:
        return "max_steps_reached"
    return "successful"


def as_float(x) -> float:
    return float(np.asarray(x))


def result_name(result: RESULTS) -> str:
    """The name of a `RESULTS` item ("successful", "not_stationary", ...), for reports and JSON."""
    for name in RESULTS._name_to_item:
        if bool(result == getattr(RESULTS, name)):
            return name
    raise ValueError(f"not a RESULTS item: {result!r}")
