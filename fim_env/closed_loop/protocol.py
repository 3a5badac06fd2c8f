"""What the closed-loop runs need from a predictor, as protocols (``fim_env`` never imports ``fim_predictor``).

A *trajectory predictor* turns a live :class:`~fim_env.scenes.Scene` (history only: its current step is its last
step) into ``K`` trajectories with probabilities for chosen agents, in the scene's frame. A *reward-map source*
gives the reward map of one agent over its target-centric grid. The FiM adapters of
:mod:`fim_predictor.online` implement both; tests use small fakes.

Timing. A predictor says at which rate it was trained (``frame_rate``, steps per second) and how many history
and future steps it uses; :func:`check_timing` compares that with the simulator's recording, so a checkpoint
made for another frame rate or horizon fails with a clear error instead of predicting garbage.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple, Protocol, runtime_checkable

import numpy as np

from fim_env.grid import GridSpec
from fim_env.scenes.highway_config import HighwayConfig
from fim_env.scenes.scene import Scene

__all__ = ["Forecast", "RewardMapSource", "TrajectoryPredictor", "check_timing"]


class Forecast(NamedTuple):
    """Predictions of several agents of one scene, in the scene's frame.

    Attributes:
        trajectories: ``[N, K, Tf, 2]`` metres; step ``k`` is ``(k + 1) / frame_rate`` seconds after the current
            step.
        probabilities: ``[N, K]``, each row non-negative and summing to 1.
    """

    trajectories: np.ndarray
    probabilities: np.ndarray


@runtime_checkable
class TrajectoryPredictor(Protocol):
    """Anything that predicts agents of a live scene.

    Attributes:
        name: Short label used in results (``"fim"``, ``"cv"``).
        source: Where it comes from (a checkpoint file, ``"constant velocity"``), named in errors.
        frame_rate: Steps per second the predictor was made for.
        frame_rate_from: How ``frame_rate`` is known (e.g. ``"model.data_preset 'highway'"``), named in errors.
        history_steps: Observed steps it needs, the current one included.
        future_steps: Steps it predicts.
    """

    name: str
    source: str
    frame_rate: float
    frame_rate_from: str
    history_steps: int
    future_steps: int

    def predict(self, scene: Scene, targets: Sequence[int]) -> Forecast:
        """Predict ``targets`` (agent indices of ``scene``) from the scene's history.

        Returns:
            A :class:`Forecast` with ``N = len(targets)`` rows in the order of ``targets``.
        """
        ...


@runtime_checkable
class RewardMapSource(Protocol):
    """Anything that gives an agent's reward map over its target-centric grid.

    Attributes:
        source: Where it comes from, named in errors.
        frame_rate: Steps per second it was made for.
        frame_rate_from: How ``frame_rate`` is known.
        history_steps: Observed steps it needs, the current one included.
        future_steps: Steps of the future it was trained on (part of its timing, checked like a predictor's).
        grid: The grid of the maps (cell ``(i, j)`` as in :mod:`fim_env.grid`).
    """

    source: str
    frame_rate: float
    frame_rate_from: str
    history_steps: int
    future_steps: int
    grid: GridSpec

    def reward_map(self, scene: Scene, target: int) -> np.ndarray:
        """``[H, W]`` reward of agent ``target`` of ``scene`` in its frame at the current step."""
        ...


def check_timing(
    model: TrajectoryPredictor | RewardMapSource,
    *,
    frame_rate: float,
    history_steps: int,
    future_steps: int,
    where: str = "the simulator",
) -> None:
    """Raise unless ``model`` was made for this frame rate, history and future.

    Args:
        model: A predictor or reward-map source.
        frame_rate: Steps per second of the live recording.
        history_steps: History steps the closed loop provides.
        future_steps: Future steps the closed loop scores (or, for a reward source, the horizon it assumes).
        where: What provides these values, for the message.

    Raises:
        ValueError: Naming the model's source (the checkpoint file), the field, the expected and the found value.
    """
    for name, value in (("frame_rate", frame_rate), ("history_steps", history_steps), ("future_steps", future_steps)):
        if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
            raise ValueError(f"{name} must be a positive number, got {value!r}")
    found_rate = float(model.frame_rate)
    if not math.isclose(found_rate, float(frame_rate), rel_tol=1e-6):
        raise ValueError(
            f"{model.source}: field frame_rate (from {model.frame_rate_from}): {where} records at "
            f"{float(frame_rate):g} Hz but the checkpoint was made for {found_rate:g} Hz; use a checkpoint trained "
            "at the simulator's rate or change the recording rate (HighwayConfig.record_hz)"
        )
    for name, expected, found in (
        ("history_steps", int(history_steps), int(model.history_steps)),
        ("future_steps", int(future_steps), int(model.future_steps)),
    ):
        if expected != found:
            raise ValueError(
                f"{model.source}: field {name}: {where} expects {expected} steps "
                f"({expected / float(frame_rate):g} s at {float(frame_rate):g} Hz) but the checkpoint has {found}; "
                "set HighwayConfig.history_seconds / future_seconds to the checkpoint's or use a matching checkpoint"
            )


def check_simulator_predictor(predictor: object, config: HighwayConfig, name: str = "predictor") -> None:
    """Raise unless ``predictor`` is a :class:`TrajectoryPredictor` made for ``config``'s recording.

    Args:
        predictor: The object to check.
        config: The simulator's settings (frame rate, history and future).
        name: How the caller calls the argument, for the message.

    Raises:
        ValueError: If it is not a predictor, or was made for another frame rate, history or future.
    """
    if not isinstance(predictor, TrajectoryPredictor):
        raise ValueError(f"{name}: {type(predictor).__name__} does not implement TrajectoryPredictor")
    check_timing(
        predictor,
        frame_rate=config.record_hz,
        history_steps=config.history_steps,
        future_steps=config.future_steps,
        where=f"the simulator (HighwayConfig of {config.env_id})",
    )
