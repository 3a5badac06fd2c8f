"""A predictor that replays what the vehicles did in a recorded run: the oracle of the traffic study.

Given the *true* future of the all-IDM run with the same seed, the tracking controller of
:mod:`fim_env.closed_loop.vehicle` should reproduce that run; the traffic study runs it beside the model so that
failures of the prediction-driven vehicles can be told apart from failures of the controller. Track indices are
those of the recording, which agree between runs of the same seed for every vehicle present at the start.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from fim_env.closed_loop.protocol import Forecast
from fim_env.closed_loop.simulation import LiveSimulation
from fim_env.scenes.highway_config import HighwayConfig
from fim_env.scenes.scene import Scene

__all__ = ["ReplayPredictor"]


class ReplayPredictor:
    """Predicts each vehicle's recorded future (one mode, probability 1).

    Once a vehicle has left the recording (crashed, off the road or off the map in the recorded run) it is
    predicted to hold its last recorded position.

    Args:
        positions: ``[N, T, 2]`` recorded stored-frame positions by track and record step.
        valid: ``[N, T]`` where they were recorded.
        frame_rate: Steps per second.
        history_steps: As the predictor it stands in for.
        future_steps: As the predictor it stands in for.
    """

    name = "replay"
    source = "a replay of the recorded all-IDM run"
    frame_rate_from = "the recording"

    def __init__(
        self, positions: np.ndarray, valid: np.ndarray, *, frame_rate: float, history_steps: int, future_steps: int
    ) -> None:
        if positions.ndim != 3 or positions.shape[-1] != 2 or valid.shape != positions.shape[:2]:
            raise ValueError(f"positions [N, T, 2] and valid [N, T] expected, got {positions.shape}, {valid.shape}")
        self.positions, self.valid = positions, valid
        self.frame_rate = float(frame_rate)
        self.history_steps, self.future_steps = int(history_steps), int(future_steps)

    @classmethod
    def record(cls, config: HighwayConfig, *, seed: int, episode: int = 0) -> ReplayPredictor:
        """Run the all-IDM episode of ``(seed, episode)`` (plus one future horizon) and keep its recording."""
        with LiveSimulation(config, seed=seed, episode=episode, extra_steps=config.future_steps) as sim:
            while sim.step < sim.last_step + config.future_steps:
                sim.advance()
            tracks = np.arange(sim.recorder.num_tracks)
            positions = sim.recorder.positions(tracks, slice(None)).copy()
            valid = sim.recorder.valid(tracks, slice(None)).copy()
        return cls(
            positions,
            valid,
            frame_rate=config.record_hz,
            history_steps=config.history_steps,
            future_steps=config.future_steps,
        )

    def predict(self, scene: Scene, targets: Sequence[int]) -> Forecast:
        """The recorded future of each target after the scene's current record step."""
        t = int(scene.metadata["record_step"])
        rows = []
        for i in targets:
            k = int(scene.track_ids[i])
            steps = slice(t + 1, t + 1 + self.future_steps)
            fut = self.positions[k, steps].copy()  # [Tf, 2]
            ok = self.valid[k, steps]
            if len(fut) < self.future_steps:
                raise ValueError(f"targets: the recording ends before step {t} + {self.future_steps}")
            if ok.any():
                last = int(np.flatnonzero(ok)[-1])
                fut[last + 1 :] = fut[last]  # a vehicle that left the recording holds its last position
            else:  # it left the recording (crashed, exited) before now: hold where it was last seen
                seen = np.flatnonzero(self.valid[k, : t + 1])
                if seen.size == 0:
                    raise ValueError(f"targets: track {k} is not in the recording up to step {t}")
                fut[:] = self.positions[k, int(seen[-1])]
            rows.append(fut[None])  # [1, Tf, 2]
        return Forecast(np.stack(rows), np.ones((len(rows), 1)))
