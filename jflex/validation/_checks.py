"""Argument checks shared by the whole library: concrete-or-traced, matrix shapes.

These are the validation layer's primitives: every public function that takes a
matrix converts and checks it here, so the messages name the argument.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float


def is_concrete(*xs) -> bool:
    """Whether none of ``xs`` is a JAX tracer (so Python-level checks can run on their values).

    Arguments:
        *xs: arrays or tracers.

    Returns:
        True outside ``jit``/``vmap``/``grad`` tracing.
    """
    return not any(isinstance(x, jax.core.Tracer) for x in xs)


def as_matrix(name: str, x: ArrayLike) -> Float[Array, "a b"]:
    """``x`` as a float64 2-D array, or ``ValueError`` naming ``name``.

    Arguments:
        name: the argument's name, for the message.
        x: array-like.

    Returns:
        The float64 matrix.
    """
    x = jnp.asarray(x, dtype=jnp.float64)
    if x.ndim != 2:
        raise ValueError(f"{name} must be a 2-D matrix, got shape {x.shape}")
    return x


def as_square(name: str, x: ArrayLike) -> Float[Array, "n n"]:
    """``x`` as a float64 square matrix, or ``ValueError`` naming ``name``.

    Arguments:
        name: the argument's name, for the message.
        x: array-like.

    Returns:
        The float64 square matrix.
    """
    x = as_matrix(name, x)
    if x.shape[0] != x.shape[1]:
        raise ValueError(f"{name} must be square, got shape {x.shape}")
    return x
