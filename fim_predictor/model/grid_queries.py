"""Grid queries: learnable cell queries cross-attending to the context.

Grid queries: ``H * W`` learnable cell queries with a learned 2-D relative positional embedding, cross-attending
to the context tokens.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from fim_env.grid import GridSpec
from fim_predictor.model.attention import TransformerLayer
from fim_predictor.model.context_encoder import Context


class GridQueries(nn.Module):
    """Grid tokens from learnable queries.

    ``Q_G [H*W, C]`` plus factorised row/column embeddings of each cell's offset ``(i - i0, j - j0)`` from the
    agent's cell, refined by cross-attention to the context.

    Each layer is a pre-norm cross-attention + feed-forward; keys carry the context's pose embedding. With
    ``distance_bias`` a learned per-head bias ``-softplus(w_h) * |cell centre - token| / 10 m`` favours
    nearby tokens.

    Args:
        hidden: ``C``.
        grid: The grid geometry (``H x W`` cells of ``d`` metres, the agent cell).
        layers: Cross-attention layers.
        num_heads: Attention heads.
        dropout: Dropout of the attention and feed-forward blocks.
        distance_bias: Add the learned distance bias.
    """

    def __init__(
        self, hidden: int, *, grid: GridSpec, layers: int, num_heads: int, dropout: float, distance_bias: bool
    ) -> None:
        super().__init__()
        self.num_heads = num_heads
        self.queries = nn.Parameter(torch.randn(grid.height * grid.width, hidden) * 0.02)  # [H*W, C]
        self.row_embedding = nn.Embedding(grid.height, hidden)  # offset i - i0 (+ i0)
        self.col_embedding = nn.Embedding(grid.width, hidden)  # offset j - j0 (+ j0)
        self.layers = nn.ModuleList(TransformerLayer(hidden, num_heads, dropout) for _ in range(layers))
        self.distance_weight = nn.Parameter(torch.zeros(layers, num_heads)) if distance_bias else None
        ii, jj = torch.meshgrid(torch.arange(grid.height), torch.arange(grid.width), indexing="ij")
        i0, j0 = grid.agent_cell  # type: ignore[misc]
        centres = torch.stack([(ii - i0) * grid.resolution, (jj - j0) * grid.resolution], dim=-1).float()
        self.register_buffer("centres", centres.reshape(-1, 2), persistent=False)  # [H*W, 2]
        self.register_buffer("rows", ii.reshape(-1), persistent=False)  # [H*W]
        self.register_buffer("cols", jj.reshape(-1), persistent=False)  # [H*W]
        self.norm = nn.LayerNorm(hidden)

    def forward(self, context: Context) -> torch.Tensor:
        """Grid tokens.

        Args:
            context: The encoded scene.

        Returns:
            ``[B, H*W, C]`` grid tokens, cell ``(i, j)`` at row ``i * W + j``.
        """
        b = context.tokens.shape[0]
        q = self.queries + self.row_embedding(self.rows) + self.col_embedding(self.cols)  # [H*W, C]
        x = q[None].expand(b, -1, -1)  # [B, H*W, C]
        dist = None
        if self.distance_weight is not None:
            centres = self.centres.to(context.poses.dtype)  # [H*W, 2]
            dist = torch.cdist(centres[None].expand(b, -1, -1), context.poses[..., :2]) / 10.0  # [B, H*W, N]
        for k, layer in enumerate(self.layers):
            bias = None
            if dist is not None:
                w = F.softplus(self.distance_weight[k])  # [heads]
                bias = -w[None, :, None, None] * dist[:, None]  # [B, heads, H*W, N]
            x = layer(x, context.tokens, key_valid=context.valid, bias=bias, memory_pos=context.pos_embedding)
        return self.norm(x)  # [B, H*W, C]
