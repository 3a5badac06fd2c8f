"""Context encoder: self-attention over agent + lane tokens with a SIMPL-style relative pose encoding."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from fim_predictor.model.attention import TransformerLayer, mlp


@dataclass
class Context:
    """Scene context tokens.

    Attributes:
        tokens: ``[B, N, C]`` agent tokens then lane tokens (``N = Na + Nm``).
        valid: ``[B, N]`` bool, real tokens.
        poses: ``[B, N, 3]`` (x, y, heading) of each token in the target frame (agents: last observed state;
            lanes: the middle point and its direction).
        pos_embedding: ``[B, N, C]`` an embedding of the poses, added to keys by the modules that attend to
            the context.
    """

    tokens: torch.Tensor
    valid: torch.Tensor
    poses: torch.Tensor
    pos_embedding: torch.Tensor


def agent_poses(features: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """``[B, Na, 3]`` (x, y, heading) at each agent's last observed step (zeros when never observed)."""
    th = mask.shape[-1]
    steps = torch.arange(th, device=mask.device)  # [Th]
    last = torch.where(mask, steps, -1).amax(dim=-1).clamp(min=0)  # [B, Na]
    state = features.gather(2, last[..., None, None].expand(-1, -1, 1, features.shape[-1]))[:, :, 0]  # [B, Na, 6]
    heading = torch.atan2(state[..., 3], state[..., 2])  # [B, Na]
    pose = torch.stack([state[..., 0], state[..., 1], heading], dim=-1)  # [B, Na, 3]
    return pose * mask.any(dim=-1, keepdim=True).to(pose.dtype)  # [B, Na, 3]


def lane_poses(features: torch.Tensor) -> torch.Tensor:
    """``[B, Nm, 3]`` (x, y, heading) of each lane piece's middle point."""
    mid = features[:, :, features.shape[2] // 2]  # [B, Nm, 4]
    return torch.stack([mid[..., 0], mid[..., 1], torch.atan2(mid[..., 3], mid[..., 2])], dim=-1)  # [B, Nm, 3]


def relative_pose_features(poses: torch.Tensor, scale: float) -> torch.Tensor:
    """``[B, N, N, 5]`` relative pose features of every token pair ``(i, j)`` (:func:`cross_pose_features`)."""
    return cross_pose_features(poses, poses, scale)


def cross_pose_features(query_poses: torch.Tensor, key_poses: torch.Tensor, scale: float) -> torch.Tensor:
    """``[B, Q, N, 5]`` pose features of every key ``j`` relative to every query ``i``.

    ``j``'s position in ``i``'s frame and their distance (all divided by ``scale``), cos and sin of the heading
    difference ``h_j - h_i``.

    Args:
        query_poses: ``[B, Q, 3]`` (x, y, heading).
        key_poses: ``[B, N, 3]`` (x, y, heading).
        scale: Metres that divide the positions and distances.
    """
    qx, qy, qh = query_poses.unbind(-1)  # [B, Q] each
    kx, ky, kh = key_poses.unbind(-1)  # [B, N] each
    dx = kx[:, None, :] - qx[:, :, None]  # [B, Q, N]
    dy = ky[:, None, :] - qy[:, :, None]  # [B, Q, N]
    c, s = torch.cos(qh)[:, :, None], torch.sin(qh)[:, :, None]  # [B, Q, 1]
    lx, ly = c * dx + s * dy, -s * dx + c * dy  # [B, Q, N]
    dist = torch.sqrt(dx * dx + dy * dy + 1e-9)  # [B, Q, N]
    dh = kh[:, None, :] - qh[:, :, None]  # [B, Q, N]
    return torch.stack([lx / scale, ly / scale, dist / scale, torch.cos(dh), torch.sin(dh)], dim=-1)


def pose_features(poses: torch.Tensor, scale: float) -> torch.Tensor:
    """``[..., 4]`` (x / scale, y / scale, cos h, sin h) of poses ``[..., 3]``."""
    return torch.stack(
        [poses[..., 0] / scale, poses[..., 1] / scale, torch.cos(poses[..., 2]), torch.sin(poses[..., 2])], dim=-1
    )


class ContextEncoder(nn.Module):
    """Pre-norm self-attention layers over agent + lane tokens.

    The relative pose of every token pair (SIMPL-style features: position of ``j`` in ``i``'s frame, distance,
    cos/sin of the heading difference) goes through one small MLP to an additive attention bias per head and
    layer, ``[B, layers, heads, N, N]``; padding keys are masked.

    Args:
        hidden: ``C``.
        layers: Self-attention layers (0: the tokens are only fused with their kind and normalised).
        num_heads: Attention heads.
        dropout: Dropout of the attention and feed-forward blocks.
        rpe_hidden: Hidden width of the relative-pose MLP.
        distance_scale: Metres that normalise the relative (and absolute) positions.
    """

    def __init__(
        self, hidden: int, *, layers: int, num_heads: int, dropout: float, rpe_hidden: int, distance_scale: float
    ) -> None:
        super().__init__()
        self.scale = distance_scale
        self.num_heads = num_heads
        self.num_layers = layers
        self.layers = nn.ModuleList(TransformerLayer(hidden, num_heads, dropout, cross=False) for _ in range(layers))
        self.rpe = mlp(5, rpe_hidden, max(1, layers) * num_heads) if self.layers else None
        self.kind_embedding = nn.Embedding(2, hidden)  # 0 agent, 1 lane
        self.pose_mlp = mlp(4, hidden, hidden)
        self.norm = nn.LayerNorm(hidden)

    def forward(
        self,
        agent_tokens: torch.Tensor,
        agent_valid: torch.Tensor,
        agent_pose: torch.Tensor,
        lane_tokens: torch.Tensor,
        lane_valid: torch.Tensor,
        lane_pose: torch.Tensor,
    ) -> Context:
        """Fuse agent and lane tokens.

        Args:
            agent_tokens: ``[B, Na, C]``.
            agent_valid: ``[B, Na]`` bool (agent 0, the target, must be valid).
            agent_pose: ``[B, Na, 3]``.
            lane_tokens: ``[B, Nm, C]``.
            lane_valid: ``[B, Nm]`` bool.
            lane_pose: ``[B, Nm, 3]``.

        Returns:
            :class:`Context`.
        """
        b, na, _ = agent_tokens.shape
        nm = lane_tokens.shape[1]
        kinds = torch.cat(
            [agent_tokens.new_zeros(na, dtype=torch.long), agent_tokens.new_ones(nm, dtype=torch.long)]
        )  # [N]
        x = torch.cat([agent_tokens, lane_tokens], dim=1) + self.kind_embedding(kinds)  # [B, N, C]
        valid = torch.cat([agent_valid, lane_valid], dim=1)  # [B, N]
        poses = torch.cat([agent_pose, lane_pose], dim=1)  # [B, N, 3]
        pos_embedding = self.pose_mlp(pose_features(poses, self.scale))  # [B, N, C]
        if self.layers:
            n = x.shape[1]
            rel = relative_pose_features(poses, self.scale)  # [B, N, N, 5]
            bias = self.rpe(rel).view(b, n, n, self.num_layers, self.num_heads)  # [B, N, N, layers, heads]
            bias = bias.permute(3, 0, 4, 1, 2)  # [layers, B, heads, N, N]
            for k, layer in enumerate(self.layers):
                x = layer(x, key_valid=valid, bias=bias[k])  # [B, N, C]
        x = self.norm(x) * valid[..., None].to(x.dtype)  # [B, N, C]
        return Context(tokens=x, valid=valid, poses=poses, pos_embedding=pos_embedding)
