"""A fixed candidate among the K modes (``decoder.fixed_mode``): the easy case, exact.

On steady driving the best single guess is the simple extrapolation, and a learned mode only approximates it (on
highway-env's two-way roads one constant-velocity guess ended 0.26 m from the truth, the best of FiM's six learned
modes 0.47 m). With ``decoder.fixed_mode`` the last of the ``K`` modes *is* that extrapolation: ``"lane"`` the
target's current speed along its lane, ``"cv"`` the straight constant-velocity line. The clustering makes the other
``K - 1`` modes; the candidate gets no learned offset, and the score head gives it a probability like any mode
from its features (a learned embedding plus the mean proposal feature) and its share of the proposals (those
nearer to it than to every cluster mean, as a cluster's share counts its members).
"""

from __future__ import annotations

import torch
from torch import nn

__all__ = ["FixedModeToken", "shares_with_candidate"]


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
