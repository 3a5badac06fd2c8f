"""A :class:`~fim_env.grid.GridSpec` as JSON, so an env spec holding a grid can be written and read back.

Gymnasium's ``EnvSpec.to_json`` (and so every Minari dataset, which stores the env spec of its episodes) takes only
JSON kwargs; ``FiM-Grid-v0`` accepts its ``grid`` in this form (a mapping) as well as a :class:`GridSpec`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import fields
from typing import Any

from fim_env.grid import GridSpec

__all__ = ["grid_from_json", "grid_to_json"]

_FIELDS = tuple(f.name for f in fields(GridSpec))


def grid_to_json(grid: GridSpec) -> dict[str, Any]:
    """``{"height": H, "width": W, "resolution": d, "agent_cell": [i0, j0]}`` of ``grid``."""
    return {
        "height": int(grid.height),
        "width": int(grid.width),
        "resolution": float(grid.resolution),
        "agent_cell": [int(v) for v in grid.agent_cell],
    }


def grid_from_json(value: GridSpec | Mapping[str, Any]) -> GridSpec:
    """A :class:`GridSpec` from itself or from the mapping :func:`grid_to_json` writes (``agent_cell`` optional).

    Raises:
        ValueError: Naming ``grid`` for another type, unknown or missing keys, or values the grid rejects.
    """
    if isinstance(value, GridSpec):
        return value
    if not isinstance(value, Mapping):
        raise ValueError(f"grid must be a GridSpec or a mapping with keys {list(_FIELDS)}, got {type(value).__name__}")
    unknown = sorted(set(value) - set(_FIELDS), key=str)
    if unknown:
        raise ValueError(f"grid: unknown keys {unknown}; expected keys {list(_FIELDS)}")
    data = dict(value)
    try:
        if data.get("agent_cell") is not None:
            i0, j0 = data["agent_cell"]
            data["agent_cell"] = (_whole(i0, "agent_cell"), _whole(j0, "agent_cell"))
        for key in ("height", "width"):
            if key in data:
                data[key] = _whole(data[key], key)
        if "resolution" in data:
            data["resolution"] = float(data["resolution"])
        return GridSpec(**data)
    except (TypeError, ValueError) as error:
        raise ValueError(f"grid {dict(value)!r}: {error}") from error


def _whole(value: Any, key: str) -> int:
    """``value`` as an int when it is a whole number (not a bool), else a ``ValueError`` naming ``key``."""
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value) or value != int(value):
        raise ValueError(f"{key} must hold whole numbers, got {value!r}")
    return int(value)
