"""Training-time augmentation: random history truncation, so one model reads any history up to its own.

Real datasets give different histories at their official current step: Waymo Open Motion 1.1 s (11 steps at
10 Hz), INTERACTION 1 s, highway-env and Argoverse 1 2 s, Argoverse 2 5 s. A sample of a shorter history is padded
at its start with unobserved steps (:func:`fim_env.sample.build_sample`: features 0, mask False), so a model of
``Th`` steps reads it as it is; :func:`truncate_history` shows the model such samples in training. With probability
``probability`` a sample keeps only its last ``L`` steps, ``L`` uniform in ``[min_steps, Th]``, for every agent of the
sample alike (a dataset cuts every track of a window at the same step); the earlier steps become padding exactly as
the sample builder writes it. The current (last) step is always kept.
"""

from __future__ import annotations

import dataclasses

import torch

from fim_predictor.data.dataset import Batch

__all__ = ["truncate_history"]


def truncate_history(batch: Batch, *, probability: float, min_steps: int, generator: torch.Generator) -> Batch:
    """The batch with the history of some samples cut to a random length (padding as the sample builder's).

    Args:
        batch: A collated batch (CPU tensors; ``agent_features [B, Na, Th, 6]``, ``agent_mask [B, Na, Th]``).
        probability: Chance that a sample is truncated, in ``[0, 1]``; 0 returns ``batch`` itself.
        min_steps: Fewest steps a truncated sample keeps (``1 <= min_steps``; values above ``Th`` keep all).
        generator: The source of randomness (a CPU generator: the same state gives the same cuts).

    Returns:
        A new batch (the input is not changed) whose truncated samples have ``agent_mask[b, :, :Th - L] = False``
        and zero features there; the batch's collate-time checks carry over (the current step is kept).

    Raises:
        ValueError: For a probability outside ``[0, 1]`` or ``min_steps < 1``.
    """
    if not 0.0 <= probability <= 1.0:
        raise ValueError(f"history truncation probability must be in [0, 1], got {probability}")
    if min_steps < 1:
        raise ValueError(f"history truncation min_steps must be >= 1, got {min_steps}")
    b, _, th = batch.agent_mask.shape
    if probability == 0.0 or min_steps >= th or b == 0:
        return batch
    cut = torch.rand(b, generator=generator) < probability  # [B] which samples
    keep = torch.randint(min_steps, th + 1, (b,), generator=generator)  # [B] steps kept, L
    keep = torch.where(cut, keep, torch.full_like(keep, th))  # [B]
    steps = torch.arange(th)  # [Th]
    kept = steps[None, :] >= (th - keep)[:, None]  # [B, Th] the last L steps
    mask = batch.agent_mask & kept[:, None, :]  # [B, Na, Th]
    features = batch.agent_features * mask[..., None].to(batch.agent_features.dtype)  # [B, Na, Th, 6]
    out = dataclasses.replace(batch, agent_features=features, agent_mask=mask)
    out.checks = batch.checks  # finiteness, the current step and the demo starts are unchanged by the cut
    return out
