"""nuScenes prediction-challenge metrics: independent minima over the top-k, miss by max pointwise error."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import torch

from ._validation import check_inputs, check_ks, check_threshold
from .accumulator import MetricAccumulator
from .errors import _mode_errors, rank_modes

__all__ = [
    "NUSCENES_MISS_THRESHOLD",
    "NuScenesAccumulator",
    "NuScenesResult",
    "NuScenesSampleMetrics",
    "nuscenes_metrics",
]

NUSCENES_MISS_THRESHOLD = 2.0
"""Metres; a mode misses when its max pointwise error is ``>=`` this (nuScenes devkit ``MissRateTopK``)."""


class NuScenesSampleMetrics(NamedTuple):
    """Per-sample nuScenes metrics of a batch, one column per ``k`` in ``ks``.

    Float values of samples with no valid future step are NaN, their ``miss`` is False.

    Attributes:
        ks: The sorted, distinct ks of the columns.
        min_ade: ``[B, len(ks)]`` minimum ADE over the top-k modes.
        min_fde: ``[B, len(ks)]`` minimum FDE over the top-k modes (possibly another mode than minADE's).
        miss: ``[B, len(ks)]`` bool, every top-k mode has a max pointwise error ``>= miss_threshold``.
        valid: ``[B]`` bool, the sample has at least one valid future step.
    """

    ks: tuple[int, ...]
    min_ade: torch.Tensor
    min_fde: torch.Tensor
    miss: torch.Tensor
    valid: torch.Tensor


def nuscenes_metrics(
    pred: torch.Tensor,
    prob: torch.Tensor,
    target: torch.Tensor,
    target_mask: torch.Tensor | None = None,
    *,
    ks: Sequence[int] = (1, 5, 10),
    miss_threshold: float = NUSCENES_MISS_THRESHOLD,
) -> NuScenesSampleMetrics:
    """Per-sample metrics under the nuScenes devkit convention (``eval/prediction/metrics.py``).

    Modes are ranked by probability (here with a *stable* sort, so ties keep the earlier mode; the devkit's
    ``argsort`` is unstable). For each ``k``: minADE_k and minFDE_k are *independent* minima over the top-k modes
    (they may come from different modes), and MR_k marks a miss when the max pointwise L2 error of *every* top-k
    mode is ``>= miss_threshold`` (non-strict). Probabilities are used only for ranking (no renormalisation). When
    ``k`` exceeds the number of modes ``K`` all ``K`` modes are used (the column is still labelled ``k``).

    Args:
        pred: ``[B, K, T, 2]`` predicted trajectories.
        prob: ``[B, K]`` mode scores; finite and ``>= 0``.
        target: ``[B, T, 2]`` ground truth (may hold NaN where ``target_mask`` is False).
        target_mask: Optional ``[B, T]`` bool of valid steps: ADE and the max error use the valid steps, FDE the
            last valid step.
        ks: The top-k sizes to report (deduplicated and sorted).
        miss_threshold: Miss distance in metres (default 2.0).

    Returns:
        :class:`NuScenesSampleMetrics`.

    Raises:
        ValueError: On bad shapes/dtypes, non-finite ``pred``/``target``, or ``prob`` negative or non-finite.
    """
    kk = check_ks(ks)
    thr = check_threshold(miss_threshold, "miss_threshold")
    x = check_inputs(pred, prob, target, target_mask)
    errs = _mode_errors(x.pred, x.target, x.mask)
    idx = rank_modes(x.prob)  # [B, K], all modes ranked
    K = idx.shape[1]
    ade = errs.ade.gather(1, idx).cummin(dim=1).values  # [B, K]: min over the top-(j+1)
    fde = errs.fde.gather(1, idx).cummin(dim=1).values
    far = (errs.max_error.gather(1, idx) >= thr).to(torch.int8).cummin(dim=1).values.bool()  # all top-(j+1) far
    cols = torch.tensor([min(k, K) - 1 for k in kk], device=idx.device)
    valid = errs.valid
    nan = torch.full((), float("nan"), dtype=ade.dtype, device=ade.device)
    return NuScenesSampleMetrics(
        ks=kk,
        min_ade=torch.where(valid[:, None], ade[:, cols], nan),
        min_fde=torch.where(valid[:, None], fde[:, cols], nan),
        miss=far[:, cols] & valid[:, None],
        valid=valid,
    )


@dataclass(frozen=True)
class NuScenesResult:
    """Dataset-level nuScenes metrics, one entry per ``k``.

    Attributes:
        ks: The ks, sorted.
        count: Number of samples averaged.
        excluded: Number of samples skipped because they had no valid future step.
        min_ade: Mean minADE_k per k.
        min_fde: Mean minFDE_k per k.
        miss_rate: MR_k per k.
    """

    ks: tuple[int, ...]
    count: int
    excluded: int
    min_ade: tuple[float, ...]
    min_fde: tuple[float, ...]
    miss_rate: tuple[float, ...]

    def at(self, k: int) -> tuple[float, float, float]:
        """``(minADE_k, minFDE_k, MR_k)`` for one of the ``ks``.

        Raises:
            KeyError: If ``k`` is not one of ``ks``.
        """
        if k not in self.ks:
            raise KeyError(f"k={k} not in ks={self.ks}")
        i = self.ks.index(k)
        return self.min_ade[i], self.min_fde[i], self.miss_rate[i]

    def as_dict(self) -> dict[str, float | int]:
        """Devkit-style names (``minADE_5``, ``minFDE_5``, ``MR_5``, ...) for logging."""
        out: dict[str, float | int] = {}
        for i, k in enumerate(self.ks):
            out[f"minADE_{k}"] = self.min_ade[i]
            out[f"minFDE_{k}"] = self.min_fde[i]
            out[f"MR_{k}"] = self.miss_rate[i]
        out["count"] = self.count
        out["excluded"] = self.excluded
        return out


class NuScenesAccumulator(MetricAccumulator[NuScenesResult]):
    """Accumulates :func:`nuscenes_metrics` over batches (and DDP ranks).

    State layout: ``[count, excluded, sum(min_ade)[n], sum(min_fde)[n], sum(miss)[n]]`` with ``n = len(ks)``.

    Args:
        ks: The top-k sizes.
        miss_threshold: Miss distance in metres.
    """

    def __init__(self, ks: Sequence[int] = (1, 5, 10), miss_threshold: float = NUSCENES_MISS_THRESHOLD) -> None:
        self.ks = check_ks(ks)
        self.miss_threshold = check_threshold(miss_threshold, "miss_threshold")
        super().__init__(2 + 3 * len(self.ks))

    def _config(self) -> tuple[tuple[int, ...], float]:
        return (self.ks, self.miss_threshold)

    def update(
        self,
        pred: torch.Tensor,
        prob: torch.Tensor,
        target: torch.Tensor,
        target_mask: torch.Tensor | None = None,
    ) -> NuScenesSampleMetrics:
        """Add a batch (arguments as :func:`nuscenes_metrics`); returns its per-sample metrics."""
        m = nuscenes_metrics(pred, prob, target, target_mask, ks=self.ks, miss_threshold=self.miss_threshold)
        self.add(m)
        return m

    def add(self, m: NuScenesSampleMetrics) -> None:
        """Add per-sample metrics computed with this accumulator's ``ks`` and threshold."""
        if m.ks != self.ks:
            raise ValueError(f"metrics computed for ks={m.ks}, accumulator has ks={self.ks}")
        v = m.valid
        n = int(v.sum())
        counts = torch.tensor([n, v.numel() - n], dtype=torch.float64)
        sums = [t[v].to(torch.float64).sum(dim=0).cpu() for t in (m.min_ade, m.min_fde, m.miss)]
        self._add(torch.cat([counts, *sums]))

    def compute(self) -> NuScenesResult:
        """Means over the accumulated valid samples (NaN when there are none)."""
        s = self._state.tolist()
        n = int(s[0])
        q = len(self.ks)

        def mean(j: int) -> tuple[float, ...]:
            return tuple(v / n if n > 0 else math.nan for v in s[2 + j * q : 2 + (j + 1) * q])

        return NuScenesResult(self.ks, n, int(s[1]), mean(0), mean(1), mean(2))
