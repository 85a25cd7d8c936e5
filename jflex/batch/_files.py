"""Files that two writers cannot corrupt: every result file of jflex (CSV, JSON, Markdown, figures, the chunks and
the manifest of a resumable run) is written through a temporary file of its own, unique to the writer, in the
target's folder, and moved over the target in one atomic rename (`os.replace`) only once it is complete. A reader
therefore sees the old file or the new one, never a partial or mixed one; two processes writing the same file
both succeed, the last rename winning; a write that fails (a full disk, a missing folder) removes its temporary
file, leaves the target as it was, and raises an `OSError` that names the target.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Iterator
from typing import IO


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
