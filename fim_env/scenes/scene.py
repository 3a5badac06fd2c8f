"""The :class:`Scene` model: every reader and generator returns one.

A scene holds all agents of one recording on a common time axis and the map around them, in metres in one
frame per scene (the source's city/map frame). Arrays are numpy; per-agent arrays are indexed ``[N, ...]`` and
per-step arrays ``[..., T]`` with ``T`` the scene's stored time steps.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from fim_env.errors import FiMDataError
from fim_env.scenes.agent_types import NUM_AGENT_TYPES, AgentType
from fim_env.scenes.checks import (
    MAX_COORDINATE,
    check_kinematics,
    check_points,
    check_sizes,
    check_time_axis,
    describe,
    is_integer,
)


@dataclass(frozen=True)
class LaneSegment:
    """One lane with its centerline polyline and attributes.

    Attributes:
        lane_id: Identifier, unique within the scene's map.
        centerline: ``[P, 2]`` float64 points along the driving direction, ``P >= 2``.
        lane_type: Source lane type, upper case (``"VEHICLE"``, ``"BIKE"``, ``"BUS"``, ``"SURFACE_STREET"``, ...).
        is_intersection: Whether the lane lies inside an intersection.
        left_neighbor: Id of the lane to the left, where the source has it.
        right_neighbor: Id of the lane to the right, where the source has it.
        predecessors: Ids of lanes that lead into this one.
        successors: Ids of lanes this one leads into.
        left_boundary: ``[Pl, 2]`` left boundary polyline, where known.
        right_boundary: ``[Pr, 2]`` right boundary polyline, where known.
    """

    lane_id: str
    centerline: np.ndarray
    lane_type: str = "VEHICLE"
    is_intersection: bool = False
    left_neighbor: str | None = None
    right_neighbor: str | None = None
    predecessors: tuple[str, ...] = ()
    successors: tuple[str, ...] = ()
    left_boundary: np.ndarray | None = None
    right_boundary: np.ndarray | None = None


@dataclass(frozen=True)
class SceneMap:
    """The static map of a scene.

    Attributes:
        lanes: Lane segments with centerlines.
        drivable_areas: Polygons ``[P, 2]`` of drivable area, where the source has them.
        crosswalks: Polygons ``[P, 2]`` of pedestrian crossings, where the source has them.
        road_lines: Painted lines ``[P, 2]`` (for example ScenarioNet road lines), where available.
    """

    lanes: tuple[LaneSegment, ...] = ()
    drivable_areas: tuple[np.ndarray, ...] = ()
    crosswalks: tuple[np.ndarray, ...] = ()
    road_lines: tuple[np.ndarray, ...] = ()

    def lane_by_id(self) -> dict[str, LaneSegment]:
        """A lookup table from lane id to lane."""
        return {lane.lane_id: lane for lane in self.lanes}


@dataclass(frozen=True)
class Scene:
    """All agents of one recording and its map.

    Attributes:
        scenario_id: Identifier of the scenario in its source.
        source: Where it came from, e.g. ``"av2"``, ``"av1"``, ``"scenarionet/nuscenes"``, ``"highway-env/merge-v0"``.
        frame_rate: Steps per second of the stored arrays.
        timestamps: ``[T]`` float64 seconds since the scene's first step.
        current_index: Index of the current (last observed) step; history is ``[: current_index + 1]``.
        track_ids: ``[N]`` str track identifiers.
        agent_types: ``[N]`` int8 :class:`AgentType` values.
        positions: ``[N, T, 2]`` float64 metres; undefined where not ``valid`` (any finite value within the bounds
            of :mod:`.checks`, usually 0).
        headings: ``[N, T]`` float64 radians, counter-clockwise from +x.
        velocities: ``[N, T, 2]`` float64 m/s.
        valid: ``[N, T]`` bool, whether the agent was observed at the step.
        sizes: ``[N, 2]`` float64 (length, width) in metres, NaN where unknown.
        focal_index: Index of the focal agent (the one the source asks to predict).
        target_indices: ``[K]`` int64 indices of all agents to predict (the focal one first).
        map: The static map.
        ego_index: Index of the recording vehicle, where there is one.
        city: City or map name, where known.
        source_file: The file the scene was read from, for error messages.
        metadata: Free-form extra information from the source.
    """

    scenario_id: str
    source: str
    frame_rate: float
    timestamps: np.ndarray
    current_index: int
    track_ids: np.ndarray
    agent_types: np.ndarray
    positions: np.ndarray
    headings: np.ndarray
    velocities: np.ndarray
    valid: np.ndarray
    sizes: np.ndarray
    focal_index: int
    target_indices: np.ndarray
    map: SceneMap = field(default_factory=SceneMap)
    ego_index: int | None = None
    city: str | None = None
    source_file: str | None = None
    metadata: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.validate()

    # ------------------------------------------------------------------ derived sizes
    @property
    def num_agents(self) -> int:
        """``N``, the number of agents."""
        return int(self.positions.shape[0])

    @property
    def num_steps(self) -> int:
        """``T``, the number of stored time steps."""
        return int(self.positions.shape[1])

    @property
    def history_steps(self) -> int:
        """Observed steps including the current one."""
        return self.current_index + 1

    @property
    def future_steps(self) -> int:
        """Steps after the current one."""
        return self.num_steps - self.current_index - 1

    @property
    def focal_track_id(self) -> str:
        """Track id of the focal agent."""
        return str(self.track_ids[self.focal_index])

    def agent_index(self, track_id: str) -> int:
        """Index of the agent with ``track_id``.

        Raises:
            FiMDataError: If no agent has that id.
        """
        hits = np.flatnonzero(self.track_ids == str(track_id))
        if hits.size == 0:
            raise FiMDataError(self._where, "track_ids", f"an agent with track id {track_id!r}")
        return int(hits[0])

    # ------------------------------------------------------------------ transformations
    def window(self, start: int, stop: int, current_index: int) -> Scene:
        """The scene restricted to steps ``[start, stop)`` with a new current step.

        Args:
            start: First step kept.
            stop: One past the last step kept.
            current_index: The current step, as an index into the kept steps.
        """
        if not 0 <= start < stop <= self.num_steps:
            raise ValueError(f"window [{start}, {stop}) must lie inside [0, {self.num_steps})")
        ts = self.timestamps[start:stop]
        return replace(
            self,
            timestamps=ts - ts[0],
            current_index=int(current_index),
            positions=self.positions[:, start:stop],
            headings=self.headings[:, start:stop],
            velocities=self.velocities[:, start:stop],
            valid=self.valid[:, start:stop],
            metadata={**self.metadata, "window": (int(start), int(stop))},
        )

    def subsample(self, stride: int, *, offset: int = 0) -> Scene:
        """Every ``stride``-th step starting at ``offset`` (the current step must be among them).

        Raises:
            ValueError: If the current step is not kept.
        """
        if stride < 1 or not 0 <= offset < stride:
            raise ValueError(f"stride must be >= 1 and 0 <= offset < stride, got {stride}, {offset}")
        if (self.current_index - offset) % stride:
            raise ValueError(f"current step {self.current_index} is not kept by stride {stride}, offset {offset}")
        keep = slice(offset, None, stride)
        ts = self.timestamps[keep]
        return replace(
            self,
            frame_rate=self.frame_rate / stride,
            timestamps=ts - ts[0],
            current_index=(self.current_index - offset) // stride,
            positions=self.positions[:, keep],
            headings=self.headings[:, keep],
            velocities=self.velocities[:, keep],
            valid=self.valid[:, keep],
        )

    def mirrored(self) -> Scene:
        """The scene reflected in the x axis (``y -> -y``): the same traffic on the other side of the road.

        Right-hand traffic becomes left-hand traffic (as in the UK, Japan or Singapore) and back: positions,
        velocities, map polylines and polygons change the sign of ``y``, headings change sign, and each lane's left
        and right neighbours and boundaries swap. The scenario id gains the suffix ``-mirrored`` (a mirrored
        scene mirrored again gets its own id back) and ``metadata["mirrored"]`` says which side it is.
        """
        flip = np.array([1.0, -1.0])

        def reflect(points: np.ndarray | None) -> np.ndarray | None:
            return None if points is None else np.asarray(points, dtype=np.float64) * flip

        lanes = tuple(
            replace(
                lane,
                centerline=reflect(lane.centerline),
                left_neighbor=lane.right_neighbor,
                right_neighbor=lane.left_neighbor,
                left_boundary=reflect(lane.right_boundary),
                right_boundary=reflect(lane.left_boundary),
            )
            for lane in self.map.lanes
        )
        scene_map = SceneMap(
            lanes=lanes,
            drivable_areas=tuple(reflect(a) for a in self.map.drivable_areas),
            crosswalks=tuple(reflect(a) for a in self.map.crosswalks),
            road_lines=tuple(reflect(a) for a in self.map.road_lines),
        )
        suffix = "-mirrored"
        was = bool(self.metadata.get("mirrored", False))
        sid = self.scenario_id + suffix
        if was and self.scenario_id.endswith(suffix):
            sid = self.scenario_id[: -len(suffix)]
        return replace(
            self,
            scenario_id=sid,
            positions=self.positions * flip,
            headings=-self.headings,
            velocities=self.velocities * flip,
            map=scene_map,
            metadata={**self.metadata, "mirrored": not was},
        )

    def with_focal(self, focal_index: int) -> Scene:
        """The same scene with another focal agent (moved to the front of ``target_indices``)."""
        rest = [int(i) for i in self.target_indices if int(i) != focal_index]
        return replace(self, focal_index=int(focal_index), target_indices=np.asarray([focal_index, *rest], np.int64))

    # ------------------------------------------------------------------ checks
    @property
    def _where(self) -> str:
        return self.source_file or f"scene {self.scenario_id}"

    def validate(self) -> None:
        """Check shapes, dtypes and values, the latter against the physical bounds of :mod:`.checks`.

        Raises:
            FiMDataError: Naming the field and what was expected.
        """
        where = self._where
        pos = self.positions
        if not isinstance(pos, np.ndarray) or pos.ndim != 3 or pos.shape[2] != 2:
            raise FiMDataError(where, "positions", "an array of shape [N, T, 2]", _shape(pos))
        n, t, _ = pos.shape
        if n == 0 or t == 0:
            raise FiMDataError(where, "positions", "at least one agent and one time step", _shape(pos))
        expect = {
            "timestamps": (t,),
            "track_ids": (n,),
            "agent_types": (n,),
            "headings": (n, t),
            "velocities": (n, t, 2),
            "valid": (n, t),
            "sizes": (n, 2),
        }
        for name, shape in expect.items():
            value = getattr(self, name)
            if not isinstance(value, np.ndarray) or value.shape != shape:
                raise FiMDataError(where, name, f"an array of shape {list(shape)}", _shape(value))
        if self.valid.dtype != np.bool_:
            raise FiMDataError(where, "valid", "dtype bool", str(self.valid.dtype))
        if self.track_ids.dtype.kind != "U":
            raise FiMDataError(where, "track_ids", "an array of strings", f"dtype {self.track_ids.dtype}")
        for name in ("timestamps", "positions", "headings", "velocities", "sizes"):
            if getattr(self, name).dtype.kind not in "iuf":
                raise FiMDataError(where, name, "a numeric array", f"dtype {getattr(self, name).dtype}")
        for name in ("agent_types", "target_indices"):
            if getattr(self, name).dtype.kind not in "iu":
                raise FiMDataError(where, name, "an integer array", f"dtype {getattr(self, name).dtype}")
        if self.agent_types.size and (self.agent_types.min() < 0 or self.agent_types.max() >= NUM_AGENT_TYPES):
            raise FiMDataError(where, "agent_types", f"AgentType values in [0, {NUM_AGENT_TYPES})")
        check_kinematics(where, self.track_ids, self.valid, self.positions, self.headings, self.velocities)
        check_sizes(where, self.track_ids, self.sizes)
        for name in ("current_index", "focal_index"):
            if not is_integer(getattr(self, name)):
                raise FiMDataError(where, name, "an integer index", describe(getattr(self, name)))
        if not 0 <= self.current_index < t:
            raise FiMDataError(where, "current_index", f"an index in [0, {t})", str(self.current_index))
        check_time_axis(where, self.timestamps, self.frame_rate)
        if t > 1 and not np.all(np.diff(self.timestamps) > 0):
            raise FiMDataError(where, "timestamps", "strictly increasing times")
        if not 0 <= self.focal_index < n:
            raise FiMDataError(where, "focal_index", f"an agent index in [0, {n})", str(self.focal_index))
        tgt = self.target_indices
        if tgt.ndim != 1 or tgt.size == 0 or tgt[0] != self.focal_index or tgt.min() < 0 or tgt.max() >= n:
            raise FiMDataError(where, "target_indices", "agent indices with the focal agent first", str(tgt))
        if self.ego_index is not None and (not is_integer(self.ego_index) or not 0 <= self.ego_index < n):
            raise FiMDataError(where, "ego_index", f"an agent index in [0, {n}) or None", describe(self.ego_index))
        self._validate_map(where)

    def _validate_map(self, where: str) -> None:
        """Check every map polyline and polygon: numeric ``[P, 2]`` arrays of finite, bounded coordinates."""
        arrays = []
        for lane in self.map.lanes:
            c = lane.centerline
            if not isinstance(c, np.ndarray) or c.ndim != 2 or c.shape[0] < 2 or c.shape[1] != 2:
                raise FiMDataError(
                    where, f"lane {lane.lane_id}.centerline", "finite points of shape [P>=2, 2]", _shape(c)
                )
            arrays.append(c)
            for side in (lane.left_boundary, lane.right_boundary):
                if side is not None:
                    arrays.append(side)
        for group in ("drivable_areas", "crosswalks", "road_lines"):
            arrays.extend(getattr(self.map, group))
        if not arrays:
            return
        try:  # all at once in the usual case (a scene is validated again by every window and subsample)
            points = np.concatenate(arrays)
            fine = points.ndim == 2 and points.shape[1] == 2 and points.dtype.kind in "iuf"
            fine = fine and all(type(a) is np.ndarray for a in arrays)
            fine = fine and bool((np.abs(points) <= MAX_COORDINATE).all())
        except (ValueError, TypeError):
            fine = False
        if not fine:
            self._validate_map_arrays(where)

    def _validate_map_arrays(self, where: str) -> None:
        """Check the map arrays one by one, naming the first bad one."""
        named = []
        for lane in self.map.lanes:
            for side in ("centerline", "left_boundary", "right_boundary"):
                if getattr(lane, side) is not None:
                    named.append((f"lane {lane.lane_id}.{side}", getattr(lane, side)))
        for group in ("drivable_areas", "crosswalks", "road_lines"):
            named.extend((f"map.{group}[{k}]", poly) for k, poly in enumerate(getattr(self.map, group)))
        for name, points in named:
            check_points(where, name, points, min_points=0)

    def require_target_present(self, index: int) -> None:
        """Raise unless agent ``index`` is observed at the current step.

        Raises:
            FiMDataError: If it is not.
        """
        if not self.valid[index, self.current_index]:
            raise FiMDataError(
                self._where,
                "valid",
                f"target track {self.track_ids[index]} observed at the current step {self.current_index}",
            )

    def require_lanes(self) -> None:
        """Raise if the map has no lanes.

        Raises:
            FiMDataError: If it has none.
        """
        if not self.map.lanes:
            raise FiMDataError(self._where, "map.lanes", "at least one lane centerline", "none")


def _shape(value: object) -> str:
    shape = getattr(value, "shape", None)
    return f"shape {list(shape)}" if shape is not None else type(value).__name__


def agent_type_array(types: list[AgentType] | np.ndarray) -> np.ndarray:
    """``[N]`` int8 array from a list of :class:`AgentType`."""
    return np.asarray([int(t) for t in types], dtype=np.int8)
