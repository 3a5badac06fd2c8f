"""Waymo Open Motion Dataset reader: scenario TFRecords -> one :class:`Scene` per ``Scenario`` record.

The files users download (``uncompressed/scenario/<split>/<split>.tfrecord-00000-of-01000``) are TFRecords of
serialised ``waymo.open_dataset.Scenario`` protos. They are read with :mod:`fim_env.scenes.tfrecord` (framing and
CRC-32C checks) and decoded with the ``protobuf`` package against the schema in
:mod:`fim_env.scenes.womd_schema`: neither TensorFlow nor the Waymo package is needed.

A scenario is 9.1 s at 10 Hz: 91 steps, ``current_time_index`` 10 (1.1 s of history including the current
step, 8 s of future); every track has one state per step with its own ``valid`` flag.
"""

from __future__ import annotations

from collections.abc import Iterator
from os import PathLike
from typing import Any

import numpy as np
from google.protobuf.message import DecodeError

from fim_env.errors import FiMDataError
from fim_env.scenes.agent_types import AgentType
from fim_env.scenes.checks import check_scene_size
from fim_env.scenes.frame_rate import nominal_frame_rate
from fim_env.scenes.scene import LaneSegment, Scene, SceneMap
from fim_env.scenes.tfrecord import iter_tfrecord
from fim_env.scenes.womd_schema import (
    DIFFICULTY_NAMES,
    LANE_TYPE_NAMES,
    OBJECT_TYPE_NAMES,
    ROAD_EDGE_TYPE_NAMES,
    ROAD_LINE_TYPE_NAMES,
    SIGNAL_STATE_NAMES,
    Scenario,
)

__all__ = ["WOMD_OBJECT_TYPES", "iter_womd", "load_womd", "parse_womd_scenario"]

WOMD_OBJECT_TYPES: dict[str, AgentType] = {
    "VEHICLE": AgentType.VEHICLE,
    "PEDESTRIAN": AgentType.PEDESTRIAN,
    "CYCLIST": AgentType.CYCLIST,
    "OTHER": AgentType.UNKNOWN,
    "UNSET": AgentType.UNKNOWN,
}
"""``Track.ObjectType`` names and the :class:`AgentType` each maps to."""

WOMD_FRAME_RATE = 10.0
"""Steps per second of the dataset, used when a scenario has a single step."""

_LANE_TYPES = {"SURFACE_STREET": "VEHICLE", "FREEWAY": "VEHICLE", "BIKE_LANE": "BIKE"}  # as the ScenarioNet reader
# ObjectState fields in the order of the per-step rows built below.
_STATE_FIELDS = ("center_x", "center_y", "heading", "velocity_x", "velocity_y", "length", "width")


def load_womd(path: str | PathLike[str]) -> list[Scene]:
    """Read every scenario of a Waymo Open Motion scenario TFRecord.

    Args:
        path: The TFRecord file (any name: Waymo's are ``*.tfrecord-NNNNN-of-NNNNN``).

    Returns:
        One scene per record, in file order (see :func:`parse_womd_scenario`).

    Raises:
        FiMDataError: For an unreadable, truncated or damaged file (bad CRC), a record that is not a
            ``Scenario`` or lacks a required field, or an empty file.

    """
    scenes = list(iter_womd(path))
    if not scenes:
        raise FiMDataError(path, "records", "at least one Scenario record", "an empty file")
    return scenes


def iter_womd(path: str | PathLike[str]) -> Iterator[Scene]:
    """Yield the scenes of a Waymo Open Motion TFRecord one at a time (a 500-scenario shard need not fit in memory).

    Raises:
        FiMDataError: As :func:`load_womd`, when the bad record is reached (an empty file yields nothing).
    """
    for index, data in enumerate(iter_tfrecord(path)):
        yield parse_womd_scenario(data, source_file=str(path), record=index)


def parse_womd_scenario(data: bytes, *, source_file: str | None = None, record: int = 0) -> Scene:
    """Decode one serialised ``Scenario`` into a :class:`Scene`.

    Tracks: all of them, in file order, ids as strings; ``VEHICLE``/``PEDESTRIAN``/``CYCLIST`` map to their
    :class:`AgentType`, ``OTHER``/``UNSET`` to ``UNKNOWN``. Positions are ``center_x/y``, headings ``heading``,
    velocities ``velocity_x/y`` and ``valid`` the per-state flag; values at invalid steps are set to 0. Sizes
    are (length, width) at the first valid step (NaN where not positive). ``timestamps`` are
    ``timestamps_seconds`` relative to the first; ``frame_rate`` their rate snapped to whole Hz (10).

    Current step, targets and ego: ``current_index = current_time_index``; ``target_indices`` the
    ``tracks_to_predict`` (the scored agents of the challenge) in file order, the first being the focal agent;
    a scenario without ``tracks_to_predict`` has the ego (``sdc_track_index``) as its single target.
    ``ego_index = sdc_track_index``.

    Map: each lane's polyline (x, y) is a :class:`LaneSegment` centerline with ``entry_lanes`` as predecessors,
    ``exit_lanes`` as successors and the first left/right neighbour; lane types ``SURFACE_STREET``/``FREEWAY``
    become ``"VEHICLE"``, ``BIKE_LANE`` ``"BIKE"``, ``UNDEFINED`` stays. Lanes with fewer than two points are
    dropped (``metadata["dropped_lanes"]``). Road lines and road edges become ``road_lines``, crosswalks
    ``crosswalks``, driveways ``drivable_areas``.

    ``metadata``: ``dataset``, ``record`` (index in the file), ``difficulty`` (per target), ``objects_of_interest``
    (track ids), ``traffic_lights`` (lane id -> per-step signal state name, None where not reported),
    ``stop_signs`` (position and controlled lane ids), ``speed_bumps`` (count), ``interpolating_lanes``,
    ``road_line_types`` (per road line: the Waymo line or edge type) and ``dropped_lanes``.

    Args:
        data: The serialised proto (one TFRecord record).
        source_file: The file it came from, for error messages and ``Scene.source_file``.
        record: Its index in the file, for error messages.

    Raises:
        FiMDataError: Naming the file, the record and the field: undecodable bytes, a missing
            ``scenario_id``/``timestamps_seconds``/``current_time_index``, tracks whose state count differs
            from the timestamps, duplicate track ids, unknown enum values, indices out of range, or non-finite
            values at valid steps or in map polylines.

    """
    where = source_file or "<womd record>"
    msg = Scenario()
    try:
        msg.ParseFromString(data)
    except DecodeError as exc:
        raise FiMDataError(where, f"record {record}", "a serialised waymo.open_dataset.Scenario", str(exc)) from exc
    if not msg.HasField("scenario_id") or not msg.scenario_id:
        raise FiMDataError(where, f"record {record}.scenario_id", "a non-empty scenario id", "missing")
    pre = f"record {record} ({msg.scenario_id})."

    ts = np.asarray(msg.timestamps_seconds, dtype=np.float64)
    t = ts.size
    if t == 0:
        raise FiMDataError(where, pre + "timestamps_seconds", "one timestamp per step", "none")
    if not np.isfinite(ts).all() or (t > 1 and not np.all(np.diff(ts) > 0)):
        raise FiMDataError(where, pre + "timestamps_seconds", "finite, strictly increasing seconds")
    frame_rate = nominal_frame_rate(ts) if t > 1 else WOMD_FRAME_RATE
    if not msg.HasField("current_time_index"):
        raise FiMDataError(where, pre + "current_time_index", f"the current step, in [0, {t})", "missing")
    current = int(msg.current_time_index)
    if not 0 <= current < t:
        raise FiMDataError(where, pre + "current_time_index", f"a step in [0, {t})", str(current))

    ids, types, pos, head, vel, valid, sizes = _tracks(msg, t, where, pre)
    n = len(ids)
    ego = None
    if msg.HasField("sdc_track_index"):
        ego = int(msg.sdc_track_index)
        if not 0 <= ego < n:
            raise FiMDataError(where, pre + "sdc_track_index", f"an index into tracks, in [0, {n})", str(ego))

    targets, difficulty = [], []
    for k, required in enumerate(msg.tracks_to_predict):
        index = int(required.track_index)
        if not 0 <= index < n:
            raise FiMDataError(
                where, f"{pre}tracks_to_predict[{k}].track_index", f"an index into tracks, in [0, {n})", str(index)
            )
        if index not in targets:
            targets.append(index)
            difficulty.append(_name(DIFFICULTY_NAMES, required.difficulty, where, f"{pre}tracks_to_predict[{k}]"))
    if not targets:
        if ego is None:
            raise FiMDataError(where, pre + "tracks_to_predict", "at least one track to predict (or sdc_track_index)")
        targets, difficulty = [ego], ["NONE"]

    id_set = set(ids)
    missing = [int(i) for i in msg.objects_of_interest if str(int(i)) not in id_set]
    if missing:
        raise FiMDataError(where, pre + "objects_of_interest", "ids of tracks in the scenario", str(missing[0]))
    scene_map, extra = _map(msg, where, pre)
    return Scene(
        scenario_id=str(msg.scenario_id),
        source="womd",
        frame_rate=frame_rate,
        timestamps=ts - ts[0],
        current_index=current,
        track_ids=np.asarray(ids, dtype=str),
        agent_types=np.asarray(types, dtype=np.int8),
        positions=pos,
        headings=head,
        velocities=vel,
        valid=valid,
        sizes=sizes,
        focal_index=targets[0],
        target_indices=np.asarray(targets, dtype=np.int64),
        map=scene_map,
        ego_index=ego,
        source_file=source_file,
        metadata={
            "dataset": "waymo_open_motion",
            "record": int(record),
            "difficulty": difficulty,
            "objects_of_interest": [str(int(i)) for i in msg.objects_of_interest],
            "traffic_lights": _traffic_lights(msg, t, where, pre),
            **extra,
        },
    )


# ---------------------------------------------------------------------------------------------------- tracks
def _name(table: dict[int, str], value: int, where: str, field: str) -> str:
    if value not in table:
        raise FiMDataError(where, field, "one of " + ", ".join(f"{k} ({v})" for k, v in table.items()), str(value))
    return table[value]


def _tracks(msg: Any, t: int, where: str, pre: str) -> tuple:
    n = len(msg.tracks)
    if n == 0:
        raise FiMDataError(where, pre + "tracks", "at least one track", "none")
    check_scene_size(where, pre + "tracks", n, t)
    ids, types = [], []
    rows = np.empty((n, t, len(_STATE_FIELDS)), dtype=np.float64)
    valid = np.empty((n, t), dtype=bool)
    for i, track in enumerate(msg.tracks):
        field = f"{pre}tracks[{i}]"
        if not track.HasField("id"):
            raise FiMDataError(where, field + ".id", "a track id", "missing")
        if len(track.states) != t:
            raise FiMDataError(
                where, field + ".states", f"one state per timestamp ({t})", f"{len(track.states)} states"
            )
        kind = _name(OBJECT_TYPE_NAMES, track.object_type, where, field + ".object_type")
        ids.append(str(track.id))
        types.append(int(WOMD_OBJECT_TYPES[kind]))
        states = track.states
        rows[i] = [(s.center_x, s.center_y, s.heading, s.velocity_x, s.velocity_y, s.length, s.width) for s in states]
        valid[i] = [s.valid for s in states]
    if len(set(ids)) != n:
        dup = next(tid for tid in ids if ids.count(tid) > 1)
        raise FiMDataError(where, pre + "tracks.id", "unique track ids", f"id {dup} more than once")
    bad = ~np.isfinite(rows[..., :5]) & valid[..., None]
    if bad.any():
        i, j, c = np.argwhere(bad)[0]
        raise FiMDataError(
            where,
            f"{pre}tracks[{i}].states[{j}].{_STATE_FIELDS[c]}",
            "a finite value at a valid step",
            str(rows[i, j, c]),
        )
    rows[~valid] = 0.0
    first = valid.argmax(axis=1)
    sizes = rows[np.arange(n), first, 5:7]
    sizes[~valid.any(axis=1)] = np.nan
    sizes[~np.isfinite(sizes) | (sizes <= 0)] = np.nan
    return ids, types, rows[..., 0:2].copy(), rows[..., 2].copy(), rows[..., 3:5].copy(), valid, sizes


# ---------------------------------------------------------------------------------------------------- map
def _points(points: Any, where: str, field: str) -> np.ndarray:
    arr = np.asarray([(p.x, p.y) for p in points], dtype=np.float64).reshape(-1, 2)
    if not np.isfinite(arr).all():
        raise FiMDataError(where, field, "finite map points (x, y)", "non-finite coordinates")
    return arr


def _map(msg: Any, where: str, pre: str) -> tuple[SceneMap, dict[str, Any]]:
    lanes, lines, line_types, crosswalks, drivable = [], [], [], [], []
    stop_signs, interpolating = [], []
    dropped = speed_bumps = 0
    seen: set[int] = set()
    for k, feature in enumerate(msg.map_features):
        fid = int(feature.id)
        field = f"{pre}map_features[{k}]"
        if fid in seen:
            raise FiMDataError(where, field + ".id", "unique map feature ids", f"id {fid} more than once")
        seen.add(fid)
        kind = feature.WhichOneof("feature_data")
        if kind == "lane":
            lane = feature.lane
            center = _points(lane.polyline, where, field + ".lane.polyline")
            if len(center) < 2:
                dropped += 1
                continue
            lane_type = _name(LANE_TYPE_NAMES, lane.type, where, field + ".lane.type")
            if lane.interpolating:
                interpolating.append(str(fid))
            lanes.append(
                LaneSegment(
                    lane_id=str(fid),
                    centerline=center,
                    lane_type=_LANE_TYPES.get(lane_type, lane_type),
                    left_neighbor=str(lane.left_neighbors[0].feature_id) if lane.left_neighbors else None,
                    right_neighbor=str(lane.right_neighbors[0].feature_id) if lane.right_neighbors else None,
                    predecessors=tuple(str(i) for i in lane.entry_lanes),
                    successors=tuple(str(i) for i in lane.exit_lanes),
                )
            )
        elif kind in ("road_line", "road_edge"):
            sub = getattr(feature, kind)
            line = _points(sub.polyline, where, f"{field}.{kind}.polyline")
            names = ROAD_LINE_TYPE_NAMES if kind == "road_line" else ROAD_EDGE_TYPE_NAMES
            type_name = _name(names, sub.type, where, f"{field}.{kind}.type")
            if len(line) >= 2:
                lines.append(line)
                line_types.append(f"{kind.upper()}_{type_name}")
        elif kind in ("crosswalk", "driveway"):
            poly = _points(getattr(feature, kind).polygon, where, f"{field}.{kind}.polygon")
            if len(poly) >= 3:
                (crosswalks if kind == "crosswalk" else drivable).append(poly)
        elif kind == "stop_sign":
            p = feature.stop_sign.position
            stop_signs.append(
                {"id": str(fid), "position": [p.x, p.y], "lanes": [str(i) for i in feature.stop_sign.lane]}
            )
        elif kind == "speed_bump":
            speed_bumps += 1
    scene_map = SceneMap(
        lanes=tuple(lanes), drivable_areas=tuple(drivable), crosswalks=tuple(crosswalks), road_lines=tuple(lines)
    )
    extra = {
        "stop_signs": stop_signs,
        "speed_bumps": speed_bumps,
        "interpolating_lanes": interpolating,
        "road_line_types": line_types,
        "dropped_lanes": dropped,
    }
    return scene_map, extra


def _traffic_lights(msg: Any, t: int, where: str, pre: str) -> dict[str, list[str | None]]:
    states = msg.dynamic_map_states
    if len(states) not in (0, t):
        raise FiMDataError(
            where, pre + "dynamic_map_states", f"one entry per timestamp ({t}) or none", f"{len(states)} entries"
        )
    lights: dict[str, list[str | None]] = {}
    for j, step in enumerate(states):
        for k, lane_state in enumerate(step.lane_states):
            name = _name(SIGNAL_STATE_NAMES, lane_state.state, where, f"{pre}dynamic_map_states[{j}].lane_states[{k}]")
            lights.setdefault(str(lane_state.lane), [None] * t)[j] = name
    return lights
