"""QIRL head: reward map, MaxEnt IRL, GRT rollouts and reasoning tokens.

QIRL head: reward map from grid tokens, MaxEnt IRL against the demonstration, GRT rollouts and the reasoning
tokens gathered along them.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn
from torch.profiler import record_function

from fim_env.grid import GridSpec
from fim_irl import MOVES_8, SoftVIResult, maxent_nll, prepare_demo, sample_rollouts, soft_value_iteration


@dataclass
class Reasoning:
    """What a reasoner hands to the proposal decoder.

    Attributes:
        tokens: ``[B, L, S, C]`` reasoning tokens (``cross_attention``: one token per learnable reasoning query,
            ``S = 1``); None for ``qirl``, whose tokens (the grid tokens along each GRT, ``S = H_plan + 1``) are
            gathered on demand by :meth:`sequence_tokens` from ``grid_tokens`` and ``index``.
        positions: ``[B, L, S, 2]`` metres of the GRT cells (target frame), or None (``cross_attention``).
        cells: ``[B, L, S, 2]`` long GRT cells, or None.
        reward: ``[B, H, W]`` reward map, or None.
        irl_nll: ``[B]`` MaxEnt negative log-likelihood of the demo paths, or None (no demo given).
        grid_tokens: ``[B, H*W, C]`` the grid tokens ``tokens`` were gathered from (QIRL), or None.
        index: ``[B, L, S]`` long flat cell index ``i * W + j`` of every GRT step (QIRL), or None.
        cell_positions: ``[H*W, 2]`` metres of every cell centre (QIRL), or None.
    """

    tokens: torch.Tensor | None
    positions: torch.Tensor | None = None
    cells: torch.Tensor | None = None
    reward: torch.Tensor | None = None
    irl_nll: torch.Tensor | None = None
    grid_tokens: torch.Tensor | None = None
    index: torch.Tensor | None = None
    cell_positions: torch.Tensor | None = None

    def sequence_tokens(self) -> torch.Tensor:
        """``[B, L, S, C]`` the reasoning tokens (gathering the grid tokens along the GRTs when needed)."""
        if self.tokens is not None:
            return self.tokens
        if self.grid_tokens is None or self.index is None:
            raise ValueError("Reasoning has neither tokens nor grid_tokens + index")
        b, n, s = self.index.shape
        c = self.grid_tokens.shape[-1]
        flat = self.index.reshape(b, n * s)  # [B, L*S]
        return self.grid_tokens.gather(1, flat[..., None].expand(-1, -1, c)).view(b, n, s, c)  # [B, L, S, C]


def solved_irl_nll(
    reward: torch.Tensor,
    solved: SoftVIResult,
    *,
    demo_path: torch.Tensor,
    demo_length: torch.Tensor | None = None,
) -> torch.Tensor:
    """``[B]`` MaxEnt IRL NLL of the demos, equal to ``maxent_irl_loss(..., reduction="none")`` in value and gradient.

    :func:`fim_irl.maxent_nll` of ``solved`` (the solve the rollouts use, so the reward is solved once) and the
    demos' counts.

    Args:
        reward: ``[B, H, W]`` the reward ``solved`` was computed from (gradients flow to it).
        solved: ``soft_value_iteration(reward.detach(), horizon=T, start=start)`` (all cells valid, 8 moves).
        demo_path: ``[B, Ld, 2]`` long demo cells starting at ``solved.start``.
        demo_length: Optional ``[B]`` number of leading demo cells to use.

    Returns:
        ``[B]`` NLL; the state visitation (needed only for the gradient) is computed only when ``reward`` requires
        a gradient and gradients are enabled.

    Raises:
        ValueError: As :func:`fim_irl.prepare_demo` for a bad demo.
    """
    assert solved.start is not None and solved.log_z is not None
    demo = prepare_demo(
        demo_path,
        start=solved.start,
        horizon=solved.horizon,
        shape=tuple(reward.shape),
        demo_length=demo_length,
        moves=MOVES_8,
        dtype=reward.dtype,
    )
    return maxent_nll(reward, solved=solved, counts=demo.counts)  # [B]


class RewardHead(nn.Module):
    """A stack of 1x1 convolutions ``[B, C, H, W] -> [B, H, W]`` (ReLU between, linear output).

    Args:
        hidden: ``C``.
        layers: Convolutions (the last has one output channel).
    """

    def __init__(self, hidden: int, layers: int) -> None:
        super().__init__()
        mods: list[nn.Module] = []
        for _ in range(layers - 1):
            mods += [nn.Conv2d(hidden, hidden, 1), nn.ReLU(inplace=True)]
        mods.append(nn.Conv2d(hidden, 1, 1))
        self.net = nn.Sequential(*mods)

    def forward(self, grid_map: torch.Tensor) -> torch.Tensor:
        """``[B, C, H, W] -> [B, H, W]`` reward."""
        return self.net(grid_map)[:, 0]  # [B, H, W]


class QIRLHead(nn.Module):
    """Query-based IRL: reward map, MaxEnt IRL NLL, GRT rollouts, reasoning tokens.

    Reward map, MaxEnt IRL loss (:func:`solved_irl_nll`: the value and gradient of :func:`fim_irl.maxent_irl_loss`,
    from the solve the rollouts use), ``L`` policy rollouts (GRTs) and the reasoning tokens along them.

    The rollouts are sampled from the soft-optimal policy of the *detached* reward (sampling is not
    differentiable); the reasoning tokens are gathered from the grid tokens, so the decoder's losses reach the
    grid tokens, while the reward is shaped by the IRL loss (and the OGM loss, which reads it).

    Args:
        hidden: ``C``.
        grid: The grid geometry (``H x W`` cells, the agent cell every GRT starts in).
        plan_horizon: ``H_plan``, moves of every GRT.
        reward_layers: 1x1 convolutions of the reward head.
        demo_rollouts: In training, this many GRTs are replaced by the demonstration path (0: none).
    """

    def __init__(
        self, hidden: int, *, grid: GridSpec, plan_horizon: int, reward_layers: int, demo_rollouts: int = 0
    ) -> None:
        super().__init__()
        self.spec = grid
        self.plan_horizon = plan_horizon
        self.demo_rollouts = demo_rollouts
        self.reward_head = RewardHead(hidden, reward_layers)
        ii, jj = torch.meshgrid(torch.arange(grid.height), torch.arange(grid.width), indexing="ij")
        cells = torch.stack([ii, jj], dim=-1).reshape(-1, 2)  # [H*W, 2]
        self.register_buffer("cell_positions", self.spec.cells_to_metres(cells).float(), persistent=False)

    def start_cells(self, batch_size: int, device: torch.device) -> torch.Tensor:
        """``[B, 2]`` long agent cells."""
        return torch.tensor(self.spec.agent_cell, device=device).expand(batch_size, 2)  # [B, 2]

    def reward(self, grid_tokens: torch.Tensor) -> torch.Tensor:
        """``[B, H*W, C]`` grid tokens -> ``[B, H, W]`` reward."""
        b, _, c = grid_tokens.shape
        grid_map = grid_tokens.transpose(1, 2).reshape(b, c, self.spec.height, self.spec.width)  # [B, C, H, W]
        # the IRL solve needs float32/64 (its logsumexp over 30 steps loses the policy in bf16): under autocast the
        # reward head runs in at least float32
        dtype = torch.promote_types(grid_map.dtype, torch.float32)
        with torch.autocast(grid_map.device.type, enabled=False):
            return self.reward_head(grid_map.to(dtype))  # [B, H, W]

    def forward(
        self,
        grid_tokens: torch.Tensor,
        *,
        num_rollouts: int,
        generator: torch.Generator | None,
        demo_path: torch.Tensor | None = None,
        demo_length: torch.Tensor | None = None,
    ) -> Reasoning:
        """Reward, IRL NLL and GRTs.

        Args:
            grid_tokens: ``[B, H*W, C]``.
            num_rollouts: ``L``.
            generator: Seeds the rollouts (None: torch's global generator).
            demo_path: ``[B, H_plan + 1, 2]`` long demo cells (None: no IRL loss).
            demo_length: ``[B]`` real moves of each demo.

        Returns:
            :class:`Reasoning`; its :meth:`~Reasoning.sequence_tokens` are ``[B, L, H_plan + 1, C]``.
        """
        b = grid_tokens.shape[0]
        horizon = self.plan_horizon
        with record_function("fim/reward_head"):
            reward = self.reward(grid_tokens)  # [B, H, W]
        start = self.start_cells(b, grid_tokens.device)  # [B, 2]
        irl_nll = None
        with record_function("fim/irl_solve"):
            # One soft value iteration serves both the IRL NLL and the rollouts (the NLL of
            # fim_irl.maxent_irl_loss would solve the same detached reward again).
            with torch.no_grad():
                solved = soft_value_iteration(reward.detach(), horizon=horizon, start=start)
            if demo_path is not None:
                length = None if demo_length is None else demo_length.clamp(min=0) + 1  # [B] cells used
                irl_nll = solved_irl_nll(reward, solved, demo_path=demo_path, demo_length=length)  # [B]
        with record_function("fim/rollouts"):
            with torch.no_grad():
                paths = sample_rollouts(solved, num_samples=num_rollouts, generator=generator)
            cells = paths.cells  # [B, L, T+1, 2]
            forced = self.demo_rollouts if self.training and demo_path is not None else 0
            if forced > 0:  # teacher forcing: the first GRTs are the demonstration (demo_rollouts)
                demo = demo_path.to(cells.dtype)[:, None].expand(-1, forced, -1, -1)  # [B, n, T+1, 2]
                cells = torch.cat([demo, cells[:, forced:]], dim=1)  # [B, L, T+1, 2]
            positions = self.spec.cells_to_metres(cells).to(reward.dtype)  # [B, L, T+1, 2]
            index = cells[..., 0] * self.spec.width + cells[..., 1]  # [B, L, T+1]
        return Reasoning(
            tokens=None,
            positions=positions,
            cells=cells,
            reward=reward,
            irl_nll=irl_nll,
            grid_tokens=grid_tokens,
            index=index,
            cell_positions=self.cell_positions,
        )
