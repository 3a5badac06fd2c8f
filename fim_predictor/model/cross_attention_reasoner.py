"""The C.A. ablation reasoner: learnable reasoning queries cross-attend to the grid tokens (no reward, no IRL)."""

from __future__ import annotations

import torch
from torch import nn

from fim_predictor.model.attention import TransformerLayer
from fim_predictor.model.qirl_head import Reasoning


class CrossAttentionReasoner(nn.Module):
    """The C.A. reasoner: learnable queries read the grid tokens.

    ``L`` learnable queries ``[L, C]``, one pre-norm cross-attention + feed-forward layer over the
    ``H * W`` grid tokens (which carry their cells' positional embeddings), give one reasoning token per
    proposal: ``[B, L, 1, C]``, no positions. This replaces the QIRL head in the paper's C.A. ablation.

    Args:
        hidden: ``C``.
        num_queries: ``L``.
        num_heads: Attention heads.
        dropout: Dropout of the attention and feed-forward blocks.
    """

    def __init__(self, hidden: int, *, num_queries: int, num_heads: int, dropout: float) -> None:
        super().__init__()
        self.queries = nn.Parameter(torch.randn(num_queries, hidden) * 0.02)  # [L, C]
        self.layer = TransformerLayer(hidden, num_heads, dropout)

    def forward(self, grid_tokens: torch.Tensor) -> Reasoning:
        """``[B, H*W, C]`` grid tokens -> :class:`Reasoning` with tokens ``[B, L, 1, C]``."""
        b = grid_tokens.shape[0]
        q = self.queries[None].expand(b, -1, -1)  # [B, L, C]
        tokens = self.layer(q, grid_tokens)  # [B, L, C]
        return Reasoning(tokens=tokens[:, :, None])  # [B, L, 1, C]
