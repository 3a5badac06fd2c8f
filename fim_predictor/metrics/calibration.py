"""Calibration of the most probable mode: expected calibration error and a reliability table."""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass
from typing import Literal, NamedTuple

import torch

from ._validation import check_k, check_threshold
from .accumulator import MetricAccumulator
from .argoverse import ARGOVERSE_MISS_THRESHOLD, argoverse_metrics
from .errors import mode_errors

__all__ = [
    "BIN_TOLERANCE",
    "CalibrationAccumulator",
    "CalibrationEvent",
    "CalibrationResult",
    "CalibrationSamples",
    "ReliabilityBin",
    "calibration_bins",
    "calibration_samples",
    "expected_calibration_error",
]

CalibrationEvent = Literal["is_best", "within_threshold"]

BIN_TOLERANCE = 1e-6
"""Confidences are binned as ``floor((c + 1e-6) * n_bins)`` so that float32 values of decimal bin edges (0.7 is
0.69999999 in float32) fall in the bin they denote."""


class CalibrationSamples(NamedTuple):
    """Per-sample confidence and outcome.

    Attributes:
        confidence: ``[B]`` renormalised top-k probability of the most probable mode (NaN when ``valid`` False).
        hit: ``[B]`` bool, the calibration event happened (False when ``valid`` False).
        valid: ``[B]`` bool, the sample has at least one valid future step.
    """

    confidence: torch.Tensor
    hit: torch.Tensor
    valid: torch.Tensor


def calibration_samples(
    pred: torch.Tensor,
    prob: torch.Tensor,
    target: torch.Tensor,
    target_mask: torch.Tensor | None = None,
    *,
    k: int | None = 6,
    event: CalibrationEvent = "is_best",
    miss_threshold: float = ARGOVERSE_MISS_THRESHOLD,
) -> CalibrationSamples:
    """Confidence of the most probable mode and whether the calibration event happened.

    The confidence is the probability of the most probable mode after the Argoverse top-k renormalisation (see
    :func:`argoverse_metrics`). Events:

    * ``"is_best"`` (default): the most probable mode is the best-by-FDE mode of the top-k (FDE ties go to the
      more probable mode, so a tie with the most probable mode counts as a hit). A calibrated model's top
      probability is then the chance that its top mode is the closest of its k.
    * ``"within_threshold"``: the most probable mode's FDE is ``<= miss_threshold`` (not a miss by the strict
      Argoverse rule) - an absolute notion of "right".

    Args:
        pred: ``[B, K, T, 2]`` predicted trajectories.
        prob: ``[B, K]`` mode scores; finite and ``>= 0``.
        target: ``[B, T, 2]`` ground truth.
        target_mask: Optional ``[B, T]`` bool of valid future steps.
        k: Top-k (None: all modes).
        event: ``"is_best"`` or ``"within_threshold"``.
        miss_threshold: Metres, for ``event="within_threshold"``.

    Returns:
        :class:`CalibrationSamples`.

    Raises:
        ValueError: On bad inputs (see :func:`argoverse_metrics`) or an unknown ``event``.
    """
    if event not in ("is_best", "within_threshold"):
        raise ValueError(f"event must be 'is_best' or 'within_threshold', got {event!r}")
    thr = check_threshold(miss_threshold, "miss_threshold")
    am = argoverse_metrics(pred, prob, target, target_mask, k=k, miss_threshold=thr)
    if event == "is_best":
        hit = am.best_index == am.top_index
    else:
        fde = mode_errors(pred, target, target_mask).fde
        hit = fde.gather(1, am.top_index[:, None]).squeeze(1) <= thr
    nan = torch.full((), float("nan"), dtype=am.p_top.dtype, device=am.p_top.device)
    return CalibrationSamples(torch.where(am.valid, am.p_top, nan), hit & am.valid, am.valid)


class ReliabilityBin(NamedTuple):
    """One row of a reliability table.

    Attributes:
        lower: Lower edge (inclusive).
        upper: Upper edge (exclusive; the last bin includes 1.0).
        count: Samples in the bin.
        confidence: Mean confidence in the bin (NaN when empty).
        accuracy: Fraction of hits in the bin (NaN when empty).
    """

    lower: float
    upper: float
    count: int
    confidence: float
    accuracy: float


def _check_bins(n_bins: object) -> int:
    if isinstance(n_bins, bool) or not isinstance(n_bins, numbers.Integral) or int(n_bins) < 1:
        raise ValueError(f"n_bins must be an integer >= 1, got {n_bins!r}")
    return int(n_bins)


def calibration_bins(confidence: torch.Tensor, n_bins: int = 10) -> torch.Tensor:
    """Equal-width bin index of each confidence in ``[0, 1]``.

    Bins are ``[i / n, (i + 1) / n)``, the last one closed at 1.0 (with the :data:`BIN_TOLERANCE` shift).

    Args:
        confidence: ``[N]`` values in ``[0, 1]``.
        n_bins: Number of bins.

    Returns:
        ``[N]`` long bin indices in ``0 .. n_bins - 1``.
    """
    n = _check_bins(n_bins)
    c = confidence.to(torch.float64)
    return torch.floor((c + BIN_TOLERANCE) * n).clamp(0, n - 1).long()


def _bin_stats(confidence: torch.Tensor, hit: torch.Tensor, n_bins: int) -> torch.Tensor:
    """``[3, n_bins]`` float64: counts, sums of confidence, sums of hits."""
    c = confidence.detach().to("cpu", torch.float64).reshape(-1)
    h = hit.detach().to("cpu", torch.float64).reshape(-1)
    idx = calibration_bins(c, n_bins)
    out = torch.zeros(3, n_bins, dtype=torch.float64)
    out[0].index_add_(0, idx, torch.ones_like(c))
    out[1].index_add_(0, idx, c)
    out[2].index_add_(0, idx, h)
    return out


@dataclass(frozen=True)
class CalibrationResult:
    """Expected / maximum calibration error and the reliability table.

    Attributes:
        k: Top-k of the confidence (None: all modes; None also for :func:`expected_calibration_error`).
        event: The calibration event (``"is_best"``, ``"within_threshold"``, or ``"custom"``).
        count: Samples binned.
        excluded: Samples skipped (no valid future step).
        ece: ``sum_b (n_b / N) |accuracy_b - confidence_b|`` (NaN when ``count == 0``).
        mce: ``max_b |accuracy_b - confidence_b|`` over non-empty bins (NaN when ``count == 0``).
        bins: The reliability table, one :class:`ReliabilityBin` per bin.
    """

    k: int | None
    event: str
    count: int
    excluded: int
    ece: float
    mce: float
    bins: tuple[ReliabilityBin, ...]

    def as_dict(self) -> dict[str, float | int]:
        """``ECE_6`` / ``MCE_6`` style names for logging (the table itself is in :attr:`bins`)."""
        s = "all" if self.k is None else str(self.k)
        return {f"ECE_{s}": self.ece, f"MCE_{s}": self.mce, "ece_count": self.count}

    def reliability_table(self) -> str:
        """The reliability table as markdown."""
        rows = ["| bin | count | confidence | accuracy |", "|---|---:|---:|---:|"]
        for b in self.bins:
            rows.append(f"| [{b.lower:.2f}, {b.upper:.2f}) | {b.count} | {b.confidence:.4f} | {b.accuracy:.4f} |")
        return "\n".join(rows)


def _result(stats: torch.Tensor, k: int | None, event: str, excluded: int) -> CalibrationResult:
    n_bins = stats.shape[1]
    cnt, sc, sh = stats.tolist()
    total = sum(cnt)
    bins = []
    ece, mce = 0.0, 0.0
    for i in range(n_bins):
        if cnt[i] > 0:
            conf, acc = sc[i] / cnt[i], sh[i] / cnt[i]
            ece += cnt[i] / total * abs(acc - conf)
            mce = max(mce, abs(acc - conf))
        else:
            conf = acc = math.nan
        bins.append(ReliabilityBin(i / n_bins, (i + 1) / n_bins, int(cnt[i]), conf, acc))
    if total == 0:
        ece = mce = math.nan
    return CalibrationResult(k, event, int(total), excluded, ece, mce, tuple(bins))


def expected_calibration_error(confidence: torch.Tensor, hit: torch.Tensor, n_bins: int = 10) -> CalibrationResult:
    """ECE of arbitrary confidences and binary outcomes with ``n_bins`` equal-width bins.

    Args:
        confidence: ``[N]`` values in ``[0, 1]``.
        hit: ``[N]`` bool (or 0/1) outcomes.
        n_bins: Number of bins (default 10).

    Returns:
        :class:`CalibrationResult` (``k`` None, ``event`` ``"custom"``).

    Raises:
        ValueError: On mismatched shapes or confidences outside ``[0, 1]`` / non-finite.
    """
    n = _check_bins(n_bins)
    if confidence.shape != hit.shape or confidence.ndim != 1:
        raise ValueError(f"confidence and hit must both be [N], got {tuple(confidence.shape)}, {tuple(hit.shape)}")
    c = confidence.to(torch.float64)
    if not bool(torch.isfinite(c).all()) or bool(((c < 0) | (c > 1)).any()):
        raise ValueError("confidence must be finite and in [0, 1]")
    return _result(_bin_stats(c, hit, n), None, "custom", 0)


class CalibrationAccumulator(MetricAccumulator[CalibrationResult]):
    """Accumulates the reliability statistics of :func:`calibration_samples` over batches (and DDP ranks).

    State layout: ``[count, excluded, bin_count[n_bins], bin_sum_confidence[n_bins], bin_sum_hit[n_bins]]``.

    Args:
        k: Top-k (None: all modes).
        n_bins: Number of equal-width bins.
        event: ``"is_best"`` or ``"within_threshold"``.
        miss_threshold: Metres, for ``event="within_threshold"``.
    """

    def __init__(
        self,
        k: int | None = 6,
        n_bins: int = 10,
        event: CalibrationEvent = "is_best",
        miss_threshold: float = ARGOVERSE_MISS_THRESHOLD,
    ) -> None:
        self.n_bins = _check_bins(n_bins)
        super().__init__(2 + 3 * self.n_bins)
        if event not in ("is_best", "within_threshold"):
            raise ValueError(f"event must be 'is_best' or 'within_threshold', got {event!r}")
        self.k = check_k(k)
        self.event: CalibrationEvent = event
        self.miss_threshold = check_threshold(miss_threshold, "miss_threshold")

    def _config(self) -> tuple[int | None, int, str, float]:
        return (self.k, self.n_bins, self.event, self.miss_threshold)

    def update(
        self,
        pred: torch.Tensor,
        prob: torch.Tensor,
        target: torch.Tensor,
        target_mask: torch.Tensor | None = None,
    ) -> CalibrationSamples:
        """Add a batch (arguments as :func:`calibration_samples`); returns its per-sample outcomes."""
        s = calibration_samples(
            pred, prob, target, target_mask, k=self.k, event=self.event, miss_threshold=self.miss_threshold
        )
        self.add(s)
        return s

    def add(self, s: CalibrationSamples) -> None:
        """Add per-sample outcomes computed with this accumulator's settings."""
        v = s.valid.cpu()
        n = int(v.sum())
        stats = _bin_stats(s.confidence.cpu()[v], s.hit.cpu()[v], self.n_bins)
        self._add(torch.cat([torch.tensor([n, v.numel() - n], dtype=torch.float64), stats.reshape(-1)]))

    def compute(self) -> CalibrationResult:
        """ECE, MCE and the reliability table of everything accumulated."""
        st = self._state
        return _result(st[2:].reshape(3, self.n_bins), self.k, self.event, int(st[1]))
