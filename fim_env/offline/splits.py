"""Train / validation / test splits of scene groups: sizes from fractions, members from a seed."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

__all__ = ["SPLITS", "assign_splits", "check_fractions", "parse_fractions", "split_sizes"]

SPLITS: tuple[str, ...] = ("train", "val", "test")
"""The split names, in the order their fractions are given."""


def check_fractions(fractions: Sequence[float]) -> tuple[float, float, float]:
    """``(train, val, test)`` fractions: three finite numbers ``>= 0`` that sum to 1 (within ``1e-6``).

    Raises:
        ValueError: Naming the fractions and what was expected.
    """
    try:
        values = tuple(float(f) for f in fractions)
    except (TypeError, ValueError):
        raise ValueError(f"split fractions must be 3 numbers (train, val, test), got {fractions!r}") from None
    if len(values) != len(SPLITS):
        raise ValueError(f"split fractions must be 3 numbers (train, val, test), got {len(values)}: {list(values)}")
    if not all(math.isfinite(f) and f >= 0 for f in values) or abs(sum(values) - 1.0) > 1e-6:
        raise ValueError(f"split fractions must be finite, >= 0 and sum to 1, got {list(values)}")
    return values  # type: ignore[return-value]


def parse_fractions(text: str) -> tuple[float, float, float]:
    """Fractions from ``"0.8,0.1,0.1"`` (see :func:`check_fractions`).

    Raises:
        ValueError: For text that is not 3 comma-separated numbers, or fractions :func:`check_fractions` rejects.
    """
    parts = [p.strip() for p in str(text).split(",")]
    try:
        values = [float(p) for p in parts]
    except ValueError:
        raise ValueError(f"split fractions must be 3 comma-separated numbers like 0.8,0.1,0.1, got {text!r}") from None
    return check_fractions(values)


def split_sizes(count: int, fractions: Sequence[float]) -> tuple[int, int, int]:
    """Groups in each split: ``floor(f * count)``, the rest to the largest remainders (ties: the earlier split).

    Args:
        count: Groups to split (``>= 0``).
        fractions: ``(train, val, test)``, checked by :func:`check_fractions`.

    Returns:
        Three sizes summing to ``count``; a split of fraction 0 is empty.
    """
    values = check_fractions(fractions)
    exact = [f * int(count) for f in values]
    sizes = [math.floor(e) for e in exact]
    order = sorted(range(len(values)), key=lambda k: (-(exact[k] - sizes[k]), k))
    for k in order[: int(count) - sum(sizes)]:
        sizes[k] += 1
    return tuple(sizes)  # type: ignore[return-value]


def assign_splits(count: int, *, fractions: Sequence[float], seed: int) -> np.ndarray:
    """``[count]`` int64 split of each group (an index into :data:`SPLITS`), a permutation drawn from ``seed``.

    The same ``count``, fractions and seed give the same assignment; it depends on nothing else, so a group that
    later fails to load leaves the others where they were.

    Raises:
        ValueError: For a negative ``count`` or bad fractions.
    """
    if isinstance(count, bool) or int(count) != count or count < 0:
        raise ValueError(f"count must be an integer >= 0, got {count!r}")
    sizes = split_sizes(int(count), fractions)
    order = np.random.default_rng(seed).permutation(int(count))
    out = np.empty(int(count), np.int64)
    out[order] = np.repeat(np.arange(len(SPLITS)), sizes)
    return out
