"""The fast-control gain: the one law closed around the fast subsystem (eq. 14b), in the fast time scale tau.

A `FastGain` holds one of the paper's two fast laws:

- full state (eq. 15): u_f = -K x, x = (z_f, dz_f/dtau), K = [K_Pf K_Df] (m, s);
  the closed loop is A - B K.
- fixed-order compensator (eq. 17): u_f = u_t = -H0 w,
  dw/dtau = P0 w + P_w u_t - N y, y = C x, with the gain G = [N P_w] (p, r + m) of
  eq. (20e) and the `CompensatorStructure` that gives H0 and P0 (eq. 18-19); the
  closed loop is A~ - B~ G C~ (eq. 20, 23).

Either law can be fixed or scheduled in q2: a scheduled `FastGain` holds the gain
at every node of a q2 grid (``gain`` with a leading axis over ``q2_grid``) and
``at(q2)`` is the fixed gain interpolated at q2 (`jflex.ScheduledGain` builds one
from a `jflex.gain_schedule`; how and why the interpolation is safe:
jflex/control/_scheduled_gain.py). The composite controllers evaluate it at the
measured q2 at every control sample.

The composite controllers (`CompositeFullStateControl`, `CompositeOutputControl`),
the robustness sweeps (`jflex.batch.sweep`), the gain schedules and the reports
all take a `FastGain`; `fast_gain` makes one from a design result.
"""

from __future__ import annotations

from typing import Any

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ..design import CompensatorStructure, FullStateDesign, loop_state_space
from ..model import FastSubsystem
from ..validation import is_concrete
from ._scheduled_gain import (
    COMPENSATOR,
    FULL_STATE,
    ScheduledGain,
    check_schedule_grid,
    check_switch_points,
    interpolate_in_q2,
    schedule_nodes,
)


class FastGain(eqx.Module):
    """A fast-control gain: a full-state K (eq. 15) or a compensator G = [N P_w] with its structure (eq. 17),
    fixed or scheduled in q2.

    Arguments:
        gain: the full-state gain K (m, s), u_f = -K x; or, with ``structure``, the
            compensator gain G = [N P_w] (p, r + m). With ``q2_grid``: the gain at
            every node, (n, m, s) or (n, p, r + m).
        structure: the `CompensatorStructure` of G (None: a full-state gain). Static.
        q2_grid: None (a fixed gain) or the (n,) grid of a scheduled gain, rad:
            strictly increasing, finite, within [-pi, pi], n >= 2. Static (a tuple).
        periodic: a scheduled gain only: interpolate across +-pi; None: when the grid
            covers the circle (jflex/control/_scheduled_gain.py). A periodic grid
            holding both -pi and pi keeps the node at -pi only (the same
            configuration; their gains must agree). Static.
        switch: a scheduled gain only: None (interpolate everywhere), or one point per interval
            where the gain switches from one node's to the next's instead of interpolating (NaN:
            interpolate there; `jflex.switch_where_unstable` chooses them). Static.

    Raises:
        ValueError: a gain that is not a 2-D array (3-D with a grid, its leading axis
            the grid's length), a G whose shape does not fit its structure (p =
            structure.order rows, more than m columns), a bad grid, non-finite
            scheduled gains, ``periodic`` without a grid.
    """

    gain: Float[Array, "..."]
    structure: CompensatorStructure | None = eqx.field(static=True, default=None)
    q2_grid: tuple[float, ...] | None = eqx.field(static=True, default=None)
    periodic: bool = eqx.field(static=True, default=False)
    switch: tuple[float, ...] | None = eqx.field(static=True, default=None)

    def __init__(self, gain, structure: CompensatorStructure | None = None, q2_grid=None,
                 periodic: bool | None = None, switch=None):
        gain = jnp.asarray(gain, dtype=jnp.float64)
        if structure is not None and not isinstance(structure, CompensatorStructure):
            structure = CompensatorStructure(tuple(structure))
        self.structure = structure
        if q2_grid is None:
            if periodic is not None or switch is not None:
                raise ValueError("periodic and switch belong to a scheduled gain: give q2_grid too")
            self.gain, self.q2_grid, self.periodic, self.switch = gain, None, False, None
            return
        grid = check_schedule_grid(q2_grid)
        if gain.ndim != 3 or gain.shape[0] != grid.size:
            raise ValueError(f"a scheduled gain is an (n_q2, a, b) array with n_q2 = {grid.size} nodes of q2_grid, "
                             f"got gains of shape {tuple(gain.shape)}")
        values = np.asarray(gain) if is_concrete(gain) else None
        if values is not None and not np.all(np.isfinite(values)):
            bad = np.flatnonzero(~np.all(np.isfinite(values.reshape(grid.size, -1)), axis=1))
            raise ValueError(f"the scheduled gains are not finite at nodes {bad[:5].tolist()} "
                             f"(q2 = {np.round(grid[bad[:5]], 4).tolist()})")
        grid, keep, periodic = schedule_nodes(grid, values, periodic)
        self.gain = gain if keep.size == gain.shape[0] else gain[keep]
        self.q2_grid = tuple(float(x) for x in grid)
        self.periodic = periodic
        self.switch = None if switch is None else check_switch_points(grid, periodic, switch)

    def __check_init__(self):
        shape = tuple(jnp.shape(self.gain))
        if self.q2_grid is None and len(shape) != 2:
            raise ValueError(f"a fast gain is a 2-D array, got shape {shape}")
        if self.q2_grid is not None and (len(shape) != 3 or shape[0] != len(self.q2_grid)):
            raise ValueError(f"a scheduled gain is an ({len(self.q2_grid)}, a, b) array, got shape {shape}")
        if self.structure is not None:
            p, m = self.structure.order, self.structure.n_inputs
            if shape[-2] != p or shape[-1] <= m:
                what = "each node's compensator gain G" if self.q2_grid is not None else "the compensator gain G"
                raise ValueError(f"{what} must be ({p}, r + {m}) for {self.structure}, got {shape[-2:]}")

    @classmethod
    def full_state(cls, K) -> "FastGain":
        """The full-state gain K (m, s) of u_f = -K x (eq. 15)."""
        return cls(K)

    @classmethod
    def compensator(cls, G, structure: CompensatorStructure) -> "FastGain":
        """The compensator with gain G = [N P_w] (eq. 20e), or a pair (N, P_w), and its structure (eq. 17-19)."""
        if not isinstance(structure, CompensatorStructure):
            structure = CompensatorStructure(tuple(structure))
        if isinstance(G, tuple):
            G = structure.join(*G)
        return cls(G, structure)

    @classmethod
    def scheduled(cls, q2_grid, gains, structure: CompensatorStructure | None = None,
                  periodic: bool | None = None) -> "FastGain":
        """The gain scheduled over ``q2_grid``: (n, m, s) full-state gains, or with ``structure`` (n, p, r + m)
        compensator gains (`jflex.ScheduledGain` builds one from a `jflex.gain_schedule`)."""
        return cls(gains, structure, q2_grid=q2_grid, periodic=periodic)

    # ------------------------------------------------------------------ scheduled in q2

    @property
    def is_scheduled(self) -> bool:
        """Whether the gain is scheduled in q2 (``q2_grid`` set)."""
        return self.q2_grid is not None

    @property
    def q2(self) -> np.ndarray | None:
        """The grid of a scheduled gain as an array, rad (None for a fixed gain)."""
        return None if self.q2_grid is None else np.asarray(self.q2_grid)

    def at(self, q2) -> "FastGain":
        """The fixed gain at q2 (rad; traceable): a scheduled gain interpolated piecewise linearly in q2
        wrapped to [-pi, pi), or switched on the intervals of ``switch`` (jflex/control/_scheduled_gain.py),
        a fixed gain itself."""
        if self.q2_grid is None:
            return self
        return FastGain(interpolate_in_q2(self.q2_grid, self.gain, q2, self.periodic, self.switch), self.structure)

    def _need_fixed(self, name: str):
        if self.q2_grid is not None:
            raise ValueError(f"{name} belongs to a fixed gain; this one is scheduled in q2: take gain.at(q2) first")

    # ------------------------------------------------------------------ what it holds

    @property
    def kind(self) -> str:
        """``"full_state"`` or ``"compensator"``."""
        return FULL_STATE if self.structure is None else COMPENSATOR

    @property
    def is_compensator(self) -> bool:
        return self.structure is not None

    def _need(self, compensator: bool, name: str):
        if self.is_compensator != compensator:
            raise ValueError(f"{name} belongs to a {COMPENSATOR if compensator else FULL_STATE} gain; this one is {self.kind}")

    @property
    def K(self) -> Float[Array, "m s"]:
        """The full-state gain K (u_f = -K x); of a scheduled gain its (n, m, s) node values."""
        self._need(False, "K")
        return self.gain

    @property
    def G(self) -> Float[Array, "p q"]:
        """The compensator gain G = [N P_w] (eq. 20e); of a scheduled gain its (n, p, r + m) node values."""
        self._need(True, "G")
        return self.gain

    @property
    def N(self) -> Float[Array, "p r"]:
        """The compensator's gain on y (eq. 17c) (of a scheduled gain: at every node)."""
        return self.G[..., : self.G.shape[-1] - self.structure.n_inputs]

    @property
    def P_w(self) -> Float[Array, "p m"]:
        """The compensator's gain on u_t (eq. 17c) (of a scheduled gain: at every node)."""
        return self.G[..., self.G.shape[-1] - self.structure.n_inputs:]

    @property
    def order(self) -> int:
        """The compensator order p (0 for a full-state gain)."""
        return 0 if self.structure is None else self.structure.order

    def compensator_matrices(self):
        """(F, N_in, H_out) with dw/dtau = F w + N_in y, u_t = H_out w: F = P0 - P_w H0, N_in = -N, H_out = -H0 (eq. 17)."""
        self._need_fixed("compensator_matrices")
        return self.structure.compensator_matrices(self.G)

    def loop_arguments(self) -> tuple[Any, CompensatorStructure | None]:
        """(controller, structure) as the `jflex.design` robustness functions take them: (K, None) or ((N, P_w), structure)."""
        self._need_fixed("loop_arguments")
        if self.structure is None:
            return self.gain, None
        return self.structure.split(self.gain), self.structure

    # ------------------------------------------------------------------ closed around a plant

    def closed_loop(self, plant: FastSubsystem) -> Float[Array, "n n"]:
        """The closed-loop matrix: A - B K, or A~ - B~ G C~ (eq. 20, 23)."""
        self._need_fixed("closed_loop")
        if self.structure is None:
            return plant.A - plant.B @ self.gain
        A_aug, B_aug, C_aug = self.structure.augment(plant.A, plant.B, plant.C)
        return A_aug - B_aug @ self.gain @ C_aug

    def loop_state_space(self, plant: FastSubsystem):
        """(A_L, B_L, C_L) of the loop transfer L(s) = C_L (sI - A_L)^-1 B_L, broken at the plant input."""
        self._need_fixed("loop_state_space")
        return loop_state_space(plant, *self.loop_arguments())

    def check_plant(self, plant: FastSubsystem) -> None:
        """Raise ValueError unless the gain's shape (of a scheduled gain: each node's) fits the plant (A, B, C)."""
        s, m = np.shape(plant.B)
        shape = np.shape(self.gain)[-2:]
        if self.structure is None:
            if shape != (m, s):
                raise ValueError(f"the full-state gain K must be ({m}, {s}) for this plant, got {shape}")
            return
        r, p = np.shape(plant.C)[0], self.structure.order
        if m != self.structure.n_inputs:
            raise ValueError(f"the plant has {m} inputs, the compensator structure {self.structure.n_inputs}")
        if shape != (p, r + m):
            raise ValueError(f"the compensator gain G must be ({p}, {r + m}) for this plant, got {shape}")


def fast_gain(design: Any, structure: CompensatorStructure | None = None) -> FastGain:
    """A `FastGain` from a design result or a gain.

    Arguments:
        design: a `FastGain` (returned as is); a `FullStateDesign` (its K); a
            compensator result with ``G`` and ``structure`` (a `jflex.Design`,
            a `jflex.multi_model_design` result); a batched `jflex.Design` over q2
            (`jflex.gain_schedule`: its compensator schedule, `jflex.ScheduledGain`);
            a pair (N, P_w) with ``structure``;
            or an array: G when ``structure`` is given, else the full-state K.
        structure: the `CompensatorStructure` when ``design`` does not carry it.

    Returns:
        The `FastGain`.

    Raises:
        ValueError: a compensator without a structure, or a gain of the wrong shape.
    """
    if isinstance(design, FastGain):
        return design
    if isinstance(design, FullStateDesign):
        return FastGain.full_state(design.K)
    if getattr(design, "batch_size", None) is not None:  # a batched design: a gain schedule over q2
        return ScheduledGain(design, structure=structure)
    if hasattr(design, "G"):
        structure = getattr(design, "structure", None) if structure is None else structure
        if structure is None:
            raise ValueError(f"a compensator gain needs its CompensatorStructure (pass structure=...); "
                             f"{type(design).__name__} has none")
        return FastGain.compensator(design.G, structure)
    if isinstance(design, tuple):
        if structure is None:
            raise ValueError("a compensator given as (N, P_w) needs its CompensatorStructure (pass structure=...)")
        return FastGain.compensator(design, structure)
    if structure is not None:
        return FastGain.compensator(design, structure)
    return FastGain.full_state(design)
