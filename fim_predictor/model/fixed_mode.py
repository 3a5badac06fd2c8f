"""A fixed candidate among the K modes (``decoder.fixed_mode``): the easy case, exact.

On steady driving the best single guess is the simple extrapolation, and a learned mode only approximates it (on
highway-env's two-way roads one constant-velocity guess ended 0.26 m from the truth, the best of FiM's six learned
modes 0.47 m). With ``decoder.fixed_mode`` the last of the ``K`` modes *is* that extrapolation: ``"lane"`` the
target's current speed along its lane, ``"cv"`` the straight constant-velocity line. The clustering makes the other
``K - 1`` modes; the candidate gets no learned offset, and the score head gives it a probability like any mode
from its features (a learned embedding plus the mean proposal feature) and its share of the proposals (those
nearer to it than to every cluster mean, as a cluster's share counts its members).

With ``decoder.fixed_mode_motion`` the candidate's logit also adds a learned term of how the target has moved
(:class:`FixedModeMotionScore` of :func:`observed_motion`): whether the extrapolation is right depends first on
the target's motion state. A parked car, standing still to the centimetre, is where it is exact, while the learned
modes, a grid cell's rounding away from it, draw probability from it (``benchmarks/RESULTS.md``, the real-data
model).
"""

from __future__ import annotations

import torch
from torch import nn

__all__ = ["MOTION_FEATURES", "FixedModeMotionScore", "FixedModeToken", "observed_motion", "shares_with_candidate"]

MOTION_FEATURES = 3
"""Features of :func:`observed_motion`."""


class FixedModeToken(nn.Module):
    """The feature of the fixed candidate mode: a learned embedding added to the mean proposal feature.

    Args:
        hidden: ``C``.
    """

    def __init__(self, hidden: int) -> None:
        super().__init__()
        self.embedding = nn.Parameter(torch.randn(hidden) * 0.02)  # [C]

    def forward(self, proposal_features: torch.Tensor) -> torch.Tensor:
        """``[B, L, C]`` proposal features -> ``[B, 1, C]`` the candidate's feature."""
        mean = proposal_features.mean(dim=1, keepdim=True)  # [B, 1, C]
        return mean + self.embedding.to(mean.dtype)  # [B, 1, C]


def shares_with_candidate(points: torch.Tensor, means: torch.Tensor, candidate: torch.Tensor) -> torch.Tensor:
    """``[B, K]`` long: how many of the ``L`` proposals lie nearest each of ``K - 1`` cluster means and the candidate.

    Args:
        points: ``[B, L, D]`` flattened proposals.
        means: ``[B, K - 1, D]`` cluster means.
        candidate: ``[B, 1, D]`` the flattened fixed candidate.

    Returns:
        ``[B, K]`` member counts summing to ``L`` (ties: the earlier mode, the candidate last).
    """
    with torch.no_grad():
        centres = torch.cat([means, candidate.to(means.dtype)], dim=1)  # [B, K, D]
        distance = torch.cdist(points.to(centres.dtype), centres)  # [B, L, K]
        nearest = distance.argmin(dim=-1)  # [B, L]
        counts = torch.zeros(centres.shape[:2], dtype=torch.long, device=points.device)  # [B, K]
        return counts.scatter_add_(1, nearest, torch.ones_like(nearest))  # [B, K]


def observed_motion(agent_features: torch.Tensor, agent_mask: torch.Tensor) -> torch.Tensor:
    """``[B, 3]`` the target's observed motion, the input of :class:`FixedModeMotionScore`.

    The features: ``log1p`` of its current speed (m/s), ``log1p`` of the farthest observed position from its
    current one (m), and the share of its history steps observed.

    Args:
        agent_features: ``[B, Na, Th, 6]`` (x, y, cos h, sin h, vx, vy) in the target frame (the target, agent 0, at
            the origin at the last step).
        agent_mask: ``[B, Na, Th]`` bool observed.
    """
    target = agent_features[:, 0]  # [B, Th, 6]
    seen = agent_mask[:, 0].to(target.dtype)  # [B, Th]
    speed = torch.linalg.vector_norm(target[:, -1, 4:6], dim=-1) * seen[:, -1]  # [B]
    reach = (torch.linalg.vector_norm(target[:, :, :2], dim=-1) * seen).amax(dim=1)  # [B]
    return torch.stack([torch.log1p(speed), torch.log1p(reach), seen.mean(dim=1)], dim=-1)  # [B, 3]


class FixedModeMotionScore(nn.Module):
    """A learned term of the fixed candidate's logit from :func:`observed_motion` (``decoder.fixed_mode_motion``).

    A two-layer MLP whose output layer starts at zero, so a model warm-started from one without it predicts the
    same until training moves it.

    Args:
        hidden: Width of the hidden layer.
    """

    def __init__(self, hidden: int = 16) -> None:
        super().__init__()
        self.net = nn.Sequential(nn.Linear(MOTION_FEATURES, hidden), nn.ReLU(), nn.Linear(hidden, 1))
        nn.init.zeros_(self.net[2].weight)
        nn.init.zeros_(self.net[2].bias)

    def forward(self, motion: torch.Tensor) -> torch.Tensor:
        """``[B, 3]`` observed motion -> ``[B]`` the term added to the fixed candidate's logit."""
        return self.net(motion)[..., 0]  # [B]
