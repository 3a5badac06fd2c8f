"""Markdown table of metric results (for the evaluate CLI and reports)."""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Protocol

__all__ = ["SupportsAsDict", "format_table"]


class SupportsAsDict(Protocol):
    """Any result with an ``as_dict()`` of metric name to number (every ``*Result`` of this package)."""

    def as_dict(self) -> Mapping[str, float | int]:
        """Metric name -> value."""
        ...


def _cell(v: float | int | None, precision: int) -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return str(int(v))
    if isinstance(v, int):
        return str(v)
    if math.isnan(v):
        return "nan"
    return f"{v:.{precision}f}"


def format_table(
    results: Mapping[str, SupportsAsDict | Mapping[str, float | int]],
    *,
    precision: int = 4,
    columns: list[str] | None = None,
) -> str:
    """A markdown table with one row per result and one column per metric.

    Columns are the union of the results' ``as_dict()`` keys in first-seen order (or ``columns``); a metric a
    row lacks prints as ``-``. Floats print with ``precision`` decimals, ints as ints, NaN as ``nan``.

    Args:
        results: Row name -> a result (anything with ``as_dict()``) or an already flat mapping. Results of several
            conventions for one model can be merged into one mapping by the caller.
        precision: Decimals for floats.
        columns: Optional explicit column order (others are dropped).

    Returns:
        The table as markdown lines (no trailing newline).
    """
    flat: dict[str, Mapping[str, float | int]] = {
        name: (r if isinstance(r, Mapping) else r.as_dict()) for name, r in results.items()
    }
    if columns is None:
        columns = []
        for d in flat.values():
            columns += [c for c in d if c not in columns]
    head = "| name | " + " | ".join(columns) + " |"
    rule = "|---|" + "---:|" * len(columns)
    lines = [head, rule]
    for name, d in flat.items():
        cells = [_cell(d.get(c), precision) for c in columns]
        lines.append("| " + name.replace("|", "\\|") + " | " + " | ".join(cells) + " |")
    return "\n".join(lines)
