"""Per-mode displacement errors (ADE, FDE, max error) with a validity mask, and probability ranking of modes."""

from __future__ import annotations

from typing import NamedTuple

import torch

from ._validation import check_k, check_pred, check_target

__all__ = ["ModeErrors", "mode_errors", "rank_modes"]


class ModeErrors(NamedTuple):
    """Displacement errors of every mode.

    Values of samples with no valid future step (``valid`` False) are NaN.

    Attributes:
        ade: ``[B, K]`` mean L2 error over the valid steps.
        fde: ``[B, K]`` L2 error at the last valid step.
        max_error: ``[B, K]`` largest L2 error over the valid steps.
        valid: ``[B]`` bool, the sample has at least one valid future step.
    """

    ade: torch.Tensor
    fde: torch.Tensor
    max_error: torch.Tensor
    valid: torch.Tensor


def _mode_errors(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> ModeErrors:
    """Errors from validated inputs (``target`` already zeroed at invalid steps)."""
    T = pred.shape[2]
    err = torch.linalg.vector_norm(pred - target[:, None], dim=-1)  # [B, K, T]
    m = mask[:, None, :].to(err.dtype)
    err = err * m
    n_valid = mask.sum(dim=1)  # [B]
    valid = n_valid > 0
    nan = torch.full((), float("nan"), dtype=err.dtype, device=err.device)
    ade = torch.where(valid[:, None], err.sum(dim=-1) / n_valid.clamp(min=1)[:, None].to(err.dtype), nan)
    steps = torch.arange(1, T + 1, device=mask.device)
    last = (mask.long() * steps).argmax(dim=1)  # [B], the last valid step (0 if none)
    fde = err.gather(2, last[:, None, None].expand(-1, err.shape[1], 1)).squeeze(2)
    fde = torch.where(valid[:, None], fde, nan)
    max_error = torch.where(valid[:, None], err.amax(dim=-1), nan)
    return ModeErrors(ade, fde, max_error, valid)


def mode_errors(pred: torch.Tensor, target: torch.Tensor, target_mask: torch.Tensor | None = None) -> ModeErrors:
    """ADE, FDE and max pointwise error of every predicted mode.

    Without a mask these equal av2's ``compute_ade`` / ``compute_fde`` per mode (FDE at index ``T - 1``).

    Args:
        pred: ``[B, K, T, 2]`` predicted trajectories.
        target: ``[B, T, 2]`` ground-truth trajectory (may hold NaN where ``target_mask`` is False).
        target_mask: Optional ``[B, T]`` bool, the valid future steps (all valid when None). ADE averages over the
            valid steps, FDE is taken at the last valid step.

    Returns:
        :class:`ModeErrors`.

    Raises:
        ValueError: On bad shapes/dtypes or non-finite values .
    """
    p = check_pred(pred)
    tg, mask = check_target(target, p, target_mask)
    return _mode_errors(p, tg, mask)


def rank_modes(prob: torch.Tensor, k: int | None = None) -> torch.Tensor:
    """Indices of the ``k`` most probable modes, most probable first.

    The sort is stable: among equal probabilities the earlier mode (lower index) ranks first. When ``k`` is None
    or larger than the number of modes ``K``, all ``K`` modes are returned (ranked).

    Args:
        prob: ``[B, K]`` mode scores.
        k: Number of modes to keep (``>= 1``) or None.

    Returns:
        ``[B, min(k, K)]`` long indices into the mode dimension.
    """
    k = check_k(k)
    K = prob.shape[-1]
    k_eff = K if k is None else min(k, K)
    order = torch.sort(prob, dim=-1, descending=True, stable=True).indices
    return order[..., :k_eff]
