"""An exponential moving average of the model's weights (``optim.ema_decay``), validated and shipped instead of them.

On the small highway-env sets this machine trains on, the raw weights of consecutive epochs differ by up to 1.5 m
of validation brier-minFDE_6 and the probability head swings between confident and uniform (brier_6 0.29-0.69,
``benchmarks/RESULTS.md``); the best checkpoint then depends on which epoch happened to land well. The average of
the last ~``1 / (1 - decay)`` steps' weights (Polyak averaging) is a smoother, usually better model.

Update after optimiser step ``t`` (1-based), with the usual warm-up so that the first steps are not tied to the
initial weights:

    d_t = min(decay, (1 + t) / (10 + t)),     shadow <- d_t * shadow + (1 - d_t) * weights

Floating-point buffers are averaged like parameters; integer buffers are copied. Checkpoints hold both the raw
weights (``model_state``, which training continues from) and the average (``ema_state``, which
:func:`fim_predictor.checkpoint.load_model` and warm starts use).
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import torch
from torch import nn


class WeightAverage:
    """Shadow copies of a model's state, updated with :meth:`update` after each optimiser step.

    Args:
        model: The (unwrapped) model whose ``state_dict`` is averaged.
        decay: ``0 < decay < 1``; the averaging window is about ``1 / (1 - decay)`` steps.

    Raises:
        ValueError: If ``decay`` is outside ``(0, 1)``.
    """

    def __init__(self, model: nn.Module, decay: float) -> None:
        if not 0.0 < decay < 1.0:
            raise ValueError(f"optim.ema_decay must be in (0, 1) (0 turns the average off), got {decay}")
        self.decay = float(decay)
        self.updates = 0
        self.shadow = {name: t.detach().clone() for name, t in model.state_dict().items()}

    def factor(self) -> float:
        """The decay used by the next :meth:`update`."""
        t = self.updates + 1
        return min(self.decay, (1.0 + t) / (10.0 + t))

    @torch.no_grad()
    def update(self, model: nn.Module) -> None:
        """``shadow <- d * shadow + (1 - d) * weights`` for every floating tensor; other tensors are copied."""
        d = self.factor()
        state = model.state_dict()
        floats = [name for name, s in self.shadow.items() if s.is_floating_point()]
        if floats:
            torch._foreach_lerp_([self.shadow[n] for n in floats], [state[n].detach() for n in floats], 1.0 - d)
        for name, s in self.shadow.items():
            if not s.is_floating_point():
                s.copy_(state[name])
        self.updates += 1

    def state_dict(self) -> dict[str, torch.Tensor]:
        """The averaged weights (a ``model.state_dict()``-shaped dict) plus the update count."""
        return {**self.shadow, "__ema_updates__": torch.tensor(self.updates, dtype=torch.int64)}

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        """Restore from :meth:`state_dict` output.

        Raises:
            ValueError: If a tensor is missing or has another shape than the model's.
        """
        updates = state.get("__ema_updates__")
        weights = {k: v for k, v in state.items() if k != "__ema_updates__"}
        if set(weights) != set(self.shadow):
            missing = sorted(set(self.shadow) - set(weights))[:5]
            raise ValueError(f"ema_state does not fit the model (missing or extra tensors, e.g. {missing})")
        for name, value in weights.items():
            if tuple(value.shape) != tuple(self.shadow[name].shape):
                raise ValueError(
                    f"ema_state[{name!r}] has shape {tuple(value.shape)}, expected {self.shadow[name].shape}"
                )
            self.shadow[name].copy_(value)
        self.updates = int(updates) if updates is not None else 0

    @contextmanager
    def applied(self, model: nn.Module) -> Iterator[None]:
        """Run the block with the averaged weights loaded into ``model``; the raw weights are restored after."""
        raw = {name: t.detach().clone() for name, t in model.state_dict().items()}
        model.load_state_dict(self.shadow)
        try:
            yield
        finally:
            model.load_state_dict(raw)


def averaged_weights(state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """An ``ema_state`` as a plain ``state_dict`` (the update count dropped)."""
    return {k: v for k, v in state.items() if k != "__ema_updates__"}
