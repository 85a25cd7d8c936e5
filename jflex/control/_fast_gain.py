"""The fast-control gain: the one law closed around the fast subsystem (eq. 14b), in the fast time scale tau.

A `FastGain` holds one of the paper's two fast laws:

- full state (eq. 15): u_f = -K x, x = (z_f, dz_f/dtau), K = [K_Pf K_Df] (m, s);
  the closed loop is A - B K.
- fixed-order compensator (eq. 17): u_f = u_t = -H0 w,
  dw/dtau = P0 w + P_w u_t - N y, y = C x, with the gain G = [N P_w] (p, r + m) of
  eq. (20e) and the `CompensatorStructure` that gives H0 and P0 (eq. 18-19); the
  closed loop is A~ - B~ G C~ (eq. 20, 23).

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

FULL_STATE = "full_state"
COMPENSATOR = "compensator"


class FastGain(eqx.Module):
    """A fast-control gain: a full-state K (eq. 15) or a compensator G = [N P_w] with its structure (eq. 17).

    Arguments:
        gain: the full-state gain K (m, s), u_f = -K x; or, with ``structure``, the
            compensator gain G = [N P_w] (p, r + m).
        structure: the `CompensatorStructure` of G (None: a full-state gain). Static.

    Raises:
        ValueError: a gain that is not a 2-D array, or a G whose shape does not fit
            its structure (p = structure.order rows, more than m columns).
    """

    gain: Float[Array, "a b"]
    structure: CompensatorStructure | None = eqx.field(static=True, default=None)

    def __init__(self, gain, structure: CompensatorStructure | None = None):
        self.gain = jnp.asarray(gain, dtype=jnp.float64)
        if structure is not None and not isinstance(structure, CompensatorStructure):
            structure = CompensatorStructure(tuple(structure))
        self.structure = structure

    def __check_init__(self):
        shape = tuple(jnp.shape(self.gain))
        if len(shape) != 2:
            raise ValueError(f"a fast gain is a 2-D array, got shape {shape}")
        if self.structure is not None:
            p, m = self.structure.order, self.structure.n_inputs
            if shape[0] != p or shape[1] <= m:
                raise ValueError(f"the compensator gain G must be ({p}, r + {m}) for {self.structure}, got {shape}")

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
        """The full-state gain K (u_f = -K x)."""
        self._need(False, "K")
        return self.gain

    @property
    def G(self) -> Float[Array, "p q"]:
        """The compensator gain G = [N P_w] (eq. 20e)."""
        self._need(True, "G")
        return self.gain

    @property
    def N(self) -> Float[Array, "p r"]:
        """The compensator's gain on y (eq. 17c)."""
        return self.structure.split(self.G)[0]

    @property
    def P_w(self) -> Float[Array, "p m"]:
        """The compensator's gain on u_t (eq. 17c)."""
        return self.structure.split(self.G)[1]

    @property
    def order(self) -> int:
        """The compensator order p (0 for a full-state gain)."""
        return 0 if self.structure is None else self.structure.order

    def compensator_matrices(self):
        """(F, N_in, H_out) with dw/dtau = F w + N_in y, u_t = H_out w: F = P0 - P_w H0, N_in = -N, H_out = -H0 (eq. 17)."""
        return self.structure.compensator_matrices(self.G)

    def loop_arguments(self) -> tuple[Any, CompensatorStructure | None]:
        """(controller, structure) as the `jflex.design` robustness functions take them: (K, None) or ((N, P_w), structure)."""
        if self.structure is None:
            return self.gain, None
        return self.structure.split(self.gain), self.structure

    # ------------------------------------------------------------------ closed around a plant

    def closed_loop(self, plant: FastSubsystem) -> Float[Array, "n n"]:
        """The closed-loop matrix: A - B K, or A~ - B~ G C~ (eq. 20, 23)."""
        if self.structure is None:
            return plant.A - plant.B @ self.gain
        A_aug, B_aug, C_aug = self.structure.augment(plant.A, plant.B, plant.C)
        return A_aug - B_aug @ self.gain @ C_aug

    def loop_state_space(self, plant: FastSubsystem):
        """(A_L, B_L, C_L) of the loop transfer L(s) = C_L (sI - A_L)^-1 B_L, broken at the plant input."""
        return loop_state_space(plant, *self.loop_arguments())

    def check_plant(self, plant: FastSubsystem) -> None:
        """Raise ValueError unless the gain's shape fits the plant (A, B, C)."""
        s, m = np.shape(plant.B)
        if self.structure is None:
            if np.shape(self.gain) != (m, s):
                raise ValueError(f"the full-state gain K must be ({m}, {s}) for this plant, got {np.shape(self.gain)}")
            return
        r, p = np.shape(plant.C)[0], self.structure.order
        if m != self.structure.n_inputs:
            raise ValueError(f"the plant has {m} inputs, the compensator structure {self.structure.n_inputs}")
        if np.shape(self.gain) != (p, r + m):
            raise ValueError(f"the compensator gain G must be ({p}, {r + m}) for this plant, got {np.shape(self.gain)}")


def fast_gain(design: Any, structure: CompensatorStructure | None = None) -> FastGain:
    """A `FastGain` from a design result or a gain.

    Arguments:
        design: a `FastGain` (returned as is); a `FullStateDesign` (its K); a
            compensator result with ``G`` and ``structure`` (a `jflex.Design`,
            a `jflex.multi_model_design` result); a pair (N, P_w) with ``structure``;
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
