"""Behaviour cloning on the grid MDP: a policy network over the per-cell features, fitted to the demos' moves.

The non-IRL reference of the reward learners: :class:`BCPolicy` maps features ``[b, F, H, W]`` (plus two channels of
each cell's offset from the start cell) to action logits ``[b, A, H, W]``; the policy at the agent's cell ``s`` is
the softmax of ``logits[:, :, s]`` over the moves allowed there (off-grid and blocked targets masked, as in the
MDP). It is stationary (no time input). :func:`fit_behaviour_cloning` minimises the demos' negative log-likelihood
``-sum_t log pi(a_t | s_t)`` over the ``T`` moves of each stay-padded demo (:func:`fim_irl.prepare_demo`), the same
path and scale as the MaxEnt NLL ``-log P(path)`` of :func:`fim_irl.maxent_nll`.
"""

from __future__ import annotations

import numbers
from collections.abc import Sequence
from dataclasses import dataclass, field

import torch
from torch import nn

from .learners import _check_demos, _check_features
from .moves import MOVES_8, action_mask, moves_tensor

__all__ = ["BCPolicy", "BCResult", "fit_behaviour_cloning"]


class BCPolicy(nn.Module):
    """A fully convolutional policy: ``[features, (i - i0) / H, (j - j0) / W]`` -> action logits per cell.

    Three 3x3 convs (dilations 1, 2, 4: a 15 x 15 cell receptive field) and a 1x1 conv to ``A`` logits.

    Args:
        channels: ``F``, the feature channels.
        num_actions: ``A``, the moves.
        hidden: Conv channels.
    """

    def __init__(self, channels: int, *, num_actions: int = len(MOVES_8), hidden: int = 16) -> None:
        super().__init__()
        for name, value in (("channels", channels), ("num_actions", num_actions), ("hidden", hidden)):
            if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < 1:
                raise ValueError(f"BCPolicy.{name} must be an integer >= 1, got {value!r}")
        layers: list[nn.Module] = []
        c = channels + 2
        for dilation in (1, 2, 4):
            layers += [nn.Conv2d(c, hidden, 3, padding=dilation, dilation=dilation), nn.ReLU()]
            c = hidden
        layers.append(nn.Conv2d(hidden, num_actions, 1))
        self.net = nn.Sequential(*layers)

    def forward(self, features: torch.Tensor, start: torch.Tensor) -> torch.Tensor:
        """``[b, F, H, W]`` features and ``[b, 2]`` start cells -> ``[b, A, H, W]`` logits."""
        B, _, H, W = features.shape
        ii = torch.arange(H, device=features.device, dtype=features.dtype)[None, :, None]
        jj = torch.arange(W, device=features.device, dtype=features.dtype)[None, None, :]
        s = start.to(features.dtype)
        di = ((ii - s[:, 0, None, None]) / H).expand(B, H, W)
        dj = ((jj - s[:, 1, None, None]) / W).expand(B, H, W)
        return self.net(torch.cat([features, di[:, None], dj[:, None]], dim=1))


def _log_policy(
    model: nn.Module, features: torch.Tensor, start: torch.Tensor, valid: torch.Tensor | None, moves
) -> torch.Tensor:
    """``[b, A, H * W]`` log pi(a | s) with disallowed moves at ``-inf``."""
    B, _, H, W = features.shape
    logits = model(features, start)
    A = moves_tensor(moves).shape[0]
    if tuple(logits.shape) != (B, A, H, W):
        raise ValueError(f"policy must map [b, F, H, W] to logits [b, {A}, H, W], got {tuple(logits.shape)}")
    v = torch.ones((B, H, W), dtype=torch.bool, device=features.device) if valid is None else valid
    allowed = action_mask(v, moves=moves)  # [b, A, H, W]
    logits = logits.masked_fill(~allowed, float("-inf"))
    return torch.log_softmax(logits, dim=1).reshape(B, A, H * W)


def _actions(cells: torch.Tensor, moves) -> torch.Tensor:
    """``[b, T]`` move indices between consecutive cells ``[b, T + 1, 2]`` (each step a move of ``moves``)."""
    mv = moves_tensor(moves, device=cells.device)
    step = cells[:, 1:] - cells[:, :-1]  # [b, T, 2]
    return (step[:, :, None, :] == mv[None, None]).all(-1).float().argmax(-1)


def _path_log_prob(log_pi: torch.Tensor, cells: torch.Tensor, actions: torch.Tensor, W: int) -> torch.Tensor:
    """``[b, T]`` log pi(a_t | s_t) along paths; ``log_pi [b, A, H * W]``, ``cells [b, T + 1, 2]``."""
    k = cells[:, :-1, 0] * W + cells[:, :-1, 1]  # [b, T]
    at_cells = log_pi.gather(2, k[:, None, :].expand(-1, log_pi.shape[1], -1))  # [b, A, T]
    return at_cells.gather(1, actions[:, None, :])[:, 0]


@dataclass
class BCResult:
    """Result of :func:`fit_behaviour_cloning`: the policy, its moves and the training losses.

    Attributes:
        model: The trained :class:`BCPolicy` (or the module passed in).
        moves: The move set it was trained on.
        history: Mean NLL per demo per epoch.
        step_losses: Loss of every mini-batch step.
    """

    model: nn.Module
    moves: Sequence[Sequence[int]] | torch.Tensor = MOVES_8
    history: list[float] = field(default_factory=list)
    step_losses: list[float] = field(default_factory=list)

    @torch.no_grad()
    def log_policy(
        self, features: torch.Tensor, *, start: torch.Tensor, valid: torch.Tensor | None = None
    ) -> torch.Tensor:
        """``[B, A, H, W]`` log pi(a | s) of every cell (eval mode; disallowed moves ``-inf``)."""
        _check_features(features, "[B, F, H, W]")
        B, _, H, W = features.shape
        was = self.model.training
        self.model.eval()
        try:
            return _log_policy(self.model, features, start, valid, self.moves).reshape(B, -1, H, W)
        finally:
            self.model.train(was)

    @torch.no_grad()
    def nll(
        self,
        features: torch.Tensor,
        *,
        demo_path: torch.Tensor,
        start: torch.Tensor,
        horizon: int,
        valid: torch.Tensor | None = None,
        demo_length: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """``[N]`` ``-sum_t log pi(a_t | s_t)`` of each stay-padded demo (``+inf`` where a demo move is disallowed)."""
        d = _check_demos(features, demo_path, start, horizon, valid, demo_length, self.moves)
        lp = self.log_policy(features, start=d.start, valid=d.valid).flatten(2)
        cells = d.demo.cells
        return -_path_log_prob(lp, cells, _actions(cells, self.moves), features.shape[3]).sum(1)

    @torch.no_grad()
    def sample(
        self,
        features: torch.Tensor,
        *,
        start: torch.Tensor,
        horizon: int,
        num_samples: int,
        generator: torch.Generator | None = None,
        valid: torch.Tensor | None = None,
        greedy: bool = False,
    ) -> torch.Tensor:
        """``[B, L, T + 1, 2]`` cell paths of ``T = horizon`` moves from ``start`` (``greedy``: the argmax move).

        Each step draws one uniform number per path from ``generator`` (inverse CDF), so a generator state gives
        the same paths.
        """
        d = _check_demos(features, start[:, None, :], start, horizon, valid, None, self.moves)
        B, _, H, W = features.shape
        if isinstance(num_samples, bool) or not isinstance(num_samples, int) or num_samples < 1:
            raise ValueError(f"num_samples must be an integer >= 1, got {num_samples!r}")
        lp = self.log_policy(features, start=d.start, valid=d.valid).flatten(2)  # [B, A, HW]
        p = lp.exp()
        mv = moves_tensor(self.moves, device=features.device)
        L, A = num_samples, p.shape[1]
        cur = d.start[:, None, :].expand(B, L, 2).clone()
        out = [cur]
        for _ in range(d.horizon):
            k = cur[..., 0] * W + cur[..., 1]  # [B, L]
            pa = p.gather(2, k[:, None, :].expand(B, A, L)).transpose(1, 2)  # [B, L, A]
            if greedy:
                a = pa.argmax(-1)
            else:
                cdf = pa.cumsum(-1)
                u = torch.rand((B, L, 1), generator=generator, dtype=cdf.dtype).to(cdf.device) * cdf[..., -1:]
                last = torch.where(pa > 0, torch.arange(A, device=pa.device), -1).amax(-1)
                a = torch.minimum((cdf <= u).sum(-1), last)
            cur = cur + mv[a]
            out.append(cur)
        return torch.stack(out, dim=2)


def fit_behaviour_cloning(
    *,
    features: torch.Tensor,
    demo_path: torch.Tensor,
    start: torch.Tensor,
    horizon: int,
    valid: torch.Tensor | None = None,
    demo_length: torch.Tensor | None = None,
    moves: Sequence[Sequence[int]] | torch.Tensor = MOVES_8,
    hidden: int = 16,
    epochs: int = 20,
    batch_size: int = 32,
    lr: float = 3e-3,
    weight_decay: float = 0.0,
    seed: int = 0,
) -> BCResult:
    """Behaviour cloning: fit a :class:`BCPolicy` to the moves of the demos by maximum likelihood.

    Each epoch shuffles the demos (generator seeded by ``seed``, which also seeds the initialisation; the global
    torch RNG is left untouched) and takes one Adam step per mini-batch on the mean over demos of
    ``-sum_t log pi(a_t | s_t)`` (the ``T`` moves of each stay-padded demo). Same inputs and seed, same result.

    Args:
        features: ``[N, F, H, W]`` float features of the demos' scenes.
        demo_path: ``[N, Ld, 2]`` demo cells (see :func:`fim_irl.prepare_demo`).
        start: ``[N, 2]`` long start cells.
        horizon: ``T >= 1``.
        valid: Optional ``[N, H, W]`` bool mask of enterable cells.
        demo_length: Optional ``[N]`` demo lengths.
        moves: Move set.
        hidden: Conv channels.
        epochs: Passes over the demos (``>= 0``).
        batch_size: Demos per step (``>= 1``).
        lr: Adam learning rate.
        weight_decay: Adam weight decay.
        seed: Initialisation and shuffling seed (``>= 0``).

    Returns:
        :class:`BCResult`.

    Raises:
        ValueError: On bad features / demos (as :func:`fim_irl.fit_linear_maxent`) or a bad ``hidden``,
            ``epochs``, ``batch_size`` or ``seed``.
    """
    d = _check_demos(features, demo_path, start, horizon, valid, demo_length, moves)
    N, F, H, W = features.shape
    for name, value, low in (("hidden", hidden, 1), ("epochs", epochs, 0), ("batch_size", batch_size, 1)):
        if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < low:
            raise ValueError(f"fit_behaviour_cloning: {name} must be an integer >= {low}, got {value!r}")
    if isinstance(seed, bool) or not isinstance(seed, numbers.Integral) or seed < 0:
        raise ValueError(f"fit_behaviour_cloning: seed must be an integer >= 0, got {seed!r}")
    A = moves_tensor(moves).shape[0]
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(int(seed))
        model = BCPolicy(F, num_actions=A, hidden=hidden).to(device=features.device, dtype=features.dtype)
    generator = torch.Generator().manual_seed(int(seed))
    cells = d.demo.cells
    actions = _actions(cells, moves)  # [N, T]
    opt = torch.optim.Adam(model.parameters(), lr=lr, weight_decay=weight_decay)
    result = BCResult(model=model, moves=moves)
    for _ in range(int(epochs)):
        perm = torch.randperm(N, generator=generator).to(features.device)
        total = 0.0
        for b0 in range(0, N, int(batch_size)):
            idx = perm[b0 : b0 + int(batch_size)]
            v = None if d.valid is None else d.valid[idx]
            lp = _log_policy(model, features[idx], d.start[idx], v, moves)
            loss = -_path_log_prob(lp, cells[idx], actions[idx], W).sum(1).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
            lv = float(loss.detach())
            result.step_losses.append(lv)
            total += lv * len(idx)
        result.history.append(total / N)
    return result
