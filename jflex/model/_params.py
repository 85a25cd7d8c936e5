"""Physical parameters of the two-link flexible arm (paper Section 4).

All masses in kg, lengths in m, inertias in kg m^2, flexural rigidities EI in N m^2.
The links are uniform Euler-Bernoulli beams, so each link's density is
m_i / l_i, its centre of mass sits at l_i / 2 and its inertia about its joint is
m_i l_i^2 / 3 (0.0667 kg m^2 for the case study; the paper prints 0.066).
"""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

from ..validation import as_real_array, check_option, check_range
from . import _paper


def _pair(value, name: str) -> Array:
    arr = as_real_array(f"ArmParams.{name}", value)
    if arr.shape != (2,):
        raise ValueError(f"ArmParams.{name} must be a pair (link 1, link 2), got shape {arr.shape}")
    return arr


def _scalar(value, name: str) -> Array:
    arr = as_real_array(f"ArmParams.{name}", value)
    if arr.shape != ():
        raise ValueError(f"ArmParams.{name} must be a scalar, got shape {arr.shape}")
    return arr



#: Fields that must be positive, and fields that may be zero (payload, gravity).
_POSITIVE = ("link_lengths", "link_masses", "flexural_rigidities", "hub_inertias", "hub2_mass")
_NONNEGATIVE = ("payload_mass", "payload_inertia", "gravity")


class ArmParams(eqx.Module):
    """Physical parameters of the planar two-link flexible arm.

    A frozen pytree (an ``equinox.Module``): every field is a float64 array leaf, so
    the parameters can be vmapped over (payload sweeps, EI scalings) and
    differentiated. Every field is validated at construction: finite, positive (payload
    and gravity: >= 0); concrete values raise ``ValueError``, traced ones carry an
    ``equinox.error_if`` (a runtime error inside ``jit``/``vmap``).

    Attributes:
        link_lengths: (l1, l2), m.
        link_masses: (m1, m2), kg (uniform density m_i / l_i).
        flexural_rigidities: (EI1, EI2), N m^2.
        hub_inertias: (J_h1, J_h2), kg m^2; hub 1 turns with q1, hub 2 with the base
            of link 2 (q1 + q2 + tip slope of link 1).
        hub2_mass: m_h2, the hub mass at joint 2, kg.
        payload_mass: m_p at the tip of link 2, kg.
        payload_inertia: J_p of the payload about the tip, kg m^2.
        gravity: g, m/s^2, acting along -y of the base frame; 0 (horizontal plane) by default.

    The defaults are the case-study data of Section 4 with EI = 1 N m^2 (the
    "stated" arm); `ArmParams.paper_mu()` gives the stiffer arm whose mu equals the
    printed 0.0503.
    """

    link_lengths: Float[Array, "2"]
    link_masses: Float[Array, "2"]
    flexural_rigidities: Float[Array, "2"]
    hub_inertias: Float[Array, "2"]
    hub2_mass: Float[Array, ""]
    payload_mass: Float[Array, ""]
    payload_inertia: Float[Array, ""]
    gravity: Float[Array, ""]

    def __init__(
        self,
        link_lengths=(_paper.LINK_LENGTH, _paper.LINK_LENGTH),
        link_masses=(_paper.LINK_MASS, _paper.LINK_MASS),
        flexural_rigidities=(_paper.FLEXURAL_RIGIDITY, _paper.FLEXURAL_RIGIDITY),
        hub_inertias=(_paper.HUB_INERTIA, _paper.HUB_INERTIA),
        hub2_mass=_paper.HUB2_MASS,
        payload_mass=_paper.PAYLOAD_MASS,
        payload_inertia=_paper.PAYLOAD_INERTIA,
        gravity=0.0,
    ):
        self.link_lengths = _pair(link_lengths, "link_lengths")
        self.link_masses = _pair(link_masses, "link_masses")
        self.flexural_rigidities = _pair(flexural_rigidities, "flexural_rigidities")
        self.hub_inertias = _pair(hub_inertias, "hub_inertias")
        self.hub2_mass = _scalar(hub2_mass, "hub2_mass")
        self.payload_mass = _scalar(payload_mass, "payload_mass")
        self.payload_inertia = _scalar(payload_inertia, "payload_inertia")
        self.gravity = _scalar(gravity, "gravity")
        # Ranges: concrete values raise ValueError here; traced ones (a vmapped payload sweep, say)
        # carry an equinox.error_if, so one bad element fails the computation instead of misleading.
        for name in _POSITIVE:
            setattr(self, name, check_range(f"ArmParams.{name}", getattr(self, name), lower=0.0, strict_lower=True))
        for name in _NONNEGATIVE:
            setattr(self, name, check_range(f"ArmParams.{name}", getattr(self, name), lower=0.0))

    @property
    def link_densities(self) -> Float[Array, "2"]:
        """rho_i = m_i / l_i, kg/m (uniform links)."""
        return self.link_masses / self.link_lengths

    @property
    def link_inertias(self) -> Float[Array, "2"]:
        """Inertia of each uniform link about its own joint, m_i l_i^2 / 3."""
        return self.link_masses * self.link_lengths**2 / 3.0

    @property
    def link2_centre_of_mass(self) -> Float[Array, ""]:
        """Distance of link 2's centre of mass from joint 2, l2 / 2 (0.5 m in the paper)."""
        return self.link_lengths[1] / 2.0

    def tip_loads(self) -> tuple[Float[Array, "2"], Float[Array, "2"]]:
        """Clamped-mass tip loads (M_L, J_L) of each link.

        For link 1 everything beyond joint 2: hub 2, link 2 and the payload, the
        inertia taken about joint 2 with the payload at distance l2. For link 2 the
        payload alone.

        Returns:
            (M_L, J_L), each of shape (2,) [link].
        """
        l2 = self.link_lengths[1]
        m2 = self.link_masses[1]
        ML1 = self.hub2_mass + m2 + self.payload_mass
        JL1 = self.hub_inertias[1] + m2 * l2**2 / 3.0 + self.payload_inertia + self.payload_mass * l2**2
        return jnp.stack([ML1, self.payload_mass]), jnp.stack([JL1, self.payload_inertia])

    def replace(self, **changes) -> "ArmParams":
        """A copy with some fields changed (validated again)."""
        fields = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        fields.update(changes)
        return ArmParams(**fields)

    def scale_stiffness(self, factor) -> "ArmParams":
        """A copy with both flexural rigidities multiplied by ``factor``.

        Scaling EI by c scales K by c and mu by 1/c and leaves K_tilde, H'22s and
        H'21s, hence the fast design in the tau time scale, unchanged.
        """
        return self.replace(flexural_rigidities=self.flexural_rigidities * factor)

    @classmethod
    def paper_mu(cls, mu: float = _paper.MU, **kwargs) -> "ArmParams":
        """The case-study arm with EI scaled so that mu = 1/min(k_ij) equals the paper's 0.0503.

        With the stated masses this means EI of about 41.7 N m^2 on both links
        (the stated EI = 1 N m^2 gives mu of about 2.1: no time-scale separation).

        Arguments:
            mu: the target perturbation parameter (default: the printed 0.0503).
            **kwargs: other `ArmParams` fields.

        Returns:
            An `ArmParams` whose model has ``two_time_scale(...).mu == mu``.
        """
        from ._modes import clamped_modes

        mu = check_option("mu", mu, lower=0.0, strict_lower=True)
        base = cls(**kwargs)
        k_min = float(jnp.min(clamped_modes(base).stiffness))
        return base.scale_stiffness(1.0 / (mu * k_min))

    @classmethod
    def paper_implied(cls, mu: float | None = _paper.MU, **kwargs) -> "ArmParams":
        """The arm whose model reproduces the printed H'22s and H'21s (Section 4).

        Not the stated data: a hub mass at joint 2 of 1 kg (stated: 0.2 kg), and the
        printed link inertia 0.066 kg m^2 in place of m l^2 / 3 = 0.0667, entered as
        hub inertias 0.1 + (0.066 - m l^2 / 3) (a link's rigid inertia about its
        joint enters M and link 1's tip inertia exactly like the hub inertia there).
        A least-squares fit of all masses and inertias to the 24 printed entries
        returns the stated values except m_h2 = 1.001 (docs/model_vs_paper.md).
        EI is scaled so that mu equals the printed 0.0503 (EI = 66.6 N m^2); the
        printed mu is *not* explained by any convention tried with EI = 1.

        Arguments:
            mu: target perturbation parameter (default the printed 0.0503); None
                keeps EI = 1 N m^2.
            **kwargs: other `ArmParams` fields.

        Returns:
            The `ArmParams` of the paper-implied arm.
        """
        m, l = _paper.LINK_MASS, _paper.LINK_LENGTH
        dJ = _paper.LINK_INERTIA - m * l**2 / 3.0
        kwargs.setdefault("hub2_mass", _paper.HUB2_MASS_IMPLIED)
        kwargs.setdefault("hub_inertias", (_paper.HUB_INERTIA + dJ, _paper.HUB_INERTIA + dJ))
        return cls(**kwargs) if mu is None else cls.paper_mu(mu, **kwargs)
