"""Winner-takes-all Huber (SmoothL1) regression of multi-modal trajectories."""

from __future__ import annotations

from typing import Literal

import torch
import torch.nn.functional as F


def last_valid_index(mask: torch.Tensor) -> torch.Tensor:
    """``[B]`` long index of the last True step of ``mask [B, T]`` (0 where none is)."""
    steps = torch.arange(mask.shape[1], device=mask.device)  # [T]
    return torch.where(mask, steps, -1).amax(dim=1).clamp(min=0)  # [B]


def endpoint_errors(trajectories: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """``[B, M]`` distance of each mode to the ground truth at the last valid step.

    Args:
        trajectories: ``[B, M, T, 2]``.
        target: ``[B, T, 2]``.
        mask: ``[B, T]`` bool valid steps.
    """
    last = last_valid_index(mask)  # [B]
    rows = torch.arange(target.shape[0], device=target.device)  # [B]
    end_pred = trajectories[rows, :, last]  # [B, M, 2]
    end_true = target[rows, last][:, None]  # [B, 1, 2]
    return torch.linalg.vector_norm(end_pred - end_true, dim=-1)  # [B, M]


def average_errors(trajectories: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """``[B, M]`` mean distance to the ground truth over the valid steps (0 where none is)."""
    m = mask.to(trajectories.dtype)[:, None]  # [B, 1, T]
    dist = torch.linalg.vector_norm(trajectories - target[:, None], dim=-1)  # [B, M, T]
    return (dist * m).sum(-1) / m.sum(-1).clamp(min=1.0)  # [B, M]


def winner_index(
    trajectories: torch.Tensor, target: torch.Tensor, mask: torch.Tensor, rule: Literal["fde", "ade"] = "fde"
) -> torch.Tensor:
    """``[B]`` long winner-takes-all mode (ties: the lowest index).

    ``"fde"``: smallest endpoint error at the last valid step (LaneGCN); ``"ade"``: smallest average error over
    the valid steps (QCNet).

    Raises:
        ValueError: For an unknown rule.
    """
    if rule == "fde":
        errors = endpoint_errors(trajectories.detach(), target, mask)  # [B, M]
    elif rule == "ade":
        errors = average_errors(trajectories.detach(), target, mask)  # [B, M]
    else:
        raise ValueError(f"rule must be 'fde' or 'ade', got {rule!r}")
    return errors.argmin(dim=1)  # [B]


def wta_huber_loss(
    trajectories: torch.Tensor,
    target: torch.Tensor,
    mask: torch.Tensor,
    winner: torch.Tensor,
    *,
    beta: float = 1.0,
) -> torch.Tensor:
    """SmoothL1 between the winning mode and the ground truth, averaged over valid coordinates of the batch.

    Args:
        trajectories: ``[B, M, T, 2]``.
        target: ``[B, T, 2]``.
        mask: ``[B, T]`` bool valid steps.
        winner: ``[B]`` long winning mode.
        beta: SmoothL1 ``beta`` (metres).

    Returns:
        Scalar loss (0, with a graph, when no step is valid).
    """
    rows = torch.arange(target.shape[0], device=target.device)  # [B]
    best = trajectories[rows, winner]  # [B, T, 2]
    per = F.smooth_l1_loss(best, target, reduction="none", beta=beta)  # [B, T, 2]
    m = mask.to(per.dtype)[..., None].expand_as(per)  # [B, T, 2]
    return (per * m).sum() / m.sum().clamp(min=1.0)
