"""Map encoder: a PointNet-like network over the points of each lane piece, one token per piece."""

from __future__ import annotations

import torch
from torch import nn

from fim_predictor.model.attention import mlp

LANE_INPUT_CHANNELS = 6  # x, y, dir_x, dir_y, dx to the previous point, dy


class MapEncoder(nn.Module):
    """PointNet over lane points: shared MLP, max-pool, concat the pooled feature back, shared MLP, max-pool.

    With ``layers = S`` there are ``S`` such stages; the last max-pool gives the token. Lane-type and
    intersection embeddings are added to the token.

    Args:
        hidden: ``C``.
        layers: ``S``, PointNet stages.
        num_types: Size of the lane-type embedding.
    """

    def __init__(self, hidden: int, *, layers: int, num_types: int) -> None:
        super().__init__()
        self.stages = nn.ModuleList()
        in_dim = LANE_INPUT_CHANNELS
        for s in range(layers):
            self.stages.append(mlp(in_dim if s == 0 else 2 * hidden, hidden, hidden))
        self.out = nn.Sequential(nn.LayerNorm(hidden), nn.Linear(hidden, hidden))
        self.type_embedding = nn.Embedding(num_types, hidden)
        self.intersection_embedding = nn.Embedding(2, hidden)

    def forward(self, features: torch.Tensor, types: torch.Tensor, intersection: torch.Tensor) -> torch.Tensor:
        """Encode lane pieces.

        Args:
            features: ``[B, Nm, Ns, 4]`` (x, y, dir_x, dir_y), target frame.
            types: ``[B, Nm]`` long lane types.
            intersection: ``[B, Nm]`` bool.

        Returns:
            ``[B, Nm, C]`` lane tokens (padding pieces get tokens too; the caller masks them).
        """
        pts = features[..., :2]  # [B, Nm, Ns, 2]
        step = torch.cat([torch.zeros_like(pts[..., :1, :]), pts[..., 1:, :] - pts[..., :-1, :]], dim=-2)
        x = torch.cat([features, step], dim=-1)  # [B, Nm, Ns, 6]
        pooled = None
        for s, stage in enumerate(self.stages):
            if s > 0:
                x = torch.cat([x, pooled[..., None, :].expand_as(x)], dim=-1)  # [B, Nm, Ns, 2C]
            x = stage(x)  # [B, Nm, Ns, C]
            pooled = x.amax(dim=-2)  # [B, Nm, C]
        token = self.out(pooled)  # [B, Nm, C]
        t = types.clamp(0, self.type_embedding.num_embeddings - 1)  # [B, Nm]
        return token + self.type_embedding(t) + self.intersection_embedding(intersection.long())  # [B, Nm, C]
