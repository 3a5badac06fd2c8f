"""The data contract of a FiM model: what it needs of its samples, checked in one place.

A model fixes some of the sample settings (:meth:`~fim_predictor.model.config.FiMConfig.sample_config` derives the
:class:`~fim_env.sample.SampleConfig` that makes its batches). :func:`check_compatible` checks that data fits a
model, either as the sample config it was built with (a dataset's index: training splits, ``fim evaluate``) or as a
:class:`~fim_predictor.data.dataset.Batch` (every forward pass). Both are read into the same named fields and
compared with the same :func:`requirements`, so training, inference and evaluation reject the same data with the
same message, naming each field with the model's and the data's value.

Only what the model reads is required: the history and future lengths always; the grid geometry with grid tokens
(a grid reasoner or the OGM head); the occupancy frames with the OGM head; the planning horizon and the GRT demo
horizon with the QIRL reasoner. A batch does not record its grid resolution or the future its demo was rasterised
from; there only the long future's length (``>= demo_future_steps``) is checked.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from fim_env.sample import SampleConfig
from fim_predictor.model.config import FiMConfig

if TYPE_CHECKING:
    from fim_predictor.data.dataset import Batch

__all__ = ["Requirement", "check_compatible", "mismatches", "requirements"]

HINT = (
    "build the data with the model's settings (`fim data build --checkpoint CKPT ...`, FiMConfig.sample_config()) or "
    "use a checkpoint trained on this data"
)


@dataclass(frozen=True)
class Requirement:
    """One thing a model needs of its data.

    Attributes:
        field: The :class:`~fim_env.sample.SampleConfig` setting (``grid.shape`` is ``(grid.height, grid.width)``).
        expected: The model's value.
        at_least: The data may hold more (``>= expected``) rather than exactly ``expected``.
        why: What in the model sets it, shown with a mismatch (may be empty).
    """

    field: str
    expected: Any
    at_least: bool = False
    why: str = ""

    def holds(self, got: Any) -> bool:
        """Whether the data's value ``got`` fits."""
        if self.at_least:
            return got is not None and got >= self.expected
        return got == self.expected

    def describe(self, got: Any) -> str:
        """``"field: expected X, got Y"`` (plus why the model needs it)."""
        want = f">= {self.expected!r}" if self.at_least else repr(self.expected)
        return f"{self.field}: expected {want}, got {got!r}" + (f" ({self.why})" if self.why else "")


def requirements(config: FiMConfig) -> list[Requirement]:
    """What a model made with ``config`` needs of its data, in the order of a sample's arrays."""
    grid = config.grid
    out = [Requirement("history_steps", config.history_steps), Requirement("future_steps", config.future_steps)]
    if config.uses_grid:
        out += [
            Requirement("grid.shape", (grid.height, grid.width)),
            Requirement("grid.resolution", grid.resolution),
            Requirement("grid.agent_cell", tuple(grid.agent_cell)),  # type: ignore[arg-type]
        ]
    if config.use_ogm:
        out.append(Requirement("ogm_steps", config.ogm_steps))
    if config.reasoner == "qirl":
        demo = config.demo_future_steps
        horizon = f"grt_horizon={config.grt_horizon!r} rasterises the demo from {demo} future steps"
        out += [
            Requirement("plan_horizon", grid.plan_horizon),
            Requirement("demo_future_steps", demo, why=horizon),
            Requirement("long_future_steps", demo, at_least=True, why=horizon),
        ]
    return out


def _sample_value(data: SampleConfig, field: str) -> Any:
    grid = data.grid
    if field == "grid.shape":
        return None if grid is None else (grid.height, grid.width)
    if field.startswith("grid."):
        return None if grid is None else getattr(grid, field.removeprefix("grid."))
    return getattr(data, field)


_UNKNOWN = object()  # a setting a batch does not record


def _batch_value(batch: Batch, field: str, expected: Any, demo_starts: tuple[tuple[int, int], ...] | None) -> Any:
    if field == "history_steps":
        return batch.agent_features.shape[2]
    if field == "future_steps":
        return batch.future.shape[1]
    if field == "long_future_steps":
        return batch.long_future.shape[1]
    if field == "grid.shape":
        return tuple(batch.occupancy.shape[2:])
    if field == "ogm_steps":
        return batch.occupancy.shape[1]
    if field == "plan_horizon":
        return batch.demo_path.shape[1] - 1
    if field == "grid.agent_cell":  # every demo path starts in the agent's cell
        if demo_starts is not None:  # read on the host already (collate_samples): no device round trip
            return next((cell for cell in demo_starts if cell != tuple(expected)), expected)
        start = batch.demo_path[:, 0]  # [B, 2]
        off = (start != start.new_tensor(expected)).any(dim=-1)  # [B]
        return tuple(start[int(off.int().argmax())].tolist()) if bool(off.any()) else expected
    return _UNKNOWN  # grid.resolution, demo_future_steps


def mismatches(
    config: FiMConfig, data: SampleConfig | Batch, *, demo_starts: tuple[tuple[int, int], ...] | None = None
) -> list[str]:
    """``"field: expected X, got Y"`` for each :func:`requirements` entry ``data`` does not meet (empty: it fits).

    Args:
        config: The model config.
        data: A :class:`~fim_env.sample.SampleConfig` (the settings the data was built with) or a
            :class:`~fim_predictor.data.dataset.Batch` (its tensor shapes: ``agent_features [B, Na, Th, 6]``,
            ``future [B, Tf, 2]``, ``long_future [B, Tl, 2]``, ``occupancy [B, T_ogm, H, W]``,
            ``demo_path [B, H_plan + 1, 2]``).
        demo_starts: A batch's distinct demo start cells, already read on the host
            (:class:`~fim_predictor.data.dataset.BatchChecks`); None reads ``demo_path`` itself.
    """
    out = []
    for req in requirements(config):
        if isinstance(data, SampleConfig):
            got = _sample_value(data, req.field)
        else:
            got = _batch_value(data, req.field, req.expected, demo_starts)
        if got is not _UNKNOWN and not req.holds(got):
            out.append(req.describe(got))
    return out


def check_compatible(
    config: FiMConfig,
    data: SampleConfig | Batch,
    *,
    where: str | None = None,
    demo_starts: tuple[tuple[int, int], ...] | None = None,
) -> None:
    """Check that ``data`` fits a model made with ``config`` (training, inference and evaluation all call this).

    Args:
        config: The model config.
        data: The data's :class:`~fim_env.sample.SampleConfig` or a :class:`~fim_predictor.data.dataset.Batch`
            (see :func:`mismatches`).
        where: Names the data in the message (default ``"the data"`` / ``"the batch"``).
        demo_starts: See :func:`mismatches`.

    Raises:
        ValueError: Naming every mismatched field with the model's (expected) and the data's value, e.g.
            ``the batch does not match the model config: future_steps: expected 8, got 10; ...``.
    """
    bad = mismatches(config, data, demo_starts=demo_starts)
    if bad:
        name = where or ("the data" if isinstance(data, SampleConfig) else "the batch")
        raise ValueError(f"{name} does not match the model config: {'; '.join(bad)}. Hint: {HINT}")
