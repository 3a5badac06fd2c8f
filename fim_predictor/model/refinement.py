"""Refinement: the K (detached) proposals re-encoded as trajectory queries that retrieve context (DETR-like)."""

from __future__ import annotations

import torch
from torch import nn

from fim_predictor.model.attention import TransformerLayer, mlp
from fim_predictor.model.context_encoder import Context, cross_pose_features

TRAJECTORY_SCALE = 10.0  # metres; proposal positions are divided by this before their MLP


class TrajectoryQueries(nn.Module):
    """Trajectory queries from the proposals, refined by cross-attention to the context.

    Trajectory queries ``Q_T [B, K, Tf / r, C]`` = ``MLP(proposal positions / 10 m) + step embedding + mode
    feature``, one token per ``r = token_stride`` consecutive steps (their ``r`` positions concatenated),
    then ``layers`` pre-norm cross-attention layers over the context (all ``K * Tf / r`` queries
    of a scene at once, keys carrying the context pose embedding).

    Proposals are detached first (QCNet), so the refinement losses do not move the proposals through their
    positions; they do reach the proposal decoder through the (cluster-averaged) mode features.

    With ``pose_bias`` each query token also knows where its trajectory is: the pose of its last step (heading
    along the token's displacement) relative to every context token (SIMPL's five features, as in the context
    encoder) goes through a small MLP to an additive attention bias per head and layer. The proposal decoder's
    queries attend to the context before they know where they will end; these attend around the place their mode
    reaches at each time (QCNet's refinement attends to the map near its proposal).

    Args:
        hidden: ``C``.
        future_steps: ``Tf`` (a multiple of ``token_stride``).
        token_stride: ``r``, future steps per query token.
        layers: Cross-attention layers over the context (0: none).
        num_heads: Attention heads.
        dropout: Dropout of the attention and feed-forward blocks.
        pose_bias: Bias the attention by the query's trajectory pose relative to each context token.
        rpe_hidden: Hidden width of the pose-bias MLP.
        distance_scale: Metres that normalise the relative positions of the pose bias.
    """

    def __init__(
        self,
        hidden: int,
        *,
        future_steps: int,
        token_stride: int,
        layers: int,
        num_heads: int,
        dropout: float,
        pose_bias: bool = False,
        rpe_hidden: int = 16,
        distance_scale: float = 50.0,
    ) -> None:
        super().__init__()
        self.stride = token_stride
        self.num_heads = num_heads
        self.scale = distance_scale
        self.rpe = mlp(5, rpe_hidden, layers * num_heads) if pose_bias and layers else None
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
        bias = None if self.rpe is None else self.pose_bias(proposals.detach(), context)  # [layers, B, h, K*n, N]
        for i, layer in enumerate(self.layers):
            x = layer(
                x,
                context.tokens,
                key_valid=context.valid,
                memory_pos=context.pos_embedding,
                bias=None if bias is None else bias[i],
            )  # [B, K*n, C]
        return x.view(b, k, n, -1)  # [B, K, n, C]

    def pose_bias(self, proposals: torch.Tensor, context: Context) -> torch.Tensor:
        """``[layers, B, heads, K * Tf / r, N]`` attention bias of each query token's pose over the context.

        A token's pose is its last step's position, heading along its displacement from the previous token's last
        step (the first from the target's current position, the origin; a standing mode keeps heading 0, the
        target's).

        Args:
            proposals: ``[B, K, Tf, 2]`` in the target frame.
            context: Encoded scene (its ``poses [B, N, 3]``).

        Raises:
            RuntimeError: If the module was built without ``pose_bias`` (or with no layers).
        """
        if self.rpe is None:
            raise RuntimeError("TrajectoryQueries.pose_bias needs pose_bias=True and at least one layer")
        b, k, _, _ = proposals.shape
        points = proposals[:, :, self.stride - 1 :: self.stride]  # [B, K, n, 2]
        previous = torch.cat([torch.zeros_like(points[:, :, :1]), points[:, :, :-1]], dim=2)  # [B, K, n, 2]
        step = points - previous  # [B, K, n, 2]
        heading = torch.atan2(step[..., 1], step[..., 0])  # [B, K, n]
        poses = torch.cat([points, heading[..., None]], dim=-1).reshape(b, -1, 3)  # [B, K*n, 3]
        rel = cross_pose_features(poses, context.poses.to(poses.dtype), self.scale)  # [B, K*n, N, 5]
        q, n = rel.shape[1], rel.shape[2]
        bias = self.rpe(rel).view(b, q, n, len(self.layers), self.num_heads)  # [B, K*n, N, layers, h]
        return bias.permute(3, 0, 4, 1, 2)  # [layers, B, h, K*n, N]
