"""Base class of the metric accumulators: float64 sums and counts that merge and all-reduce across ranks."""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Any, Generic, Self, TypeVar

import torch
import torch.distributed as dist

__all__ = ["MetricAccumulator"]

R = TypeVar("R")


class MetricAccumulator(ABC, Generic[R]):
    """Accumulates per-sample metrics as sums and counts in one flat float64 CPU state vector.

    Every statistic of a subclass is a sum (of metric values, of hits, of samples), so two accumulators merge by
    adding their states and DDP ranks reduce with a single ``all_reduce(SUM)``; means are formed only in
    :meth:`compute`. Subclasses define the layout of the state, ``update(...)`` and ``compute()``.
    """

    def __init__(self, size: int) -> None:
        self._state = torch.zeros(size, dtype=torch.float64)

    @property
    def state(self) -> torch.Tensor:
        """A copy of the flat float64 state vector (sums and counts)."""
        return self._state.clone()

    def reset(self) -> None:
        """Zero all sums and counts."""
        self._state.zero_()

    def _config(self) -> tuple[Any, ...]:
        """Settings that must agree for two accumulators to merge (e.g. ``k``, thresholds)."""
        return ()

    def _add(self, values: torch.Tensor) -> None:
        self._state += values.detach().to(device="cpu", dtype=torch.float64)

    def merge(self, other: Self) -> Self:
        """Add the sums and counts of ``other`` (same class and settings) into this accumulator.

        Args:
            other: Another accumulator of the same type and configuration; it is left unchanged.

        Returns:
            ``self``.

        Raises:
            ValueError: If ``other`` has another type or configuration.
        """
        if type(other) is not type(self):
            raise ValueError(f"cannot merge {type(other).__name__} into {type(self).__name__}")
        if other._config() != self._config() or other._state.shape != self._state.shape:
            raise ValueError(
                f"cannot merge accumulators with different settings: {other._config()} vs {self._config()}"
            )
        self._state += other._state
        return self

    def all_reduce(self, group: Any | None = None) -> Self:
        """Sum the state over the ranks of ``group`` in place (a no-op unless torch.distributed is initialised).

        Call it once, after the last ``update`` and before :meth:`compute`, on every rank of the group: calling it
        twice adds the already-reduced totals again. With an NCCL backend the state travels through the current
        CUDA device.

        Args:
            group: A process group, or None for the default (world) group.

        Returns:
            ``self``.
        """
        if not (dist.is_available() and dist.is_initialized()):
            return self
        t = self._state.clone()
        if dist.get_backend(group) == "nccl":
            t = t.to(torch.device("cuda", torch.cuda.current_device()))
        dist.all_reduce(t, op=dist.ReduceOp.SUM, group=group)
        self._state = t.to("cpu")
        return self

    @abstractmethod
    def compute(self) -> R:
        """The accumulated means and counts as a typed result."""
