"""Argoverse 2 motion-forecasting reader: ``scenario_<id>.parquet`` + ``log_map_archive_<id>.json`` -> :class:`Scene`.

Reads with ``pyarrow`` and ``json`` only (the ``av2`` package is not needed). One parquet row is one
(track, timestep) observation; rows are scattered into ``[N, T]`` arrays with numpy, ``T = num_timestamps``
(110 at 10 Hz: 50 observed + 60 future steps). A step is ``valid`` where the track has a row; elsewhere
positions, headings and velocities are 0. AV2 gives no object sizes, so ``sizes`` is NaN.

The map reader :func:`load_av2_map` also reads the sensor-dataset maps, which have no lane centerlines: there
the centerline is the mean of the two lane boundaries resampled (by arc length) to a common number of points.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from os import PathLike
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from fim_env.errors import FiMDataError
from fim_env.geometry import resample_polyline
from fim_env.scenes.agent_types import AgentType
from fim_env.scenes.checks import (
    MAX_FILE_BYTES,
    MAX_LANE_LINKS,
    MAX_LANES,
    MAX_MAP_FEATURES,
    MAX_POLYLINE_POINTS,
    MAX_ROWS,
    MAX_STEPS,
    MAX_TEXT_CHARS,
    check_coordinates,
    check_count,
    check_file_size,
    check_scene_size,
    describe,
)
from fim_env.scenes.scene import LaneSegment, Scene, SceneMap

__all__ = ["AV2_OBJECT_TYPES", "load_av2", "load_av2_map"]

AV2_OBJECT_TYPES: dict[str, AgentType] = {
    "vehicle": AgentType.VEHICLE,
    "pedestrian": AgentType.PEDESTRIAN,
    "motorcyclist": AgentType.MOTORCYCLIST,
    "cyclist": AgentType.CYCLIST,
    "bus": AgentType.BUS,
    "static": AgentType.STATIC,
    "background": AgentType.BACKGROUND,
    "construction": AgentType.CONSTRUCTION,
    "riderless_bicycle": AgentType.RIDERLESS_BICYCLE,
    "unknown": AgentType.UNKNOWN,
}
"""AV2 ``object_type`` strings and the :class:`AgentType` each maps to."""

SCORED_TRACK = 2
"""AV2 ``object_category`` of the scored (non-focal) agents that join ``target_indices``."""

_REQUIRED = {
    "observed": "bool",
    "track_id": "string",
    "object_type": "string",
    "object_category": "int",
    "timestep": "int",
    "position_x": "float",
    "position_y": "float",
    "heading": "float",
    "velocity_x": "float",
    "velocity_y": "float",
    "scenario_id": "string",
    "num_timestamps": "int",
    "focal_track_id": "string",
    "city": "string",
}
_OPTIONAL = {"start_timestamp": "float", "end_timestamp": "float", "map_id": "int", "slice_id": "string"}
_KIND_CHECK = {
    "bool": pa.types.is_boolean,
    "int": pa.types.is_integer,
    "float": lambda t: pa.types.is_floating(t) or pa.types.is_integer(t),
    "string": lambda t: pa.types.is_string(t) or pa.types.is_large_string(t) or pa.types.is_string_view(t),
}
_MIN_CENTERLINE_POINTS = 10  # as av2's ArgoverseStaticMap.get_lane_segment_centerline
_CITY_CODES = {
    "austin": "ATX",
    "dearborn": "DTW",
    "miami": "MIA",
    "palo-alto": "PAO",
    "pittsburgh": "PIT",
    "washington-dc": "WDC",
}
"""AV2 city names and the codes in sensor-dataset map names (``log_map_archive_<log>____<CODE>_city_<n>.json``)."""
_CITY_IN_NAME = re.compile(r"____([A-Z]{3})_city_")
_MAX_INT_ID = 10**MAX_TEXT_CHARS  # longer integer ids would print as more than MAX_TEXT_CHARS digits
_LANE_KEYS = (
    "id",
    "lane_type",
    "is_intersection",
    "left_lane_boundary",
    "right_lane_boundary",
    "left_neighbor_id",
    "right_neighbor_id",
    "predecessors",
    "successors",
)


def load_av2(scenario_parquet: str | PathLike[str], map_json: str | PathLike[str] | None = None) -> Scene:
    """Read one Argoverse 2 motion-forecasting scenario.

    Args:
        scenario_parquet: The ``scenario_<id>.parquet`` file.
        map_json: The ``log_map_archive_*.json`` vector map, used as given. ``None`` looks next to the parquet
            file for the one whose name contains the scenario id (and, where the name has a city code, the
            scenario's city); with no map there the scene's map is empty, and with only other logs' maps
            there the scenario is refused (pass one explicitly to use it anyway).

    Returns:
        The scene: ``T = num_timestamps`` steps, ``current_index`` the last observed step (49), agents in order of
        first appearance, ``focal_index`` the ``focal_track_id`` agent, ``target_indices`` the focal agent then
        the SCORED_TRACK agents, ``ego_index`` the ``"AV"`` track. ``metadata`` holds ``city``, ``map_id``,
        ``slice_id``, ``object_category`` (``[N]`` int64) and ``map_file``.

    Raises:
        FiMDataError: On a missing or unreadable file, missing columns, wrong dtypes, nulls, invalid UTF-8,
            non-finite or physically impossible values, duplicate (track_id, timestep) rows, unknown object
            types, a focal track that is missing or absent at the current step, more rows, steps or tracks than
            the limits of :mod:`~fim_env.scenes.checks` (checked before the arrays are allocated), only
            another log's map beside the file, or a malformed map.

    """
    path = Path(scenario_parquet)
    if not path.is_file():
        raise FiMDataError(path, "scenario_parquet", "an existing AV2 scenario parquet file", "no such file")
    table = _read_table(path)
    cols = _columns(table, path)
    if table.num_rows == 0:
        raise FiMDataError(path, "rows", "at least one (track, timestep) row", "an empty table")
    const = {name: _constant(cols, name, path) for name in (*_REQUIRED, *_OPTIONAL) if name in cols and _is_const(name)}

    num_steps = int(const["num_timestamps"])
    check_count(path, "num_timestamps", num_steps, MAX_STEPS, "time steps")  # before the time axis is allocated
    step = cols["timestep"].astype(np.int64)
    if num_steps < 1 or step.min() < 0 or step.max() >= num_steps:
        raise FiMDataError(
            path, "timestep", f"steps in [0, num_timestamps={num_steps})", f"[{step.min()}, {step.max()}]"
        )
    observed = cols["observed"].astype(bool)
    if not observed.any():
        raise FiMDataError(path, "observed", "at least one observed row", "none")
    current = int(step[observed].max())
    timestamps, frame_rate = _time_axis(const, num_steps)

    tracks = cols["track_id"]
    uniq, first, inverse = np.unique(tracks.codes, return_index=True, return_inverse=True)
    order = np.argsort(first, kind="stable")
    rank = np.empty_like(order)
    rank[order] = np.arange(order.size)
    agent = rank[inverse.reshape(-1)]
    track_ids = tracks.labels[uniq[order]].astype(str)
    first_row = first[order]
    n = track_ids.size
    check_scene_size(path, "num_timestamps", n, num_steps)
    _check_duplicates(path, agent, step, num_steps, track_ids)

    type_ids = _object_types(path, cols["object_type"])
    category = cols["object_category"].astype(np.int64)
    for name, values in (("object_type", type_ids), ("object_category", category)):
        per_track = values[first_row]
        bad = values != per_track[agent]
        if bad.any():
            row = int(np.flatnonzero(bad)[0])
            raise FiMDataError(path, name, "one value per track", f"several for track {track_ids[agent[row]]}")
    for name in ("position_x", "position_y", "heading", "velocity_x", "velocity_y"):
        bad = ~np.isfinite(cols[name])
        if bad.any():
            row = int(np.flatnonzero(bad)[0])
            when = "observed" if observed[row] else "future"
            raise FiMDataError(
                path,
                name,
                "finite values",
                f"{cols[name][row]} for track {track_ids[agent[row]]} at {when} timestep {step[row]}",
            )

    positions = np.zeros((n, num_steps, 2))
    velocities = np.zeros((n, num_steps, 2))
    headings = np.zeros((n, num_steps))
    valid = np.zeros((n, num_steps), dtype=bool)
    positions[agent, step] = np.stack([cols["position_x"], cols["position_y"]], axis=1)
    velocities[agent, step] = np.stack([cols["velocity_x"], cols["velocity_y"]], axis=1)
    headings[agent, step] = cols["heading"]
    valid[agent, step] = True

    focal_id = str(const["focal_track_id"])
    hits = np.flatnonzero(track_ids == focal_id)
    if hits.size == 0:
        raise FiMDataError(path, "focal_track_id", "the id of a track in the scenario", repr(focal_id))
    focal = int(hits[0])
    if not valid[focal, current]:
        raise FiMDataError(
            path, "focal_track_id", f"focal track {focal_id} observed at the current step {current}", "absent"
        )
    track_category = category[first_row]
    scored = [int(i) for i in np.flatnonzero(track_category == SCORED_TRACK) if i != focal]
    ego = np.flatnonzero(track_ids == "AV")

    map_file = _find_map(path, str(const["scenario_id"]), str(const["city"])) if map_json is None else Path(map_json)
    scene_map = SceneMap() if map_file is None else load_av2_map(map_file)
    map_id = const.get("map_id")
    return Scene(
        scenario_id=str(const["scenario_id"]),
        source="av2",
        frame_rate=frame_rate,
        timestamps=timestamps,
        current_index=current,
        track_ids=track_ids,
        agent_types=type_ids[first_row].astype(np.int8),
        positions=positions,
        headings=headings,
        velocities=velocities,
        valid=valid,
        sizes=np.full((n, 2), np.nan),
        focal_index=focal,
        target_indices=np.asarray([focal, *scored], dtype=np.int64),
        map=scene_map,
        ego_index=int(ego[0]) if ego.size else None,
        city=str(const["city"]),
        source_file=str(path),
        metadata={
            "city": str(const["city"]),
            "map_id": None if map_id is None else int(map_id),
            "slice_id": None if const.get("slice_id") is None else str(const["slice_id"]),
            "object_category": track_category,
            "map_file": None if map_file is None else str(map_file),
        },
    )


# ---------------------------------------------------------------------------------------------------- parquet
def _is_const(name: str) -> bool:
    return name in {"scenario_id", "num_timestamps", "focal_track_id", "city", *_OPTIONAL}


@dataclass(frozen=True)
class _Text:
    """A string column as ``labels[codes]``: ``[K]`` sorted unique strings and ``[R]`` indices into them.

    Kept apart so that ``R`` rows of long strings are never expanded into an ``[R]`` numpy string array.
    """

    labels: np.ndarray
    codes: np.ndarray


def _read_table(path: Path) -> pa.Table:
    """The known columns of the parquet file, string columns dictionary-encoded, sizes checked first."""
    try:
        with pq.ParquetFile(path) as parquet:
            meta, schema = parquet.metadata, parquet.schema_arrow
        names = [n for n in (*_REQUIRED, *_OPTIONAL) if n in schema.names]
        text = [n for n in names if _KIND_CHECK["string"](schema.field(n).type)]
        unpacked = sum(meta.row_group(g).total_byte_size for g in range(meta.num_row_groups))
    except Exception as exc:  # a damaged footer raises many kinds of errors
        raise FiMDataError(path, "parquet", "a readable Apache Parquet file", f"{type(exc).__name__}: {exc}") from exc
    check_count(path, "rows", meta.num_rows, MAX_ROWS, "(track, timestep) rows")
    check_count(path, "parquet", unpacked, MAX_FILE_BYTES, "bytes unpacked")
    try:
        return pq.read_table(path, columns=names, read_dictionary=text)
    except Exception as exc:  # damaged pages too
        raise FiMDataError(path, "parquet", "a readable Apache Parquet file", f"{type(exc).__name__}: {exc}") from exc


def _columns(table: pa.Table, path: Path) -> dict[str, Any]:
    """Check the schema and return each known column as a numpy array ``[R]`` (strings as :class:`_Text`)."""
    missing = [name for name in _REQUIRED if name not in table.column_names]
    if missing:
        raise FiMDataError(path, ", ".join(missing), "the AV2 scenario columns " + ", ".join(_REQUIRED), "missing")
    out: dict[str, Any] = {}
    for name, kind in {**_REQUIRED, **_OPTIONAL}.items():
        if name not in table.column_names:
            continue
        column = table.column(name)
        try:  # parquet readers trust the pages: a damaged file can hold bad UTF-8 or out-of-range indices
            column.validate(full=True)
        except pa.ArrowInvalid as exc:
            raise FiMDataError(path, name, "valid UTF-8 text and in-range dictionary indices", str(exc)) from exc
        value_type = column.type.value_type if pa.types.is_dictionary(column.type) else column.type
        if not _KIND_CHECK[kind](value_type):
            raise FiMDataError(path, name, f"a {kind} column", str(value_type))
        if column.null_count:
            raise FiMDataError(path, name, "no null values", f"{column.null_count} nulls")
        if kind == "string":
            out[name] = _text(path, name, column)
            continue
        column = column.combine_chunks()
        if pa.types.is_dictionary(column.type):
            column = column.dictionary_decode()
        values = column.to_numpy(zero_copy_only=False)
        out[name] = values.astype(np.float64) if kind == "float" else values
    return out


def _text(path: Path, name: str, column: pa.ChunkedArray) -> _Text:
    """A (validated) string column as :class:`_Text`, its values' length checked."""
    if not pa.types.is_dictionary(column.type):
        column = column.dictionary_encode()
    column = column.unify_dictionaries()
    dictionary = column.chunk(0).dictionary if column.num_chunks else pa.array([], pa.string())
    longest = pc.max(pc.utf8_length(dictionary)).as_py() if len(dictionary) else 0
    check_count(path, name, longest, MAX_TEXT_CHARS, "characters per value")
    chunks = [c.indices.to_numpy(zero_copy_only=False) for c in column.chunks]
    indices = np.concatenate(chunks).astype(np.int64) if chunks else np.zeros(0, np.int64)
    # a file's dictionary may repeat values: fold them so that equal strings get one code
    labels, fold = np.unique(dictionary.to_numpy(zero_copy_only=False).astype(str), return_inverse=True)
    return _Text(labels=labels, codes=fold.reshape(-1)[indices])


def _constant(cols: dict[str, Any], name: str, path: Path) -> Any:
    column = cols[name]
    values = column.labels[np.unique(column.codes)] if isinstance(column, _Text) else np.unique(column)
    if values.size != 1:
        raise FiMDataError(path, name, "one value for the whole scenario", f"{values.size} values")
    return values[0].item()


def _time_axis(const: dict[str, Any], num_steps: int) -> tuple[np.ndarray, float]:
    """``[T]`` seconds since the first step, and the frame rate (from the ns timestamps where usable)."""
    start, end = const.get("start_timestamp"), const.get("end_timestamp")
    if num_steps > 1 and start is not None and end is not None and np.isfinite([start, end]).all() and end > start:
        duration = (end - start) * 1e-9
        return np.linspace(0.0, duration, num_steps), round((num_steps - 1) / duration, 6)
    return np.arange(num_steps) / 10.0, 10.0


def _check_duplicates(path: Path, agent: np.ndarray, step: np.ndarray, num_steps: int, track_ids: np.ndarray) -> None:
    keys, counts = np.unique(agent * num_steps + step, return_counts=True)
    if (counts > 1).any():
        key = int(keys[np.argmax(counts > 1)])
        raise FiMDataError(
            path,
            "(track_id, timestep)",
            "one row per track and timestep",
            f"{counts.max()} rows for track {track_ids[key // num_steps]} at timestep {key % num_steps}",
        )


def _object_types(path: Path, names: _Text) -> np.ndarray:
    """``[R]`` int8 :class:`AgentType` values of the rows' ``object_type`` strings."""
    present = np.unique(names.codes)
    unknown = [str(u) for u in names.labels[present] if str(u) not in AV2_OBJECT_TYPES]
    if unknown:
        raise FiMDataError(path, "object_type", "one of " + ", ".join(AV2_OBJECT_TYPES), ", ".join(map(repr, unknown)))
    lut = np.zeros(names.labels.size, dtype=np.int8)
    lut[present] = [int(AV2_OBJECT_TYPES[str(u)]) for u in names.labels[present]]
    return lut[names.codes]


def _find_map(path: Path, scenario_id: str, city: str) -> Path | None:
    """The map beside ``path`` named for the scenario (and its city), None if there is no map at all.

    Raises:
        FiMDataError: If the only maps there belong to other logs or another city (a wrong map would be used
            silently otherwise).
    """
    candidates = sorted(path.parent.glob("log_map_archive_*.json"))
    code = _CITY_CODES.get(city.lower())
    matching = [
        c
        for c in candidates
        if scenario_id
        and scenario_id in c.name
        and (code is None or (m := _CITY_IN_NAME.search(c.name)) is None or m.group(1) == code)
    ]
    if matching:
        return matching[0]
    if candidates:
        others = ", ".join(c.name for c in candidates[:3]) + (", ..." if len(candidates) > 3 else "")
        raise FiMDataError(
            path,
            "map_json",
            f"a map log_map_archive_*{scenario_id}*.json of this scenario (city {city}) beside it, or a map "
            "passed explicitly",
            f"only maps of other logs or cities: {others}",
        )
    return None


# ---------------------------------------------------------------------------------------------------- map
def load_av2_map(map_json: str | PathLike[str]) -> SceneMap:
    """Read an AV2 vector map (``log_map_archive_*.json``, forecasting or sensor dataset).

    Every lane segment becomes a :class:`LaneSegment` (ids as strings, centerline ``[P, 2]`` from ``centerline``
    or, where it is absent, the mean of the left/right boundaries resampled to ``max(Pl, Pr, 10)`` points); every
    drivable area a polygon ``[P, 2]``; every pedestrian crossing the polygon ``edge1 + reversed(edge2)``
    ``[4, 2]``. Heights (``z``) are dropped.

    Args:
        map_json: The map file.

    Raises:
        FiMDataError: If the file is missing, not JSON, lacks a key, or holds a bad point list or id.

    """
    path = Path(map_json)
    if not path.is_file():
        raise FiMDataError(path, "map_json", "an existing AV2 map JSON file", "no such file")
    check_file_size(path, "map_json", "AV2 map JSON file")
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, ValueError, RecursionError) as exc:  # ValueError: also ints of > 4300 digits
        raise FiMDataError(path, "json", "a valid JSON document (nested at most ~1000 deep)", str(exc)) from exc
    if not isinstance(data, dict):
        raise FiMDataError(path, "json", "an object with lane_segments, drivable_areas, pedestrian_crossings")
    for key in ("lane_segments", "drivable_areas", "pedestrian_crossings"):
        if not isinstance(data.get(key), dict):
            raise FiMDataError(
                path, key, "an object keyed by id", "missing" if key not in data else type(data[key]).__name__
            )
    check_count(path, "lane_segments", len(data["lane_segments"]), MAX_LANES, "lanes")
    areas_and_crossings = len(data["drivable_areas"]) + len(data["pedestrian_crossings"])
    check_count(path, "drivable_areas", areas_and_crossings, MAX_MAP_FEATURES, "areas and crossings")
    lanes = tuple(_lane(path, key, record) for key, record in data["lane_segments"].items())
    areas = tuple(
        _points(
            path, f"drivable_areas[{key}].area_boundary", _record(path, "drivable_areas", key, rec)["area_boundary"], 3
        )
        for key, rec in data["drivable_areas"].items()
    )
    crosswalks = []
    for key, rec in data["pedestrian_crossings"].items():
        rec = _record(path, "pedestrian_crossings", key, rec, ("edge1", "edge2"))
        edge1 = _points(path, f"pedestrian_crossings[{key}].edge1", rec["edge1"], 2)
        edge2 = _points(path, f"pedestrian_crossings[{key}].edge2", rec["edge2"], 2)
        crosswalks.append(np.concatenate([edge1, edge2[::-1]], axis=0))
    return SceneMap(lanes=lanes, drivable_areas=areas, crosswalks=tuple(crosswalks))


def _record(path: Path, group: str, key: str, rec: Any, keys: tuple[str, ...] = ("area_boundary",)) -> dict:
    if not isinstance(rec, dict):
        raise FiMDataError(path, f"{group}[{key}]", "an object", type(rec).__name__)
    missing = [k for k in keys if k not in rec]
    if missing:
        raise FiMDataError(path, f"{group}[{key}].{missing[0]}", f"keys {', '.join(keys)}", "missing")
    return rec


def _lane(path: Path, key: str, rec: Any) -> LaneSegment:
    rec = _record(path, "lane_segments", key, rec, _LANE_KEYS)
    where = f"lane_segments[{key}]"
    left = _points(path, f"{where}.left_lane_boundary", rec["left_lane_boundary"], 2)
    right = _points(path, f"{where}.right_lane_boundary", rec["right_lane_boundary"], 2)
    if "centerline" in rec:
        center = _points(path, f"{where}.centerline", rec["centerline"], 2)
    else:
        num = max(len(left), len(right), _MIN_CENTERLINE_POINTS)
        center = 0.5 * (resample_polyline(left, num) + resample_polyline(right, num))
    if not isinstance(rec["is_intersection"], bool):
        raise FiMDataError(path, f"{where}.is_intersection", "true or false", repr(rec["is_intersection"]))
    if not isinstance(rec["lane_type"], str):
        raise FiMDataError(path, f"{where}.lane_type", "a string such as VEHICLE, BIKE, BUS", repr(rec["lane_type"]))
    links = {}
    for name in ("predecessors", "successors"):
        if not isinstance(rec[name], list):
            raise FiMDataError(path, f"{where}.{name}", "a list of lane ids", type(rec[name]).__name__)
        check_count(path, f"{where}.{name}", len(rec[name]), MAX_LANE_LINKS, "lane ids")
        links[name] = tuple(_lane_id(path, f"{where}.{name}", v) for v in rec[name])
    return LaneSegment(
        lane_id=_lane_id(path, f"{where}.id", rec["id"]),
        centerline=center,
        lane_type=rec["lane_type"].upper(),
        is_intersection=rec["is_intersection"],
        left_neighbor=_lane_id(path, f"{where}.left_neighbor_id", rec["left_neighbor_id"], optional=True),
        right_neighbor=_lane_id(path, f"{where}.right_neighbor_id", rec["right_neighbor_id"], optional=True),
        predecessors=links["predecessors"],
        successors=links["successors"],
        left_boundary=left,
        right_boundary=right,
    )


def _lane_id(path: Path, field: str, value: Any, optional: bool = False) -> str | None:
    if value is None and optional:
        return None
    if (
        isinstance(value, bool)
        or not isinstance(value, int | str)
        or (isinstance(value, str) and not 0 < len(value) <= MAX_TEXT_CHARS)
        or (isinstance(value, int) and abs(value) >= _MAX_INT_ID)
    ):
        raise FiMDataError(path, field, "a lane id (integer)" + (" or null" if optional else ""), describe(value))
    return str(value)


def _points(path: Path, field: str, value: Any, min_points: int) -> np.ndarray:
    """``[P, 2]`` float64 x/y of a list of ``{x, y, z}`` points, checked."""
    expected = f"a list of >= {min_points} points {{x, y, z}} with finite numeric x, y"
    if not isinstance(value, list) or len(value) < min_points:
        found = f"{len(value)} points" if isinstance(value, list) else type(value).__name__
        raise FiMDataError(path, field, expected, found)
    check_count(path, field, len(value), MAX_POLYLINE_POINTS, "points")
    try:
        pairs = [(p["x"], p["y"]) for p in value]
    except (KeyError, TypeError) as exc:
        raise FiMDataError(path, field, expected, f"{type(exc).__name__}: {exc}") from exc
    # numpy would read true as 1.0 and "7.5" as 7.5: only JSON numbers are coordinates
    bad = next((v for pair in pairs for v in pair if type(v) not in (int, float)), None)
    if bad is not None:
        raise FiMDataError(path, field, expected, f"ValueError: {describe(bad)} is not a number")
    try:
        points = np.asarray(pairs, dtype=np.float64)
    except OverflowError as exc:  # an integer beyond float64
        raise FiMDataError(path, field, expected, f"{type(exc).__name__}: {exc}") from exc
    check_coordinates(path, field, points)
    return points
