"""Argument checks shared by the whole library: the validation layer.

Every public function that takes an array or an option converts and checks it
here, so that bad input raises an error that names the argument, instead of
flowing through as NaN or a wrong number:

- shapes and dtypes (real, float64): always, at trace time;
- finiteness and ranges of concrete (non-traced) values: a ``ValueError`` at
  the call;
- finiteness and ranges of traced values (inside ``jit``, ``vmap``, ``grad``):
  `check_finite` and `check_range` attach an ``equinox.error_if``, a runtime
  error with the same message, where the caller asks for it.
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float


def is_concrete(*xs) -> bool:
    """Whether none of ``xs`` is a JAX tracer (so Python-level checks can run on their values).

    Arguments:
        *xs: arrays or tracers.

    Returns:
        True outside ``jit``/``vmap``/``grad`` tracing.
    """
    return not any(isinstance(x, jax.core.Tracer) for x in xs)


def as_real_array(name: str, x: ArrayLike) -> Float[Array, "..."]:
    """``x`` as a float64 array; ``TypeError`` naming ``name`` if it is complex or not numeric.

    Arguments:
        name: the argument's name, for the message.
        x: array-like.

    Returns:
        The float64 array (no finiteness check: see `check_finite`).
    """
    dtype = getattr(x, "dtype", None)
    if dtype is None:
        try:
            x = jnp.asarray(x)  # (tuples of tracers convert here, not with numpy)
            dtype = x.dtype
        except Exception as exc:  # ragged lists, strings and the like
            raise TypeError(f"{name} must be a real array, got {type(x).__name__} ({exc})") from None
    if jnp.issubdtype(dtype, jnp.complexfloating):
        raise TypeError(f"{name} must be real, got a complex array (dtype {dtype})")
    if not (jnp.issubdtype(dtype, jnp.floating) or jnp.issubdtype(dtype, jnp.integer) or jnp.issubdtype(dtype, jnp.bool_)):
        raise TypeError(f"{name} must be a real array, got dtype {dtype}")
    return jnp.asarray(x, dtype=jnp.float64)


def check_finite(name: str, x: Array, *, traced: bool = True) -> Array:
    """``x`` unchanged if every entry is finite; else an error naming ``name``.

    Arguments:
        name: the argument's name, for the message.
        x: array (concrete or traced).
        traced: whether to attach a runtime check (``equinox.error_if``) when
            ``x`` is traced; concrete values are always checked.

    Returns:
        ``x``.

    Raises:
        ValueError: concrete ``x`` with NaN or inf entries.
    """
    if is_concrete(x):
        arr = np.asarray(x)
        if not np.all(np.isfinite(arr)):
            bad = int(np.size(arr) - np.count_nonzero(np.isfinite(arr)))
            raise ValueError(f"{name} must be finite, got {bad} non-finite entr{'y' if bad == 1 else 'ies'} (NaN or inf)")
        return x
    if traced:
        return eqx.error_if(x, ~jnp.all(jnp.isfinite(x)), f"{name} must be finite (NaN or inf found)")
    return x


def check_range(name: str, x: Array, *, lower: float | None = None, upper: float | None = None,
                strict_lower: bool = False, traced: bool = True) -> Array:
    """``x`` unchanged if every entry is finite and within the bounds; else an error naming ``name``.

    Arguments:
        name: the argument's name, for the message.
        x: array or scalar (concrete or traced).
        lower, upper: the bounds (None: unbounded).
        strict_lower: ``x > lower`` instead of ``x >= lower``.
        traced: whether to attach an ``equinox.error_if`` when ``x`` is traced.

    Returns:
        ``x``.

    Raises:
        ValueError: concrete ``x`` out of range or not finite.
    """
    x = check_finite(name, x, traced=traced)
    rel = ">" if strict_lower else ">="
    low = ("positive" if strict_lower else ">= 0") if lower == 0 else f"{rel} {lower:g}" if lower is not None else ""
    what = " and ".join(s for s in (low, f"<= {upper:g}" if upper is not None else "") if s)
    if is_concrete(x):
        arr = np.asarray(x)
        ok = np.ones(arr.shape, bool)
        if lower is not None:
            ok &= (arr > lower) if strict_lower else (arr >= lower)
        if upper is not None:
            ok &= arr <= upper
        if not np.all(ok):
            shown = arr if arr.size == 1 else arr[~ok]
            raise ValueError(f"{name} must be {what}, got {shown}")
        return x
    if traced:
        bad = jnp.zeros(jnp.shape(x), bool)
        if lower is not None:
            bad |= (x <= lower) if strict_lower else (x < lower)
        if upper is not None:
            bad |= x > upper
        return eqx.error_if(x, jnp.any(bad), f"{name} must be {what}")
    return x


def check_option(name: str, value, *, lower: float | None = None, upper: float | None = None,
                 strict_lower: bool = False, integer: bool = False) -> float | int:
    """A Python option (a number that selects work, never traced): finite, in range, of the right kind.

    Arguments:
        name: the option's name, for the message.
        value: the number.
        lower, upper, strict_lower: the bounds, as in `check_range`.
        integer: require an integer.

    Returns:
        ``value`` as a float (or an int if ``integer``).

    Raises:
        TypeError: not a real number (or not an integer where one is needed).
        ValueError: not finite, or out of range.
    """
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)) and not (
            hasattr(value, "shape") and np.shape(value) == () and is_concrete(value)):
        raise TypeError(f"{name} must be a real number, got {type(value).__name__}")
    number = float(value)
    if not math.isfinite(number):
        raise ValueError(f"{name} must be finite, got {value}")
    if integer and number != int(number):
        raise TypeError(f"{name} must be an integer, got {value}")
    check_range(name, np.asarray(number), lower=lower, upper=upper, strict_lower=strict_lower)
    return int(number) if integer else number


def as_matrix(name: str, x: ArrayLike, *, finite: bool = True) -> Float[Array, "a b"]:
    """``x`` as a real float64 2-D array, or an error naming ``name``.

    Arguments:
        name: the argument's name, for the message.
        x: array-like.
        finite: check (when concrete) that every entry is finite.

    Returns:
        The float64 matrix.

    Raises:
        TypeError: complex or non-numeric ``x``.
        ValueError: not 2-D, or (concrete) with NaN/inf entries.
    """
    x = as_real_array(name, x)
    if x.ndim != 2:
        raise ValueError(f"{name} must be a 2-D matrix, got shape {x.shape}")
    if finite:
        x = check_finite(name, x, traced=False)
    return x


def as_square(name: str, x: ArrayLike, *, finite: bool = True) -> Float[Array, "n n"]:
    """``x`` as a real float64 square matrix, or an error naming ``name`` (see `as_matrix`).

    Arguments:
        name: the argument's name, for the message.
        x: array-like.
        finite: check (when concrete) that every entry is finite.

    Returns:
        The float64 square matrix.
    """
    x = as_matrix(name, x, finite=finite)
    if x.shape[0] != x.shape[1]:
        raise ValueError(f"{name} must be square, got shape {x.shape}")
    return x
