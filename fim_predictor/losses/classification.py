"""LaneGCN-style max-margin mode classification."""

from __future__ import annotations

import torch


def max_margin_loss(
    scores: torch.Tensor,
    errors: torch.Tensor,
    *,
    threshold: float = 2.0,
    min_gap: float = 0.2,
    margin: float = 0.2,
) -> torch.Tensor:
    """Max-margin loss on mode scores (LaneGCN ``PredLoss``).

    The winner of each sample is its mode with the smallest (endpoint) error. Only samples whose winner's error
    is below ``threshold`` count; within them, every mode ``k`` whose error exceeds the winner's by more than
    ``min_gap`` adds ``max(0, margin - (s_win - s_k))``. The loss is the mean over those (sample, mode) pairs.

    Args:
        scores: ``[B, K]`` scores (probabilities or logits).
        errors: ``[B, K]`` per-mode errors (detached is fine; they carry no gradient here).
        threshold: Metres.
        min_gap: Metres.
        margin: On the scores.

    Returns:
        Scalar loss; 0 (with a graph to ``scores``) when no pair qualifies.
    """
    err = errors.detach()  # [B, K]
    best_err, win = err.min(dim=1)  # [B], [B]
    s_win = scores.gather(1, win[:, None])  # [B, 1]
    pairs = (best_err[:, None] < threshold) & (err - best_err[:, None] > min_gap)  # [B, K]
    hinge = torch.relu(margin - (s_win - scores))  # [B, K]
    count = pairs.sum()
    if int(count) == 0:
        return scores.sum() * 0.0
    return (hinge * pairs.to(hinge.dtype)).sum() / count.to(hinge.dtype)
