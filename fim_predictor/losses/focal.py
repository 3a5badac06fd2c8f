"""Sigmoid focal loss (binary) for occupancy grids."""

from __future__ import annotations

from typing import Literal

import torch
import torch.nn.functional as F


def sigmoid_focal_loss(
    logits: torch.Tensor,
    targets: torch.Tensor,
    *,
    alpha: float = 0.25,
    gamma: float = 2.0,
    normalization: Literal["positives", "mean", "none"] = "positives",
) -> torch.Tensor:
    """Focal BCE, ``-alpha_t (1 - p_t)^gamma log p_t`` per element (Lin et al. 2017; torchvision's formula).

    ``p_t = p`` for positives and ``1 - p`` for negatives, ``alpha_t = alpha`` / ``1 - alpha`` (``alpha < 0``
    disables the weighting).

    Args:
        logits: ``[...]`` logits.
        targets: ``[...]`` 0/1 (bool or float) of the same shape.
        alpha: Positive-class weight (0.25).
        gamma: Focusing exponent (2.0).
        normalization: ``"positives"``: sum over elements / max(1, number of positives) (RetinaNet);
            ``"mean"``: mean over elements (torchvision); ``"none"``: the per-element loss.

    Returns:
        Scalar (or per-element) loss.

    Raises:
        ValueError: On a shape mismatch or unknown normalisation.
    """
    if logits.shape != targets.shape:
        raise ValueError(f"logits {tuple(logits.shape)} and targets {tuple(targets.shape)} must have the same shape")
    t = targets.to(logits.dtype)
    p = torch.sigmoid(logits)
    ce = F.binary_cross_entropy_with_logits(logits, t, reduction="none")
    p_t = p * t + (1 - p) * (1 - t)
    loss = ce * (1 - p_t) ** gamma
    if alpha >= 0:
        loss = (alpha * t + (1 - alpha) * (1 - t)) * loss
    if normalization == "none":
        return loss
    if normalization == "mean":
        return loss.mean()
    if normalization == "positives":
        return loss.sum() / t.sum().clamp(min=1.0)
    raise ValueError(f"normalization must be 'positives', 'mean' or 'none', got {normalization!r}")
