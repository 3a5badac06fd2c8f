"""Mode diversity: whether the K predicted modes are different trajectories or one trajectory K times.

A multi-modal predictor whose modes collapse onto one another still scores a fair minFDE on easy samples and
hides it; these two figures show it directly (both from the endpoints of the top-``k`` modes by probability):

* ``spread``: the mean distance between two distinct modes' endpoints (metres; 0 when all coincide);
* ``far_share``: the share of the other modes whose endpoint is more than ``far`` metres (2.0) from the winner's
  (the mode closest to the ground truth at its last valid step); 0 when the modes collapsed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import torch

from fim_predictor.metrics.accumulator import MetricAccumulator

__all__ = ["DiversityAccumulator", "DiversityResult", "DiversitySample", "mode_diversity"]

FAR_DISTANCE = 2.0  # metres, the Argoverse miss threshold


class DiversitySample(NamedTuple):
    """Per-sample diversity (``[B]`` each)."""

    spread: torch.Tensor
    far_share: torch.Tensor


def mode_diversity(
    pred: torch.Tensor,
    prob: torch.Tensor,
    target: torch.Tensor,
    target_mask: torch.Tensor | None = None,
    *,
    k: int = 6,
    far: float = FAR_DISTANCE,
) -> DiversitySample:
    """Endpoint spread and far-mode share of the top-``k`` modes.

    Args:
        pred: ``[B, K, T, 2]``.
        prob: ``[B, K]`` (ranks the modes).
        target: ``[B, T, 2]``.
        target_mask: ``[B, T]`` bool valid steps (None: all); the endpoint is the last valid step.
        k: Modes kept (``min(k, K)``); with one mode both figures are 0.
        far: Metres.

    Returns:
        :class:`DiversitySample`.
    """
    b, kk, t, _ = pred.shape
    k = min(k, kk)
    mask = torch.ones(b, t, dtype=torch.bool, device=pred.device) if target_mask is None else target_mask
    top = prob.argsort(dim=1, descending=True, stable=True)[:, :k]  # [B, k]
    steps = torch.arange(t, device=pred.device)
    last = torch.where(mask, steps, -1).amax(dim=1).clamp(min=0)  # [B]
    rows = torch.arange(b, device=pred.device)
    ends = pred[rows[:, None], top, last[:, None]].to(torch.float64)  # [B, k, 2]
    if k < 2:
        zero = torch.zeros(b, dtype=torch.float64, device=pred.device)
        return DiversitySample(zero, zero.clone())
    dist = torch.cdist(ends, ends)  # [B, k, k]
    spread = dist.sum(dim=(1, 2)) / (k * (k - 1))  # [B]
    err = torch.linalg.vector_norm(ends - target[rows, last].to(torch.float64)[:, None], dim=-1)  # [B, k]
    win = err.argmin(dim=1)  # [B]
    from_win = dist[rows, win]  # [B, k]
    far_share = ((from_win > far).sum(dim=1)).to(torch.float64) / (k - 1)  # [B] (the winner is 0 from itself)
    return DiversitySample(spread, far_share)


@dataclass(frozen=True)
class DiversityResult:
    """Means over the accumulated samples."""

    k: int
    count: int
    spread: float
    far_share: float

    def as_dict(self) -> dict[str, float]:
        """Logging names: ``spread_6`` (metres), ``far-share_6``."""
        return {f"spread_{self.k}": self.spread, f"far-share_{self.k}": self.far_share}


class DiversityAccumulator(MetricAccumulator[DiversityResult]):
    """Accumulates :func:`mode_diversity` over batches (and DDP ranks). State: ``[count, sum spread, sum far]``.

    Args:
        k: Top-k modes.
        far: Metres.
    """

    def __init__(self, k: int = 6, far: float = FAR_DISTANCE) -> None:
        super().__init__(3)
        if k < 1:
            raise ValueError(f"k must be >= 1, got {k}")
        self.k, self.far = k, far

    def _config(self) -> tuple[int, float]:
        return (self.k, self.far)

    def update(
        self,
        pred: torch.Tensor,
        prob: torch.Tensor,
        target: torch.Tensor,
        target_mask: torch.Tensor | None = None,
    ) -> DiversitySample:
        """Add a batch (arguments as :func:`mode_diversity`)."""
        m = mode_diversity(pred, prob, target, target_mask, k=self.k, far=self.far)
        self._add(torch.stack([torch.tensor(float(len(m.spread)), dtype=torch.float64), m.spread.sum().cpu(),
                               m.far_share.sum().cpu()]))  # fmt: skip
        return m

    def compute(self) -> DiversityResult:
        """Means (NaN with no samples)."""
        n, spread, far = self._state.tolist()
        if n == 0:
            return DiversityResult(self.k, 0, math.nan, math.nan)
        return DiversityResult(self.k, int(n), spread / n, far / n)
