"""The exact trust-region step (Moré and Sorensen 1983), shared by the interior point and the active-set phase."""

from __future__ import annotations

import jax
import jax.numpy as jnp


def trust_region_step(g, H, radius):
    """Exact solution of min g.p + p.H p / 2 over |p| <= radius (Moré-Sorensen, bisection on lambda)."""
    return trust_region_step_eigh(g, jnp.linalg.eigh(0.5 * (H + H.T)), radius)


def trust_region_step_eigh(g, eigh, radius):
    """`trust_region_step` from ``eigh`` = (e, V), the eigendecomposition of the symmetric H."""
    e, V = eigh
    gp = V.T @ g
    lo = jnp.maximum(0.0, -e[0])
    lo = lo + 1e-12 * jnp.maximum(1.0, jnp.max(jnp.abs(e)))

    def norm(lam):
        return jnp.linalg.norm(gp / (e + lam))

    hi = lo + jnp.linalg.norm(g) / radius + 1.0

    def body(_, bracket):
        a, b = bracket
        mid = jnp.sqrt(a * b)
        too_long = norm(mid) > radius
        return jnp.where(too_long, mid, a), jnp.where(too_long, b, mid)

    newton_ok = (e[0] > 0) & (jnp.linalg.norm(gp / jnp.where(e > 0, e, 1.0)) <= radius)
    lam = jnp.where(norm(lo) <= radius, lo, jax.lax.fori_loop(0, 80, body, (lo, hi))[1])
    lam = jnp.where(newton_ok, 0.0, lam)
    return -V @ (gp / (e + lam))
