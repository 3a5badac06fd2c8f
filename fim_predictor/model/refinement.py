"""Refinement: the K (detached) proposals re-encoded as trajectory queries that retrieve context (DETR-like)."""

from __future__ import annotations

import torch
from torch import nn

from fim_predictor.model.attention import TransformerLayer, mlp
from fim_predictor.model.context_encoder import Context

TRAJECTORY_SCALE = 10.0  # metres; proposal positions are divided by this before their MLP


class TrajectoryQueries(nn.Module):
    """Trajectory queries from the proposals, refined by cross-attention to the context.

    Trajectory queries ``Q_T [B, K, Tf / r, C]`` = ``MLP(proposal positions / 10 m) + step embedding + mode
    feature``, one token per ``r = token_stride`` consecutive steps (their ``r`` positions concatenated),
    then ``layers`` pre-norm cross-attention layers over the context (all ``K * Tf / r`` queries
    of a scene at once, keys carrying the context pose embedding).

    Proposals are detached first (QCNet), so the refinement losses do not move the proposals through their
    positions; they do reach the proposal decoder through the (cluster-averaged) mode features.

    Args:
        hidden: ``C``.
        future_steps: ``Tf`` (a multiple of ``token_stride``).
        token_stride: ``r``, future steps per query token.
        layers: Cross-attention layers over the context (0: none).
        num_heads: Attention heads.
        dropout: Dropout of the attention and feed-forward blocks.
    """

    def __init__(
        self, hidden: int, *, future_steps: int, token_stride: int, layers: int, num_heads: int, dropout: float
    ) -> None:
        super().__init__()
        self.stride = token_stride
        self.position_mlp = mlp(2 * self.stride, hidden, hidden)
        tokens = future_steps // self.stride
        self.step_embedding = nn.Parameter(torch.randn(tokens, hidden) * 0.02)  # [Tf / r, C]
        self.mode_mlp = mlp(hidden, hidden, hidden)
        self.layers = nn.ModuleList(TransformerLayer(hidden, num_heads, dropout) for _ in range(layers))

    def forward(self, proposals: torch.Tensor, mode_features: torch.Tensor, context: Context) -> torch.Tensor:
        """Trajectory queries.

        Args:
            proposals: ``[B, K, Tf, 2]`` (detached here).
            mode_features: ``[B, K, C]`` per-mode features from the proposal decoder.
            context: Encoded scene.

        Returns:
            ``[B, K, Tf / r, C]``.
        """
        b, k, tf, _ = proposals.shape
        n = tf // self.stride
        steps = proposals.detach().reshape(b, k, n, 2 * self.stride) / TRAJECTORY_SCALE  # [B, K, n, 2r]
        q = self.position_mlp(steps) + self.step_embedding  # [B, K, n, C]
        q = q + self.mode_mlp(mode_features)[:, :, None]  # [B, K, n, C]
        x = q.reshape(b, k * n, -1)  # [B, K*n, C]
        for layer in self.layers:
            x = layer(x, context.tokens, key_valid=context.valid, memory_pos=context.pos_embedding)  # [B, K*n, C]
        return x.view(b, k, n, -1)  # [B, K, n, C]
