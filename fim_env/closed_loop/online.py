"""Part 1 of the closed-loop study: predict live, score when the future has happened.

An episode runs as :class:`~fim_env.closed_loop.simulation.LiveSimulation` runs it. Every ``every_seconds`` (once
``history_steps`` are recorded) every vehicle within ``radius`` of the ego vehicle whose whole history is
recorded is predicted by every predictor, from a scene that holds the history only. Each prediction waits in a
queue; at the step when its last future step has been simulated it is paired with what the vehicle actually did
(:class:`PredictionRecord`). Predictions whose vehicle left the simulation before that (a crash, the road's end,
an intersection exit) are counted as dropped; those whose future reaches past the episode's end are not made.
All predictors see the same scenes at the same moments, so their records pair up one to one.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from fim_env.closed_loop.protocol import TrajectoryPredictor, check_simulator_predictor
from fim_env.closed_loop.simulation import LiveSimulation
from fim_env.scenes.highway_config import HighwayConfig

__all__ = ["OnlineConfig", "OnlineEpisode", "PredictionRecord", "run_online_prediction"]


@dataclass(frozen=True)
class OnlineConfig:
    """How often and whom to predict.

    Attributes:
        every_seconds: Seconds between two prediction moments.
        radius: Metres; vehicles farther than this from the ego vehicle at the moment are not predicted.
        max_targets: Most vehicles predicted per moment (nearest to the ego first).
    """

    every_seconds: float = 1.0
    radius: float = 50.0
    max_targets: int = 16

    def __post_init__(self) -> None:
        if not (math.isfinite(self.every_seconds) and self.every_seconds > 0):
            raise ValueError(f"OnlineConfig.every_seconds must be positive, got {self.every_seconds!r}")
        if not (math.isfinite(self.radius) and self.radius > 0):
            raise ValueError(f"OnlineConfig.radius must be positive, got {self.radius!r}")
        if self.max_targets < 1:
            raise ValueError(f"OnlineConfig.max_targets must be >= 1, got {self.max_targets!r}")


class PredictionRecord(NamedTuple):
    """One prediction, resolved once its future happened.

    Attributes:
        env_id: The scenario type.
        seed: Base seed of the episode.
        episode: Episode number.
        predictor: The predictor's ``name``.
        track: Recorder track index of the predicted vehicle.
        made_step: Record step at which it was predicted (the scene's current step).
        scored_step: Record step at which it was paired with the truth (``made_step + future_steps``).
        trajectories: ``[K, Tf, 2]`` stored-frame metres.
        probabilities: ``[K]``.
        truth: ``[Tf, 2]`` what the vehicle did at steps ``made_step + 1 ... made_step + Tf``.
    """

    env_id: str
    seed: int
    episode: int
    predictor: str
    track: int
    made_step: int
    scored_step: int
    trajectories: np.ndarray
    probabilities: np.ndarray
    truth: np.ndarray


class OnlineEpisode(NamedTuple):
    """The outcome of one online-prediction episode.

    Attributes:
        records: Resolved predictions, in the order they were resolved (then by predictor name).
        moments: Prediction moments.
        dropped: Predictions (per predictor) whose vehicle left the simulation before their future completed.
        steps: Record steps simulated.
    """

    records: list[PredictionRecord]
    moments: int
    dropped: int
    steps: int


def _check_predictors(predictors: Mapping[str, TrajectoryPredictor], config: HighwayConfig) -> None:
    if not predictors:
        raise ValueError("predictors: give at least one predictor")
    for name, predictor in predictors.items():
        check_simulator_predictor(predictor, config, f"predictors[{name!r}]")


def run_online_prediction(
    config: HighwayConfig,
    predictors: Mapping[str, TrajectoryPredictor],
    *,
    seed: int,
    episode: int = 0,
    online: OnlineConfig | None = None,
) -> OnlineEpisode:
    """Run one episode, predicting live and scoring each prediction when its future has happened.

    Args:
        config: The simulation (``history_seconds`` / ``future_seconds`` / ``record_hz`` must match every predictor).
        predictors: ``{name: predictor}``; all are asked at the same moments about the same vehicles.
        seed: Base seed.
        episode: Episode number.
        online: Moments and radius (default :class:`OnlineConfig`).

    Returns:
        The :class:`OnlineEpisode`.

    Raises:
        ValueError: For a predictor made for another frame rate or horizon (naming its checkpoint, the field, the
            expected and found values), or bad arguments.
    """
    online = OnlineConfig() if online is None else online
    _check_predictors(predictors, config)
    hist, fut = config.history_steps, config.future_steps
    every = max(1, int(round(online.every_seconds * config.record_hz)))
    records: list[PredictionRecord] = []
    pending: dict[int, list[tuple[str, int, np.ndarray, np.ndarray]]] = {}  # scored_step -> waiting predictions
    moments = dropped = 0
    with LiveSimulation(config, seed=seed, episode=episode) as sim:
        rec = sim.recorder
        while True:
            t = sim.step
            for name, track, traj, prob in pending.pop(t, []):
                steps = slice(t - fut + 1, t + 1)
                if not rec.valid([track], steps).all():
                    dropped += 1
                    continue
                truth = rec.positions([track], steps)[0]
                records.append(
                    PredictionRecord(config.env_id, sim.seed, sim.episode, name, track, t - fut, t, traj, prob, truth)
                )
            due = t >= hist - 1 and (t - (hist - 1)) % every == 0 and t + fut <= sim.last_step
            ego = sim.ego
            if due and ego is not None:
                targets = _targets(sim, ego, hist, online)
                if len(targets):
                    moments += 1
                    scene, tracks = rec.scene(hist, targets, ego=ego)
                    index = {int(k): i for i, k in enumerate(tracks)}
                    agents = [index[int(k)] for k in targets]
                    for name in sorted(predictors):
                        forecast = predictors[name].predict(scene, agents)
                        for row, track in enumerate(targets):
                            entry = (name, int(track), forecast.trajectories[row], forecast.probabilities[row])
                            pending.setdefault(t + fut, []).append(entry)
            if t >= sim.last_step:
                break
            sim.advance()
    return OnlineEpisode(records, moments, dropped, sim.step + 1)


def _targets(sim: LiveSimulation, ego: object, hist: int, online: OnlineConfig) -> list[int]:
    """Tracks with a full history within the radius of the ego now, nearest first."""
    rec = sim.recorder
    ego_track = rec.track_of(ego)
    tracks = rec.full_history(hist)
    if ego_track is None or len(tracks) == 0:
        return []
    now = slice(rec.step, rec.step + 1)
    here = rec.positions([ego_track], now)[0, 0]
    dist = np.linalg.norm(rec.positions(tracks, now)[:, 0] - here, axis=-1)
    order = np.argsort(dist, kind="stable")
    return [int(tracks[i]) for i in order if dist[i] <= online.radius][: online.max_targets]
