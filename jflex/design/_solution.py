"""The result of a compensator design: a pytree with a status (`RESULTS`), statistics and a KKT certificate.

`RESULTS` says how a design ended (like optimistix's RESULTS): a feasible KKT point of the canonical
problem (paper Section 3, eq. 21-23, with the optional pole bound) within the tolerance, or why not.
The solvers and strategies record what they did as data (``events``: (kind, dict) pairs); the prose is
made by `design_message` from the status, the certificate and those events, so the report and the
command line can phrase them without the solver.
"""

from __future__ import annotations

from typing import Any

import dataclasses

import equinox as eqx
import jax.numpy as jnp
import numpy as np


class RESULTS(eqx.Enumeration):
    """How a design ended (`Design.result`); ``RESULTS[r]`` is the sentence."""

    successful = "converged: a feasible KKT point within the tolerance, with a confirmed cost"
    not_stationary = "NOT converged: the relative KKT residual is above the tolerance"
    infeasible = "infeasible: the end point violates the spectral constraints"
    untrustworthy_cost = "cost not trustworthy: the independent Lyapunov solves of J disagree"
    no_stabilising_start = "no stabilising controller found: no start could be brought inside the margin"
    unbounded = ("no minimiser: J falls while the gains grow without bound (the infimum is not attained by a "
                 "bounded controller; a PoleBound keeps the design bounded)")


#: Why one solver run stopped (``stats["runs"][i]["result"]``, `jflex.design.iterative_solve`).
class RUN_RESULTS(eqx.Enumeration):
    successful = "the solver's stopping test was met"
    max_steps_reached = "iteration limit reached"
    trust_region_collapsed = "the trust region collapsed"
    nonfinite = "the objective became non-finite"


class Design(eqx.Module):
    """The result of every fixed-order design: `jflex.design_compensator` (the paper's LTR problem, Section 3,
    eq. 21-23) and `jflex.h2_design` (any plant in LFT form) alike.

    The controller of order k closes the loop as dx_K/dt = A_K x_K + B_K y, u = C_K x_K + D_K y; in the
    sign convention of the paper's compensator problem its gain is G = -K, K = [[D_K, C_K], [B_K, A_K]]
    (for the LTR problem G is the paper's [N P_w], eq. 17c).

    Attributes:
        cost: J, the design's cost: the squared closed-loop H2 norm (for the LTR problem J of eq. 21 with
            the paper's X0~, unshifted in every formulation), confirmed by an independent Lyapunov solve
            (``cost_check``); inf where no stabilising start was found.
        h2_norm: sqrt(J).
        controller: (A_K, B_K, C_K, D_K).
        theta: the free parameters (flat): vec G = g0 + E theta for an H2 problem, vec G itself for the
            LTR problem.
        G: the gain in the paper's convention (G = -K; [N P_w] for the LTR problem).
        kkt: the relative KKT residual, the certificate of ``converged`` (`jflex.design.kkt_from_gradients`):
            max(|x o (grad J + sum_i nu_i grad c_i)| / J, sum_i nu_i |c_i| / J) at the best multipliers nu >= 0.
        stationarity: |x o grad J| / J (no multiplier).
        complementarity: sum_i nu_i |c_i| / J at the multipliers of ``kkt``.
        multipliers: {constraint name: nu} of the constraints near their bound.
        active: the names of the constraints the certificate considered.
        converged: ``result == RESULTS.successful``: a feasible KKT point within ``stats["tol"]`` with a
            confirmed cost.
        result: a `RESULTS` item (``RESULTS[result]`` in words).
        iterations: solver iterations of all runs and starts together.
        wall_time_s: the wall-clock time of the call (compilation included).
        spectral_abscissa: max Re lambda(A_c) (over the plants of a multi-model design).
        max_pole: max |lambda(A_c)|.
        margin: the stability margin (alpha(A_c) <= -margin).
        max_pole_magnitude: the bound on every |lambda(A_c)|, or None.
        cost_check: the independent check of J (``cost``, ``cost_sign``: J by two Lyapunov solvers, ...).
        method, formulation, rho: the solver's name, "margin" or "shifted", the LTR control weight (None for
            an H2 design).
        history: what the strategies recorded (``runs``, ``polish``, ``active_set``, ``iterates``, ...).
        stats: ``tol``, ``runs``, ``starts`` and what each entry point adds.
        events: what was done, as (kind, dict) pairs, for `design_message`.
        structure: the `CompensatorStructure` (LTR) or `ControllerStructure` (H2) of the controller, so that
            the design alone defines it (e.g. for `jflex.fast_gain` and `jflex.sweep`).
    """

    cost: float
    h2_norm: float
    controller: tuple
    theta: Any
    G: Any
    kkt: float
    stationarity: float
    complementarity: float
    multipliers: dict
    active: tuple
    converged: bool
    result: RESULTS
    iterations: int
    wall_time_s: float
    spectral_abscissa: float
    max_pole: float
    margin: float
    max_pole_magnitude: Any = None
    cost_check: dict = eqx.field(default_factory=dict)
    method: str = "barrier-newton"
    formulation: str = "margin"
    rho: Any = None
    history: Any = None
    stats: dict = eqx.field(default_factory=dict)
    events: tuple = ()
    structure: Any = None
    grid: dict = eqx.field(default_factory=dict)

    # ------------------------------------------------------------------ batches

    @property
    def batch_size(self) -> int | None:
        """The number of elements of a batched design (`stack_designs`), None for a single design."""
        return None if np.ndim(self.cost) == 0 else int(np.shape(self.cost)[0])

    @property
    def q2(self):
        """The q2 of each element of a design batched over q2 (`jflex.gain_schedule`), from ``grid``."""
        if "q2" not in self.grid:
            raise AttributeError("this design has no q2 grid (only a design batched over q2 has)")
        return self.grid["q2"]

    def __getitem__(self, i: int) -> "Design":
        """Element i of a batched design, as a single `Design`."""
        n = self.batch_size
        if n is None:
            raise TypeError("a single design has no elements (only a batched design, stack_designs, has)")
        i = int(i)
        if not -n <= i < n:
            raise IndexError(f"element {i} of a batch of {n}")
        items = {}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if f.name in _PER_ELEMENT:
                items[f.name] = v[i]
            elif f.name == "controller":
                items[f.name] = tuple(np.asarray(x)[i] for x in v)
            elif f.name == "result":  # the batched item's value at i (stack_designs batches the value)
                items[f.name] = eqx.tree_at(lambda r: r._value, v, jnp.asarray(v._value)[i])
            elif f.name == "grid":
                items[f.name] = {k: np.asarray(x)[i] for k, x in v.items()}
            elif f.name in _ARRAYS:
                items[f.name] = None if v is None else np.asarray(v)[i]
            else:
                items[f.name] = v
        for k in ("cost", "h2_norm", "kkt", "stationarity", "complementarity", "wall_time_s", "spectral_abscissa",
                  "max_pole"):
            items[k] = float(items[k])
        items["iterations"], items["converged"] = int(items["iterations"]), bool(items["converged"])
        return Design(**items)

    def messages(self) -> list[str]:
        """One line per element of a batched design (with its grid point), or the one message."""
        if self.batch_size is None:
            return [self.message]
        out = []
        for i in range(self.batch_size):
            where = ", ".join(f"{k} = {float(np.asarray(v)[i]):+.4f}" for k, v in self.grid.items())
            out.append(f"{where}: {self[i].message}" if where else self[i].message)
        return out

    @property
    def K(self):
        """K = -G = [[D_K, C_K], [B_K, A_K]] (None where no design was made)."""
        return None if self.G is None else -np.asarray(self.G)

    @property
    def N(self):
        """The paper's N (p x r, eq. 17c) of an LTR design."""
        return self._ltr_split()[0]

    @property
    def P_w(self):
        """The paper's P_w (p x m, eq. 17c) of an LTR design."""
        return self._ltr_split()[1]

    def _ltr_split(self):
        if not hasattr(self.structure, "obs_indices"):
            raise AttributeError("N and P_w are the gains of an LTR design (design_compensator); this design's "
                                 f"structure is {type(self.structure).__name__}: use controller or G")
        m = self.structure.n_inputs
        G = np.asarray(self.G)
        return G[..., : G.shape[-1] - m], G[..., G.shape[-1] - m:]

    @property
    def order(self) -> int:
        """The controller order k."""
        return int(getattr(self.structure, "order", 0) or 0)

    @property
    def message(self) -> str:
        """`design_message` of this design (of a batched design: how many elements converged)."""
        if self.batch_size is not None:
            ok = int(np.sum(np.asarray(self.converged)))
            return f"{ok} of {self.batch_size} elements converged (messages() gives each)"
        return design_message(self)


#: The fields of a batched `Design` that are a tuple over the elements (dicts, names, events).
_PER_ELEMENT = ("multipliers", "active", "cost_check", "history", "events", "stats", "theta")
#: The fields of a batched `Design` that are arrays with a leading batch axis.
_ARRAYS = ("cost", "h2_norm", "G", "kkt", "stationarity", "complementarity", "converged", "iterations",
           "wall_time_s", "spectral_abscissa", "max_pole")


def stack_designs(designs, *, grid: dict | None = None) -> Design:
    """A batched `Design` from single designs of the same problem shape: every array field gets a leading
    axis over the designs, the per-element dicts and names become tuples, ``result`` a batched `RESULTS`.

    Arguments:
        designs: a non-empty sequence of single `Design` objects with the same gain shape and structure.
        grid: the batch coordinates, e.g. ``{"q2": (n,) array}`` (each of length n).

    Returns:
        The batched `Design` (``design[i]`` is element i again; ``batch_size`` is n).
    """
    designs = list(designs)
    if not designs or any(not isinstance(d, Design) or d.batch_size is not None for d in designs):
        raise ValueError("stack_designs needs a non-empty sequence of single jflex.Design objects")
    grid = {k: np.asarray(v) for k, v in (grid or {}).items()}
    for k, v in grid.items():
        if v.shape[:1] != (len(designs),):
            raise ValueError(f"stack_designs: grid[{k!r}] has {v.shape[:1]} entries for {len(designs)} designs")
    shapes = {np.shape(d.G) for d in designs if d.G is not None}
    if len(shapes) > 1:
        raise ValueError(f"stack_designs: gains of different shapes {sorted(shapes)}")
    first = designs[0]
    items = {}
    for f in dataclasses.fields(Design):
        values = [getattr(d, f.name) for d in designs]
        if f.name in _PER_ELEMENT:
            items[f.name] = tuple(values)
        elif f.name == "controller":
            items[f.name] = tuple(np.stack([np.asarray(c[j]) for c in values]) for j in range(len(values[0])))
        elif f.name == "result":
            idx = np.array([int(np.asarray(v._value)) for v in values])
            items[f.name] = eqx.tree_at(lambda r: r._value, values[0],
                                        jnp.asarray(idx, dtype=jnp.asarray(values[0]._value).dtype))
        elif f.name == "G":
            shape = next(iter(shapes)) if shapes else ()
            items[f.name] = np.stack([np.full(shape, np.nan) if v is None else np.asarray(v) for v in values])
        elif f.name in _ARRAYS:
            items[f.name] = np.asarray(values)
        elif f.name == "grid":
            items[f.name] = grid
        else:
            items[f.name] = getattr(first, f.name)
    return Design(**items)


# --------------------------------------------------------------------------- words


def _word_of(formulation):
    return "J of the shifted loop" if formulation == "shifted" else "J"


def _status_text(d: Design) -> list[str]:
    s = d.stats
    parts = []
    if d.result == RESULTS.no_stabilising_start:
        return [RESULTS[d.result]] + ([s["note"]] if s.get("note") else [])
    if d.result == RESULTS.unbounded:
        return [f"{RESULTS[d.result]}: loop gain {s['loop_gain_growth']:.2e} times the start's, J {d.cost:.8g}, "
                f"max |pole| {d.max_pole:.4g}"]
    if d.converged and s.get("note") == ZERO_NOTE:
        return [f"converged: {ZERO_NOTE}; H2 norm {d.h2_norm:.3g}"]
    if d.result == RESULTS.infeasible:
        parts.append(f"infeasible: spectral abscissa {d.spectral_abscissa:.4g} (margin {d.margin}), "
                     f"max |pole| {d.max_pole:.4g}")
        return parts
    if d.result == RESULTS.untrustworthy_cost:
        c = d.cost_check
        parts.append(f"cost not trustworthy: kron {c['cost']:.10g} vs sign {c['cost_sign']:.10g}, "
                     f"residual {c['residual_L']:.2e}")
    word = "converged" if d.converged else "NOT converged"
    parts.append(f"{word}: relative KKT residual {d.kkt:.2e} (tol {s.get('tol', 1e-6):.0e}), "
                 f"active {', '.join(d.active) or 'none'}; J {d.cost:.8g}, spectral abscissa "
                 f"{d.spectral_abscissa:.4g} (margin {d.margin:g})")
    if not d.converged and s.get("loop_gain_growth", 1.0) > 1e4:
        parts.append(f"the loop gain grew {s['loop_gain_growth']:.1e} times from the start: J may have no minimiser "
                     "(the gains growing without bound)")
    return parts


def _describe_round(r):
    """One round of the active-set phase in words."""
    if "error" in r:
        return f"face of {', '.join(r['active'])} not run: {r['error']}"
    text = f"face of {', '.join(r['active'])}: {r['iterations']} iterations, stationarity {r['stationarity']:.2e}"
    if r.get("reverted"):
        return text + " (a restart, less stationary than the run it restarted: undone)"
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
    """The sentences of one event of `Design.events`."""
    word = _word_of(formulation)
    if kind == "start":
        return ["start: stabilising_start from G = 0"]
    if kind == "warm_start_infeasible":
        return ["the warm start violates the margin here: not optimised"]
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
    if kind == "branch_kept":
        return [f"kept the interior point's end on the neighbour's branch (its gains interpolate with the "
                f"neighbour's): the active-set phase's point ({word} {e['face_cost']:.6g}, "
                f"{'certified' if e['face_converged'] else 'not certified'}) moved G by {100 * e['face_move']:.3g} % "
                f"and its midpoint with the neighbour has abscissa {e['face_midpoint_abscissa']:.3g}"]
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


#: Two Lyapunov solvers' J must agree to this (relative) for a design's cost to count as confirmed.
COST_AGREEMENT = 1e-6


def cost_confirmed(J: float, J_other: float) -> bool:
    """Whether J > 0 and an independent solve's J agrees with it to `COST_AGREEMENT` (relative)."""
    return bool(J > 0 and abs(J_other - J) <= COST_AGREEMENT * abs(J))


def verdict(feasible: bool, trustworthy: bool, kkt: float, tol: float) -> tuple[bool, RESULTS]:
    """(converged, result) of every design's certificate: converged only for a feasible point with a
    confirmed cost and a relative KKT residual at most ``tol``; otherwise the first reason that fails."""
    converged = bool(feasible and trustworthy and kkt <= tol)
    result = (RESULTS.successful if converged else RESULTS.infeasible if not feasible
              else RESULTS.untrustworthy_cost if not trustworthy else RESULTS.not_stationary)
    return converged, result


#: The note of a design whose J is zero to rounding (`jflex.h2_design`): a global minimum, since J >= 0.
ZERO_NOTE = "J = 0 to rounding: the disturbance does not reach z in closed loop (a global minimum)"


def design_message(design: Design) -> str:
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
