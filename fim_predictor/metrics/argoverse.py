"""Argoverse (AV1 / AV2 leaderboard) metrics: top-K by probability, renormalised, best mode by FDE."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import NamedTuple

import torch

from ._validation import check_inputs, check_k, check_threshold
from .accumulator import MetricAccumulator
from .errors import _mode_errors, rank_modes

__all__ = [
    "ARGOVERSE_MISS_THRESHOLD",
    "P_MIN_FLOOR",
    "ArgoverseAccumulator",
    "ArgoverseResult",
    "ArgoverseSampleMetrics",
    "argoverse_metrics",
    "renormalise",
]

ARGOVERSE_MISS_THRESHOLD = 2.0
"""Metres; a prediction is a miss when its FDE is strictly greater (av2 ``compute_is_missed_prediction``)."""

P_MIN_FLOOR = 0.05
"""AV1 p-minADE/p-minFDE: the probability term is ``min(-log p, -log 0.05)``."""


class ArgoverseSampleMetrics(NamedTuple):
    """Per-sample Argoverse metrics of a batch.

    Float values of samples with no valid future step (``valid`` False) are NaN, their ``miss`` is False and their
    ``best_index`` is -1.

    Attributes:
        min_ade: ``[B]`` ADE of the best mode (the best mode is chosen by FDE, not by ADE).
        min_fde: ``[B]`` FDE of the best mode.
        miss: ``[B]`` bool, ``min_fde > miss_threshold`` (strict).
        brier: ``[B]`` ``(1 - p_best) ** 2``.
        brier_min_fde: ``[B]`` ``min_fde + (1 - p_best) ** 2``.
        brier_min_ade: ``[B]`` ``min_ade + (1 - p_best) ** 2``.
        p_min_fde: ``[B]`` AV1 ``min_fde + min(-log p_best, -log 0.05)``.
        p_min_ade: ``[B]`` AV1 ``min_ade + min(-log p_best, -log 0.05)``.
        p_best: ``[B]`` renormalised probability of the best mode.
        best_index: ``[B]`` long, index of the best mode in the input mode dimension.
        top_index: ``[B]`` long, index of the most probable mode (rank 0 of the stable sort).
        p_top: ``[B]`` renormalised probability of the most probable mode.
        valid: ``[B]`` bool, the sample has at least one valid future step.
    """

    min_ade: torch.Tensor
    min_fde: torch.Tensor
    miss: torch.Tensor
    brier: torch.Tensor
    brier_min_fde: torch.Tensor
    brier_min_ade: torch.Tensor
    p_min_fde: torch.Tensor
    p_min_ade: torch.Tensor
    p_best: torch.Tensor
    best_index: torch.Tensor
    top_index: torch.Tensor
    p_top: torch.Tensor
    valid: torch.Tensor


def renormalise(p: torch.Tensor) -> torch.Tensor:
    """Rescale ``[B, k]`` non-negative scores to sum to 1 per row; an all-zero row becomes uniform ``1 / k``."""
    s = p.sum(dim=-1, keepdim=True)
    uniform = torch.full_like(p, 1.0 / p.shape[-1])
    return torch.where(s > 0, p / torch.where(s > 0, s, torch.ones_like(s)), uniform)


def argoverse_metrics(
    pred: torch.Tensor,
    prob: torch.Tensor,
    target: torch.Tensor,
    target_mask: torch.Tensor | None = None,
    *,
    k: int | None = 6,
    miss_threshold: float = ARGOVERSE_MISS_THRESHOLD,
) -> ArgoverseSampleMetrics:
    """Per-sample metrics under the Argoverse leaderboard convention (QCNet / argoverse-api recipe).

    1. Keep the ``k`` most probable modes, ranked by a *stable* descending sort (among equal probabilities the
       earlier mode is kept/ranked first). If there are fewer than ``k`` modes (or ``k`` is None), all modes are
       used, exactly as the leaderboards slice ``pred[:, :k]``.
    2. Renormalise the kept probabilities to sum to 1 (all zero: uniform ``1 / k``).
    3. The best mode minimises FDE; ties go to the earlier mode in rank order (the more probable one, then the
       lower index), i.e. a strict ``<`` scan.
    4. minADE = ADE of that mode (not the minimum ADE), minFDE, MR = ``minFDE > miss_threshold`` (strict, as
       av2's ``compute_is_missed_prediction``), brier = ``(1 - p_best) ** 2``, brier-minFDE/ADE add it to
       minFDE/minADE, AV1 p-minFDE/ADE add ``min(-log p_best, -log 0.05)``.

    Args:
        pred: ``[B, K, T, 2]`` predicted trajectories.
        prob: ``[B, K]`` mode scores; finite and ``>= 0``, need not sum to 1.
        target: ``[B, T, 2]`` ground truth (may hold NaN where ``target_mask`` is False).
        target_mask: Optional ``[B, T]`` bool of valid future steps: ADE averages over them, FDE is taken at the last
            valid step; a sample with no valid step is flagged ``valid=False`` (NaN metrics).
        k: Number of modes kept (``>= 1``), or None for all.
        miss_threshold: Miss distance in metres (default 2.0).

    Returns:
        :class:`ArgoverseSampleMetrics`.

    Raises:
        ValueError: On bad shapes/dtypes, non-finite ``pred``/``target``, or ``prob`` negative or non-finite.
    """
    k = check_k(k)
    thr = check_threshold(miss_threshold, "miss_threshold")
    x = check_inputs(pred, prob, target, target_mask)
    errs = _mode_errors(x.pred, x.target, x.mask)
    idx = rank_modes(x.prob, k)  # [B, k']
    ade = errs.ade.gather(1, idx)
    fde = errs.fde.gather(1, idx)
    p = renormalise(x.prob.gather(1, idx))
    valid = errs.valid
    # first rank position attaining the minimum FDE (strict <: the earlier, more probable mode wins ties)
    best_rank = (fde == fde.amin(dim=1, keepdim=True)).to(torch.int8).argmax(dim=1, keepdim=True)
    min_ade = ade.gather(1, best_rank).squeeze(1)
    min_fde = fde.gather(1, best_rank).squeeze(1)
    p_best = p.gather(1, best_rank).squeeze(1)
    brier = (1.0 - p_best) ** 2
    log_term = -torch.log(p_best.clamp(min=P_MIN_FLOOR))
    nan = torch.full((), float("nan"), dtype=p.dtype, device=p.device)
    best_index = torch.where(valid, idx.gather(1, best_rank).squeeze(1), torch.full_like(valid, -1, dtype=torch.long))
    p_best_v = torch.where(valid, p_best, nan)
    brier_v = torch.where(valid, brier, nan)
    return ArgoverseSampleMetrics(
        min_ade=min_ade,
        min_fde=min_fde,
        miss=valid & (min_fde > thr),
        brier=brier_v,
        brier_min_fde=min_fde + brier_v,
        brier_min_ade=min_ade + brier_v,
        p_min_fde=min_fde + torch.where(valid, log_term, nan),
        p_min_ade=min_ade + torch.where(valid, log_term, nan),
        p_best=p_best_v,
        best_index=best_index,
        top_index=idx[:, 0],
        p_top=p[:, 0],
        valid=valid,
    )


@dataclass(frozen=True)
class ArgoverseResult:
    """Dataset-level Argoverse metrics: means over the samples with a valid future.

    Attributes:
        k: The ``k`` of the top-k (None: all modes).
        count: Number of samples averaged.
        excluded: Number of samples skipped because they had no valid future step.
        min_ade: Mean minADE_k.
        min_fde: Mean minFDE_k.
        miss_rate: MR_k, the fraction with minFDE > threshold.
        brier_min_fde: Mean brier-minFDE_k.
        brier_min_ade: Mean brier-minADE_k.
        brier: Mean Brier score ``(1 - p_best) ** 2``.
        p_min_fde: Mean AV1 p-minFDE_k.
        p_min_ade: Mean AV1 p-minADE_k.
    """

    k: int | None
    count: int
    excluded: int
    min_ade: float
    min_fde: float
    miss_rate: float
    brier_min_fde: float
    brier_min_ade: float
    brier: float
    p_min_fde: float
    p_min_ade: float

    def as_dict(self) -> dict[str, float | int]:
        """Leaderboard-style names (``minADE_6``, ``MR_6``, ``brier-minFDE_6``, ...) for logging."""
        s = "all" if self.k is None else str(self.k)
        return {
            f"minADE_{s}": self.min_ade,
            f"minFDE_{s}": self.min_fde,
            f"MR_{s}": self.miss_rate,
            f"brier-minFDE_{s}": self.brier_min_fde,
            f"brier-minADE_{s}": self.brier_min_ade,
            f"brier_{s}": self.brier,
            f"p-minFDE_{s}": self.p_min_fde,
            f"p-minADE_{s}": self.p_min_ade,
            "count": self.count,
            "excluded": self.excluded,
        }

    def to_dict(self) -> dict[str, float | int | None]:
        """The dataclass fields as a plain dict (e.g. for JSON)."""
        return asdict(self)


_FIELDS = ("min_ade", "min_fde", "miss", "brier_min_fde", "brier_min_ade", "brier", "p_min_fde", "p_min_ade")


class ArgoverseAccumulator(MetricAccumulator[ArgoverseResult]):
    """Accumulates :func:`argoverse_metrics` over batches (and DDP ranks).

    State layout: ``[count, excluded, sum(min_ade), sum(min_fde), sum(miss), sum(brier_min_fde),
    sum(brier_min_ade), sum(brier), sum(p_min_fde), sum(p_min_ade)]``.

    Args:
        k: Top-k (None: all modes).
        miss_threshold: Miss distance in metres.
    """

    def __init__(self, k: int | None = 6, miss_threshold: float = ARGOVERSE_MISS_THRESHOLD) -> None:
        super().__init__(2 + len(_FIELDS))
        self.k = check_k(k)
        self.miss_threshold = check_threshold(miss_threshold, "miss_threshold")

    def _config(self) -> tuple[int | None, float]:
        return (self.k, self.miss_threshold)

    def update(
        self,
        pred: torch.Tensor,
        prob: torch.Tensor,
        target: torch.Tensor,
        target_mask: torch.Tensor | None = None,
    ) -> ArgoverseSampleMetrics:
        """Add a batch (arguments as :func:`argoverse_metrics`); returns its per-sample metrics."""
        m = argoverse_metrics(pred, prob, target, target_mask, k=self.k, miss_threshold=self.miss_threshold)
        self.add(m)
        return m

    def add(self, m: ArgoverseSampleMetrics) -> None:
        """Add per-sample metrics already computed with this accumulator's ``k`` and threshold."""
        v = m.valid
        n = int(v.sum())
        counts = torch.tensor([n, v.numel() - n], dtype=torch.float64)
        sums = torch.stack([getattr(m, f)[v].to(torch.float64).sum() for f in _FIELDS]).cpu()
        self._add(torch.cat([counts, sums]))

    def compute(self) -> ArgoverseResult:
        """Means over the accumulated valid samples (NaN when there are none)."""
        s = self._state.tolist()
        n = int(s[0])
        means = [v / n if n > 0 else math.nan for v in s[2:]]
        return ArgoverseResult(self.k, n, int(s[1]), *means)
