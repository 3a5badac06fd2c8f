"""Training budgets: a run sized by wall time or by samples seen, its schedule spread over that budget.

``train.time_budget`` is either a duration (``"2h"``, ``"90m"``, ``"45min"``, ``"3600s"``, ``"1h30m"``) or a sample
count (``"850k samples"``, ``"1.2M samples"``, ``"200000 samples"``).

- A **sample budget** fixes the run's length before the first step: ``ceil(samples / (batch_size * world_size))``
  steps, so it is exact, deterministic, and the same on every machine.
- A **time budget** is turned into a step count once, after the first :func:`calibration_steps` steps: the run
  measures its seconds per training step (the first step, with its one-off costs, left out) and the seconds of a
  validation pass (a few validation batches, scaled to the split), and plans as many steps as fit in what is left
  of the budget with the validations the run will do. The planned count is stored in every checkpoint, so
  ``--resume auto`` continues on the same schedule to the same result as an uninterrupted run; only a run stopped
  before it had planned (before its first checkpoint after calibration) plans again.

Either way the learning-rate schedule (``cosine``: warm-up, then decay to ``min_lr_ratio`` at the last planned
step) is spread over the budget instead of over ``train.epochs``. The calibration steps lie inside the warm-up
where the warm-up is long enough (the warm-up factor does not depend on the run's length), so the schedule of a
planned run is the one a run given that step count from the start would follow.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

__all__ = ["Budget", "calibration_steps", "format_duration", "parse_budget", "plan_steps"]

_DURATION = re.compile(r"(\d+(?:\.\d*)?|\.\d+)\s*(hours?|h|minutes?|mins|min|m|seconds?|secs|sec|s)", re.IGNORECASE)
_SAMPLES = re.compile(r"^\s*(\d+(?:\.\d*)?|\.\d+)\s*([kKmM]?)\s*samples?\s*$")
_UNIT_SECONDS = {"h": 3600.0, "m": 60.0, "s": 1.0}
_MIN_CALIBRATION = 5


@dataclass(frozen=True)
class Budget:
    """What a run may spend: ``seconds`` of wall time or ``samples`` seen (exactly one is set).

    Attributes:
        text: The budget as written (``"2h"``, ``"850k samples"``).
        seconds: Wall-time budget in seconds, or None.
        samples: Sample budget, or None.
    """

    text: str
    seconds: float | None = None
    samples: int | None = None

    def steps_for_samples(self, samples_per_step: int) -> int:
        """The steps of a sample budget (at least 1)."""
        if self.samples is None:
            raise ValueError("steps_for_samples needs a sample budget")
        return max(1, math.ceil(self.samples / max(1, samples_per_step)))


def parse_budget(value: str | int | float) -> Budget:
    """A :class:`Budget` from ``train.time_budget`` (a number alone is seconds).

    Raises:
        ValueError: Naming the value and the forms accepted.
    """
    if isinstance(value, bool):
        raise ValueError(f"train.time_budget must be a duration or a sample count, got {value!r}")
    if isinstance(value, int | float):
        if not (math.isfinite(value) and value > 0):
            raise ValueError(f"train.time_budget must be positive, got {value!r}")
        return Budget(text=f"{value:g}s", seconds=float(value))
    text = str(value).strip()
    match = _SAMPLES.match(text)
    if match:
        scale = {"": 1, "k": 1_000, "m": 1_000_000}[match.group(2).lower()]
        samples = int(round(float(match.group(1)) * scale))
        if samples < 1:
            raise ValueError(f"train.time_budget={text!r}: a sample budget must be >= 1 sample")
        return Budget(text=text, samples=samples)
    parts = list(_DURATION.finditer(text))
    if parts and _DURATION.sub("", text).strip() == "":
        seconds = sum(float(p.group(1)) * _UNIT_SECONDS[p.group(2)[0].lower()] for p in parts)
        if seconds > 0:
            return Budget(text=text, seconds=seconds)
    raise ValueError(
        f"train.time_budget={text!r} is neither a duration ('2h', '90m', '1h30m', '3600s') nor a sample count "
        "('850k samples', '200000 samples')"
    )


def calibration_steps(warmup_steps: int) -> int:
    """Steps a time-budget run measures before it plans: the warm-up, but at least 5 and at most 50."""
    return max(_MIN_CALIBRATION, min(int(warmup_steps), 50))


def plan_steps(
    *,
    budget_seconds: float,
    elapsed_seconds: float,
    steps_done: int,
    seconds_per_step: float,
    seconds_per_validation: float,
    steps_per_epoch: int,
    eval_every: int | None,
) -> int:
    """The total steps of a time-budget run: those done plus as many as fit in the rest of the budget.

    A run validates at every epoch end (or every ``eval_every`` steps) and once at its end, each validation costing
    ``seconds_per_validation``; ``n`` more steps then take ``n * seconds_per_step`` plus their validations.

    Returns:
        At least ``steps_done + 1``.
    """
    left = budget_seconds - elapsed_seconds
    per = max(seconds_per_step, 1e-9)
    every = eval_every or max(1, steps_per_epoch)
    # steps and validations share the time: n steps bring about n / every + 1 validations
    cost_per_step = per + seconds_per_validation / every
    more = int((left - seconds_per_validation) // cost_per_step)
    return steps_done + max(1, more)


def format_duration(seconds: float) -> str:
    """``3725.0 -> "1h02m"``, ``125 -> "2m05s"``, ``9 -> "9s"``."""
    seconds = max(0.0, float(seconds))
    if seconds >= 3600:
        hours, rest = divmod(int(round(seconds)), 3600)
        return f"{hours}h{rest // 60:02d}m"
    if seconds >= 60:
        minutes, rest = divmod(int(round(seconds)), 60)
        return f"{minutes}m{rest:02d}s"
    return f"{seconds:.0f}s"
