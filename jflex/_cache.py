"""JAX's persistent compilation cache, on by default for every process that imports jflex.

A design compiles a handful of XLA programs per problem shape (the interior point's step, its start, the
end-point checks); compiling them is most of the time a first design takes. JAX can keep compiled programs
on disk and load them in a later process instead of compiling again (a cache key is the program, the jax
version and the compiler flags, so a hit is the same executable). jflex turns that cache on when it is
imported, in the user's cache directory:

- ``JFLEX_CACHE_DIR``: the directory (default ``$XDG_CACHE_HOME/jflex/jax``, else ``~/.cache/jflex/jax``);
  ``JFLEX_CACHE_DIR=off`` (or ``0``, ``false``, ``no``, or empty) turns the cache off;
- a cache the user has configured for JAX (``JAX_COMPILATION_CACHE_DIR``, or ``jax_compilation_cache_dir``
  set before jflex is imported) is used as it is and not changed;
- ``JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS`` as JAX reads it; when it is not set jflex caches every
  program (`MIN_COMPILE_TIME_S`; JAX's default, 1 s, would skip most of jflex's programs, which take
  0.01-2 s each).
"""

from __future__ import annotations

import os
import pathlib

import jax

#: Programs that compile faster than this (seconds) are not written to the cache (unless
#: ``JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS`` says otherwise): 0, every program, since a design's host
#: steps dispatch tens to hundreds of small programs (benchmarks/results/bench_design_time.md) whose
#: compilation a later process would otherwise repeat.
MIN_COMPILE_TIME_S = 0.0

_OFF = ("", "0", "off", "false", "no", "none")


def default_cache_dir() -> pathlib.Path:
    """The cache directory jflex uses when ``JFLEX_CACHE_DIR`` is not set: ``$XDG_CACHE_HOME/jflex/jax``,
    else ``~/.cache/jflex/jax``."""
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return pathlib.Path(base) / "jflex" / "jax"


def configure_compilation_cache() -> str | None:
    """Turn JAX's persistent compilation cache on as the module docstring says (called by ``import jflex``).

    Returns:
        The cache directory in use, or None where the cache is off. A directory that cannot be created
        leaves the cache off (a warning says why); the design itself never depends on the cache.
    """
    configured = jax.config.jax_compilation_cache_dir
    if configured:  # the user's own JAX configuration (environment or jax.config) wins
        return str(configured)
    value = os.environ.get("JFLEX_CACHE_DIR")
    if value is not None and value.strip().lower() in _OFF:
        return None
    path = pathlib.Path(value).expanduser() if value is not None else default_cache_dir()
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        import warnings

        warnings.warn(f"jflex: the compilation cache directory {str(path)!r} cannot be created ({err}); "
                      "compiled programs are not cached (set JFLEX_CACHE_DIR to another directory, or to 'off')",
                      RuntimeWarning, stacklevel=3)
        return None
    jax.config.update("jax_compilation_cache_dir", str(path))
    if "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS" not in os.environ:
        jax.config.update("jax_persistent_cache_min_compile_time_secs", MIN_COMPILE_TIME_S)
    return str(path)


def compilation_cache_dir() -> str | None:
    """The directory of JAX's persistent compilation cache in this process, or None where it is off.

    Returns:
        The path as a string, or None.
    """
    return jax.config.jax_compilation_cache_dir or None
