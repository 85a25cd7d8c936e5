"""The exact trust-region step (Moré and Sorensen 1983), shared by the interior point and the active-set phase."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp


def trust_region_step(g, H, radius):
    """Exact solution of min g.p + p.H p / 2 over |p| <= radius (Moré-Sorensen, bisection on lambda)."""
    return trust_region_step_eigh(g, jnp.linalg.eigh(0.5 * (H + H.T)), radius)


def trust_region_step_eigh(g, eigh, radius):
    """`trust_region_step` from ``eigh`` = (e, V), the eigendecomposition of the symmetric H."""
    e, V = eigh
    gp = V.T @ g
    # Every offset is relative to the size of H (equivariant when g and H are scaled together, as they are when
    # the cost's units change): an absolute one left a problem whose Hessian is of order 1e-18 with no step.
    size = jnp.max(jnp.abs(e)) + jnp.finfo(e.dtype).tiny
    lo = jnp.maximum(0.0, -e[0])
    lo = lo + 1e-12 * size

    def norm(lam):
        return jnp.linalg.norm(gp / (e + lam))

    hi = lo + jnp.linalg.norm(g) / radius + size

    def body(_, bracket):
        a, b = bracket
        mid = jnp.sqrt(a * b)
        too_long = norm(mid) > radius
        return jnp.where(too_long, mid, a), jnp.where(too_long, b, mid)

    newton_ok = (e[0] > 0) & (jnp.linalg.norm(gp / jnp.where(e > 0, e, 1.0)) <= radius)
    lam = jnp.where(norm(lo) <= radius, lo, jax.lax.fori_loop(0, 80, body, (lo, hi))[1])
    lam = jnp.where(newton_ok, 0.0, lam)
    return -V @ (gp / (e + lam))


class TrustRegionUpdate(eqx.Module):
    """The acceptance of a trust-region step and the radius update (apart from the step itself).

    With ratio = actual / predicted decrease (-1 where the trial value is not finite or nothing is
    predicted): the step is accepted if ratio > ``accept_ratio`` (and the caller's extra test holds);
    the radius shrinks to ``shrink`` times the radius (or times min(|p|, radius) with
    ``shrink_to_step``) if the step is rejected or ratio < ``shrink_ratio``, and doubles (at most
    ``max_radius``) if ratio > ``grow_ratio`` with |p| > ``grow_fraction`` times the radius.
    ``noise`` > 0 accepts a step whose predicted decrease and rise of f are within noise |f| (next to a
    stationary point the ratio is rounding noise; else the region would collapse there).
    Used by the interior point (`jflex.design.BarrierNewton`) and the face method (`jflex.design.FaceNewton`).
    The fields are static: they choose the branches of the update (a new value compiles anew).
    """

    accept_ratio: float = eqx.field(static=True, default=1e-4)
    shrink_ratio: float = eqx.field(static=True, default=0.25)
    shrink: float = eqx.field(static=True, default=0.25)
    shrink_to_step: bool = eqx.field(static=True, default=True)
    grow_ratio: float = eqx.field(static=True, default=0.75)
    grow_fraction: float = eqx.field(static=True, default=0.99)
    max_radius: float = eqx.field(static=True, default=10.0)
    noise: float = eqx.field(static=True, default=0.0)

    def ratio(self, f, f_new, predicted):
        """(ratio, in_noise) of a trial value f_new against f with the predicted decrease."""
        ratio = jnp.where(jnp.isfinite(f_new) & (predicted > 0), (f - f_new) / predicted, -1.0)
        if self.noise == 0.0:
            return ratio, jnp.asarray(False)
        noise = self.noise * jnp.finfo(f.dtype).eps * jnp.abs(f)
        in_noise = jnp.isfinite(f_new) & (predicted >= 0) & (predicted <= noise) & (f_new <= f + noise)
        return jnp.where(in_noise, 1.0, ratio), in_noise

    def accept(self, f, f_new, ratio, in_noise):
        if self.noise == 0.0:
            return ratio > self.accept_ratio
        return (ratio > self.accept_ratio) & ((f_new < f) | in_noise)

    def radius(self, radius, ratio, accept, step_norm):
        """The next radius."""
        small = jnp.minimum(step_norm, radius) if self.shrink_to_step else radius
        grow = (ratio > self.grow_ratio) & (step_norm > self.grow_fraction * radius)
        if self.shrink_to_step:  # the interior point's form (a rejected step has ratio < shrink_ratio)
            return jnp.where(ratio < self.shrink_ratio, self.shrink * small,
                             jnp.where(grow, jnp.minimum(2 * radius, self.max_radius), radius))
        return jnp.where(accept, jnp.where(accept & grow, 2.0 * radius, radius), self.shrink * small)
