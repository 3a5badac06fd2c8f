"""Member weighting: each mode re-weights the proposals of its cluster before the refinement's offsets.

K-means returns each mode as the plain mean of its members. The members are trajectories decoded from GRTs, so the
``L`` of them cover the future far better than their ``K`` means (on the quickstart's held-out samples the best of
all 64 proposals ended 2.0-2.5 m from the truth, the best of the six means 3.3-3.5 m;
``benchmarks/refinement_gain.py``), and a mean of a fan of plans lies between them. A learned score per proposal,
softmax-normalised within each cluster, lets a mode move toward the members its features make likely, anywhere in
the hull of its cluster; with equal scores (the initialisation) it is exactly the K-means mean. The scores read the
proposal features detached and learn from two signals: the refined-trajectory regression through the winning mode,
and on every sample a cross-entropy on the proposal that follows the truth best (``loss.member_ce_weight``,
:mod:`fim_predictor.losses.total`).
"""

from __future__ import annotations

import torch
from torch import nn

from fim_predictor.model.attention import mlp

NO_MEMBER = -1e4  # logit of a proposal outside the cluster (exp underflows to 0 in float32 and bfloat16)


class MemberWeights(nn.Module):
    """``refined_k = sum_l w_kl proposal_l`` with ``w_k = softmax`` over the members of cluster ``k`` of a score.

    The proposals are detached (as the refinement detaches the K-means means, QCNet): the refinement loss
    trains the scores, not the proposal decoder through its positions.

    Args:
        hidden: ``C``, width of the proposal features.
    """

    def __init__(self, hidden: int) -> None:
        super().__init__()
        self.score = mlp(hidden, hidden, 1)
        nn.init.zeros_(self.score[-1].weight)  # equal scores at the start: the K-means means
        nn.init.zeros_(self.score[-1].bias)

    def scores(self, features: torch.Tensor) -> torch.Tensor:
        """``[B, L, C]`` proposal features -> ``[B, L]`` member logits."""
        return self.score(features)[..., 0]  # [B, L]

    def forward(self, proposals: torch.Tensor, score: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
        """Re-weighted cluster means.

        Args:
            proposals: ``[B, L, Tf, 2]`` every proposal.
            score: ``[B, L]`` their logits (:meth:`scores`).
            weights: ``[B, K, L]`` the K-means averaging weights (``> 0`` on a cluster's members; an empty
                cluster holds its seed proposal).

        Returns:
            ``[B, K, Tf, 2]``.
        """
        b, n, tf, _ = proposals.shape
        member = weights > 0  # [B, K, L]
        logits = torch.where(member, score[:, None, :], torch.full_like(score[:, None, :], NO_MEMBER))  # [B, K, L]
        w = torch.softmax(logits, dim=-1)  # [B, K, L]
        flat = proposals.detach().reshape(b, n, tf * 2).to(w.dtype)  # [B, L, Tf*2]
        return torch.bmm(w, flat).view(b, -1, tf, 2)  # [B, K, Tf, 2]
