"""Several processes, one run: jflex's batches on JAX's own multi-process runtime (`jax.distributed`).

A multi-process run is N copies of the same program, one per process (on one host or several), started
by the user or by a cluster's launcher (``srun`` on SLURM, ``mpirun``). Each copy calls
`initialize_processes` before any JAX computation; `jax.distributed.initialize` then connects them
through the coordinator (process 0), and ``jax.devices()`` lists the devices of every process. From
there the batch functions need no change: `jflex.batch.batch_map` shards the batch over a mesh of all
processes' devices, every process computes the elements its own devices hold, and the results are
gathered to every process (`jax.experimental.multihost_utils.process_allgather`). Every process ends
with the whole, same result; only process 0 (`is_main_process`) writes files, and decisions that
depend on the disk (which chunks are finished, whether a folder may be used) are taken by process 0
and sent to the others (`broadcast_from_main`, `agree`), so that the processes never take different
paths through the collectives, even when they do not share a file system.

On CPU, the collectives between processes are JAX's gloo implementation
(``jax_cpu_collectives_implementation``, "gloo" by default in jax 0.10; set here when unset). Every
process holds the whole (small) input of a batch; each device takes its slice of it
(``jax.make_array_from_callback`` calls back for the addressable shards only).
"""

from __future__ import annotations

import argparse
import re
from collections.abc import Callable
from typing import Any

import jax
import numpy as np

#: The exception types `agree` carries from process 0 to the others (by their index here).
_AGREED_ERRORS: tuple[type[BaseException], ...] = (ValueError, OSError, RuntimeError)

_COORDINATOR = re.compile(r"^(?P<host>\[[0-9a-fA-F:]+\]|[^\s:\[\]]+):(?P<port>[0-9]{1,5})$")


def _check_int(name: str, value, low: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise ValueError(f"{name} must be an integer, got {value!r}")
    if value < low:
        raise ValueError(f"{name} must be >= {low}, got {value}")
    return int(value)


def check_coordinator(coordinator: str) -> str:
    """A coordinator address ``HOST:PORT`` (an IPv6 host in brackets), or a ValueError naming ``coordinator``."""
    match = _COORDINATOR.match(str(coordinator))
    if match is None or not 1 <= int(match["port"]) <= 65535:
        raise ValueError(f"coordinator must be HOST:PORT with a port in 1..65535 (e.g. 10.0.0.1:12345), "
                         f"got {coordinator!r}")
    return str(coordinator)


def initialize_processes(processes: int | None = None, process_id: int | None = None,
                         coordinator: str | None = None, *, from_environment: bool = False,
                         timeout_s: int = 300) -> bool:
    """Join a multi-process run (`jax.distributed.initialize`); call it before any JAX computation.

    With all three arguments the run is described completely (no cluster detection). With some or
    none of them and ``from_environment=True``, `jax.distributed.initialize` fills in the rest from
    the environment (JAX's own detection: SLURM, Open MPI, Kubernetes, Cloud TPU, and
    ``JAX_COORDINATOR_ADDRESS`` / ``JAX_COORDINATOR_PORT``). With none of them and
    ``from_environment=False`` nothing happens (a single-process run), and ``processes=1`` alone is
    a single-process run too.

    Arguments:
        processes: the number of processes of the run (>= 1).
        process_id: this process's index, 0 <= process_id < processes; process 0 hosts the coordinator
            and writes the files.
        coordinator: ``HOST:PORT`` of process 0's coordinator, the same for every process.
        from_environment: let JAX detect what is not given from the cluster's environment.
        timeout_s: how long to wait for the other processes to connect, seconds.

    Returns:
        True if this process is now part of a multi-process run (already initialised counts), False
        for a single-process run.

    Raises:
        ValueError: a bad argument (named), or a process_id given without processes.
        RuntimeError: JAX's backends were initialised already (a JAX computation ran before this call).
    """
    if processes is not None:
        processes = _check_int("processes", processes, 1)
    if process_id is not None:
        process_id = _check_int("process_id", process_id, 0)
        if processes is not None and process_id >= processes:
            raise ValueError(f"process_id must be < processes = {processes}, got {process_id}")
    if coordinator is not None:
        coordinator = check_coordinator(coordinator)
    if processes is None and process_id is None and coordinator is None and not from_environment:
        return False
    if processes == 1 and not from_environment:
        return False
    if not from_environment and None in (processes, process_id, coordinator):
        missing = [n for n, v in (("processes", processes), ("process_id", process_id),
                                  ("coordinator", coordinator)) if v is None]
        raise ValueError(f"a multi-process run needs processes, process_id and coordinator; missing "
                         f"{', '.join(missing)} (or take them from the cluster's environment: from_environment=True)")
    timeout_s = _check_int("timeout_s", timeout_s, 1)
    if jax.distributed.is_initialized():
        return True
    if jax.config.jax_cpu_collectives_implementation is None:
        jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(coordinator_address=coordinator, num_processes=processes, process_id=process_id,
                               initialization_timeout=timeout_s)
    return jax.process_count() > 1


def add_process_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Add ``--processes N --process-id I --coordinator HOST:PORT --distributed`` to a command's parser.

    `initialize_from_arguments` reads them back. Every command that runs batches over processes
    (``jflex sweep``, ``jflex schedule``) takes the same four flags.

    Returns:
        The parser.
    """
    group = parser.add_argument_group("several processes (jax.distributed; docs/distributed.md)")
    group.add_argument("--processes", type=int, default=None, metavar="N",
                       help="number of processes of the run (every process is started with the same flags)")
    group.add_argument("--process-id", type=int, default=None, metavar="I",
                       help="this process's index, 0..N-1 (process 0 hosts the coordinator and writes the files)")
    group.add_argument("--coordinator", default=None, metavar="HOST:PORT",
                       help="address of process 0's coordinator, the same for every process")
    group.add_argument("--distributed", action="store_true",
                       help="take what is not given from the cluster's environment (JAX's detection: SLURM, "
                            "Open MPI, Kubernetes; JAX_COORDINATOR_ADDRESS)")
    return parser


def initialize_from_arguments(args: argparse.Namespace) -> bool:
    """`initialize_processes` with the flags of `add_process_arguments`.

    Returns:
        As `initialize_processes`.

    Raises:
        ValueError: a bad flag, named as on the command line.
    """
    try:
        return initialize_processes(args.processes, args.process_id, args.coordinator,
                                    from_environment=args.distributed)
    except ValueError as exc:
        message = str(exc)
        for name in ("process_id", "processes", "coordinator"):
            message = re.sub(rf"\b{name}\b", "--" + name.replace("_", "-"), message)
        raise ValueError(message) from None


def is_multi_process() -> bool:
    """Whether this process is one of several of a `jax.distributed` run (False before initialisation)."""
    return jax.distributed.is_initialized() and jax.process_count() > 1


def is_main_process() -> bool:
    """Whether this process writes the files: process 0 of a multi-process run, or the only process."""
    return not is_multi_process() or jax.process_index() == 0


def broadcast_from_main(tree: Any) -> Any:
    """Process 0's value of a pytree of arrays, on every process (bit for bit; the identity with one process).

    Every process must pass a pytree of the same structure, shapes and dtypes (the values of the
    others are ignored). The leaves are gathered (`process_allgather`, a copy, no arithmetic) and
    process 0's are kept, so negative zeros and NaN payloads arrive unchanged.

    Returns:
        The pytree with process 0's leaves as numpy arrays (unchanged with one process).
    """
    if not is_multi_process():
        return tree
    from jax.experimental import multihost_utils

    leaves, treedef = jax.tree_util.tree_flatten(tree)
    gathered = multihost_utils.process_allgather([np.asarray(leaf) for leaf in leaves], tiled=False)
    return jax.tree_util.tree_unflatten(treedef, [np.asarray(g[0]) for g in gathered])


def _broadcast_text(text: str) -> str:
    data = np.frombuffer(text.encode(), dtype=np.uint8)
    size = int(broadcast_from_main(np.asarray(data.size, dtype=np.int64)))
    mine = np.zeros(size, np.uint8)
    mine[: min(size, data.size)] = data[:size]
    return bytes(broadcast_from_main(mine)).decode()


def agree(check: Callable[[], Any]) -> Any:
    """Run ``check()`` on process 0 only, and raise its error on every process.

    For the decisions that read or write the disk (a folder's lock, a run's options, a manifest):
    the other processes do not look at the disk themselves, so they cannot decide differently.

    Arguments:
        check: a function of no arguments; its return value is returned on process 0 (None elsewhere).

    Returns:
        ``check()``'s value on process 0, None on the others.

    Raises:
        ValueError, OSError, RuntimeError: the error ``check`` raised on process 0 (the same type, with
            its message, on every process); any other exception of ``check`` is turned into a RuntimeError
            on the other processes.
    """
    if not is_multi_process():
        return check()
    value, error = None, None
    if is_main_process():
        try:
            value = check()
        except BaseException as exc:  # noqa: BLE001 - sent to the other processes, then raised here
            error = exc
    kind = 0 if error is None else 1 + next((i for i, t in enumerate(_AGREED_ERRORS) if isinstance(error, t)),
                                            len(_AGREED_ERRORS) - 1)
    kind = int(broadcast_from_main(np.asarray(kind, dtype=np.int64)))
    message = _broadcast_text("" if error is None else str(error))
    if error is not None:
        raise error
    if kind:
        raise _AGREED_ERRORS[kind - 1](f"{message} (process 0)")
    return value


_element_programs: dict = {}


def process_map(fn: Callable, batched: Any, *, static: Any = None) -> Any:
    """``fn`` over the leading axis of ``batched``, each element by the same one-element program on every process.

    The elements are split into contiguous blocks, one per process (all of them with one process); each
    process runs ``jax.jit(fn)`` on its elements one after the other, on its first local device, and the
    blocks are gathered to every process (`process_allgather`, a copy). Every element is thus computed by
    the same compiled program whatever the number of processes, so a run on N processes gives the
    one-process result bit for bit (on machines of the same kind). `jflex.batch.batch_map` does not promise
    that: the program of a device's shard depends on the mesh and the shard's length, and XLA may round
    differently inside it; for an iteration that amplifies the last bits (a Newton run of a thousand steps
    on a nonconvex cost) the end points then differ visibly.

    Arguments:
        fn: a pure function ``fn(element, static) -> pytree of arrays`` (``fn(element)`` when ``static`` is None).
        batched: a pytree of arrays sharing a leading batch axis (every process passes the same).
        static: a pytree passed to every element unbatched (the same on every process).

    Returns:
        The pytree of results with the batch axis first, as numpy arrays, on every process.

    Raises:
        ValueError: leaves without a common leading axis, or an empty batch.
    """
    leaves, treedef = jax.tree_util.tree_flatten(batched)
    sizes = {np.shape(leaf)[0] if np.ndim(leaf) > 0 else None for leaf in leaves}
    if len(sizes) != 1 or None in sizes:
        raise ValueError(f"batched must be a pytree of arrays with one common leading axis, got leading sizes "
                         f"{sorted(map(str, sizes))}")
    size = sizes.pop()
    if size < 1:
        raise ValueError("batched must hold at least one element, got an empty batch")
    key = (fn, static is None)
    if key not in _element_programs:
        _element_programs[key] = jax.jit((lambda e, s: fn(e)) if static is None else fn)
    one = _element_programs[key]
    count, me = (jax.process_count(), jax.process_index()) if is_multi_process() else (1, 0)
    block = -(-size // count)

    def element(i):
        return jax.tree_util.tree_unflatten(treedef, [np.asarray(leaf)[i] for leaf in leaves])

    mine = [jax.tree_util.tree_map(np.asarray, one(element(i), static))
            for i in range(me * block, min((me + 1) * block, size))]
    if count == 1:
        return jax.tree_util.tree_map(lambda *xs: np.stack(xs), *mine)
    shapes = jax.eval_shape(one, element(0), static)
    filler = jax.tree_util.tree_map(lambda s: np.zeros(s.shape, s.dtype), shapes)
    mine += [filler] * (block - len(mine))
    from jax.experimental import multihost_utils

    stacked = jax.tree_util.tree_map(lambda *xs: np.stack(xs), *mine)
    gathered = multihost_utils.process_allgather(stacked, tiled=False)  # (count, block, ...)
    return jax.tree_util.tree_map(lambda g: np.asarray(g).reshape((count * block,) + g.shape[2:])[:size], gathered)
