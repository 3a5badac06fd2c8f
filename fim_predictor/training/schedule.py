"""Learning-rate schedules as ``step -> factor`` functions (used with ``torch.optim.lr_scheduler.LambdaLR``)."""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

__all__ = ["lr_factor"]


def lr_factor(optim: dict[str, Any], *, total_steps: int, steps_per_epoch: int) -> Callable[[int], float]:
    """The multiplier of the base learning rate at each step (0-based; the factor of the step about to run).

    Schedules (``optim.schedule``):

    - ``cosine``: linear warm-up over ``warmup_steps`` from ``1 / warmup_steps`` to 1, then cosine decay to
      ``min_lr_ratio`` at ``total_steps``.
    - ``piecewise``: SIMPL's piecewise-linear schedule: ``piecewise_factors`` at ``piecewise_epochs`` (epochs,
      fractions allowed), linear in between, the last factor after the last knot.
    - ``constant``: warm-up, then 1.

    Args:
        optim: The ``optim`` section of a training config.
        total_steps: Steps of the whole run.
        steps_per_epoch: Steps of one epoch (for ``piecewise``).
    """
    kind = optim["schedule"]
    warmup = max(0, int(optim["warmup_steps"]))
    floor = float(optim["min_lr_ratio"])
    total = max(1, total_steps)

    def warm(step: int) -> float:
        return min(1.0, (step + 1) / warmup) if warmup > 0 else 1.0

    if kind == "constant":
        return warm
    if kind == "cosine":

        def cosine(step: int) -> float:
            if step < warmup:
                return warm(step)
            progress = min(1.0, (step - warmup) / max(1, total - warmup))
            return floor + (1.0 - floor) * 0.5 * (1.0 + math.cos(math.pi * progress))

        return cosine
    knots = [float(e) * steps_per_epoch for e in optim["piecewise_epochs"]]
    values = [float(v) for v in optim["piecewise_factors"]]

    def piecewise(step: int) -> float:
        if step <= knots[0]:
            return values[0]
        for i in range(1, len(knots)):
            if step <= knots[i]:
                x0, x1, y0, y1 = knots[i - 1], knots[i], values[i - 1], values[i]
                return y0 + (y1 - y0) * (step - x0) / max(x1 - x0, 1e-12)
        return values[-1]

    return piecewise
