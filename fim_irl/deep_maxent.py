"""Deep MaxEnt IRL (Wulfmeier et al. 2015): a neural reward over per-cell features, fitted by the MaxEnt gradient.

:func:`fit_deep_maxent` trains a module mapping features ``[b, F, H, W]`` to a reward ``[b, H, W]`` (by default
:class:`RewardCNN`, a small fully convolutional net built from ``seed``) on demonstration paths: each mini-batch
solves soft value iteration on the current reward (batched over the batch's scenes, no graph through the
recursion) and back-propagates the exact MaxEnt gradient ``SVF - demo counts`` (:func:`fim_irl.maxent_nll`) into the
module. Conventions of the demos as in :func:`fim_irl.fit_linear_maxent` and :func:`fim_irl.prepare_demo`.
"""

from __future__ import annotations

import numbers
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import torch
from torch import nn

from .learners import _check_demos
from .loss import maxent_nll
from .moves import MOVES_8
from .soft_vi import soft_value_iteration

__all__ = ["DeepMaxEntResult", "RewardCNN", "fit_deep_maxent"]


class RewardCNN(nn.Module):
    """A small fully convolutional reward: a linear term of the features plus a 3x3 conv stack.

    ``R = w . phi + conv1x1(relu(conv3x3(relu(conv3x3(phi)))))``; the linear skip makes linear MaxEnt the special case
    of a zero conv stack, the stack (receptive field 5 x 5 cells) adds non-linear and neighbourhood terms.

    Args:
        channels: ``F``, the feature channels.
        hidden: Channels of the conv stack.
    """

    def __init__(self, channels: int, *, hidden: int = 16) -> None:
        super().__init__()
        for name, value in (("channels", channels), ("hidden", hidden)):
            if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < 1:
                raise ValueError(f"RewardCNN.{name} must be an integer >= 1, got {value!r}")
        self.linear = nn.Conv2d(channels, 1, 1)
        self.stack = nn.Sequential(
            nn.Conv2d(channels, hidden, 3, padding=1),
            nn.ReLU(),
            nn.Conv2d(hidden, hidden, 3, padding=1),
            nn.ReLU(),
            nn.Conv2d(hidden, 1, 1),
        )
        nn.init.zeros_(self.stack[-1].weight)  # start as a linear reward; the stack grows from there
        nn.init.zeros_(self.stack[-1].bias)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        """``[b, F, H, W]`` features -> ``[b, H, W]`` reward."""
        return (self.linear(features) + self.stack(features))[:, 0]


@dataclass
class DeepMaxEntResult:
    """Result of :func:`fit_deep_maxent`.

    Attributes:
        model: The trained module (the one passed in, or the :class:`RewardCNN` built from ``seed``).
        history: Mean loss (NLL per demo) per epoch.
        step_losses: Loss of every mini-batch step.
    """

    model: nn.Module
    history: list[float] = field(default_factory=list)
    step_losses: list[float] = field(default_factory=list)

    @torch.no_grad()
    def reward(self, features: torch.Tensor) -> torch.Tensor:
        """``[B, H, W]`` reward of ``features [B, F, H, W]`` under the trained module (eval mode, no gradient)."""
        was_training = self.model.training
        self.model.eval()
        try:
            return _reward_of(self.model, features.to(next(self.model.parameters()).dtype))
        finally:
            self.model.train(was_training)


def _reward_of(model: nn.Module, features: torch.Tensor) -> torch.Tensor:
    r = model(features)
    if r.ndim == 4 and r.shape[1] == 1:
        r = r[:, 0]
    B, _, H, W = features.shape
    if tuple(r.shape) != (B, H, W):
        raise ValueError(f"model must map [b, F, H, W] to a reward [b, H, W], got {tuple(r.shape)}")
    return r


def _check_int(name: str, value: object, low: int) -> int:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < low:
        raise ValueError(f"fit_deep_maxent: {name} must be an integer >= {low}, got {value!r}")
    return int(value)


def fit_deep_maxent(
    model: nn.Module | None = None,
    /,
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
    lr: float = 1e-2,
    weight_decay: float = 0.0,
    seed: int | None = 0,
    generator: torch.Generator | None = None,
    optimizer: torch.optim.Optimizer | None = None,
    callback: Callable[[int, float], None] | None = None,
) -> DeepMaxEntResult:
    """Deep MaxEnt IRL: fit a neural reward ``[b, F, H, W] -> [b, H, W]`` to demonstration paths.

    Each epoch shuffles the demos and takes one Adam step per mini-batch on their mean
    :func:`fim_irl.maxent_nll` (one soft value iteration of the batch's ``b`` scenes at once; the analytic gradient
    ``SVF - demo counts`` is back-propagated into the module). Same inputs and seed, same result.

    Args:
        model: Optional module (positional only); its output ``[b, H, W]`` or ``[b, 1, H, W]`` is the reward.
            None: a :class:`RewardCNN` with ``hidden`` channels, initialised from ``seed`` (the global torch RNG
            is left untouched). A given module is used as initialised (seed torch before building it).
        features: ``[N, F, H, W]`` float per-cell features of the ``N`` demos' scenes (the model's dtype).
        demo_path: ``[N, Ld, 2]`` demo cells (see :func:`fim_irl.prepare_demo`).
        start: ``[N, 2]`` long start cells.
        horizon: ``T >= 1``.
        valid: Optional ``[N, H, W]`` bool mask of enterable cells.
        demo_length: Optional ``[N]`` demo lengths.
        moves: Move set.
        hidden: Conv channels of the default :class:`RewardCNN`.
        epochs: Passes over the demos (``>= 0``).
        batch_size: Demos per step (``>= 1``).
        lr: Adam learning rate (ignored when ``optimizer`` is given).
        weight_decay: Adam weight decay.
        seed: Seeds the default model's initialisation and, without ``generator``, the shuffling.
        generator: ``torch.Generator`` for the shuffling (overrides ``seed`` there).
        optimizer: Optional optimizer over the model's parameters.
        callback: Called as ``callback(epoch, mean_loss)`` after each epoch.

    Returns:
        :class:`DeepMaxEntResult`.

    Raises:
        ValueError: On bad features / demos (as :func:`fim_irl.fit_linear_maxent`), a bad ``epochs``,
            ``batch_size``, ``hidden`` or ``seed``, or a model output of the wrong shape.
    """
    d = _check_demos(features, demo_path, start, horizon, valid, demo_length, moves)
    N, F, H, W = features.shape
    batch_size = _check_int("batch_size", batch_size, 1)
    epochs = _check_int("epochs", epochs, 0)
    if seed is not None:
        seed = _check_int("seed", seed, 0)
    if model is None:
        hidden = _check_int("hidden", hidden, 1)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(0 if seed is None else seed)
            model = RewardCNN(F, hidden=hidden).to(device=features.device, dtype=features.dtype)
    elif not isinstance(model, nn.Module):
        raise ValueError(f"fit_deep_maxent: model must be a torch.nn.Module or None, got {type(model).__name__}")
    if generator is None and seed is not None:
        generator = torch.Generator().manual_seed(seed)
    opt = optimizer or torch.optim.Adam(model.parameters(), lr=lr, weight_decay=weight_decay)
    result = DeepMaxEntResult(model=model)
    for epoch in range(epochs):
        perm = torch.randperm(N, generator=generator).to(features.device)
        total, count = 0.0, 0
        for b0 in range(0, N, batch_size):
            idx = perm[b0 : b0 + batch_size]
            r = _reward_of(model, features[idx])
            v = None if d.valid is None else d.valid[idx]
            solved = soft_value_iteration(r.detach(), horizon=d.horizon, valid=v, moves=moves, start=d.start[idx])
            loss = maxent_nll(r, solved=solved, counts=d.demo.counts[idx].to(r.dtype)).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
            lv = float(loss.detach())
            result.step_losses.append(lv)
            total += lv * len(idx)
            count += len(idx)
        result.history.append(total / count)
        if callback is not None:
            callback(epoch, result.history[-1])
    return result
