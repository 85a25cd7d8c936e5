"""A manoeuvre to tune on: the paper's rest-to-rest profile between two joint configurations (Section 4).

A `Scenario` is one closed-loop run of `jflex.tune`'s cost: the reference
q_d(t) of the paper's (1 - cos) velocity profile from ``q_start`` to ``q_end`` in
T seconds (`jflex.ReferenceTrajectory`), simulated to ``t_final``, optionally on
another arm (a heavier payload, another EI). Its array leaves (q_start, q_end,
T, the arm's parameters) can be stacked and vmapped over; ``t_final`` is static
(it sets the number of control intervals).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ..control import ReferenceTrajectory, paper_controllers
from ..model import ArmParams
from ..model import paper as _paper
from ..validation import is_concrete


def _pair(value, name):
    arr = jnp.asarray(value, dtype=jnp.float64)
    if arr.shape != (2,):
        raise ValueError(f"Scenario: {name} must be the two joint angles (q1, q2) in rad, shape (2,), got shape {arr.shape}")
    if is_concrete(arr) and not np.all(np.isfinite(np.asarray(arr))):
        raise ValueError(f"Scenario: {name} must be finite, got {np.asarray(arr)}")
    return arr


class Scenario(eqx.Module):
    """One manoeuvre of the paper's profile: q_d from q_start to q_end in T seconds, run to t_final.

    Arguments:
        q_start: (2,) q_d(0), rad (the arm starts at rest there, d = 0).
        q_end: (2,) q_d(T), rad.
        T: the manoeuvre's duration, s (paper: 4 s); the residual vibration is
            measured over [T, t_final].
        t_final: end of the run, s (static; must exceed T; a whole number of
            control periods, checked where it is simulated).
        params: the arm of this scenario (`jflex.ArmParams`, e.g. a heavier
            payload); None: the arm `jflex.tune` is given.

    Raises:
        ValueError: angles not of shape (2,) or not finite, T not positive and
            finite, t_final not larger than T, params not an `ArmParams`.
    """

    q_start: Float[Array, 2]
    q_end: Float[Array, 2]
    T: Float[Array, ""]
    t_final: float = eqx.field(static=True)
    params: ArmParams | None

    def __init__(self, q_start, q_end, T, t_final: float = 8.0, params: ArmParams | None = None):
        self.q_start = _pair(q_start, "q_start")
        self.q_end = _pair(q_end, "q_end")
        T = jnp.asarray(T, dtype=jnp.float64)
        if T.shape != ():
            raise ValueError(f"Scenario: T must be a scalar duration in s, got shape {T.shape}")
        if is_concrete(T) and not (np.isfinite(float(T)) and float(T) > 0):
            raise ValueError(f"Scenario: T must be a positive, finite duration in s, got {float(T)}")
        self.T = T
        try:
            t_final = float(t_final)
        except (TypeError, ValueError):
            raise ValueError(f"Scenario: t_final must be a number of seconds, got {t_final!r}") from None
        if not np.isfinite(t_final) or (is_concrete(T) and not t_final > float(T)):
            raise ValueError(f"Scenario: t_final = {t_final} s must be finite and exceed T = {float(T)} s "
                             "(the residual vibration is measured over [T, t_final])")
        self.t_final = t_final
        if params is not None and not isinstance(params, ArmParams):
            raise ValueError(f"Scenario: params must be a jflex.ArmParams or None, got {type(params).__name__}")
        self.params = params

    @classmethod
    def paper(cls, t_final: float = 8.0, params: ArmParams | None = None) -> Scenario:
        """The paper's manoeuvre: q_d from (0, -pi/2) to (0, 0) rad in T = 4 s."""
        return cls(_paper.MANOEUVRE_Q0, _paper.MANOEUVRE_QF, _paper.MANOEUVRE_T, t_final, params)

    def reference(self) -> ReferenceTrajectory:
        """The `jflex.ReferenceTrajectory` q_d(t) of this manoeuvre."""
        return ReferenceTrajectory(self.q_start, self.q_end, self.T)

    def controllers(self, params: ArmParams | None = None, fast=None, zs_rate: str = "slow_model") -> dict:
        """The slow and composite controllers for this manoeuvre, as `jflex.paper_controllers` gives them for the
        paper's: the paper's slow gains with this scenario's reference q_d(t), and the fast gains ``fast``.

        Arguments:
            params: the arm the controllers compute with (perfect compensation) and the fast gains are designed
                on when ``fast`` is None; None: the scenario's own arm.
            fast: what `jflex.paper_controllers` takes as ``design``: None or "model" (designed on the arm's
                fast subsystem at q2 = 0), a `jflex.FastGain`, fixed or scheduled in q2 (`jflex.ScheduledGain`),
                or a dict {"full_state": FastGain, "compensator": FastGain}.
            zs_rate: how the full-state law forms dz_f/dt (`jflex.CompositeFullStateControl`).

        Returns:
            {"slow": ..., "composite_full_state": ... for a full-state gain, "composite_output": ... for a
            compensator}; simulate them with ``theta0`` at rest at ``q_start`` (`jflex.simulate`'s default: the
            reference's q_d(0)).

        Raises:
            ValueError: no arm (neither ``params`` nor the scenario's), or what `jflex.paper_controllers` raises.
        """
        arm = self.params if params is None else params
        if arm is None:
            raise ValueError("Scenario.controllers: give params (the scenario has no arm of its own)")
        return paper_controllers(arm, fast, reference=self.reference(), zs_rate=zs_rate)

    def describe(self) -> dict:
        """Plain numbers (for reports): q_start, q_end (rad), T, t_final (s), payload_mass (kg, None: the tuned arm's)."""
        return {
            "q_start": np.asarray(self.q_start).tolist(),
            "q_end": np.asarray(self.q_end).tolist(),
            "T": float(self.T),
            "t_final": self.t_final,
            "payload_mass": None if self.params is None else float(self.params.payload_mass),
        }


def stack_scenarios(scenarios, params: ArmParams):
    """Group scenarios by t_final and stack each group's leaves (params None -> ``params``).

    Returns:
        list of (t_final, indices, (q_start, q_end, T, params) stacked along axis 0).
    """
    groups: dict[float, list[int]] = {}
    for i, s in enumerate(scenarios):
        groups.setdefault(s.t_final, []).append(i)
    out = []
    for t_final, idx in groups.items():
        members = [scenarios[i] for i in idx]
        arms = [params if s.params is None else s.params for s in members]
        stacked_params = jax.tree.map(lambda *xs: jnp.stack(xs), *arms)
        out.append((t_final, idx, (jnp.stack([s.q_start for s in members]), jnp.stack([s.q_end for s in members]),
                                   jnp.stack([s.T for s in members]), stacked_params)))
    return out
