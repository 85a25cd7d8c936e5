"""The XLA CPU runtime jflex asks for: the legacy (non-thunk) CPU runtime.

Measured with jax 0.10.2 on CPU (one intra-op thread, as the project's
benchmarks and CI run): XLA's thunk runtime, the default, executes the
exact-Hessian Newton step of the compensator optimiser about 20x slower inside a
``lax.while_loop`` than as a standalone computation (57 ms against 2.4 ms per
step), and a ``jax.vmap`` of that step (two Lyapunov solves in one Hessian)
deadlocks when ``intra_op_parallelism_threads=1``. With
``--xla_cpu_use_thunk_runtime=false`` the step costs 2.6 ms inside a loop and
the vmapped step runs.

`use_legacy_cpu_runtime` appends that flag to ``XLA_FLAGS``. XLA reads the flags
when the first backend is created, so it must be called before the first JAX
computation of the process: the ``jflex`` command line, the test suite's
``conftest.py`` and the benchmark scripts call it first thing. It is not
applied on import of the library (a global setting is the caller's choice).
"""

from __future__ import annotations

import functools
import os
import subprocess
import sys

LEGACY_CPU_RUNTIME_FLAG = "--xla_cpu_use_thunk_runtime=false"


@functools.lru_cache(maxsize=1)
def _flag_supported() -> bool:
    """Whether this jaxlib's XLA accepts the flag (XLA aborts on unknown flags): probed in a subprocess."""
    env = dict(os.environ)
    env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + " " + LEGACY_CPU_RUNTIME_FLAG).strip()
    env["JAX_PLATFORMS"] = "cpu"
    probe = "import jax.numpy as jnp; print(float(jnp.ones(2).sum()))"
    try:
        out = subprocess.run([sys.executable, "-c", probe], env=env, capture_output=True, text=True, timeout=120)
    except (OSError, subprocess.SubprocessError):
        return False
    return out.returncode == 0 and out.stdout.strip() == "2.0"


def use_legacy_cpu_runtime() -> bool:
    """Append ``--xla_cpu_use_thunk_runtime=false`` to ``XLA_FLAGS`` if this XLA supports it.

    Call it before the first JAX computation of the process (later it has no
    effect on the backend already created). Nothing is changed if the flag is
    already present, if ``JFLEX_THUNK_RUNTIME=1`` is set (to keep XLA's
    default), or if the installed XLA does not know the flag.

    Returns:
        Whether the flag is in ``XLA_FLAGS`` on return.
    """
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_cpu_use_thunk_runtime" in flags:
        return LEGACY_CPU_RUNTIME_FLAG in flags
    if os.environ.get("JFLEX_THUNK_RUNTIME") == "1" or not _flag_supported():
        return False
    os.environ["XLA_FLAGS"] = (flags + " " + LEGACY_CPU_RUNTIME_FLAG).strip()
    return True
