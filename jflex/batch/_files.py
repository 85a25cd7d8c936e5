"""Files that two writers cannot corrupt: every result file of jflex (CSV, JSON, Markdown, figures, the chunks and
the manifest of a resumable run) is written through a temporary file of its own, unique to the writer, in the
target's folder, and moved over the target in one atomic rename (`os.replace`) only once it is complete. A reader
therefore sees the old file or the new one, never a partial or mixed one; two processes writing the same file
both succeed, the last rename winning; a write that fails (a full disk, a missing folder) removes its temporary
file, leaves the target as it was, and raises an `OSError` that names the target.

A folder is written by one run at a time: `folder_lock` holds a lock file in it (created atomically
with ``O_CREAT | O_EXCL``, holding the pid and host of its owner), and a second run is refused with a
`FolderInUseError` that names the owner. A lock left by a process that died on this host is taken
over with a warning. `start_run_record` refuses, before any computation, a rerun of a folder with
other options, and marks the run unfinished until `finish_run_record`. In a multi-process run
(`jflex.batch.initialize_processes`) process 0 takes the lock and keeps the record for the whole run,
and the other processes get its decision (`jflex.batch.agree`).
"""

from __future__ import annotations

import contextlib
import json
import os
import socket
import sys
import tempfile
import time
import uuid
import warnings
from collections.abc import Iterator
from typing import IO

from ._distributed import agree, is_main_process


@contextlib.contextmanager
def atomic_write(path: str | os.PathLike, mode: str = "w", **open_options) -> Iterator[IO]:
    """Open a file to write ``path`` atomically (module docstring): ``with atomic_write(p) as f: f.write(...)``.

    Arguments:
        path: the target file; its folder must exist.
        mode: "w" (text) or "wb" (binary).
        **open_options: passed to `open` (e.g. ``newline=""`` for CSV).

    Yields:
        The open temporary file.

    Raises:
        ValueError: a mode that is not a write mode.
        OSError: the file could not be written (the message names ``path``); the target is unchanged.
    """
    if mode not in ("w", "wb"):
        raise ValueError(f"atomic_write writes whole files: mode must be 'w' or 'wb', got {mode!r}")
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{os.path.basename(path)}.", suffix=".tmp", dir=folder)
    except OSError as err:
        raise OSError(err.errno, f"cannot write {path}: {err.strerror}") from err
    try:
        with os.fdopen(fd, mode, **open_options) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException as err:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        if isinstance(err, OSError) and path not in str(err):
            raise OSError(err.errno, f"cannot write {path}: {err.strerror or err}") from err
        raise


# --------------------------------------------------------------------------- one run per folder

#: The lock file `folder_lock` holds in the folder while a run writes it.
LOCK_NAME = ".jflex.lock"
#: A lock file still empty (being written) or a takeover claim older than this, seconds, is stale.
_HALF_WRITTEN_S = 30.0

_held: dict[str, list] = {}  # realpath of the folder -> [token, depth]: the locks this process holds


class FolderInUseError(ValueError):
    """The output folder belongs to another run: locked by a run in progress, or holding a run with other options."""


def _read_json(path: str):
    try:
        with open(path) as f:
            return json.load(f)
    except (OSError, ValueError):
        return None


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's live process
        return True
    except (OverflowError, ValueError):
        return False
    return True


def _age_s(path: str) -> float:
    try:
        return time.time() - os.stat(path).st_mtime
    except OSError:
        return 0.0


def _describe(holder) -> str:
    if not isinstance(holder, dict):
        return "an unknown run (the lock file is empty or unreadable)"
    command = f", running {holder['command']!r}" if holder.get("command") else ""
    return f"pid {holder.get('pid')} on {holder.get('host')}, since {holder.get('started')}{command}"


def _stale(holder, lock: str) -> bool:
    """A lock whose owner is gone: a dead pid on this host (or this pid, not held by this process), or a
    lock file left empty for longer than `_HALF_WRITTEN_S`."""
    if not isinstance(holder, dict):
        return _age_s(lock) > _HALF_WRITTEN_S
    if holder.get("host") != socket.gethostname() or not isinstance(holder.get("pid"), int):
        return False
    return holder["pid"] == os.getpid() or not _pid_alive(holder["pid"])


def _take_over(lock: str, holder) -> None:
    """Remove a stale lock, one taker at a time (a claim file made with O_EXCL), and only if it is still the same."""
    claim = lock + ".takeover"
    try:
        os.close(os.open(claim, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644))
    except FileExistsError:
        if _age_s(claim) > _HALF_WRITTEN_S:
            with contextlib.suppress(OSError):
                os.unlink(claim)
        return  # another process is taking it over; the caller tries again
    try:
        if _read_json(lock) == holder:
            os.unlink(lock)
            warnings.warn(f"took over the stale lock {lock} of {_describe(holder)}: that process is gone",
                          RuntimeWarning, stacklevel=4)
    except FileNotFoundError:
        pass
    finally:
        with contextlib.suppress(OSError):
            os.unlink(claim)


def _acquire(folder: str, command: str | None) -> str:
    lock = os.path.join(folder, LOCK_NAME)
    token = uuid.uuid4().hex
    info = {"pid": os.getpid(), "host": socket.gethostname(), "started": time.strftime("%Y-%m-%d %H:%M:%S"),
            "command": command, "token": token}
    for _ in range(5):
        try:
            fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            holder = _read_json(lock)
            if _stale(holder, lock):
                _take_over(lock, holder)
                continue
            raise FolderInUseError(
                f"{folder} is being written by another jflex run ({_describe(holder)}; lock file {lock}): "
                "wait for it to end, write to another folder, or delete the lock file if that run is gone"
            ) from None
        except OSError as err:
            raise OSError(err.errno, f"cannot write {lock}: {err.strerror}") from err
        try:
            with os.fdopen(fd, "w") as f:
                json.dump(info, f)
                f.flush()
                os.fsync(f.fileno())
        except OSError as err:
            with contextlib.suppress(OSError):
                os.unlink(lock)
            raise OSError(err.errno, f"cannot write {lock}: {err.strerror}") from err
        return token
    raise FolderInUseError(f"{folder}: could not take over the stale lock {lock} (another process keeps changing it)")


def _release(folder: str, token: str) -> None:
    lock = os.path.join(folder, LOCK_NAME)
    holder = _read_json(lock)
    if isinstance(holder, dict) and holder.get("token") == token:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(lock)
    else:
        warnings.warn(f"the lock {lock} of this run was replaced by {_describe(holder)}; left in place",
                      RuntimeWarning, stacklevel=3)


@contextlib.contextmanager
def folder_lock(folder: str | os.PathLike, command: str | None = None) -> Iterator[None]:
    """Hold ``folder``'s lock while a run writes it: ``with folder_lock(out_dir): ...`` (module docstring).

    The lock is a file `LOCK_NAME` in the folder, created with ``O_CREAT | O_EXCL`` (one creator wins),
    holding this process's pid and host, and removed on leaving the block (also on an error). A lock of
    this process is re-entrant (nested blocks on one folder share it). A lock whose pid is dead on this
    host, or left empty for over 30 s, is taken over with a `RuntimeWarning`; a lock of a live process,
    or of another host (whose pids cannot be checked here), refuses the run. In a multi-process run
    process 0 holds the lock for every process of the run, and all of them get its decision.

    Arguments:
        folder: the folder (created if needed).
        command: what the run is (shown to a run that is refused), e.g. ``"jflex sweep"``.

    Yields:
        None, with the lock held.

    Raises:
        FolderInUseError: another live run holds the folder (the message names its pid, host and lock file).
        OSError: the folder or the lock file cannot be written (the message names the path).
    """
    folder = os.fspath(folder)
    real = os.path.realpath(folder)

    def acquire():
        if real in _held:
            _held[real][1] += 1
            return
        try:
            os.makedirs(folder, exist_ok=True)
        except OSError as err:
            raise OSError(err.errno, f"cannot write {folder}: {err.strerror}") from err
        _held[real] = [_acquire(folder, command), 1]

    def release():
        entry = _held.get(real)
        if entry is None:
            return
        entry[1] -= 1
        if entry[1] == 0:
            del _held[real]
            _release(folder, entry[0])

    agree(acquire)
    try:
        yield
    finally:
        if is_main_process():  # no collective here: the block may have ended in an error on process 0 alone
            release()


def _record_path(folder: str, name: str) -> str:
    return os.path.join(folder, f"{name}_run.json")


def start_run_record(folder: str | os.PathLike, name: str, options: dict) -> str:
    """Refuse a rerun of ``folder`` with other options, before any computation; mark the run unfinished.

    The record ``FOLDER/<name>_run.json`` holds the options of the run that wrote the folder and whether
    it finished (`finish_run_record`). A rerun with the same options resumes; with other options it is
    refused at once (its chunks could not be reused, and its files would mix with the earlier run's).
    In a multi-process run process 0 reads and writes the record.

    Arguments:
        folder: the run's output folder (it must exist).
        name: the command, e.g. ``"sweep"`` (the file name).
        options: the options that decide the results, JSON-able (e.g. ``{"n_q2": 361, ...}``).

    Returns:
        The record's path.

    Raises:
        FolderInUseError: the folder holds a run with other options (the message names each difference).
        OSError: the record cannot be written (the message names it).
    """
    folder = os.fspath(folder)
    path = _record_path(folder, name)
    options = json.loads(json.dumps(options))  # as they will read back (tuples as lists)

    def check():
        found = _read_json(path) if os.path.exists(path) else None
        if isinstance(found, dict) and isinstance(found.get("options"), dict) and found["options"] != options:
            keys = sorted(set(found["options"]) | set(options))
            diffs = [f"{k} {found['options'].get(k)!r} there, {options.get(k)!r} here" for k in keys
                     if found["options"].get(k) != options.get(k)]
            raise FolderInUseError(
                f"{folder} holds a `jflex {name}` run with other options ({'; '.join(diffs)}): use another "
                f"folder, rerun with the same options to resume it, or delete {path} and the folder's results "
                "to start over"
            )
        if found is not None and not isinstance(found, dict):
            warnings.warn(f"{path} is unreadable; rewriting it", RuntimeWarning, stacklevel=3)
        with atomic_write(path) as f:
            json.dump({"command": f"jflex {name}", "options": options, "finished": False,
                       "argv": sys.argv[1:]}, f, indent=1)
        return path

    agree(check)
    return path


def finish_run_record(folder: str | os.PathLike, name: str, files: list[str] | None = None) -> str:
    """Mark the run of `start_run_record` finished, with the files it wrote (process 0 writes it).

    Returns:
        The record's path.

    Raises:
        OSError: the record cannot be written (the message names it).
    """
    folder = os.fspath(folder)
    path = _record_path(folder, name)

    def finish():
        record = _read_json(path)
        record = record if isinstance(record, dict) else {"command": f"jflex {name}"}
        record.update(finished=True, files=[os.path.relpath(p, folder) for p in (files or [])])
        with atomic_write(path) as f:
            json.dump(record, f, indent=1)
        return path

    agree(finish)
    return path
