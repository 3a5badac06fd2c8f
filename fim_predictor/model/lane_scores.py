"""Where each mode ends relative to the target's lane: the inputs of the lane term of the mode logits.

``decoder.lane_scores`` adds to each mode's logit a learned function of how its trajectory ends relative to the
lane-following paths (:func:`~fim_predictor.model.anchors.lane_anchors`: the target's current speed along each
branch of its current lane, slot 0 the straightest). Why: on held-out highway-env samples the mode whose endpoint
is nearest the straightest lane path was the winner (smallest endpoint error) for 54% of the quickstart's
validation samples and 58% of the accuracy benchmark's test samples, while the trained score head picked the
winner for 25% and 52% (``benchmarks/history/RESULTS-2026-12-24.md``, "Fifth pass"). The mode features carry that
relation only implicitly (through the refinement's queries), so the head is given it in metres.

Features of mode ``k`` (``G = LANE_SCORE_FEATURES``), all ``log1p`` of metres so that a 1 m and a 30 m gap are
both in range:

- ``e0``: endpoint distance to the straightest lane path's endpoint, and ``e0 - min_k e0`` (how much farther than
  the nearest mode);
- ``eb``: endpoint distance to the nearest branch's endpoint, and ``eb - min_k eb``;
- the endpoint offset from the straightest path's endpoint along and across the target's heading (signed
  ``log1p``), so "behind the lane path" (braking) and "ahead" (accelerating) differ.
"""

from __future__ import annotations

import torch

LANE_SCORE_FEATURES = 6
"""``G``: features per mode of :func:`lane_relation`."""


def signed_log1p(x: torch.Tensor) -> torch.Tensor:
    """``sign(x) log(1 + |x|)`` elementwise."""
    return torch.sign(x) * torch.log1p(x.abs())


def lane_relation(modes: torch.Tensor, lanes: torch.Tensor) -> torch.Tensor:
    """``[B, K, G]`` how each mode's endpoint lies relative to the lane-following paths (no gradient).

    Args:
        modes: ``[B, K, Tf, 2]`` mode trajectories, metres in the target frame (x along its heading).
        lanes: ``[B, M, Tf, 2]`` lane-following paths, slot 0 the straightest branch (slots past a sample's
            branches repeat slot 0; a sample without a lane holds its straight constant-velocity path).

    Returns:
        ``[B, K, G]`` (``G = LANE_SCORE_FEATURES``), in the order of the module docstring.
    """
    with torch.no_grad():
        end = modes[:, :, -1].detach()  # [B, K, 2]
        lane_end = lanes[:, :, -1].to(end.dtype)  # [B, M, 2]
        gap = torch.linalg.vector_norm(end[:, :, None] - lane_end[:, None], dim=-1)  # [B, K, M]
        e0 = gap[..., 0]  # [B, K]
        eb = gap.amin(dim=-1)  # [B, K]
        offset = end - lane_end[:, :1]  # [B, K, 2]
        features = [
            e0,
            e0 - e0.amin(dim=1, keepdim=True),
            eb,
            eb - eb.amin(dim=1, keepdim=True),
        ]
        distances = torch.log1p(torch.stack(features, dim=-1))  # [B, K, 4]
        return torch.cat([distances, signed_log1p(offset)], dim=-1)  # [B, K, G]
