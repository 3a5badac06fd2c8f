"""Agent encoder: a LaneGCN-style multi-scale residual 1-D CNN over each agent's history, one token per agent."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

AGENT_INPUT_CHANNELS = 9  # x, y, cos h, sin h, vx, vy, dx, dy, observed
KINEMATIC_CHANNELS = 8  # vx, vy, speed, cos h, sin h, dx, dy, |d| at the current step
DISPLACEMENT_SCALE = 0.1  # a displacement per step reads in the units of a velocity at 10 Hz


def _norm(channels: int) -> nn.GroupNorm:
    return nn.GroupNorm(1, channels)


class ResBlock1d(nn.Module):
    """Two 3-tap convolutions with GroupNorm and a (strided, projected) residual (LaneGCN ``Res1d``).

    Args:
        in_channels: Input channels.
        out_channels: Output channels.
        stride: Time stride of the first convolution.
    """

    def __init__(self, in_channels: int, out_channels: int, stride: int = 1) -> None:
        super().__init__()
        self.conv1 = nn.Conv1d(in_channels, out_channels, 3, stride=stride, padding=1, bias=False)
        self.norm1 = _norm(out_channels)
        self.conv2 = nn.Conv1d(out_channels, out_channels, 3, padding=1, bias=False)
        self.norm2 = _norm(out_channels)
        self.skip: nn.Module = nn.Identity()
        if stride != 1 or in_channels != out_channels:
            self.skip = nn.Sequential(
                nn.Conv1d(in_channels, out_channels, 1, stride=stride, bias=False), _norm(out_channels)
            )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``[N, C_in, T] -> [N, C_out, ceil(T / stride)]``."""
        y = F.relu(self.norm1(self.conv1(x)))  # [N, C_out, T']
        y = self.norm2(self.conv2(y))  # [N, C_out, T']
        return F.relu(y + self.skip(x))  # [N, C_out, T']


class AgentEncoder(nn.Module):
    """Multi-scale residual 1-D CNN with a top-down (FPN-like) fusion; the token is the last time step.

    Input per agent and step: the 6 sample features (target frame), the displacement from the previous step
    (0 where either step is unobserved) and the observed flag. Scale ``s`` has ``C / 2^(S-1-s)`` channels and
    time stride 2 (except the first). The coarser levels are projected to ``C`` with 1x1 convs, upsampled and
    summed into the finer ones; a residual block then reads the current (last) step. An agent-type embedding is
    added.

    Positions and velocities are divided by ``input_scale`` (metres, m/s) and displacements by
    ``input_scale * DISPLACEMENT_SCALE`` before the CNN. With ``kinematics`` an MLP of the current step's velocity,
    speed, heading and displacement is added to the token: the CNN's GroupNorm(1) normalises each sequence as a
    whole, so absolute speed barely survives it.

    Args:
        hidden: ``C``.
        scales: ``S``, CNN scales (time strides 1, 2, 2, ...).
        blocks: Residual blocks per scale.
        num_types: Size of the agent-type embedding.
        input_scale: Metres (and m/s) per unit of the position, displacement and velocity inputs (1: raw metres).
        kinematics: Add the embedding of each agent's current state to its token (off by default).
    """

    def __init__(
        self,
        hidden: int,
        *,
        scales: int,
        blocks: int,
        num_types: int,
        input_scale: float = 1.0,
        kinematics: bool = False,
    ) -> None:
        super().__init__()
        self.input_scale = input_scale
        self.kinematics = (
            nn.Sequential(nn.Linear(KINEMATIC_CHANNELS, hidden), nn.ReLU(inplace=True), nn.Linear(hidden, hidden))
            if kinematics
            else None
        )
        widths = [max(8, hidden // 2 ** (scales - 1 - s)) for s in range(scales)]
        self.groups = nn.ModuleList()
        in_ch = AGENT_INPUT_CHANNELS
        for s, width in enumerate(widths):
            group = [ResBlock1d(in_ch, width, stride=1 if s == 0 else 2)]
            group += [ResBlock1d(width, width) for _ in range(blocks - 1)]
            self.groups.append(nn.Sequential(*group))
            in_ch = width
        self.lateral = nn.ModuleList(nn.Sequential(nn.Conv1d(w, hidden, 1, bias=False), _norm(hidden)) for w in widths)
        self.output = ResBlock1d(hidden, hidden)
        self.type_embedding = nn.Embedding(num_types, hidden)

    def forward(self, features: torch.Tensor, mask: torch.Tensor, types: torch.Tensor) -> torch.Tensor:
        """Encode agents.

        Args:
            features: ``[B, Na, Th, 6]`` (x, y, cos h, sin h, vx, vy), target frame.
            mask: ``[B, Na, Th]`` bool observed steps.
            types: ``[B, Na]`` long agent types.

        Returns:
            ``[B, Na, C]`` agent tokens (padding agents get tokens too; the caller masks them).
        """
        b, na, th, _ = features.shape
        m = mask.to(features.dtype)[..., None]  # [B, Na, Th, 1]
        x = features * m  # [B, Na, Th, 6]
        pos = x[..., :2]  # [B, Na, Th, 2]
        both = m[..., 1:, :] * m[..., :-1, :]  # [B, Na, Th-1, 1]
        disp = torch.cat([torch.zeros_like(pos[..., :1, :]), (pos[..., 1:, :] - pos[..., :-1, :]) * both], dim=2)
        if self.input_scale != 1.0:
            scale = x.new_tensor([self.input_scale] * 2 + [1.0] * 2 + [self.input_scale] * 2)  # [6]
            x = x / scale  # [B, Na, Th, 6]
            disp = disp / (self.input_scale * DISPLACEMENT_SCALE)  # [B, Na, Th, 2]
        inp = torch.cat([x, disp, m], dim=-1)  # [B, Na, Th, 9]
        y = inp.reshape(b * na, th, AGENT_INPUT_CHANNELS).transpose(1, 2)  # [B*Na, 9, Th]
        levels = []
        for group in self.groups:
            y = group(y)  # [B*Na, C_s, T_s]
            levels.append(y)
        out = self.lateral[-1](levels[-1])  # [B*Na, C, T_last]
        for s in range(len(levels) - 2, -1, -1):
            out = F.interpolate(out, size=levels[s].shape[-1], mode="linear", align_corners=False)  # [B*Na, C, T_s]
            out = out + self.lateral[s](levels[s])  # [B*Na, C, T_s]
        out = self.output(out)[:, :, -1].view(b, na, -1)  # [B, Na, C]
        if self.kinematics is not None:
            now = x[:, :, -1]  # [B, Na, 6]
            vel, step = now[..., 4:6], disp[:, :, -1]  # [B, Na, 2] each
            speed = torch.linalg.vector_norm(vel, dim=-1, keepdim=True)  # [B, Na, 1]
            dist = torch.linalg.vector_norm(step, dim=-1, keepdim=True)  # [B, Na, 1]
            state = torch.cat([vel, speed, now[..., 2:4], step, dist], dim=-1)  # [B, Na, 8]
            out = out + self.kinematics(state)  # [B, Na, C]
        return out + self.type_embedding(types.clamp(0, self.type_embedding.num_embeddings - 1))
