"""Occupancy (OGM) head: a small U-Net over (grid tokens, reward map) -> future occupancy logits."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn


def _block(in_ch: int, out_ch: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(in_ch, out_ch, 3, padding=1, bias=False),
        nn.GroupNorm(1, out_ch),
        nn.ReLU(inplace=True),
        nn.Conv2d(out_ch, out_ch, 3, padding=1, bias=False),
        nn.GroupNorm(1, out_ch),
        nn.ReLU(inplace=True),
    )


class OccupancyHead(nn.Module):
    """A small U-Net from (grid tokens, reward) to occupancy logits.

    U-Net: ``levels`` stride-2 down steps (channels ``base * 2^l``), bilinear up-sampling to the skip's size
    (so odd grids like 25 x 25 work), concatenated skips, and a 1x1 output conv to ``T_ogm`` channels whose bias
    starts at the RetinaNet prior ``-log(99)`` (1% occupancy).

    Args:
        hidden: ``C`` (the input has ``C + 1`` channels: grid tokens and the reward map).
        steps: ``T_ogm``, occupancy frames out.
        base_channels: Channels of the first level (doubling per level).
        levels: Stride-2 down-sampling levels.
        detach_reward: Read the reward map detached (the occupancy loss then does not shape the reward).
    """

    def __init__(
        self, hidden: int, *, steps: int, base_channels: int, levels: int, detach_reward: bool = False
    ) -> None:
        super().__init__()
        self.detach_reward = detach_reward
        widths = [base_channels * 2**level for level in range(levels + 1)]
        self.inp = _block(hidden + 1, widths[0])
        self.down = nn.ModuleList(
            nn.Sequential(
                nn.Conv2d(widths[k], widths[k + 1], 3, stride=2, padding=1), _block(widths[k + 1], widths[k + 1])
            )
            for k in range(levels)
        )
        self.up = nn.ModuleList(_block(widths[k + 1] + widths[k], widths[k]) for k in reversed(range(levels)))
        self.out = nn.Conv2d(widths[0], steps, 1)
        nn.init.constant_(self.out.bias, -math.log(99.0))

    def forward(self, grid_tokens: torch.Tensor, reward: torch.Tensor | None, shape: tuple[int, int]) -> torch.Tensor:
        """Occupancy logits.

        Args:
            grid_tokens: ``[B, H*W, C]``.
            reward: ``[B, H, W]`` reward map, or None (reasoners without one: a zero channel).
            shape: ``(H, W)``.

        Returns:
            ``[B, T_ogm, H, W]`` logits.
        """
        b, _, c = grid_tokens.shape
        h, w = shape
        x = grid_tokens.transpose(1, 2).reshape(b, c, h, w)  # [B, C, H, W]
        if reward is None:
            r = x.new_zeros(b, 1, h, w)  # [B, 1, H, W]
        else:
            r = (reward.detach() if self.detach_reward else reward)[:, None]  # [B, 1, H, W]
        y = self.inp(torch.cat([x, r], dim=1))  # [B, c0, H, W]
        skips = [y]
        for down in self.down:
            y = down(y)  # [B, c_{l+1}, H / 2^(l+1), W / 2^(l+1)]
            skips.append(y)
        skips.pop()
        for up in self.up:
            skip = skips.pop()  # [B, c_l, H_l, W_l]
            y = F.interpolate(y, size=skip.shape[-2:], mode="bilinear", align_corners=False)  # [B, c_{l+1}, H_l, W_l]
            y = up(torch.cat([y, skip], dim=1))  # [B, c_l, H_l, W_l]
        return self.out(y)  # [B, T_ogm, H, W]
