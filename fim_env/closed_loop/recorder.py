"""Live recording of a highway-env road at a fixed rate, and the current scene as a :class:`Scene`.

This reuses the generator's conversion (:mod:`fim_env.scenes.highway`): the same per-track recording (position,
body heading, velocity along the direction of motion with highway-env's slip angle, size, lane), the same lane
network (:func:`~fim_env.scenes.highway_map.extract_lane_network`) cropped around the agents, and the same
``mirror_y`` convention. Unlike the generator it builds a scene at the *current* step from the last
``history_steps`` steps only, so a predictor given that scene cannot see the future.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from fim_env.geometry import wrap_angle
from fim_env.scenes.agent_types import AgentType
from fim_env.scenes.highway import _lane_indices, _Recording
from fim_env.scenes.highway_map import crop_lanes, extract_lane_network
from fim_env.scenes.scene import Scene, SceneMap

__all__ = ["LiveRecorder"]


class LiveRecorder:
    """Records every vehicle (and static obstacle) of a highway-env road, one call per record step.

    Args:
        road: The env's ``road`` (its lane network is read once, here).
        capacity_steps: Most record steps this recorder will hold.
        record_hz: Record steps per second.
        mirror_y: Store ``y -> -y`` (see :class:`~fim_env.scenes.HighwayConfig`).
        lane_spacing: Lane polyline point spacing [m].
        map_margin: Lanes are cropped to the box around the scene's agents plus this margin [m].
        source: ``Scene.source`` of the scenes made here.
        scenario_id: Prefix of their ``scenario_id``.
    """

    def __init__(
        self,
        road: Any,
        capacity_steps: int,
        *,
        record_hz: float,
        mirror_y: bool = True,
        lane_spacing: float = 2.0,
        map_margin: float = 30.0,
        source: str = "highway-env/live",
        scenario_id: str = "live",
    ) -> None:
        if capacity_steps < 1:
            raise ValueError(f"capacity_steps must be >= 1, got {capacity_steps}")
        if not record_hz > 0:
            raise ValueError(f"record_hz must be positive, got {record_hz}")
        self.record_hz = float(record_hz)
        self.mirror_y = bool(mirror_y)
        self.map_margin = float(map_margin)
        self.source = source
        self.scenario_id = scenario_id
        self.network = extract_lane_network(road.network, spacing=lane_spacing, mirror_y=mirror_y)
        codes = {(a, b, i): n for n, (a, b, i) in enumerate(_lane_indices(road.network))}
        self._rec = _Recording(int(capacity_steps), codes, mirror_y)
        self._aliases: list[Any] = []  # keeps replacement vehicles alive so that their id() stays unique
        self.step = -1
        """The last recorded step (-1 before the first :meth:`record`)."""

    @property
    def capacity(self) -> int:
        """Most record steps this recorder holds."""
        return self._rec.steps

    @property
    def num_tracks(self) -> int:
        """Tracks seen so far."""
        return len(self._rec.objects)

    # ------------------------------------------------------------------ recording
    def record(self, road: Any) -> int:
        """Record every vehicle and obstacle now on ``road`` as the next step; returns that step.

        Raises:
            RuntimeError: If the recorder is full.
        """
        from highway_env.vehicle.objects import Obstacle

        t = self.step + 1
        if t >= self._rec.steps:
            raise RuntimeError(f"the recorder holds {self._rec.steps} steps and is full")
        for vehicle in road.vehicles:
            self._rec.record(t, vehicle, AgentType.VEHICLE)
        for obj in road.objects:
            if isinstance(obj, Obstacle):
                self._rec.record(t, obj, AgentType.STATIC)
        self.step = t
        return t

    def alias(self, new: Any, old: Any) -> None:
        """Record ``new`` under ``old``'s track from now on (a vehicle replaced by another object).

        Raises:
            ValueError: If ``old`` was never recorded.
        """
        k = self._rec.index.get(id(old))
        if k is None:
            raise ValueError("old: the vehicle to replace was never recorded")
        self._rec.index[id(new)] = k
        self._aliases.append(new)

    def track_of(self, obj: Any) -> int | None:
        """The track index of a recorded object, or None."""
        return self._rec.index.get(id(obj))

    # ------------------------------------------------------------------ reading
    def valid(self, tracks: Sequence[int] | np.ndarray, steps: slice | np.ndarray) -> np.ndarray:
        """``[len(tracks), S]`` whether each track was recorded at each of ``steps``."""
        return self._rec.valid[np.asarray(tracks, dtype=np.int64)][:, steps]

    def positions(self, tracks: Sequence[int] | np.ndarray, steps: slice | np.ndarray) -> np.ndarray:
        """``[len(tracks), S, 2]`` stored-frame positions (undefined where not valid)."""
        return self._rec.positions[np.asarray(tracks, dtype=np.int64)][:, steps]

    def headings(self, tracks: Sequence[int] | np.ndarray, steps: slice | np.ndarray) -> np.ndarray:
        """``[len(tracks), S]`` stored-frame body headings (undefined where not valid)."""
        return self._rec.headings[np.asarray(tracks, dtype=np.int64)][:, steps]

    def full_history(self, history_steps: int) -> np.ndarray:
        """Vehicle tracks recorded at every one of the last ``history_steps`` steps (``[M]`` int64)."""
        start = self.step - history_steps + 1
        if start < 0:
            return np.zeros(0, dtype=np.int64)
        n = self.num_tracks
        ok = self._rec.valid[:n, start : self.step + 1].all(axis=1)
        ok &= np.asarray(self._rec.types, dtype=np.int8) == int(AgentType.VEHICLE)
        return np.flatnonzero(ok)

    def scene(
        self, history_steps: int, targets: Sequence[int] = (), *, ego: Any | None = None
    ) -> tuple[Scene, np.ndarray]:
        """The scene of the last ``history_steps`` recorded steps, the latest as current step (no future).

        Args:
            history_steps: Steps kept, the current one included.
            targets: Track indices to predict (each recorded at the current step); the first is the focal one.
            ego: The ego vehicle object, marked as ``ego_index`` when recorded.

        Returns:
            ``(scene, tracks)``: the scene and the ``[N]`` track index of each of its agents.

        Raises:
            ValueError: If fewer than ``history_steps`` steps are recorded, or a target is not present now.
        """
        t = self.step
        start = t - history_steps + 1
        if history_steps < 1 or start < 0:
            raise ValueError(f"history_steps: {history_steps} steps asked for but only {t + 1} are recorded")
        rec = self._rec
        n = len(rec.objects)
        vw = rec.valid[:n, start : t + 1]
        tracks = np.flatnonzero(vw.any(axis=1))
        where = {int(k): i for i, k in enumerate(tracks)}
        missing = [int(k) for k in targets if int(k) not in where or not vw[int(k), -1]]
        if missing:
            raise ValueError(f"targets: tracks {missing} are not recorded at the current step {t}")
        target_idx = np.asarray([where[int(k)] for k in targets], dtype=np.int64)
        mask = vw[tracks]
        pos = rec.positions[tracks, start : t + 1]
        pts = pos[mask]
        low, high = pts.min(axis=0) - self.map_margin, pts.max(axis=0) + self.map_margin
        ego_track = None if ego is None else rec.index.get(id(ego))
        ego_index = where.get(int(ego_track)) if ego_track is not None else None
        if len(target_idx) == 0:  # a scene needs a focal agent; any agent present now will do
            target_idx = np.asarray([int(np.flatnonzero(mask[:, -1])[0])], dtype=np.int64)
        types = np.asarray(rec.types, dtype=np.int8)[tracks]
        scene = Scene(
            scenario_id=f"{self.scenario_id}-t{t}",
            source=self.source,
            frame_rate=self.record_hz,
            timestamps=np.arange(history_steps, dtype=np.float64) / self.record_hz,
            current_index=history_steps - 1,
            track_ids=np.asarray([str(k) for k in tracks]),
            agent_types=types,
            positions=np.where(mask[..., None], pos, 0.0),
            headings=np.where(mask, wrap_angle(rec.headings[tracks, start : t + 1]), 0.0),
            velocities=np.where(mask[..., None], rec.velocities[tracks, start : t + 1], 0.0),
            valid=mask.copy(),
            sizes=np.asarray([rec.sizes[k] for k in tracks], dtype=np.float64),
            focal_index=int(target_idx[0]),
            target_indices=target_idx,
            map=SceneMap(lanes=crop_lanes(self.network, low, high)),
            ego_index=ego_index,
            metadata={"record_step": int(t), "lane_index": rec.lanes[tracks, start : t + 1].copy()},
        )
        return scene, tracks
