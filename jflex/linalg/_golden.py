"""Golden-section search: the minimum of a unimodal scalar function on an interval."""

from __future__ import annotations

from typing import Callable

import jax.numpy as jnp
import numpy as np

#: g = (sqrt(5) - 1) / 2, the factor the bracket shrinks by at every step.
GOLDEN = 0.5 * (np.sqrt(5.0) - 1.0)


def golden_section_search(f: Callable, lo, hi, steps: int):
    """Minimise a unimodal scalar function on [lo, hi] by golden-section search.

    The bracket [a, b] = [lo, hi] holds two interior points c = b - g (b - a) and
    d = a + g (b - a), g = (sqrt(5) - 1) / 2. Each step keeps [a, d] if
    f(c) < f(d), else [c, b], and evaluates f at the one new interior point, so
    the bracket shrinks by the factor g per step. The steps are a fixed number
    and unrolled (no while loop), so the search runs under jit and vmap, eagerly
    too.

    Arguments:
        f: the scalar function, JAX-traceable when the search is traced; it is
            called steps + 2 times.
        lo, hi: the interval, lo < hi (scalars, traced or not).
        steps: the number of steps (a Python int).

    Returns:
        (x, f(x)): the better of the two final interior points and its value.
    """

    def step(state):
        a, b, c, d, fc, fd = state
        left = fc < fd  # the minimum lies in [a, d]
        a, b = jnp.where(left, a, c), jnp.where(left, d, b)
        x_new = jnp.where(left, b - GOLDEN * (b - a), a + GOLDEN * (b - a))
        f_new = f(x_new)
        c, d, fc, fd = (
            jnp.where(left, x_new, d),
            jnp.where(left, c, x_new),
            jnp.where(left, f_new, fd),
            jnp.where(left, fc, f_new),
        )
        return a, b, c, d, fc, fd

    c = hi - GOLDEN * (hi - lo)
    d = lo + GOLDEN * (hi - lo)
    state = (lo, hi, c, d, f(c), f(d))
    # Unrolled, not a fori_loop: a while loop in the vmapped, sharded sweep kernel (jflex.batch.sweep)
    # hung in execution with jax 0.10.2 on 2 host CPU devices (the single-device run was fine).
    for _ in range(steps):
        state = step(state)
    _, _, c, d, fc, fd = state
    return jnp.where(fc < fd, c, d), jnp.minimum(fc, fd)
