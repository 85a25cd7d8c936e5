"""The certified gain schedule over the whole q2 circle (beyond the paper): `gain_schedule`.

At every q2 of a grid the full-state LQR of eq. (15) is redone for the fast subsystem at that q2
(K*(q2)) and the fixed-order LTR compensator of eq. (17-27) is designed for it, on the bounded
problem the 1 ms loop can fly (by default rho = 1e-2, alpha(A_c) <= -0.01, every |lambda(A_c)| <= 1000
per unit of fast time: the options of `jflex.control.SIMULATION_COMPENSATOR`):

- every element gets a start of its own, by continuation along q2 from q2 = 0 in both directions: the
  neighbour's design (the interior point's end point, strictly inside the constraints, else the
  certified one), else that design brought inside the margin at this q2 (`jflex.stabilising_start`
  from it), else a stabilising start from G = 0 at this q2; no element is skipped;
- the elements of one continuation step (the + and - directions) are split over the processes
  (`process_map`: the interior point of `jflex.design.BarrierNewton` in a ``lax.while_loop``, one
  one-element program, so that several processes give the one-process result bit for bit), then each
  gets the active-set phase (`jflex.design.ActiveSet`) and the certificate of a single design
  (`jflex.design.certify`);
- the continuity of the result along q2 (`schedule_continuity`): where the gains jump (a branch switch)
  and where the linear interpolant of the gains between two neighbours does not keep the loop stable.
"""

from __future__ import annotations

import dataclasses
import time
import warnings
from typing import Any, Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..control import SIMULATION_COMPENSATOR
from ..design import (
    KKT_TOLERANCE,
    RESULTS,
    ActiveSet,
    BarrierNewton,
    CompensatorStructure,
    Design,
    SpectralConstraints,
    certify,
    closed_loop,
    design_compensator,
    ltr_cost,
    paper_ltr_problem,
    stabilising_start,
    stack_designs,
)
from ..design.solvers import BARRIER_DEFAULTS, loop
from ..linalg import spectral_abscissa
from ..model import ArmModel, ArmParams, arm_model, fast_subsystem
from ._distributed import process_map
from ._multimodel import _batch_solver
from ._sharding import batch_map, stack_pytrees
from ._sweep import check_grid, compensator_start

#: The default problem of the schedule: the one the nonlinear 1 ms loop can fly (`SIMULATION_COMPENSATOR`).
SCHEDULE_RHO = float(SIMULATION_COMPENSATOR["rho"])
SCHEDULE_MARGIN = 0.01
SCHEDULE_POLE_BOUND = float(SIMULATION_COMPENSATOR["max_pole_magnitude"])
SCHEDULE_OBS_INDICES = tuple(SIMULATION_COMPENSATOR["obs_indices"])

#: A neighbour's design that misses the margin at the next q2 is brought to an abscissa below
#: -REPAIR_TARGET * margin there (`jflex.stabilising_start` from it), so that the interior point starts
#: strictly inside the margin without leaving the branch.
REPAIR_TARGET = 1.2
#: Before that repair (``nudge=True``): the neighbour's gain moved by least-norm linearised steps (at most
#: NUDGE_STEPS, each at most NUDGE_MAX_STEP of |G|) until its nearly active constraints lie NUDGE_PUSH of their
#: scale inside (`_nudge_inside`): a small move along the branch instead of a new minimisation.
NUDGE_PUSH = 0.05
NUDGE_STEPS = 6
NUDGE_MAX_STEP = 0.2
#: Options of `design_compensator` that apply to the q2 = 0 start design only (the elements are one run each).
START_OPTIONS = ("starts", "start_seed", "polish", "rho_continuation")
#: The q2 = 0 start design when no start is given: one interior-point run from `jflex.stabilising_start`,
#: then the active-set phase (`SIMULATION_COMPENSATOR`'s run, certified).
DEFAULT_START_OPTIONS = dict(starts=1, rho_continuation=False, polish=False)

#: Branch switch: a relative gain jump larger than SWITCH_FLOOR and either larger than SWITCH_RATIO times
#: the median jump of the SWITCH_WINDOW intervals on either side or larger than SWITCH_ABSOLUTE (half the
#: gains' size changed in one step: no smooth branch sampled finely enough to interpolate does that).
SWITCH_RATIO = 5.0
SWITCH_WINDOW = 3
SWITCH_FLOOR = 0.05
SWITCH_ABSOLUTE = 0.5
#: An interval is interpolable when it is no branch switch and the gains interpolated linearly at its
#: midpoint keep at least this fraction of the margin there (alpha(A_c) <= -fraction * margin).
INTERPOLATION_MARGIN = 0.5
#: ``refine``: an interval narrower than this (rad) is not split (-pi and pi of a closed grid: one configuration).
REFINE_MIN_WIDTH = 1e-9


# --------------------------------------------------------------------------- kernels


def _problem_kernel(q2, static):
    """The LTR problem at q2 (the LQR target redone there) and whether that LQR gain stabilises the plant."""
    model, structure, rho = static
    plant = fast_subsystem(model, q2)
    # check=False: the eqx.error_if runtime check is replaced by a flag reported per element.
    problem = paper_ltr_problem(plant, structure.obs_indices, rho, check=False)
    lqr_ok = spectral_abscissa(plant.A - plant.B @ problem.K_full) < 0
    return problem, lqr_ok


def _element_kernel(element, static):
    """One element's interior-point run (`BarrierNewton` on the margin and the bound) from its start."""
    problem, G0 = element
    constraints, solver = static
    objective = solver.objective(problem, G0, constraints, "margin")
    st = loop(solver, objective, G0)
    return {"G": st.G, "iterations": st.iterations}


def _problems(model, q2, structure, rho, devices):
    # One program per element whatever the number of processes (`process_map`): the problems, and so every
    # element's run, are the same bits on one process or several.
    out = process_map(_problem_kernel, np.asarray(q2, dtype=float), static=(model, structure, jnp.asarray(rho)))
    problems, lqr_ok = out
    return [jax.tree_util.tree_map(lambda x: x[i], problems) for i in range(len(q2))], np.asarray(lqr_ok)


def _eig(problem, G):
    return np.linalg.eigvals(np.asarray(closed_loop(problem, jnp.asarray(G))))


def _inside(problem, G, margin, bound) -> bool:
    """Strictly inside the constraints at this problem (numpy's eigenvalues)."""
    if G is None or not np.all(np.isfinite(np.asarray(G))):
        return False
    ev = _eig(problem, G)
    return bool(np.max(ev.real) < -margin and (bound is None or np.max(np.abs(ev)) < bound))


def _nudge_inside(problem, G, spectral, push=NUDGE_PUSH, steps=NUDGE_STEPS):
    """G moved by the least-norm steps that put its nearly active constraints (`SpectralConstraints.active_gradients`:
    the margin, the bound, or their pair forms) at ``-push`` of their scale inside, linearised; None if that does not
    bring it strictly inside within ``steps`` steps or a step changes G by more than NUDGE_MAX_STEP of its size.

    A neighbour's certified gain ends on its constraints; at the next q2 it is just outside them. This small move
    keeps it on its branch (`jflex.stabilising_start` from it minimises another function and can leave it)."""
    G = np.asarray(G, dtype=float)
    margin, bound = spectral.margin, spectral.max_pole_magnitude
    for _ in range(steps):
        if _inside(problem, G, margin * (1 + push / 2), None if bound is None else bound * (1 - push / 2)):
            return jnp.asarray(G)
        active = spectral.active_gradients(problem, jnp.asarray(G), rel_tol=2 * push)
        if not active:
            return None
        A = np.stack([g for _, g, _ in active])
        r = np.array([-push * spectral.get(name).scale - value for name, _, value in active])
        try:
            step = A.T @ np.linalg.lstsq(A @ A.T, r, rcond=None)[0]
        except np.linalg.LinAlgError:
            return None
        if not (np.all(np.isfinite(step)) and np.linalg.norm(step) <= NUDGE_MAX_STEP * np.linalg.norm(G)):
            return None
        G = G + step.reshape(G.shape)
    return jnp.asarray(G) if _inside(problem, G, margin, bound) else None


def _keep_branch(d, problem, G_bar, G_nb, model, structure, rho, devices, q_nb, q_i, certify_options, events):
    """``carry_branch``: the active-set phase's point, or the interior point's end ``G_bar`` where only the latter
    can be interpolated with the neighbour's gain ``G_nb`` (its midpoint keeps `INTERPOLATION_MARGIN` of the
    margin): the face method can travel far along a flat face of the bounded problem for a tiny decrease of J,
    to another branch. The element then says so (event "branch_kept": both costs and the face's move)."""
    q_mid = q_nb + 0.5 * _wrap_angle(q_i - q_nb)
    (p_mid,), _ = _problems(model, [_wrap_angle(q_mid)], structure, rho, devices)
    limit = -INTERPOLATION_MARGIN * certify_options["margin"]
    alpha_face = float(np.max(_eig(p_mid, (np.asarray(G_nb) + np.asarray(d.G)) / 2).real))
    if alpha_face <= limit:
        return d
    alpha_bar = float(np.max(_eig(p_mid, (np.asarray(G_nb) + np.asarray(G_bar)) / 2).real))
    if not alpha_bar <= limit:
        return d
    kept = certify(problem, G_bar, **certify_options, events=list(events) + [("branch_kept", dict(
        face_cost=float(d.cost), face_converged=bool(d.converged), face_midpoint_abscissa=alpha_face,
        face_move=float(np.linalg.norm(np.asarray(d.G) - np.asarray(G_bar)) / np.linalg.norm(np.asarray(G_bar)))))])
    if not np.isfinite(kept.cost):
        return d
    return dataclasses.replace(kept, stats={**kept.stats, "branch_kept": True, "face_cost": float(d.cost),
                                            "face_converged": bool(d.converged), "face_G": np.asarray(d.G)})


def _start_at(problem, candidates, margin, bound, repair_from=None, spectral=None):
    """(G0, kind) for one element: the first candidate inside the constraints, else one repaired (``repair_from``,
    default the last candidate), else a new one."""
    for kind, G in candidates:
        if _inside(problem, G, margin, bound):
            return jnp.asarray(G), kind
        if spectral is not None and G is not None and np.all(np.isfinite(np.asarray(G))):
            G = _nudge_inside(problem, G, spectral)
            if G is not None:
                return G, "nudged" + kind[len("continuation"):]
    if repair_from is None and candidates:
        repair_from = candidates[-1][1]
    if repair_from is not None:
        G, ok = stabilising_start(problem, jnp.asarray(repair_from), target_abscissa=-REPAIR_TARGET * margin)
        if ok and _inside(problem, G, margin, bound):
            return G, "repaired"
    G, ok = stabilising_start(problem, target_abscissa=-max(5 * margin, 0.05))
    if ok and _inside(problem, G, margin, bound):
        return G, "stabilising_start"
    return None, "none"


# --------------------------------------------------------------------------- continuity


class ScheduleContinuity(eqx.Module):
    """The continuity of a gain schedule along q2, interval by interval (sorted q2; the last interval wraps
    around the circle to the first element when the grid covers it).

    The jump of an interval between elements i and j is the scale-free relative change of the gains,

        jump = ||G_j - G_i||_F / max(||G_i||_F, ||G_j||_F)    (0: equal, 2: opposite),

    and the interval is a branch switch when its jump exceeds `SWITCH_FLOOR` and either `SWITCH_RATIO` times
    the median jump of the `SWITCH_WINDOW` intervals on either side (a change of the branch, not of the grid
    spacing or of how fast the gains vary along one branch) or `SWITCH_ABSOLUTE`. It is interpolable when it is no switch and the
    linear interpolant of the gains at its midpoint keeps at least `INTERPOLATION_MARGIN` of the margin
    there (numpy's eigenvalues of the closed loop at the midpoint's plant).

    Attributes:
        left, right: (k,) element indices (into the schedule's grid) of each interval's ends.
        q2_left, q2_right: (k,) their q2 (rad).
        jump: (k,) the relative gain jump.
        reference: (k,) the median jump of the neighbouring intervals.
        switch: (k,) bool, a branch switch.
        midpoint_abscissa: (k,) alpha(A_c) of the interpolated gain at the midpoint (nan if not checked).
        interpolable: (k,) bool.
        cost_left, cost_right: (k,) J of the two ends (the cost of each branch at a switch).
    """

    left: np.ndarray
    right: np.ndarray
    q2_left: np.ndarray
    q2_right: np.ndarray
    jump: np.ndarray
    reference: np.ndarray
    switch: np.ndarray
    midpoint_abscissa: np.ndarray
    interpolable: np.ndarray
    cost_left: np.ndarray
    cost_right: np.ndarray

    def __check_init__(self):
        k = np.shape(self.jump)
        for name in ("left", "right", "q2_left", "q2_right", "reference", "switch", "midpoint_abscissa",
                     "interpolable", "cost_left", "cost_right"):
            if np.shape(getattr(self, name)) != k:
                raise ValueError(f"ScheduleContinuity.{name} must have shape {k}, got {np.shape(getattr(self, name))}")

    def switches(self) -> list[dict]:
        """The branch switches: q2 of both ends (deg), the jump and the cost of either side."""
        return [dict(q2_left_deg=float(np.degrees(self.q2_left[i])), q2_right_deg=float(np.degrees(self.q2_right[i])),
                     jump=float(self.jump[i]), cost_left=float(self.cost_left[i]), cost_right=float(self.cost_right[i]))
                for i in np.flatnonzero(self.switch)]


def _wraps(q_sorted) -> bool:
    """Whether a sorted grid covers the circle (its wrap-around gap is at most 1.5 of its largest step)."""
    if q_sorted.size < 3:
        return False
    gap = q_sorted[0] + 2 * np.pi - q_sorted[-1]
    return bool(gap <= 1.5 * np.max(np.diff(q_sorted)) + 1e-12)


def schedule_continuity(q2, G, *, cost=None, midpoint_abscissa=None, margin: float = SCHEDULE_MARGIN) -> ScheduleContinuity:
    """The continuity of gains G(q2) along q2: branch switches and interpolable intervals (`ScheduleContinuity`).

    Arguments:
        q2: (n,) the grid (rad, any order).
        G: (n, p, q) the gains at the grid points (rows with a non-finite entry make jump nan).
        cost: (n,) J of each element (optional, for the report of each branch's cost).
        midpoint_abscissa: (k,) alpha(A_c) at the midpoints of the intervals in the order this function
            makes them (sorted q2, then the wrap-around interval if any; `interval_midpoints`), or None
            (then no interval counts as interpolable: nothing was checked).
        margin: the design's stability margin.

    Returns:
        The `ScheduleContinuity`.

    Raises:
        ValueError: shapes that do not match.
    """
    q2 = np.asarray(q2, dtype=float).ravel()
    G = np.asarray(G, dtype=float)
    if G.shape[:1] != q2.shape or G.ndim != 3:
        raise ValueError(f"G must be (n, p, q) with n = len(q2) = {q2.size}, got {G.shape}")
    cost = np.full(q2.shape, np.nan) if cost is None else np.asarray(cost, dtype=float).ravel()
    left, right = interval_ends(q2)
    flat = G.reshape(q2.size, -1)
    norm = np.linalg.norm(flat, axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        jump = np.linalg.norm(flat[right] - flat[left], axis=1) / np.maximum(norm[left], norm[right])
    k = jump.size
    closed = k > 0 and right[-1] == np.argsort(q2, kind="stable")[0] and k == q2.size
    reference = np.full(k, np.nan)
    for i in range(k):
        idx = [(i + s) % k if closed else i + s for s in range(-SWITCH_WINDOW, SWITCH_WINDOW + 1) if s != 0]
        near = [jump[j] for j in idx if 0 <= j < k and np.isfinite(jump[j])]
        reference[i] = np.median(near) if near else np.nan
    with np.errstate(invalid="ignore"):
        switch = ((jump > SWITCH_RATIO * np.nan_to_num(reference, nan=0.0)) | (jump > SWITCH_ABSOLUTE)) & (
            jump > SWITCH_FLOOR)
    switch = switch | ~np.isfinite(jump)
    if midpoint_abscissa is None:
        mid = np.full(k, np.nan)
    else:
        mid = np.asarray(midpoint_abscissa, dtype=float).ravel()
        if mid.shape != (k,):
            raise ValueError(f"midpoint_abscissa must have {k} entries (one per interval), got {mid.shape}")
    with np.errstate(invalid="ignore"):
        interpolable = ~switch & (mid <= -INTERPOLATION_MARGIN * margin)
    return ScheduleContinuity(left=left, right=right, q2_left=q2[left], q2_right=q2[right], jump=jump,
                              reference=reference, switch=switch, midpoint_abscissa=mid, interpolable=interpolable,
                              cost_left=cost[left], cost_right=cost[right])


def interval_ends(q2) -> tuple[np.ndarray, np.ndarray]:
    """(left, right) element indices of the intervals of a grid: neighbours in sorted q2, then the
    wrap-around pair (largest q2, smallest q2) when the grid covers the circle."""
    q2 = np.asarray(q2, dtype=float).ravel()
    order = np.argsort(q2, kind="stable")
    left, right = list(order[:-1]), list(order[1:])
    if _wraps(q2[order]):
        left.append(order[-1])
        right.append(order[0])
    return np.asarray(left, dtype=int), np.asarray(right, dtype=int)


def interval_midpoints(q2) -> np.ndarray:
    """The midpoint q2 of each interval of `interval_ends` (the wrap-around one at +-pi's side, mod 2 pi)."""
    q2 = np.asarray(q2, dtype=float).ravel()
    left, right = interval_ends(q2)
    a, b = q2[left], q2[right]
    b = np.where(b < a, b + 2 * np.pi, b)
    return (a + b) / 2


# --------------------------------------------------------------------------- the schedule


def _progress_printer(progress):
    if callable(progress):
        return progress
    if not progress:
        return None
    t0 = time.perf_counter()

    def report(done, total, note=""):
        print(f"gain_schedule: {done}/{total} elements ({time.perf_counter() - t0:.0f} s){note}", flush=True)

    return report


def gain_schedule(
    params: ArmParams | ArmModel,
    q2_grid,
    start: Any = None,
    *,
    structure: CompensatorStructure | None = None,
    rho: float = SCHEDULE_RHO,
    margin: float = SCHEDULE_MARGIN,
    max_pole_magnitude: float | None = SCHEDULE_POLE_BOUND,
    constraints=None,
    tol: float = KKT_TOLERANCE,
    active_set: bool | None = None,
    devices=None,
    mode: str = "map",
    solver: BarrierNewton | None = None,
    progress: bool | Callable = False,
    refine: int = 0,
    nudge: bool = False,
    carry_branch: bool = False,
    **design_options,
) -> Design:
    """The full-state LQR and the fixed-order compensator at every q2 of a grid, each element certified.

    Continuation along q2 from the element nearest q2 = 0 in both directions: step k designs the elements
    k places above and below it (in sorted q2) together (split over the processes, ``mode``), each from its
    neighbour's design (module docstring: the start of every element, and what is done where that does
    not meet the constraints). Each element is one interior-point run (`jflex.design.BarrierNewton`, the
    run of `design_compensator` from a given start), then, with a pole bound, the active-set phase
    (`jflex.design.ActiveSet`), then the certificate of a single design (`jflex.design.certify`).

    Arguments:
        params: the arm.
        q2_grid: 1-D grid of q2 (rad), finite; e.g. ``jflex.batch.q2_grid_with_zero(361)`` for the whole
            circle (-pi and pi are the same configuration, reached by the two directions of the continuation).
        start: the start of the element nearest q2 = 0 (a `jflex.Design`, a compensator `jflex.FastGain`, or a
            gain G with ``structure``); None: `design_compensator` at q2 = 0 on the same problem with
            `DEFAULT_START_OPTIONS` (one run from `jflex.stabilising_start`, then the active-set phase) and
            the options of `START_OPTIONS` among ``design_options``.
        structure: the `CompensatorStructure` if ``start`` does not carry it (default (1, 3)).
        rho: the LTR control weight (eq. 26), default 1e-2.
        margin: the stability margin alpha(A_c) <= -margin (fast time scale), default 0.01.
        max_pole_magnitude: the bound on every |lambda(A_c)|, default 1000; None: no bound (the canonical
            margin-only problem, with no active-set phase by default).
        constraints: the constraints as objects, in place of ``margin`` and ``max_pole_magnitude``, e.g.
            ``(jflex.StabilityMargin(0.01), jflex.PoleBound(1000.0))`` or ``(jflex.StabilityMargin(0.01),)``.
        tol: the KKT tolerance of each element's certificate.
        active_set: run the active-set phase on each element (default: when there is a pole bound).
        devices: JAX devices to shard each step over (default all).
        mode: "map" (default): the elements of a step split over the processes, each element by one
            one-element compiled program (`jflex.batch.process_map`: the result is the same bits on one
            process or several; one device per process); "vmap": ``jax.vmap`` of the interior point sharded
            over ``devices`` (`batch_map`), for GPUs (on CPU its batched LAPACK calls can deadlock in XLA's
            thread pool, docs/architecture.md: there it warns and runs "map").
        solver: the `jflex.design.BarrierNewton` of each element (default `BARRIER_DEFAULTS`, the run of
            `design_compensator`).
        progress: print progress (True) or call ``progress(done, total)`` after each step.
        refine: levels of adaptive refinement (default 0: none). At each level the midpoint of every interval
            that is not interpolable (`schedule_continuity`: a branch switch, or the linear interpolant of the
            gains at its midpoint keeps less than `INTERPOLATION_MARGIN` of the margin) is inserted into the
            grid and designed from the interval's end nearer the first element (its interior end point, its
            certified gain, nudged or repaired as at any step), else from the other end; all midpoints of a
            level in one compiled call. The result then has the grid and the inserted points, in increasing q2.
        nudge: (default False) before the repair by `jflex.stabilising_start`, try the neighbour's gain moved by
            small least-norm steps until its nearly active constraints lie inside (`_nudge_inside`): it stays
            on the neighbour's branch (start "nudged", "nudged_certified", and "..._other" from the far end
            of a refined interval).
        carry_branch: (default False) keep each element on its neighbour's branch: where the active-set phase's
            point cannot be interpolated with the neighbour's gain (midpoint check as above) but the interior
            point's end can, keep the latter (certified as any element, usually ``not_stationary``: it is
            not the face's stationary point) and say so (event "branch_kept" with the face's J and move;
            ``stats["branch_kept"]``, ``stats["face_cost"]``, ``stats["face_G"]``): the face of the bounded problem is so flat that
            the face method can move G by more than its size for a relative decrease of J of order 1e-6.
        **design_options: fields of `BarrierNewton` (mu0, max_iterations, ...) for every element, and
            `START_OPTIONS` for the q2 = 0 start design (only when ``start`` is None).

    Returns:
        A batched `jflex.Design` (leading axis over ``q2_grid``, in its order): per element ``cost``, ``G``,
        ``kkt``, ``converged``, ``result`` (the certificate of a single design; an element whose LQR target
        does not stabilise the plant is ``infeasible``, one with no start ``no_stabilising_start``),
        ``iterations``; ``q2`` (and ``grid["q2"]``) the grid; ``stats[i]``: ``K_full`` (the LQR gain at that
        q2), ``lqr_stable``, ``start`` (how the element started: "given" / "q2=0 design" for the first,
        "continuation" (the neighbour's interior end point), "continuation_certified" (the neighbour's
        certified gain), "repaired", "stabilising_start", "none"), ``warm_start_feasible`` (whether the
        neighbour's design met the constraints here), ``start_from_q2`` (the neighbour's q2, nan for the
        first and for a new start), ``step`` (the continuation step), ``interior_cost`` (J after the interior
        point), and for the interval to the next element in sorted q2 (`schedule_continuity`):
        ``jump_next``, ``switch_next``, ``midpoint_abscissa_next``, ``interpolable_next`` (None for the last
        element when the grid does not wrap), ``refine_level`` (0 for the grid's points, k for a midpoint
        inserted at level k, with ``refined_from`` the q2 of its interval's ends) and, with ``carry_branch``,
        ``branch_kept``. ``continuity_of(design)`` rebuilds the `ScheduleContinuity`.

    Raises:
        ValueError: bad grid, unknown options, options for the start design with a start given, a start of
            the wrong shape, a given start that misses the constraints at the first element, or ``refine``
            not an integer >= 0.
        RuntimeError: no start given and the q2 = 0 design found no stabilising gain.
    """
    t_all = time.perf_counter()
    q2 = check_grid("q2_grid", q2_grid)
    if isinstance(refine, bool) or not isinstance(refine, (int, np.integer)) or refine < 0:
        raise ValueError(f"refine must be an integer >= 0 (levels of midpoint refinement), got {refine!r}")
    refine = int(refine)
    if constraints is not None:
        if margin != SCHEDULE_MARGIN or max_pole_magnitude != SCHEDULE_POLE_BOUND:
            raise ValueError("give constraints= or margin= / max_pole_magnitude=, not both")
        spectral = SpectralConstraints.from_objects(constraints)
        margin, max_pole_magnitude = spectral.margin, spectral.max_pole_magnitude
    if not rho > 0 or not margin >= 0 or (max_pole_magnitude is not None and not max_pole_magnitude > 0):
        raise ValueError(f"rho and max_pole_magnitude must be > 0 and margin >= 0, got rho={rho}, margin={margin}, "
                         f"max_pole_magnitude={max_pole_magnitude}")
    margin, rho = float(margin), float(rho)
    bound = None if max_pole_magnitude is None else float(max_pole_magnitude)
    known = set(BARRIER_DEFAULTS) | set(START_OPTIONS)
    unknown = set(design_options) - known
    if unknown:
        raise ValueError(f"unknown optimiser options: {sorted(unknown)} (known: {sorted(known)})")
    start_options = {k: v for k, v in design_options.items() if k in START_OPTIONS}
    barrier_options = {k: v for k, v in design_options.items() if k in BARRIER_DEFAULTS}
    element_solver = _batch_solver(solver, barrier_options, default=BarrierNewton(**BARRIER_DEFAULTS))
    if start is not None and start_options:
        raise ValueError(f"the options {sorted(start_options)} are those of the q2 = 0 start design: "
                         "not with a start given")
    if active_set is None:
        active_set = bound is not None
    if mode == "vmap" and all(d.platform == "cpu" for d in (jax.devices() if devices is None else devices)):
        warnings.warn("gain_schedule(mode='vmap') can deadlock on CPU (batched LAPACK calls in XLA's thread pool); "
                      "running mode='map' instead", RuntimeWarning, stacklevel=2)
        mode = "map"
    if mode not in ("map", "vmap"):
        raise ValueError(f"mode must be 'map' or 'vmap', got {mode!r}")
    start, structure = compensator_start(start, structure, "gain_schedule", SCHEDULE_OBS_INDICES)
    model = arm_model(params)
    if start is not None:
        start.check_plant(fast_subsystem(model, float(q2[0])))
    report = _progress_printer(progress)
    spectral = SpectralConstraints(margin, bound)
    problems, lqr_ok = _problems(model, q2, structure, rho, devices)

    order = np.argsort(q2, kind="stable")
    pos = int(np.argmin(np.abs(q2[order])))  # the anchor's place in sorted order
    anchor = int(order[pos])
    start_kind = "given"
    if start is None:
        problem0 = problems[anchor] if q2[anchor] == 0.0 else _problems(model, [0.0], structure, rho, devices)[0][0]
        if report:
            report(0, q2.size, ": designing the q2 = 0 start")
        d0 = design_compensator(problem0, margin=margin, max_pole_magnitude=bound, tol=tol, active_set=active_set,
                                **{**DEFAULT_START_OPTIONS, **start_options}, **barrier_options)
        if not np.isfinite(d0.cost):
            raise RuntimeError(f"the q2 = 0 start design found no stabilising gain: {d0.message}")
        G_start, start_kind = jnp.asarray(d0.G), "q2=0 design"
    else:
        G_start = jnp.asarray(start.G)
        if not _inside(problems[anchor], G_start, margin, bound):
            raise ValueError(f"the start does not meet the constraints (margin {margin}, bound {bound}) at "
                             f"q2 = {q2[anchor]:.4g}, the first element of the continuation")

    static = (spectral, element_solver.compiled())
    phase = ActiveSet(None)
    q2_all = [float(x) for x in q2]
    interior = [None] * q2.size  # the interior point's end point of each element
    final = [None] * q2.size
    designs = [None] * q2.size
    info: dict[int, dict] = {}

    def design_batch(members):
        """Design ``members`` [(element, neighbour or None, candidates, repair_from)] in one compiled call."""
        todo = []
        for i, nb, candidates, repair_from in members:
            parents[i] = nb
            t0 = time.perf_counter()
            if nb is None and candidates is None:
                G0, kind = G_start, start_kind
                feasible_here = True
            else:
                G0, kind = _start_at(problems[i], candidates, margin, bound, repair_from, spectral if nudge else None)
                feasible_here = kind.startswith("continuation")
            src = other_of[i] if kind.endswith("_other") else nb
            info[i] = dict(info.get(i, {}), start=kind, warm_start_feasible=bool(feasible_here),
                           start_from_q2=float(q2_all[src]) if src is not None and kind != "stabilising_start"
                           else np.nan, start_time_s=time.perf_counter() - t0)
            if G0 is not None:
                todo.append((i, G0))
        if todo:
            batched = (stack_pytrees([problems[i] for i, _ in todo]), jnp.stack([G0 for _, G0 in todo]))
            if mode == "map":  # each element by one one-element program, on any number of processes
                out = process_map(_element_kernel, batched, static=static)
            else:
                out = batch_map(_element_kernel, batched, static=static, devices=devices, pad_to=2, sequential=False)
        for k, (i, G0) in enumerate(todo):
            problem = problems[i]
            G, its = jnp.asarray(out["G"][k]), int(out["iterations"][k])
            feasible = bool(np.all(np.isfinite(np.asarray(G))) and spectral.is_feasible(_eig(problem, G)))
            interior[i] = G if _inside(problem, G, margin, bound) else None
            events = [("start", {})] if info[i]["start"] == "stabilising_start" else []
            info[i]["interior_cost"] = float(ltr_cost(problem, G, check=False)) if feasible else np.inf
            history = None
            G_bar = G
            if active_set and feasible:
                G, face_its, record = phase.phase(problem, G, spectral)
                its += face_its
                events.append(("active_set", record))
                history = dict(active_set=record)
            d = certify(problem, G, margin=margin, max_pole_magnitude=bound, tol=tol, iterations=its, events=events,
                        history=history)
            nb = parents.get(i)
            if carry_branch and G is not G_bar and nb is not None and final[nb] is not None and np.isfinite(d.cost):
                d = _keep_branch(d, problem, G_bar, final[nb], model, structure, rho, devices, q2_all[nb], q2_all[i],
                                 dict(margin=margin, max_pole_magnitude=bound, tol=tol, iterations=its, history=history),
                                 events)
                G = jnp.asarray(d.G)
            if not lqr_ok[i]:
                d = dataclasses.replace(d, converged=False, result=RESULTS.infeasible)
            final[i] = G if np.isfinite(d.cost) else None
            designs[i] = d
        for i, nb, _, _ in members:
            if designs[i] is None:  # no start: the element says so (its gain: the neighbour's, not optimised)
                G = final[nb] if nb is not None and final[nb] is not None else jnp.zeros(problems[i].n_gains)
                d = certify(problems[i], G, margin=margin, max_pole_magnitude=bound, tol=tol)
                designs[i] = dataclasses.replace(d, converged=False, result=RESULTS.no_stabilising_start,
                                                 events=(("warm_start_infeasible", {}),))
                info[i]["interior_cost"] = np.nan

    other_of: dict[int, int] = {}
    parents: dict[int, int | None] = {}
    steps = max(pos, q2.size - 1 - pos)
    done = 0
    for step in range(steps + 1):
        if step == 0:
            members = [(int(order[pos]), None, None, None)]
        else:
            members = []
            for p, d in ((pos + step, 1), (pos - step, -1)):
                if 0 <= p < q2.size:
                    i, nb = int(order[p]), int(order[p - d])
                    members.append((i, nb, _candidates(interior, final, nb, carry_branch), None))
        for i, *_ in members:
            info[i] = dict(step=step, refine_level=0)
        design_batch(members)
        done += len(members)
        if report:
            report(done, q2.size)

    # Adaptive refinement: the midpoint of every interval that is not interpolable, from the end nearer the anchor;
    # with carry_branch, then the far end again from that midpoint (and on outwards while that helps).
    mid_cache: dict[tuple[int, int], float] = {}
    alive = [True] * len(q2_all)

    def interval_alpha(pairs):
        """alpha(A_c) of the interpolant at the midpoint of each (a, b) (element indices), cached."""
        need = [k for k in pairs if k not in mid_cache]
        if need:
            where = [_wrap_angle(q2_all[a] + 0.5 * np.mod(q2_all[b] - q2_all[a], 2 * np.pi)) for a, b in need]
            mid_problems, _ = _problems(model, where, structure, rho, devices)
            for (a, b), p in zip(need, mid_problems):
                mix = (np.asarray(designs[a].G) + np.asarray(designs[b].G)) / 2
                mid_cache[a, b] = float(np.max(_eig(p, mix).real)) if np.all(np.isfinite(mix)) else np.nan
        return np.array([mid_cache[k] for k in pairs])

    def continuity():
        idx = np.flatnonzero(alive)
        qa = np.asarray(q2_all)[idx]
        G_all = np.stack([np.asarray(designs[i].G) for i in idx])
        left, right = interval_ends(qa)
        mid_alpha = interval_alpha([(int(idx[a]), int(idx[b])) for a, b in zip(left, right)])
        cont = schedule_continuity(qa, G_all, cost=np.array([designs[i].cost for i in idx]),
                                   midpoint_abscissa=mid_alpha, margin=margin)
        return dataclasses.replace(cont, left=idx[cont.left], right=idx[cont.right]), G_all

    def new_element(q, wrap=True):
        nonlocal lqr_ok
        i = len(q2_all)
        q2_all.append(_wrap_angle(q) if wrap else float(q))  # a redesign keeps its q2 (pi stays pi)
        new_problem, new_ok = _problems(model, [q2_all[i]], structure, rho, devices)
        problems.append(new_problem[0])
        lqr_ok = np.append(lqr_ok, new_ok)
        for store in (interior, final, designs):
            store.append(None)
        alive.append(True)
        return i

    anchor_q2 = float(q2[anchor])
    distance = lambda i: abs(_wrap_angle(q2_all[i] - anchor_q2))  # noqa: E731
    limit = -INTERPOLATION_MARGIN * margin
    for level in range(1, refine + 1):
        cont, _ = continuity()
        bad = np.flatnonzero(~cont.interpolable)
        if bad.size == 0:
            break
        members, far = [], []
        for j in bad:
            a, b = int(cont.left[j]), int(cont.right[j])
            width = np.mod(q2_all[b] - q2_all[a], 2 * np.pi)
            if not width > REFINE_MIN_WIDTH:  # -pi and pi: one configuration, nothing between them
                continue
            parent, other = (a, b) if (distance(a), designs[a].cost) <= (distance(b), designs[b].cost) else (b, a)
            i = new_element(q2_all[a] + width / 2)
            candidates = _candidates(interior, final, parent, carry_branch) + [
                (k + "_other", G) for k, G in _candidates(interior, final, other, carry_branch)]
            other_of[i] = other
            info[i] = dict(step=info[parent]["step"], refine_level=level,
                           refined_from=(float(q2_all[a]), float(q2_all[b])))
            members.append((i, parent, candidates, final[parent]))
            if carry_branch and distance(other) > distance(parent):
                far.append((i, other))
        if not members:
            break
        design_batch(members)
        done += len(members)
        if report:
            report(done, int(np.sum(alive)), f": refinement level {level}, {len(members)} midpoints")
        # Carry the branch on: the far end of each split interval again, from the midpoint, where the midpoint
        # and the far end still do not interpolate; kept where the new design does, and on outwards from it.
        while far:
            far = [(m, o) for m, o in far if designs[m] is not None and np.isfinite(designs[m].cost)
                   and not interval_alpha([_ordered(m, o, q2_all)])[0] <= limit]
            if not far:
                break
            redo = []
            for m, o in far:
                i = new_element(q2_all[o], wrap=False)
                info[i] = dict(info[o], refine_level=level, redesigned_from=float(q2_all[m]))
                redo.append((i, m, _candidates(interior, final, m, True), final[m]))
            design_batch(redo)
            done += len(redo)
            nxt = []
            for (m, o), (i, *_) in zip(far, redo):
                if np.isfinite(designs[i].cost) and interval_alpha([_ordered(m, i, q2_all)])[0] <= limit:
                    alive[o] = False
                    alive[i] = True
                    onward = _farther_neighbour(i, alive, q2_all, distance)
                    if onward is not None:
                        nxt.append((i, onward))
                else:
                    alive[i] = False
            if report:
                report(done, int(np.sum(alive)), f": refinement level {level}, {len(redo)} carried on")
            far = nxt

    for i in range(len(q2_all)):
        if designs[i] is not None:
            designs[i] = dataclasses.replace(designs[i], stats={
                **designs[i].stats, **info[i], "K_full": np.asarray(problems[i].K_full),
                "lqr_stable": bool(lqr_ok[i])})
    live = np.flatnonzero(alive)
    if refine:  # the elements in increasing q2 (the grid and its inserted midpoints)
        keep = live[np.argsort(np.asarray(q2_all)[live], kind="stable")]
    else:
        keep = live
    cont, G_all = continuity()
    nexts = {int(a): j for j, a in enumerate(cont.left)}
    new_index = {int(old): new for new, old in enumerate(keep)}
    out_designs = []
    for i in keep:
        d = designs[i]
        j = nexts.get(int(i))
        extra = dict(jump_next=None, switch_next=None, midpoint_abscissa_next=None, interpolable_next=None,
                     next_index=None)
        if j is not None:
            extra = dict(jump_next=float(cont.jump[j]), switch_next=bool(cont.switch[j]),
                         midpoint_abscissa_next=float(cont.midpoint_abscissa[j]),
                         interpolable_next=bool(cont.interpolable[j]), next_index=new_index[int(cont.right[j])])
        out_designs.append(dataclasses.replace(
            d, stats={**d.stats, **extra, "schedule_wall_time_s": time.perf_counter() - t_all}))
    return stack_designs(out_designs, grid={"q2": np.asarray(q2_all)[keep]})


def _ordered(a, b, q2_all):
    """(a, b) in the order of an interval of `interval_ends` (the one of smaller q2 first, unless across +-pi)."""
    return (a, b) if np.mod(q2_all[b] - q2_all[a], 2 * np.pi) <= np.pi else (b, a)


def _farther_neighbour(i, alive, q2_all, distance):
    """The live neighbour of element i (in q2 around the circle) farther from the anchor than i, or None."""
    live = [k for k in range(len(q2_all)) if alive[k] and k != i]
    if not live:
        return None
    ahead = min(live, key=lambda k: np.mod(q2_all[k] - q2_all[i], 2 * np.pi))
    behind = min(live, key=lambda k: np.mod(q2_all[i] - q2_all[k], 2 * np.pi))
    out = [k for k in (ahead, behind) if distance(k) > distance(i) + 1e-12]
    return out[0] if out else None


def _candidates(interior, final, nb, certified_first=False):
    """The neighbour's designs as starts: its interior end point, then its certified gain (the other way round
    with ``certified_first``: ``carry_branch``, where the certified gain is the one the schedule interpolates)."""
    pairs = (("continuation", interior[nb]), ("continuation_certified", final[nb]))
    return [(k, G) for k, G in (pairs[::-1] if certified_first else pairs) if G is not None]


def _wrap_angle(q2: float) -> float:
    """q2 wrapped to [-pi, pi) (host float; an angle already there is returned unchanged)."""
    q2 = float(q2)
    return q2 if -np.pi <= q2 < np.pi else float(np.mod(q2 + np.pi, 2 * np.pi) - np.pi)


def continuity_of(schedule: Design) -> ScheduleContinuity:
    """The `ScheduleContinuity` a `gain_schedule` result carries in its elements' stats.

    Arguments:
        schedule: a batched `jflex.Design` from `gain_schedule`.

    Returns:
        The `ScheduleContinuity` (intervals in the order of `interval_ends`).

    Raises:
        ValueError: a design without the schedule's stats.
    """
    if schedule.batch_size is None or "jump_next" not in schedule.stats[0]:
        raise ValueError("continuity_of needs a gain_schedule result (a batched Design with the schedule's stats)")
    q2 = np.asarray(schedule.q2)
    left, _ = interval_ends(q2)
    mids = np.array([schedule.stats[int(a)]["midpoint_abscissa_next"] for a in left], dtype=float)
    return schedule_continuity(q2, schedule.G, cost=schedule.cost, midpoint_abscissa=mids, margin=float(schedule.margin))
