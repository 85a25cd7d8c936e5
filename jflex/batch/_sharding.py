"""Batched evaluation across devices, and resumable chunked runs.

`batch_map` is ``jax.vmap`` with its batch axis sharded over every available JAX
device (a 1-D `jax.sharding.Mesh` with a `NamedSharding` on the batch axis): on a
machine with several GPUs, or in a multi-process run started with
`jflex.batch.initialize_processes` (``jax.distributed.initialize``), the same call
spreads the batch over every process's devices with no change by the caller, and
every process gets the whole result; on one CPU it is a plain jitted vmap. The batch
is padded to a multiple of the device count (by repeating its last element) and
unpadded after.

`run_chunked` splits a long batch into chunks, runs each with `batch_map`, and
writes every finished chunk to disk atomically (write to a temporary file, then
``os.replace``). A rerun with the same arguments loads the finished chunks and
computes only the missing ones, so an interrupted sweep loses nothing it had
finished. A manifest holding a fingerprint of the inputs guards against mixing
chunks of different runs. In a multi-process run process 0 alone reads and writes
the folder (its lock, the manifest, the chunks) and sends what it found to the
others (`jflex.batch.agree`, `jflex.batch.broadcast_from_main`).
"""

from __future__ import annotations

import hashlib
import json
import os
import warnings
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from ._distributed import agree, broadcast_from_main, is_main_process, is_multi_process
from ._files import atomic_write, folder_lock

BATCH_AXIS = "batch"


def batch_size_of(tree) -> int:
    """The common leading dimension of every array leaf of a pytree.

    Raises:
        ValueError: if the leaves disagree or a leaf is a scalar.
    """
    sizes = {np.shape(leaf)[0] if np.ndim(leaf) > 0 else None for leaf in jax.tree_util.tree_leaves(tree)}
    if None in sizes:
        raise ValueError("every batched input must have a leading batch axis; got a scalar leaf")
    if len(sizes) != 1:
        raise ValueError(f"batched inputs have mismatched leading dimensions: {sorted(sizes)}")
    return sizes.pop()


def _mesh(devices=None) -> Mesh:
    devices = jax.devices() if devices is None else list(devices)
    return Mesh(np.asarray(devices), (BATCH_AXIS,))


def _pad(tree, size: int, target: int):
    if target == size:
        return tree
    return jax.tree_util.tree_map(
        lambda x: np.concatenate([np.asarray(x), np.repeat(np.asarray(x)[-1:], target - size, axis=0)]), tree
    )


def _shard(tree, mesh: Mesh):
    sharding = NamedSharding(mesh, PartitionSpec(BATCH_AXIS))

    def put(x):
        x = np.asarray(x)
        return jax.make_array_from_callback(x.shape, sharding, lambda index: x[index])

    return jax.tree_util.tree_map(put, tree)


def _gather(tree):
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        tree = multihost_utils.process_allgather(tree, tiled=True)
    return jax.tree_util.tree_map(np.asarray, tree)


_compiled: dict = {}


def several_cpu_devices(devices=None) -> bool:
    """Whether ``devices`` hold more than one CPU device of this process (``--xla_force_host_platform_device_count``).

    There, several devices running batched LAPACK calls (the ``vmap`` of an
    eigendecomposition, LU or triangular solve) at once can deadlock in XLA's
    shared CPU thread pool of the process (each call splits its batch over the pool
    and waits for pieces queued behind the other device's), so `batch_map` maps the
    elements one after the other on each device instead. The devices of other
    processes of a multi-process run do not count: they have pools of their own.

    Arguments:
        devices: the devices (default: all of ``jax.devices()``).

    Returns:
        True for two or more of this process's devices, all of them CPUs.
    """
    devices = jax.devices() if devices is None else list(devices)
    local = [d for d in devices if d.process_index == jax.process_index()]
    return len(local) > 1 and all(d.platform == "cpu" for d in local)


def batch_map(fn: Callable, batched, *, static=None, devices=None, pad_to: int | None = None,
              sequential: bool | None = None) -> Any:
    """Evaluate ``fn`` over the leading axis of ``batched``, sharded over the devices.

    Arguments:
        fn: a pure function ``fn(element, static) -> pytree`` (or ``fn(element)``
            when ``static`` is None) of one batch element.
        batched: a pytree of arrays sharing a leading batch axis.
        static: a pytree broadcast to every element (not sharded, not batched).
        devices: the devices to shard over (default: all of ``jax.devices()``).
        pad_to: pad the batch to at least this size (so that chunks of a long run
            share one compilation).
        sequential: how each device runs its shard: False, ``jax.vmap(fn)`` (one
            batched computation); True, ``lax.map`` (the elements one after the
            other in one compiled loop, under ``jax.shard_map``). Default: True on
            several CPU devices of one process (`several_cpu_devices`: batched LAPACK
            calls can deadlock there), False otherwise.

    Returns:
        The pytree of results with the batch axis first, as numpy arrays.
    """
    size = batch_size_of(batched)
    mesh = _mesh(devices)
    n_dev = mesh.devices.size
    if sequential is None:
        sequential = several_cpu_devices(mesh.devices.flat)
    target = -(-max(size, pad_to or 0) // n_dev) * n_dev
    padded = _shard(_pad(batched, size, target), mesh)
    key = (fn, n_dev, static is None, bool(sequential))
    if key not in _compiled:
        one = (lambda e, s: fn(e)) if static is None else fn
        if sequential:
            def per_shard(b, s):
                return jax.lax.map(lambda e: one(e, s), b)

            _compiled[key] = jax.jit(
                jax.shard_map(per_shard, mesh=mesh, in_specs=(PartitionSpec(BATCH_AXIS), PartitionSpec()),
                              out_specs=PartitionSpec(BATCH_AXIS), check_vma=False)
            )
        else:
            _compiled[key] = jax.jit(jax.vmap(one, in_axes=(0, None)))
    out = _compiled[key](padded, static)
    out = _gather(out)
    return jax.tree_util.tree_map(lambda x: x[:size], out)


def fingerprint(*objects) -> str:
    """A short hash of arrays / pytrees / JSON-able objects, to identify a run's inputs."""
    h = hashlib.sha256()
    for obj in objects:
        leaves, treedef = jax.tree_util.tree_flatten(obj)
        h.update(str(treedef).encode())
        for leaf in leaves:
            arr = np.asarray(leaf)
            h.update(str(arr.dtype).encode() + str(arr.shape).encode())
            h.update(np.ascontiguousarray(arr).tobytes())
    return h.hexdigest()[:16]


#: Key of the metadata entry in a chunk file (a JSON string; see `run_chunked`).
CHUNK_META_KEY = "__chunk_meta__"


def _checksum(arrays: dict[str, np.ndarray]) -> str:
    """SHA-256 of a chunk's arrays (names, dtypes, shapes and bytes, in name order)."""
    h = hashlib.sha256()
    for name in sorted(arrays):
        arr = np.ascontiguousarray(arrays[name])
        h.update(name.encode() + str(arr.dtype).encode() + str(arr.shape).encode())
        h.update(arr.tobytes())
    return h.hexdigest()


def _save_chunk(path: str, arrays: dict[str, np.ndarray], meta: dict) -> None:
    """Write a chunk and its metadata (with the checksum of its arrays) atomically."""
    meta = dict(meta, checksum=_checksum(arrays))
    with atomic_write(path, "wb") as f:
        np.savez(f, **arrays, **{CHUNK_META_KEY: np.asarray(json.dumps(meta, sort_keys=True))})


def _load_chunk(path: str, meta: dict) -> tuple[dict[str, np.ndarray] | None, str]:
    """A chunk's arrays if the file is readable and belongs to this run at this place, else (None, why)."""
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {k: data[k] for k in data.files}
    except Exception as exc:  # truncated, zero-byte or garbage files fail in several ways inside numpy/zipfile
        return None, f"unreadable ({type(exc).__name__}: {exc})"
    stored = arrays.pop(CHUNK_META_KEY, None)
    if stored is None:
        return None, "no metadata (written by another version, or not a chunk)"
    try:
        stored = json.loads(str(stored))
    except ValueError:
        return None, "unreadable metadata"
    for key, value in meta.items():
        if stored.get(key) != value:
            return None, f"its {key} is {stored.get(key)!r}, this run's {value!r}"
    rows = {v.shape[0] if v.ndim else None for v in arrays.values()}
    if rows != {meta["hi"] - meta["lo"]}:
        return None, f"it holds {sorted(map(str, rows))} rows, the index range [{meta['lo']}, {meta['hi']}) needs {meta['hi'] - meta['lo']}"
    if stored.get("checksum") != _checksum(arrays):
        return None, "its checksum does not match its contents (modified or corrupted)"
    return arrays, ""


def _write_manifest(path: str, manifest: dict) -> None:
    with atomic_write(path) as f:
        json.dump(manifest, f)


def _check_manifest(out_dir: str, manifest_path: str, manifest: dict, tag: str) -> None:
    """Write the manifest, or check the one there (ValueError: another run's; rewritten if unreadable)."""
    os.makedirs(out_dir, exist_ok=True)
    if not os.path.exists(manifest_path):
        _write_manifest(manifest_path, manifest)
        return
    try:
        with open(manifest_path) as f:
            found = json.load(f)
        if not isinstance(found, dict):
            raise ValueError("not a JSON object")
    except ValueError as exc:
        warnings.warn(f"{manifest_path} is unreadable ({exc}); rewriting it (each chunk is verified on its own)",
                      RuntimeWarning, stacklevel=4)
        _write_manifest(manifest_path, manifest)
        return
    if found.get("fingerprint") != manifest["fingerprint"]:
        raise ValueError(
            f"{out_dir} holds chunks of another run ({tag}: fingerprint {found.get('fingerprint')}, "
            f"this run {manifest['fingerprint']}); use another folder or delete it"
        )


def _finished_chunks(out_dir: str, tag: str, metas: list[dict]) -> dict[int, dict[str, np.ndarray]]:
    """The chunks of this run already on disk, verified ({index: arrays}); the others with a warning."""
    found = {}
    for meta in metas:
        path = os.path.join(out_dir, f"{tag}_chunk{meta['index']:05d}.npz")
        if os.path.exists(path):
            out, why = _load_chunk(path, meta)
            if out is None:
                warnings.warn(f"chunk file {path} is not this run's chunk {meta['index']}: {why}; recomputing it",
                              RuntimeWarning, stacklevel=3)
            else:
                found[meta["index"]] = out
    return found


#: Test hook (tests/test_distributed.py): with ``JFLEX_TEST_EXIT_AFTER_CHUNKS=n`` in its environment, a process
#: ends at once (``os._exit(3)``, no clean-up, as if killed) after it has computed and saved n chunks of a run.
EXIT_AFTER_CHUNKS_ENV = "JFLEX_TEST_EXIT_AFTER_CHUNKS"


def run_chunked(
    fn: Callable,
    batched,
    out_dir: str,
    *,
    static=None,
    chunk_size: int = 64,
    tag: str = "run",
    devices=None,
    progress: Callable[[int, int], None] | None = None,
):
    """`batch_map` chunk by chunk, saving each finished chunk so that a rerun resumes.

    Every chunk file carries its run's fingerprint (of the inputs, ``static``,
    the chunk size and ``fn``), its index range, row count, chunk size and a
    SHA-256 checksum of its arrays. A rerun loads a chunk only if all of them
    match; a chunk that is unreadable (truncated, empty, garbage), belongs to
    another run or another place in this one (copied over, another chunk size),
    or whose contents changed, is recomputed with a `RuntimeWarning` naming the
    file. A manifest that is unreadable is rewritten with a warning (the chunks
    verify themselves). The folder is locked for the run (`jflex.batch.folder_lock`).

    In a multi-process run every process calls it with the same arguments;
    process 0 alone reads and writes ``out_dir`` (which need not be shared), the
    others get the finished chunks from it, and every process returns the whole
    result. A rerun may use another number of processes (the fingerprint does not
    depend on it).

    Arguments:
        fn: as in `batch_map`; its output must be a flat dict of arrays.
        batched: pytree of arrays with a leading batch axis.
        out_dir: folder for the chunk files and the manifest (created if needed).
        static: as in `batch_map`; part of the fingerprint.
        chunk_size: batch elements per chunk.
        tag: a name for the run (file prefix).
        devices: as in `batch_map`.
        progress: optional callback ``progress(done_chunks, total_chunks)``.

    Returns:
        (results, n_computed): the concatenated dict of arrays, and how many chunks
        were computed in this call (the others were loaded from disk).

    Raises:
        ValueError: if out_dir holds the manifest of a run with different inputs.
        FolderInUseError: another live run holds ``out_dir`` (its lock).
        OSError: a file could not be written (the message names it; every process raises it).
    """
    if chunk_size < 1:
        raise ValueError(f"chunk_size must be >= 1, got {chunk_size}")
    size = batch_size_of(batched)
    fp = fingerprint(batched, static, chunk_size, getattr(fn, "__qualname__", repr(fn)))
    manifest_path = os.path.join(out_dir, f"{tag}_manifest.json")
    n_chunks = -(-size // chunk_size)
    manifest = {"fingerprint": fp, "size": size, "chunk_size": chunk_size, "n_chunks": n_chunks}
    bounds = [(i * chunk_size, min(size, (i + 1) * chunk_size)) for i in range(n_chunks)]
    metas = [{"fingerprint": fp, "index": i, "lo": lo, "hi": hi, "chunk_size": chunk_size}
             for i, (lo, hi) in enumerate(bounds)]
    stop_after = int(os.environ.get(EXIT_AFTER_CHUNKS_ENV, "0") or 0)
    with folder_lock(out_dir, command=f"run_chunked {tag}"):
        agree(lambda: _check_manifest(out_dir, manifest_path, manifest, tag))
        stored = _finished_chunks(out_dir, tag, metas) if is_main_process() else {}
        have = broadcast_from_main(np.asarray([i in stored for i in range(n_chunks)], dtype=bool))
        results, computed = [], 0
        for i, (lo, hi) in enumerate(bounds):
            chunk = jax.tree_util.tree_map(lambda x: np.asarray(x)[lo:hi], batched)
            if have[i]:
                out = stored.get(i)
                if is_multi_process():  # process 0's copy, to the processes that did not read the disk
                    out = broadcast_from_main(out if out is not None else _empty_result(fn, chunk, static))
            else:
                out = batch_map(fn, chunk, static=static, devices=devices, pad_to=chunk_size)
                if not isinstance(out, dict):
                    raise TypeError("run_chunked needs fn to return a flat dict of arrays")
                out = {k: np.asarray(v) for k, v in out.items()}
                path = os.path.join(out_dir, f"{tag}_chunk{i:05d}.npz")
                agree(lambda: _save_chunk(path, out, metas[i]))
                computed += 1
                if stop_after and computed >= stop_after:
                    os._exit(3)
            results.append(out)
            if progress is not None:
                progress(i + 1, n_chunks)
    merged = {k: np.concatenate([r[k] for r in results]) for k in results[0]}
    return merged, computed


def _empty_result(fn: Callable, chunk, static) -> dict[str, np.ndarray]:
    """Zeros shaped as ``fn``'s outputs over ``chunk`` (what a process that does not read the disk sends)."""
    one = (lambda e, s: fn(e)) if static is None else fn
    shapes = jax.eval_shape(jax.vmap(one, in_axes=(0, None)), chunk, static)
    return {k: np.zeros(v.shape, v.dtype) for k, v in shapes.items()}


def stack_pytrees(trees):
    """Stack a list of identically structured pytrees along a new leading axis."""
    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *trees)
