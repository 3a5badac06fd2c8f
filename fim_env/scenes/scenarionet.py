"""Reader for ScenarioNet scenario dicts (nuScenes, Waymo, nuPlan, AV2 converted by ScenarioNet).

A ScenarioNet ``.pkl`` holds one plain dict (a "ScenarioDescription"): ``length``, ``metadata``, ``tracks`` and
``map_features`` (schema in ``shared/data/nuscenes_scenarionet/README.md``). It is read with
:func:`~fim_env.scenes.safe_pickle.safe_load_pickle`, so a file cannot run code.

nuScenes annotates keyframes at 2 Hz and ScenarioNet interpolates them linearly x5 to 10 Hz. The original
annotations are steps ``0, 5, 10, ...`` (keyframe offset 0): on the shared mini scenes every non-ego position
between them is exactly the linear interpolation of the keyframes around it, and every track starts and ends
on such a step. :func:`load_scenarionet` with ``native_rate=True`` and :func:`nuscenes_windows` keep those.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import replace
from os import PathLike
from typing import Any

import numpy as np

from fim_env.errors import FiMDataError
from fim_env.scenes.agent_types import AgentType
from fim_env.scenes.checks import (
    MAX_AGENTS,
    MAX_COORDINATE,
    MAX_HEADING,
    MAX_LANE_LINKS,
    MAX_MAP_FEATURES,
    MAX_MAP_POINTS,
    MAX_POLYLINE_POINTS,
    MAX_SPEED,
    check_count,
    check_points,
    check_scene_size,
    describe,
    float_array,
    is_integer,
    is_real,
    text,
)
from fim_env.scenes.frame_rate import nominal_frame_rate
from fim_env.scenes.safe_pickle import safe_load_pickle
from fim_env.scenes.scene import LaneSegment, Scene, SceneMap

NUSCENES_KEYFRAME_STRIDE = 5
"""10 Hz steps per nuScenes keyframe (keyframes at 2 Hz)."""
NUSCENES_KEYFRAME_OFFSET = 0
"""Index of the first keyframe among the 10 Hz steps (verified on the shared nuScenes mini scenes)."""
DEFAULT_HISTORY_SECONDS = 2.0
"""History before the current step when the file names no ``current_time_index`` (nuScenes: 20 steps)."""
TARGET_MIN_DISPLACEMENT = 2.0
"""Metres a vehicle must move over the scene to be a default prediction target."""

_TRACK_TYPES = {
    "VEHICLE": AgentType.VEHICLE,
    "PEDESTRIAN": AgentType.PEDESTRIAN,
    "CYCLIST": AgentType.CYCLIST,
    "TRAFFIC_CONE": AgentType.STATIC,
    "TRAFFIC_BARRIER": AgentType.STATIC,
    "OTHER": AgentType.UNKNOWN,
    "UNSET": AgentType.UNKNOWN,
}
_LANE_TYPES = {"SURFACE_STREET": "VEHICLE", "FREEWAY": "VEHICLE", "BIKE_LANE": "BIKE", "BUS": "BUS"}
_STATE_WIDTH = 8  # most numbers per step of one state array (position has 3)
_INVALID_STEP_LIMITS = {"position": MAX_COORDINATE, "heading": MAX_HEADING, "velocity": MAX_SPEED}


def load_scenarionet(pkl: str | PathLike[str], *, native_rate: bool = False, current_index: int | None = None) -> Scene:
    """Read one ScenarioNet scenario ``.pkl`` into a :class:`Scene`.

    Tracks: ``VEHICLE``, ``PEDESTRIAN``, ``CYCLIST`` map to their :class:`AgentType`; ``TRAFFIC_CONE`` and
    ``TRAFFIC_BARRIER`` are kept as ``STATIC`` agents; ``OTHER``/``UNSET`` become ``UNKNOWN``. Positions are
    ``state.position[:, :2]``, ``valid = state.valid > 0.5``, sizes are (length, width) at the first valid step
    (NaN where the file has none or a non-positive value); non-finite values at invalid steps are set to 0.

    Focal agent and targets: where ``metadata`` has ``tracks_to_predict`` (Waymo, AV2) the targets are those
    tracks in file order and the first is the focal one. Otherwise (nuScenes) the focal agent is the ego
    (``metadata.sdc_id``) and the targets are the ego followed by every ``VEHICLE`` valid at the current step
    whose valid positions reach more than :data:`TARGET_MIN_DISPLACEMENT` metres from its first valid one.

    Current step: ``current_index`` if given, else ``metadata.current_time_index`` (Waymo, AV2), else
    :data:`DEFAULT_HISTORY_SECONDS` of history (step 20 at 10 Hz: nuScenes' 2 s = 4 past keyframes), clipped to
    the scene. The index counts 10 Hz steps even when ``native_rate`` is set.

    Map: ``LANE_*`` features become lanes (centerline ``polyline[:, :2]``; ``entry_lanes``/``exit_lanes``/
    ``left_neighbor``/``right_neighbor`` become predecessors/successors/neighbours where present; lane
    lane polygons and ``DRIVEWAY`` polygons become drivable areas); ``ROAD_LINE_*``/``ROAD_EDGE_*`` become
    road lines and ``CROSSWALK`` polygons crosswalks. Lanes with fewer than two points are dropped (counted in
    ``metadata["dropped_lanes"]``). A map without lanes is not an error here.

    Args:
        pkl: Path of the scenario pickle.
        native_rate: For nuScenes, keep only the 2 Hz keyframes (every 5th step from step 0); the current step
            must be a keyframe. For other datasets (already annotated at their stored rate) it changes nothing.
        current_index: The current (last observed) step, overriding the default above.

    Returns:
        The scene at 10 Hz (``frame_rate = 1 / metadata.sample_rate``), or 2 Hz for nuScenes with
        ``native_rate``; timestamps relative to the first step.

    Raises:
        FiMDataError: For an unreadable pickle, a missing key, a value of the wrong type (ids must be strings
            or integers, arrays numbers), an array whose length differs from ``length``, non-finite or
            physically impossible values at valid steps, an unknown track type, or sizes beyond the limits of
            :mod:`~fim_env.scenes.checks`. Values at invalid steps that are not finite or beyond those
            bounds are set to 0.
        ValueError: If ``native_rate`` is set and the current step is not a keyframe.

    """
    where = str(pkl)
    raw = safe_load_pickle(pkl)
    if not isinstance(raw, Mapping):
        raise FiMDataError(where, "<root>", "a scenario dict", type(raw).__name__)
    meta = _get(raw, "metadata", where, Mapping)
    tracks = _get(raw, "tracks", where, Mapping)
    features = _get(raw, "map_features", where, Mapping)
    length = raw.get("length")
    if not is_integer(length) or length < 1:
        raise FiMDataError(where, "length", "a positive integer number of steps", describe(length))
    t = int(length)
    if not tracks:
        raise FiMDataError(where, "tracks", "at least one track", "none")
    check_scene_size(where, "tracks", len(tracks), t)

    ids, types, pos, head, vel, valid, sizes = _read_tracks(tracks, t, where)
    dataset = text(where, "metadata.dataset", meta.get("dataset", "unknown"))
    timestamps, frame_rate = _read_time(meta, t, where)

    sdc = meta.get("sdc_id")
    sdc_id = None if sdc is None else text(where, "metadata.sdc_id", sdc, integers=True)
    if sdc_id is None or sdc_id not in ids:
        raise FiMDataError(where, "metadata.sdc_id", "the track id of the ego vehicle", describe(sdc))
    ego = ids.index(sdc_id)

    if current_index is None:
        current_index = meta.get("current_time_index")
        if current_index is None:
            current_index = min(round(DEFAULT_HISTORY_SECONDS * frame_rate), t - 1)
    if not is_integer(current_index) or not 0 <= current_index < t:
        raise FiMDataError(where, "current_index", f"a step in [0, {t})", describe(current_index))
    cur = int(current_index)

    targets = _targets(meta, ids, types, pos, valid, ego, cur, where)
    scene_map, dropped = _read_map(features, where)
    scene_id = raw["id"] if "id" in raw else meta.get("scenario_id", meta.get("id", ""))
    scene = Scene(
        scenario_id=text(where, "id", scene_id, integers=True),
        source=f"scenarionet/{dataset}",
        frame_rate=frame_rate,
        timestamps=timestamps,
        current_index=cur,
        track_ids=np.asarray(ids, dtype=str),
        agent_types=np.asarray(types, dtype=np.int8),
        positions=pos,
        headings=head,
        velocities=vel,
        valid=valid,
        sizes=sizes,
        focal_index=int(targets[0]),
        target_indices=targets,
        map=scene_map,
        ego_index=ego,
        city=None if meta.get("map") is None else text(where, "metadata.map", meta["map"]),
        source_file=where,
        metadata={
            "dataset": dataset,
            "version": _plain(where, "version", raw.get("version")),
            "scenario_token": _plain(where, "metadata.scenario_token", meta.get("scenario_token")),
            "date": _plain(where, "metadata.date", meta.get("date")),
            "dropped_lanes": dropped,
        },
    )
    if native_rate and dataset == "nuscenes":
        if (cur - NUSCENES_KEYFRAME_OFFSET) % NUSCENES_KEYFRAME_STRIDE:
            raise ValueError(f"native_rate needs a keyframe as current step (multiple of 5), got {cur}")
        scene = scene.subsample(NUSCENES_KEYFRAME_STRIDE, offset=NUSCENES_KEYFRAME_OFFSET)
    return scene


def nuscenes_windows(scene: Scene, *, past: int = 4, future: int = 12, stride: int = 1) -> list[Scene]:
    """Cut a nuScenes scene into prediction windows at its 2 Hz keyframes.

    nuScenes prediction observes 2 s (``past = 4`` keyframes before the current one, so 5 history steps) and
    predicts 6 s (``future = 12`` keyframes). Window ``k`` spans keyframes ``[i - past, i + future]`` with
    ``i = past + k * stride`` and ``current_index = past``; every window keeps the scene's agents, focal agent
    and ``target_indices`` (use :func:`nuscenes_prediction_targets` for the agents each window can supervise).

    Args:
        scene: A nuScenes scene at 10 Hz (reduced to its keyframes first; the current step does not matter)
            or already at 2 Hz.
        past: Keyframes before the current one.
        future: Keyframes after the current one.
        stride: Keyframes between the current steps of consecutive windows.

    Returns:
        Windows of ``past + 1 + future`` steps at 2 Hz (empty if the scene is shorter).

    Raises:
        ValueError: If the frame rate is not a whole multiple of 2 Hz, or an argument is out of range.

    """
    if past < 0 or future < 0 or stride < 1:
        raise ValueError(f"need past >= 0, future >= 0, stride >= 1; got {past}, {future}, {stride}")
    ratio = scene.frame_rate / 2.0
    factor = round(ratio)
    if factor < 1 or abs(ratio - factor) > 1e-6:
        raise ValueError(f"expected a 2 Hz or 10 Hz nuScenes scene, got {scene.frame_rate} Hz")
    if factor > 1:
        scene = replace(scene, current_index=NUSCENES_KEYFRAME_OFFSET).subsample(
            factor, offset=NUSCENES_KEYFRAME_OFFSET
        )
    return [scene.window(i - past, i + future + 1, past) for i in range(past, scene.num_steps - future, stride)]


def nuscenes_prediction_targets(window: Scene, *, include_ego: bool = True) -> np.ndarray:
    """Agents a window can supervise: vehicles observed at the current step and at every future step.

    Args:
        window: A scene (usually from :func:`nuscenes_windows`).
        include_ego: Whether the ego vehicle may be a target (the nuScenes challenge predicts only annotated
            agents, i.e. ``include_ego=False``).

    Returns:
        ``[K]`` int64 agent indices, ascending.

    """
    cur = window.current_index
    ok = (window.agent_types == AgentType.VEHICLE) & window.valid[:, cur] & window.valid[:, cur + 1 :].all(axis=1)
    if not include_ego and window.ego_index is not None:
        ok[window.ego_index] = False
    return np.flatnonzero(ok).astype(np.int64)


# ---------------------------------------------------------------------------------------------- helpers
def _get(mapping: Mapping, key: str, where: str, kind: type, prefix: str = "") -> Any:
    if key not in mapping:
        raise FiMDataError(where, f"{prefix}{key}", f"a key {key!r}", "missing")
    value = mapping[key]
    if not isinstance(value, kind):
        raise FiMDataError(where, f"{prefix}{key}", f"a {kind.__name__}", type(value).__name__)
    return value


def _plain(where: str, field: str, value: Any) -> Any:
    """``value`` if it is None, a string or a number (kept in the scene's metadata), else an error."""
    if value is None or isinstance(value, str | bool) or is_real(value):
        return value
    raise FiMDataError(where, field, "a string, a number or nothing", describe(value))


def _state_array(state: Mapping, key: str, t: int, cols: int, where: str, prefix: str) -> np.ndarray:
    """``state[key]`` as float64 ``[t, cols]`` (``cols = 0``: ``[t]``), any trailing columns beyond cut off."""
    value = _get(state, key, where, object, prefix)
    arr = float_array(where, f"{prefix}{key}", value, max_elements=_STATE_WIDTH * t, allow_bool=key == "valid")
    if cols == 0 and arr.ndim == 2 and arr.shape[1] == 1:
        arr = arr[:, 0]
    want = f"shape [{t}]" if cols == 0 else f"shape [{t}, >={cols}]"
    if arr.shape[:1] != (t,) or (cols == 0 and arr.ndim != 1) or (cols and (arr.ndim != 2 or arr.shape[1] < cols)):
        raise FiMDataError(where, f"{prefix}{key}", f"an array of {want} (length = {t})", f"shape {list(arr.shape)}")
    return arr if cols == 0 else arr[:, :cols]


def _read_tracks(tracks: Mapping, t: int, where: str) -> tuple:
    ids, types, pos, head, vel, valid, size_rows = [], [], [], [], [], [], []
    for key, track in tracks.items():
        tid = text(where, "tracks (a key)", key, integers=True)
        pre = f"tracks[{tid}]."
        if not isinstance(track, Mapping):
            raise FiMDataError(where, f"tracks[{tid}]", "a track dict", type(track).__name__)
        kind = track.get("type")
        if not isinstance(kind, str) or kind not in _TRACK_TYPES:
            raise FiMDataError(where, f"{pre}type", f"one of {sorted(_TRACK_TYPES)}", describe(kind))
        state = _get(track, "state", where, Mapping, pre)
        sp = pre + "state."
        ids.append(tid)
        types.append(int(_TRACK_TYPES[kind]))
        pos.append(_state_array(state, "position", t, 2, where, sp))
        head.append(_state_array(state, "heading", t, 0, where, sp))
        vel.append(_state_array(state, "velocity", t, 2, where, sp))
        valid.append(_state_array(state, "valid", t, 0, where, sp) > 0.5)
        dims = [
            _state_array(state, k, t, 0, where, sp) if k in state else np.full(t, np.nan) for k in ("length", "width")
        ]
        size_rows.append(np.stack(dims, axis=1))
    valid_a = np.stack(valid)
    arrays = {"position": np.stack(pos), "heading": np.stack(head), "velocity": np.stack(vel)}
    for name, arr in arrays.items():
        bad = ~np.isfinite(arr)
        bad_step = (bad.any(axis=-1) if arr.ndim == 3 else bad) & valid_a
        if bad_step.any():
            i, j = np.argwhere(bad_step)[0]
            raise FiMDataError(where, f"tracks[{ids[i]}].state.{name}", "finite values at valid steps", f"step {j}")
        arr[bad] = 0.0
        # undefined values at invalid steps must still be harmless numbers; bad valid ones Scene.validate refuses
        magnitude = np.hypot(arr[..., 0], arr[..., 1]) if name == "velocity" else np.abs(arr)
        if magnitude.ndim == 3:
            magnitude = magnitude.max(axis=-1)
        arr[(magnitude > _INVALID_STEP_LIMITS[name]) & ~valid_a] = 0.0
    first = np.where(valid_a.any(axis=1), valid_a.argmax(axis=1), 0)
    sizes = np.stack(size_rows)[np.arange(len(ids)), first]
    sizes[~valid_a.any(axis=1)] = np.nan
    sizes[~np.isfinite(sizes) | (sizes <= 0)] = np.nan
    return ids, types, arrays["position"], arrays["heading"], arrays["velocity"], valid_a, sizes


def _read_time(meta: Mapping, t: int, where: str) -> tuple[np.ndarray, float]:
    ts = meta.get("ts")
    rate = meta.get("sample_rate")
    if ts is not None:
        ts = float_array(where, "metadata.ts", ts, max_elements=t).reshape(-1)
        if ts.shape != (t,) or not np.isfinite(ts).all():
            raise FiMDataError(where, "metadata.ts", f"{t} finite timestamps (length = {t})", f"shape {list(ts.shape)}")
        ts = ts - ts[0]
    if rate is None:
        if ts is None or t < 2:
            raise FiMDataError(where, "metadata.sample_rate", "seconds per step (or metadata.ts)", "missing")
        if not ts[-1] > ts[0]:
            raise FiMDataError(where, "metadata.ts", "increasing timestamps", f"{ts[0]} to {ts[-1]}")
        # Logged timestamps jitter (Waymo's steps are 0.09995 to 0.10003 s): the rate is the nominal one.
        return ts, nominal_frame_rate(ts)
    if not is_real(rate) or not np.isfinite(rate) or not rate > 0:
        raise FiMDataError(where, "metadata.sample_rate", "a positive number of seconds per step", describe(rate))
    if ts is None:
        ts = np.arange(t) * float(rate)
    return ts, 1.0 / float(rate)


def _targets(meta, ids, types, pos, valid, ego, cur, where) -> np.ndarray:
    ttp = meta.get("tracks_to_predict")
    if isinstance(ttp, np.ndarray) and ttp.ndim == 1:
        ttp = ttp.tolist()
    if ttp is not None and not isinstance(ttp, Mapping | list | tuple):
        raise FiMDataError(where, "metadata.tracks_to_predict", "a dict or a list of track ids", describe(ttp))
    if ttp:
        field = "metadata.tracks_to_predict"
        check_count(where, field, len(ttp), MAX_AGENTS, "track ids")
        names = [text(where, field, k, integers=True) for k in (ttp.keys() if isinstance(ttp, Mapping) else ttp)]
        lookup = {tid: i for i, tid in enumerate(ids)}
        missing = [n for n in names if n not in lookup]
        if missing:
            raise FiMDataError(where, "metadata.tracks_to_predict", "ids of tracks in 'tracks'", describe(missing[0]))
        return np.asarray(list(dict.fromkeys(lookup[n] for n in names)), dtype=np.int64)
    first = pos[np.arange(len(ids)), valid.argmax(axis=1)]
    reach = np.where(valid, np.linalg.norm(pos - first[:, None], axis=-1), 0.0).max(axis=1)
    moving = (np.asarray(types) == AgentType.VEHICLE) & valid[:, cur] & (reach > TARGET_MIN_DISPLACEMENT)
    moving[ego] = False
    return np.concatenate([[ego], np.flatnonzero(moving)]).astype(np.int64)


def _ids(value: Any, where: str, field: str) -> tuple[str, ...]:
    """Lane ids from a scalar, a list of ids, or Waymo-style dicts with a ``feature_id``."""
    if value is None:
        return ()
    items = value.tolist() if isinstance(value, np.ndarray) and value.ndim == 1 else value
    items = items if isinstance(items, list | tuple) else [items]
    check_count(where, field, len(items), MAX_LANE_LINKS, "lane ids")
    return tuple(text(where, field, v.get("feature_id") if isinstance(v, Mapping) else v, integers=True) for v in items)


class _PointBudget:
    """Reads map point lists and counts them, so that features sharing one huge polyline cannot add up to GBs."""

    def __init__(self, where: str) -> None:
        self.where = where
        self.used = 0

    def points(self, value: Any, field: str) -> np.ndarray:
        """``value`` as ``[P, 2]`` float64 x/y (of ``[P, 2 or 3]`` points), checked and counted."""
        rows = len(value) if isinstance(value, list | tuple) or (isinstance(value, np.ndarray) and value.ndim) else 0
        check_count(self.where, field, rows, MAX_POLYLINE_POINTS, "points")
        self.used += rows
        check_count(self.where, "map_features", self.used, MAX_MAP_POINTS, "map points in all")
        arr = float_array(self.where, field, value, max_elements=4 * MAX_POLYLINE_POINTS)
        if arr.size == 0:
            return np.zeros((0, 2))
        if arr.ndim != 2 or arr.shape[1] < 2:
            raise FiMDataError(self.where, field, "points of shape [P, 2 or 3]", f"shape {list(arr.shape)}")
        check_points(self.where, field, arr[:, :2])
        return arr[:, :2]


def _read_map(features: Mapping, where: str) -> tuple[SceneMap, int]:
    check_count(where, "map_features", len(features), MAX_MAP_FEATURES, "map features")
    budget = _PointBudget(where)
    lanes, drivable, crosswalks, lines = [], [], [], []
    dropped = 0
    for key, feat in features.items():
        fid = text(where, "map_features (a key)", key, integers=True)
        pre = f"map_features[{fid}]."
        if not isinstance(feat, Mapping):
            raise FiMDataError(where, f"map_features[{fid}]", "a map feature dict", type(feat).__name__)
        kind = text(where, pre + "type", feat.get("type", ""))
        if kind.startswith("LANE_"):
            center = budget.points(_get(feat, "polyline", where, object, pre), pre + "polyline")
            if "polygon" in feat:
                polygon = budget.points(feat["polygon"], pre + "polygon")
                if len(polygon) >= 3:
                    drivable.append(polygon)
            if len(center) < 2:
                dropped += 1
                continue
            sub = kind[len("LANE_") :]
            left = _ids(feat.get("left_neighbor"), where, pre + "left_neighbor")
            right = _ids(feat.get("right_neighbor"), where, pre + "right_neighbor")
            lanes.append(
                LaneSegment(
                    lane_id=fid,
                    centerline=center,
                    lane_type=_LANE_TYPES.get(sub, sub),
                    left_neighbor=left[0] if left else None,
                    right_neighbor=right[0] if right else None,
                    predecessors=_ids(feat.get("entry_lanes"), where, pre + "entry_lanes"),
                    successors=_ids(feat.get("exit_lanes"), where, pre + "exit_lanes"),
                )
            )
        elif kind.startswith(("ROAD_LINE_", "ROAD_EDGE_")):
            line = budget.points(_get(feat, "polyline", where, object, pre), pre + "polyline")
            if len(line):
                lines.append(line)
        elif kind in ("CROSSWALK", "DRIVEWAY") and "polygon" in feat:
            poly = budget.points(feat["polygon"], pre + "polygon")
            if len(poly) >= 3:
                (crosswalks if kind == "CROSSWALK" else drivable).append(poly)
    return SceneMap(tuple(lanes), tuple(drivable), tuple(crosswalks), tuple(lines)), dropped
