"""File output shared by the report, the CLI, experiments and benchmarks: JSON-safe values, CSV and figures
written atomically (`jflex.batch.atomic_write`)."""

from __future__ import annotations

import csv
import math
import os
from typing import Any

import numpy as np

from ..batch import atomic_write


def to_jsonable(value: Any) -> Any:
    """Convert arrays and numpy scalars (nested in dicts/lists) to plain JSON types.

    Non-finite floats become None (JSON has no NaN or infinity).
    """
    if isinstance(value, dict):
        return {str(k): to_jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [to_jsonable(v) for v in value]
    if hasattr(value, "shape") and hasattr(value, "dtype"):
        return to_jsonable(np.asarray(value).tolist())
    if isinstance(value, (np.floating, float)):
        v = float(value)
        return v if math.isfinite(v) else None
    if isinstance(value, (np.integer,)):
        return int(value)
    if isinstance(value, (np.bool_,)):
        return bool(value)
    return value


def write_csv(path: str | os.PathLike, rows: list[dict], fieldnames: list[str] | None = None) -> str:
    """Write dict rows as a CSV file (atomically: a partial file never replaces a finished one).

    Arguments:
        path: the file.
        rows: one dict per row.
        fieldnames: the columns, in order (default: the first row's keys).

    Returns:
        The path, as a string.

    Raises:
        ValueError: no rows and no fieldnames (the columns would be unknown).
    """
    if fieldnames is None:
        if not rows:
            raise ValueError("write_csv needs rows or fieldnames")
        fieldnames = list(rows[0])
    path = os.fspath(path)
    with atomic_write(path, newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(fieldnames))
        writer.writeheader()
        writer.writerows(rows)
    return path


def save_figure(fig, path: str | os.PathLike, dpi: int = 120) -> str:
    """Lay out a matplotlib figure, write it to ``path`` and close it (every figure of the report).

    Arguments:
        fig: the figure.
        path: the file to write (its extension picks the format).
        dpi: the resolution.

    Returns:
        The file's name (``os.path.basename(path)``).
    """
    import matplotlib.pyplot as plt

    fig.tight_layout()
    path = os.fspath(path)
    try:
        with atomic_write(path, "wb") as f:
            fig.savefig(f, dpi=dpi, format=os.path.splitext(path)[1][1:] or None)
    finally:
        plt.close(fig)
    return os.path.basename(os.fspath(path))
