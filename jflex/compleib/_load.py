"""Loading the shipped COMPleib plants (`jflex.compleib`)."""

from __future__ import annotations

import functools
import json
from importlib import resources

import numpy as np

from ..design import Plant, plant_from_arrays

_DATA = resources.files("jflex.compleib") / "data"


@functools.lru_cache(maxsize=1)
def _index() -> dict:
    return json.loads((_DATA / "plants.json").read_text())


def names() -> tuple[str, ...]:
    """The names of the shipped plants, sorted (66 plants with n_x <= 20)."""
    return tuple(sorted(_index()))


def info(name: str) -> dict:
    """The dimensions (nx, nu, ny, nw, nz) and the open-loop spectral abscissa of a plant, from ``plants.json``."""
    return dict(_index()[_check_name(name)])


def _check_name(name: str) -> str:
    if not isinstance(name, str) or name not in _index():
        close = [n for n in names() if isinstance(name, str) and n.startswith(name[:2].upper())]
        raise ValueError(f"unknown COMPleib plant {name!r}" + (f"; similar: {close}" if close else
                                                               " (see jflex.compleib.names())"))
    return name


def load(name: str) -> Plant:
    """The COMPleib plant ``name`` as a `jflex.Plant` (B -> B2, C -> C2).

    Arguments:
        name: a name of `names` (e.g. "HE1", "AC2").

    Returns:
        The `Plant`, with ``name`` set.

    Raises:
        ValueError: an unknown name.
    """
    name = _check_name(name)
    with (_DATA / f"{name}.npz").open("rb") as f:
        arrays = dict(np.load(f))
    return plant_from_arrays(arrays, name=name)
