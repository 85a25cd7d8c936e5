"""A fast gain scheduled in q2: the gains of a grid of designs, interpolated in the measured joint-2 angle.

The fast subsystem (eq. 14b) depends on the configuration through q2 alone
(H'22s(q2), H'21s(q2), eq. 5b; mu = 1 / min k_ij does not depend on q2, so every
design of a schedule is in the same fast time scale tau). A design made at one q2
holds only near it; a gain schedule designs at every q2 of a grid (full-state LQR
K*(q2), eq. 15, and the compensator's G(q2) = [N(q2) P_w(q2)], eq. 17, 20e: the
batched `jflex.Design` of `jflex.gain_schedule`) and the controller uses, at every
control sample t_k, the gain interpolated at the measured q2(t_k).

`ScheduledGain` builds that gain. It is not a class of its own: it returns the
one fast-gain type, a `jflex.FastGain` with a q2 grid (``gain`` holds the node
values with a leading axis over the grid; ``at(q2)`` is the fixed gain at q2), so
that everything that takes a `FastGain` (`jflex.paper_controllers`, the composite
controllers, `jflex.Scenario.controllers`, `jflex.tune`) takes a schedule.

**Interpolation.** Piecewise linear in q2 between neighbouring nodes, q2 first
wrapped to [-pi, pi) (the arm is the same at q2 and q2 + 2 pi). On a grid that
covers the circle (its gap across +-pi no wider than its widest interval) the
interpolation is periodic: between the last node and the first node + 2 pi it runs
across +-pi, so the gain is continuous all round; a grid with both -pi and pi
must give them the same gain (they are one configuration). On a grid that covers
an arc only, q2 outside it gets the nearest end's gain (constant), and the gain
jumps at +-pi. Why linear: it reproduces every node, it is continuous, the gain
between two nodes lies on the segment between the two designs (a cubic spline can
leave their hull and overshoot), and its rate dG/dq2 is bounded by the nodes'
largest difference quotient. The interpolation is g_i + w (g_{i+1} - g_i), so a
constant schedule is exactly the fixed gain.

**Switching.** Where two neighbouring designs lie on different branches their mix
can destabilise the loop however fine the grid: `switch_where_unstable` gives such
an interval a switch point, and the gain there is one node's or the other's
(``FastGain.switch``), chosen where the worse of the two frozen loops is most
stable.

**Why interpolating a compensator with its own state is safe, and where it is not.**

- *Fixed coordinates.* The compensator is in the observer canonical form of eq.
  (17-19): H0 and P0 are fixed by the observability indices, only N and P_w vary
  with q2. Every node's compensator is therefore a realisation in the same
  coordinates: w means the same thing at every q2 (u_t = -H0 w reads the same
  components of w everywhere, and H0 does not vary, so the fast torque does not
  jump when the gains change). Interpolating (N, P_w) changes the coefficients of
  one realisation. Interpolating realisations given in per-node coordinates (a
  balanced or modal form from independent designs) would not be: similar
  realisations T_i w differ from node to node, and a combination of their
  matrices is a system unrelated to either design.
- *Frozen q2.* At each node the closed loop A~ - B~ G C~ of the fast subsystem
  is stable with the design margin (each element of a certified schedule). A
  combination of two stabilising gains need not stabilise, so the nodes do not
  certify the gains between them: check the interpolated gain on a finer grid
  (``gain.at(q2)`` at every q2 of it, e.g. `jflex.sweep` of each), and a jump in
  the gains between neighbours (a change of branch) makes that check essential.
- *Slow variation.* With q2 moving, the fast loop is a linear system whose matrix
  varies in tau at the rate d/dtau = sqrt(mu) q2_dot d/dq2, O(sqrt(mu)) on the fast
  time scale. Frozen-time stability with a uniform margin plus a small enough rate
  of variation gives exponential stability of the time-varying loop (Desoer 1969,
  "Slowly varying system x' = A(t) x"; the rate bound those theorems give is
  conservative, and jflex does not compute it). Linear interpolation keeps the rate
  bounded (dG/dq2 jumps at the nodes, but stays bounded). The evidence jflex gives
  instead is the loop linearised at rest along the path (`jflex.linearised_loop`,
  `jflex.tuning.path_decay_rates`) and the nonlinear simulation; neither is a proof
  for a fast manoeuvre, in which q2_dot is not small.
- *Sampling.* At each sample the compensator's exact zero-order-hold
  discretisation is recomputed for G(q2(t_k)) (q2 frozen over the 1 ms interval,
  `jflex.CompositeOutputControl`), so a constant schedule runs exactly the fixed
  compensator's discretisation.
"""

from __future__ import annotations

from typing import Any

import jax.numpy as jnp
import numpy as np

from ..design import CompensatorStructure

#: The two fast laws (`jflex.FastGain.kind`): the compensator of eq. (17) and the full-state gain of eq. (15).
COMPENSATOR = "compensator"
FULL_STATE = "full_state"
KINDS = (COMPENSATOR, FULL_STATE)


def ScheduledGain(  # noqa: N802 (the issue's name: a constructor of the one fast-gain type)
    schedule: Any = None,
    *,
    q2_grid=None,
    gains=None,
    structure: CompensatorStructure | None = None,
    kind: str = COMPENSATOR,
    periodic: bool | None = None,
    certified_only: bool = False,
) -> FastGain:
    """A `jflex.FastGain` scheduled in q2, from a gain schedule or from arrays (module docstring).

    Arguments:
        schedule: a batched `jflex.Design` over q2 as `jflex.gain_schedule` returns it
            (``schedule.q2`` the grid; per element ``G`` = [N P_w] and ``stats[i]["K_full"]``,
            the redesigned full-state LQR gain). None: give ``q2_grid`` and ``gains``.
        q2_grid: (n,) the grid, rad, strictly increasing, finite, within [-pi, pi], n >= 2
            (only without ``schedule``).
        gains: (n, a, b) the gain at each node: full-state K*(q2_i) (m, s), or with
            ``structure`` the compensator's G(q2_i) = [N P_w] (p, r + m) (only without ``schedule``).
        structure: the `CompensatorStructure` of a compensator given by arrays (from a
            schedule: the schedule's own).
        kind: from a schedule, which gain to take: "compensator" (G, default) or
            "full_state" (K_full).
        periodic: interpolate across +-pi (module docstring); None: when the grid
            covers the circle (its gap across +-pi no wider than its widest interval).
        certified_only: from a schedule, keep only the elements whose certificate
            says converged (the interpolation bridges the others); False keeps every element.

    Returns:
        A `jflex.FastGain` with ``q2_grid`` (``is_scheduled``; ``gain`` the (n, a, b) node
        values; ``at(q2)`` the fixed gain at q2).

    Raises:
        ValueError: both or neither of ``schedule`` and ``(q2_grid, gains)``; a schedule
            that is not a design batched over q2, or one without ``K_full`` for kind
            "full_state"; an unknown kind; a grid that is not 1-D with at least 2 points,
            not finite, not strictly increasing or outside [-pi, pi]; gains of the wrong
            shape or not finite; a structure that does not fit the gains; a periodic
            grid with both -pi and pi and different gains there; fewer than 2 certified
            elements with ``certified_only``.
    """
    # FastGain's module imports this one (the grid checks, the interpolation); the type is taken at the call.
    from ._fast_gain import FastGain

    if kind not in KINDS:
        raise ValueError(f"ScheduledGain: kind must be one of {KINDS}, got {kind!r}")
    if schedule is None:
        if q2_grid is None or gains is None:
            raise ValueError("ScheduledGain needs a schedule (a batched jflex.Design over q2) or q2_grid and gains")
        return FastGain(gains, structure, q2_grid=q2_grid, periodic=periodic)
    if q2_grid is not None or gains is not None:
        raise ValueError("ScheduledGain: give a schedule or (q2_grid, gains), not both")
    q2, values, structure = _from_design(schedule, kind, structure, certified_only)
    return FastGain(values, structure, q2_grid=q2, periodic=periodic)


def _from_design(schedule, kind, structure, certified_only):
    """(q2, node gains, structure or None) of a batched design over q2."""
    n = getattr(schedule, "batch_size", None)
    grid = getattr(schedule, "grid", None)
    if n is None or not isinstance(grid, dict) or "q2" not in grid:
        raise ValueError("ScheduledGain: schedule must be a batched jflex.Design over q2 (as jflex.gain_schedule "
                         f"returns it, with schedule.q2), got {type(schedule).__name__}"
                         + (" without a batch" if n is None else " without a q2 grid"))
    q2 = np.asarray(grid["q2"], dtype=np.float64)
    if kind == COMPENSATOR:
        structure = schedule.structure if structure is None else structure
        if not isinstance(structure, CompensatorStructure):
            raise ValueError("ScheduledGain: a compensator schedule needs its CompensatorStructure "
                             f"(the schedule's is {type(structure).__name__}; pass structure=...)")
        values = np.asarray(schedule.G, dtype=np.float64)
    else:
        stats = schedule.stats
        missing = [i for i in range(n) if "K_full" not in (stats[i] or {})]
        if missing:
            raise ValueError(f"ScheduledGain(kind='full_state'): elements {missing[:5]} of the schedule have no "
                             "stats['K_full'] (the full-state LQR gain jflex.gain_schedule records)")
        values = np.stack([np.asarray(stats[i]["K_full"], dtype=np.float64) for i in range(n)])
        structure = None
    if certified_only:
        keep = np.asarray(schedule.converged, dtype=bool).reshape(n)
        if keep.sum() < 2:
            raise ValueError(f"ScheduledGain(certified_only=True): {int(keep.sum())} of {n} elements are certified "
                             "(converged); a schedule needs at least 2")
        q2, values = q2[keep], values[keep]
    return q2, values, structure


def check_schedule_grid(q2_grid) -> np.ndarray:
    """The q2 grid of a schedule as a float64 array, or a ValueError naming what is wrong (eager).

    A 1-D grid of at least 2 finite, strictly increasing angles within [-pi, pi] (rad).
    """
    arr = np.asarray(q2_grid, dtype=np.float64)
    if arr.ndim != 1 or arr.size < 2:
        raise ValueError(f"q2_grid must be a 1-D grid of at least 2 angles (rad), got shape {arr.shape}")
    bad = ~np.isfinite(arr)
    if bad.any():
        raise ValueError(f"q2_grid has {int(bad.sum())} non-finite value(s) at index {np.flatnonzero(bad)[:5].tolist()}")
    steps = np.diff(arr)
    if np.any(steps <= 0):
        i = int(np.flatnonzero(steps <= 0)[0])
        raise ValueError(f"q2_grid must be strictly increasing: q2_grid[{i}] = {arr[i]:.6g} >= "
                         f"q2_grid[{i + 1}] = {arr[i + 1]:.6g}")
    tol = 1e-12 * np.pi
    if arr[0] < -np.pi - tol or arr[-1] > np.pi + tol:
        raise ValueError(f"q2_grid must lie within [-pi, pi] (wrap the angles), got [{arr[0]:.6g}, {arr[-1]:.6g}]")
    return np.clip(arr, -np.pi, np.pi)


def covers_circle(q2_grid: np.ndarray) -> bool:
    """Whether a (checked) grid covers the circle: its gap across +-pi is no wider than its widest interval."""
    gap = q2_grid[0] + 2 * np.pi - q2_grid[-1]
    return bool(gap <= np.max(np.diff(q2_grid)) * (1 + 1e-9))


def schedule_nodes(q2_grid: np.ndarray, gains: np.ndarray | None, periodic: bool | None):
    """The nodes a schedule keeps, and whether it is periodic (eager; `jflex.FastGain` calls it).

    Arguments:
        q2_grid: the grid checked by `check_schedule_grid`.
        gains: (n, a, b) the node values (None: not concrete, not checked).
        periodic: True, False, or None for `covers_circle`.

    Returns:
        (grid, keep, periodic): a periodic grid holding both -pi and pi (one configuration) keeps -pi only
        (``keep`` the indices kept), after checking that the two gains agree to 1e-8 of the largest gain.

    Raises:
        ValueError: a periodic grid over more than the circle, or different gains at -pi and pi.
    """
    periodic = covers_circle(q2_grid) if periodic is None else bool(periodic)
    keep = np.arange(q2_grid.size)
    if periodic and q2_grid[-1] - q2_grid[0] >= 2 * np.pi * (1 - 1e-12):  # both -pi and pi
        if gains is not None:
            diff = float(np.max(np.abs(gains[-1] - gains[0])))
            if not diff <= 1e-8 * max(float(np.max(np.abs(gains))), 1e-300):
                raise ValueError(f"q2_grid holds both -pi and pi (one configuration) with gains that differ by "
                                 f"{diff:.3g}: a periodic schedule needs them equal (pass periodic=False, or drop one)")
        keep = keep[:-1]
    if periodic and keep.size < 2:
        raise ValueError("a periodic schedule needs at least 2 distinct configurations")
    return q2_grid[keep], keep, periodic


def wrap_angle(q2):
    """q2 wrapped to [-pi, pi) (traceable); an angle already there is returned unchanged (no rounding)."""
    inside = (q2 >= -jnp.pi) & (q2 < jnp.pi)
    return jnp.where(inside, q2, jnp.mod(q2 + jnp.pi, 2 * jnp.pi) - jnp.pi)


def interpolate_in_q2(q2_grid, gains, q2, periodic: bool, switch=None):
    """The gain at q2: piecewise linear between the nodes (module docstring); jit, vmap and grad compatible.

    Arguments:
        q2_grid: (n,) the increasing node angles in [-pi, pi] (static: a tuple or numpy array).
        gains: (n, a, b) the node values (traced).
        q2: scalar angle, rad (any real: wrapped to [-pi, pi)).
        periodic: whether the nodes close the circle (then the interval from the last node to the
            first + 2 pi runs across +-pi).
        switch: None, or one entry per interval (n - 1; n with ``periodic``, the last the interval
            across +-pi, its point unwrapped above the last node) as `check_switch_points` returns
            them: NaN where the interval interpolates, else the angle at which the gain switches from
            the interval's first node to its second (no blend; `switch_where_unstable`); None is NaN.

    Returns:
        (a, b) the interpolated gain g_i + w (g_{i+1} - g_i), w in [0, 1] (g_i or g_{i+1} itself on a
        switched interval).
    """
    nodes = np.asarray(q2_grid, dtype=np.float64)
    if periodic:
        nodes = np.concatenate([nodes, [nodes[0] + 2 * np.pi]])
        gains = jnp.concatenate([gains, gains[:1]], axis=0)
    nodes = jnp.asarray(nodes)
    x = wrap_angle(jnp.asarray(q2, dtype=jnp.float64))
    if periodic:
        x = jnp.where(x < nodes[0], x + 2 * jnp.pi, x)
    x = jnp.clip(x, nodes[0], nodes[-1])
    i = jnp.clip(jnp.searchsorted(nodes, x, side="right") - 1, 0, nodes.shape[0] - 2)
    w = (x - nodes[i]) / (nodes[i + 1] - nodes[i])
    out = gains[i] + w * (gains[i + 1] - gains[i])
    if switch is None:
        return out
    at = jnp.asarray(np.array([np.nan if a is None else a for a in switch], dtype=np.float64))[i]
    return jnp.where(jnp.isnan(at), out, jnp.where(x < at, gains[i], gains[i + 1]))


def check_switch_points(q2_grid: np.ndarray, periodic: bool, switch) -> tuple[float, ...]:
    """The switch points of a scheduled gain, checked (eager; `jflex.FastGain` calls it).

    Arguments:
        q2_grid: the kept grid of the gain.
        periodic: whether it is periodic.
        switch: one value per interval (n - 1, or n with ``periodic``: the last one the interval from the last
            node across +-pi to the first, given in [-pi, pi) or unwrapped), NaN where it interpolates.

    Returns:
        The points as a tuple, None where the interval interpolates (a static field: NaN would not compare
        equal to itself), the periodic interval's unwrapped above the last node.

    Raises:
        ValueError: the wrong number of points, or a point outside its interval.
    """
    nodes = np.asarray(q2_grid, dtype=np.float64)
    if periodic:
        nodes = np.concatenate([nodes, [nodes[0] + 2 * np.pi]])
    points = np.array([np.nan if a is None else a for a in np.asarray(switch, dtype=object).reshape(-1)],
                      dtype=np.float64)
    if points.size != nodes.size - 1:
        raise ValueError(f"switch needs one point per interval of the grid ({nodes.size - 1}"
                         f"{', the last across +-pi' if periodic else ''}), got {points.size}")
    if periodic and np.isfinite(points[-1]) and points[-1] < nodes[-2]:
        points[-1] += 2 * np.pi
    for k, at in enumerate(points):
        if not np.isnan(at) and not nodes[k] < at <= nodes[k + 1]:
            raise ValueError(f"switch point {k} ({at:.6g} rad) must lie in its interval ({nodes[k]:.6g}, "
                             f"{nodes[k + 1]:.6g}] or be NaN (interpolate)")
    return tuple(None if np.isnan(x) else float(x) for x in points)


def switch_where_unstable(model, gain, *, samples: int = 41):
    """Switch, instead of interpolating, on the intervals of a scheduled compensator where the interpolated
    gain does not stabilise the frozen fast loop.

    Where two neighbouring designs lie on different branches (a jump in the gains, `jflex.gain_schedule`'s
    continuity report) their mix can be far from both and destabilise the loop between them, however fine
    the grid. Each node's gain stabilises its own plant with the design margin, and its neighbours' plants
    nearly so: on such an interval the gain switches from one node's to the other's at the angle where
    the worse of the two frozen loops is most stable. For every interval [q_i, q_{i+1}], at ``samples``
    equally spaced angles (ends included), with numpy's eigenvalues of A~ - B~ G C~ of the plant there:
    if the linear interpolant's spectral abscissa is negative at all of them, the interval interpolates;
    else its switch point s minimises max(max over [q_i, s) of alpha with G_i, max over [s, q_{i+1}] of
    alpha with G_{i+1}). The switch is a jump in (N, P_w) of a compensator in fixed coordinates: the
    torque u_t = -H0 w does not jump, the compensator's dynamics do (the time-varying loop is then a
    switched one: frozen stability on each side, no proof for a fast manoeuvre; the evidence is the
    simulation, docs/fly_schedule.md).

    Not traceable: eager numpy, on concrete gains (a design-time step, like building the schedule).

    Arguments:
        model: the `jflex.ArmParams` or `jflex.ArmModel` of the schedule.
        gain: a scheduled compensator (`jflex.ScheduledGain` of a compensator schedule).
        samples: angles per interval (>= 3).

    Returns:
        (the gain with its switch points, one dict per interval: ``q2_from``, ``q2_to``, ``switch_at``
        (None where it interpolates), ``worst_abscissa`` (the largest abscissa on the interval's samples
        with the gain chosen) and ``interpolated_abscissa`` (the linear interpolant's)).

    Raises:
        ValueError: a gain that is not a scheduled compensator, samples < 3.
    """
    from ..model import fast_subsystem

    if not getattr(gain, "is_scheduled", False) or gain.structure is None:
        raise ValueError("switch_where_unstable needs a scheduled compensator (jflex.ScheduledGain of a "
                         "compensator schedule)")
    if not (isinstance(samples, (int, np.integer)) and samples >= 3):
        raise ValueError(f"samples must be an integer >= 3, got {samples!r}")
    structure = gain.structure
    nodes = np.asarray(gain.q2_grid)
    G = np.asarray(gain.gain)
    if gain.periodic:
        nodes, G = np.concatenate([nodes, [nodes[0] + 2 * np.pi]]), np.concatenate([G, G[:1]])
    plants = {}

    def abscissa(x, g):
        key = float(x)
        if key not in plants:
            plants[key] = tuple(np.asarray(m) for m in structure.augment(*fast_subsystem(model, key)))
        A, B, C = plants[key]
        return float(np.max(np.linalg.eigvals(A - B @ g @ C).real))

    points, report = [], []
    for k in range(nodes.size - 1):
        xs = np.linspace(nodes[k], nodes[k + 1], samples)
        lin = np.array([abscissa(x, G[k] + (x - nodes[k]) / (nodes[k + 1] - nodes[k]) * (G[k + 1] - G[k]))
                        for x in xs])
        row = dict(q2_from=float(nodes[k]), q2_to=float(nodes[k + 1]), interpolated_abscissa=float(lin.max()))
        if lin.max() < 0:
            points.append(np.nan)
            report.append(dict(row, switch_at=None, worst_abscissa=float(lin.max())))
            continue
        first = np.array([abscissa(x, G[k]) for x in xs])
        second = np.array([abscissa(x, G[k + 1]) for x in xs])
        # Switching at xs[j]: the first node's gain on xs[:j], the second's on xs[j:].
        worst = [max(first[:j].max(), second[j:].max()) for j in range(1, samples)]
        j = 1 + int(np.argmin(worst))
        points.append(float(xs[j]))
        report.append(dict(row, switch_at=float(xs[j]), worst_abscissa=float(min(worst))))
    from ._fast_gain import FastGain

    switched = FastGain(gain.gain, structure, q2_grid=gain.q2_grid, periodic=gain.periodic, switch=points)
    return switched, report
