"""Argoverse 1 motion-forecasting reader: sequence ``<id>.csv`` (+ optional city vector map XML) -> :class:`Scene`.

A sequence CSV has the columns ``TIMESTAMP`` (s), ``TRACK_ID``, ``OBJECT_TYPE`` (``AGENT``, ``AV``, ``OTHERS``),
``X``, ``Y`` (m, city frame) and ``CITY_NAME`` (``PIT`` or ``MIA``); at most 50 rows per track at 10 Hz (20
observed + 30 future steps). AV1 has no object classes, sizes, headings or velocities: every agent is
:attr:`AgentType.VEHICLE`, sizes are NaN, and headings/velocities are estimated from the positions, separately
over the observed and the future steps so that no observed value depends on a future position.

The city map is the AV1 vector map ``pruned_argoverse_{CITY}_{ID}_vector_map.xml`` (OSM-like ``<node>`` and
``<way lane_id=...>`` elements); only lanes near the agents' observed positions are kept.

Tested on fixtures written to the published schema only (no real AV1 sample was available).
"""

from __future__ import annotations

import functools
import xml.etree.ElementTree as ET
from os import PathLike
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.csv as pacsv
from scipy.spatial import cKDTree

from fim_env.errors import FiMDataError
from fim_env.scenes.agent_types import AgentType
from fim_env.scenes.checks import (
    MAX_COORDINATE,
    MAX_ROWS,
    MAX_TIMESTAMP,
    check_count,
    check_file_size,
    check_magnitude,
    check_points,
    check_scene_size,
)
from fim_env.scenes.scene import LaneSegment, Scene, SceneMap

__all__ = ["AV1_CITY_IDS", "find_av1_map", "load_av1", "load_av1_map"]

AV1_CITY_IDS = {"PIT": 10314, "MIA": 10316}
"""AV1 city names and the id in their vector-map file names."""

AV1_FRAME_RATE = 10.0
AV1_HISTORY_STEPS = 20
_DT_TOLERANCE = 0.025  # s: accepted jitter of the 0.1 s step between consecutive timestamps
_STATIONARY_SPEED = 0.5  # m/s: slower than this between two steps keeps the previous heading
_COLUMNS = ("TIMESTAMP", "TRACK_ID", "OBJECT_TYPE", "X", "Y", "CITY_NAME")
_OBJECT_TYPES = ("AGENT", "AV", "OTHERS")


def load_av1(
    csv: str | PathLike[str],
    map_dir: str | PathLike[str] | None = None,
    city: str | None = None,
    *,
    radius: float = 150.0,
) -> Scene:
    """Read one Argoverse 1 forecasting sequence.

    Args:
        csv: The sequence CSV.
        map_dir: Folder with the AV1 vector maps; ``None`` gives an empty map.
        city: Expected city (``"PIT"`` or ``"MIA"``); if given it must match ``CITY_NAME``.
        radius: Keep the lanes with a centerline point within this many metres of an agent's observed position.

    Returns:
        The scene: time axis from the sorted unique timestamps (``T <= 50`` at 10 Hz), ``current_index =
        min(19, T - 1)``, the ``AGENT`` track focal and the only target, the ``AV`` track ego. ``metadata`` holds
        ``object_type`` (``[N]`` str AV1 roles), ``agent_types_note``, ``map_file`` and ``av1_lane_attributes``
        (lane id -> ``{"turn_direction": str, "has_traffic_control": bool}``).

    Raises:
        FiMDataError: On a missing or unreadable file, missing columns, non-numeric, non-finite or out-of-range
            X/Y/TIMESTAMP (see :mod:`~fim_env.scenes.checks`), timestamps not ~0.1 s apart, duplicate
            (TRACK_ID, TIMESTAMP) rows, not exactly one AGENT, more than one AV, an unknown OBJECT_TYPE or city,
            more rows, steps or tracks than the limits, physically impossible speeds, or a malformed map.

    """
    path = Path(csv)
    cols = _read_csv(path)
    names = np.unique(cols["CITY_NAME"])
    if names.size != 1 or str(names[0]) not in AV1_CITY_IDS:
        raise FiMDataError(path, "CITY_NAME", "one of " + ", ".join(AV1_CITY_IDS), ", ".join(map(str, names)))
    city_name = str(names[0])
    if city is not None and city != city_name:
        where = "city" if city not in AV1_CITY_IDS else "CITY_NAME"
        raise FiMDataError(path, where, f"city {city!r} (one of {', '.join(AV1_CITY_IDS)})", city_name)

    stamps = cols["TIMESTAMP"]
    times = np.unique(stamps)
    steps = np.searchsorted(times, stamps)
    dt = np.diff(times)
    if dt.size and np.abs(dt - 1.0 / AV1_FRAME_RATE).max() > _DT_TOLERANCE:
        k = int(np.argmax(np.abs(dt - 0.1)))
        raise FiMDataError(path, "TIMESTAMP", "unique timestamps 0.1 s apart", f"a step of {dt[k]:.3f} s at {times[k]}")
    num_steps = times.size
    current = min(AV1_HISTORY_STEPS - 1, num_steps - 1)

    uniq, first, inverse = np.unique(cols["TRACK_ID"], return_index=True, return_inverse=True)
    order = np.argsort(first, kind="stable")
    rank = np.empty_like(order)
    rank[order] = np.arange(order.size)
    agent = rank[inverse.reshape(-1)]
    track_ids = uniq[order].astype(str)
    n = track_ids.size
    check_scene_size(path, "TRACK_ID", n, num_steps)
    keys, counts = np.unique(agent * num_steps + steps, return_counts=True)
    if (counts > 1).any():
        key = int(keys[np.argmax(counts > 1)])
        raise FiMDataError(
            path,
            "(TRACK_ID, TIMESTAMP)",
            "one row per track and timestamp",
            f"duplicates for track {track_ids[key // num_steps]}",
        )
    roles = _roles(path, cols["OBJECT_TYPE"], agent, first[order], track_ids)

    positions = np.zeros((n, num_steps, 2))
    valid = np.zeros((n, num_steps), dtype=bool)
    positions[agent, steps] = np.stack([cols["X"], cols["Y"]], axis=1)
    valid[agent, steps] = True
    stamps_rel = times - times[0]
    headings, velocities = _kinematics(positions, valid, stamps_rel, current)

    focal = int(np.flatnonzero(roles == "AGENT")[0])
    if not valid[focal, current]:
        raise FiMDataError(path, "OBJECT_TYPE", f"the AGENT track observed at the current step {current}", "absent")
    ego = np.flatnonzero(roles == "AV")

    scene_map, attributes, map_file = SceneMap(), {}, None
    if map_dir is not None:
        map_file = find_av1_map(map_dir, city_name)
        observed = positions[:, : current + 1][valid[:, : current + 1]]
        scene_map, attributes = load_av1_map(map_file, near=observed, radius=radius)
    return Scene(
        scenario_id=path.stem,
        source="av1",
        frame_rate=AV1_FRAME_RATE,
        timestamps=stamps_rel,
        current_index=current,
        track_ids=track_ids,
        agent_types=np.full(n, int(AgentType.VEHICLE), dtype=np.int8),
        positions=positions,
        headings=headings,
        velocities=velocities,
        valid=valid,
        sizes=np.full((n, 2), np.nan),
        focal_index=focal,
        target_indices=np.asarray([focal], dtype=np.int64),
        map=scene_map,
        ego_index=int(ego[0]) if ego.size else None,
        city=city_name,
        source_file=str(path),
        metadata={
            "object_type": roles,
            "agent_types_note": "AV1 has no object classes: every track is VEHICLE",
            "kinematics_note": "headings and velocities estimated from positions (AV1 gives neither)",
            "start_timestamp": float(times[0]),
            "map_file": None if map_file is None else str(map_file),
            "av1_lane_attributes": attributes,
        },
    )


# ---------------------------------------------------------------------------------------------------- csv
def _read_csv(path: Path) -> dict[str, np.ndarray]:
    """Read and check the six columns as ``[R]`` arrays (TIMESTAMP, X, Y float64, the others str)."""
    if not path.is_file():
        raise FiMDataError(path, "csv", "an existing AV1 sequence CSV file", "no such file")
    check_file_size(path, "csv", "AV1 sequence CSV file")
    options = pacsv.ConvertOptions(column_types={name: pa.string() for name in _COLUMNS})
    try:
        table = pacsv.read_csv(path, convert_options=options)
        names = table.column_names  # decoded here: a header of bad UTF-8 fails on access
    except (pa.ArrowException, OSError, UnicodeDecodeError) as exc:
        raise FiMDataError(path, "csv", "a readable CSV file", f"{type(exc).__name__}: {exc}") from exc
    missing = [name for name in _COLUMNS if name not in names]
    if missing:
        raise FiMDataError(path, ", ".join(missing), "the AV1 columns " + ", ".join(_COLUMNS), "missing")
    if table.num_rows == 0:
        raise FiMDataError(path, "rows", "at least one row", "none")
    check_count(path, "rows", table.num_rows, MAX_ROWS, "rows")
    cols = {}
    for name in _COLUMNS:
        column = table.column(name).combine_chunks()
        if not pa.types.is_string(column.type):  # pyarrow may pick another type for an all-null column
            column = column.cast(pa.string())
        values = np.asarray(column.fill_null("").to_numpy(zero_copy_only=False), dtype=str)
        if name in ("TIMESTAMP", "X", "Y"):
            try:
                values = values.astype(np.float64)
            except ValueError as exc:
                raise FiMDataError(path, name, "numbers", str(exc)) from exc
            bad = ~np.isfinite(values)
            if bad.any():
                raise FiMDataError(path, name, "finite values", f"{values[bad][0]} in row {int(np.argmax(bad))}")
            limit, unit = (MAX_TIMESTAMP, "s") if name == "TIMESTAMP" else (MAX_COORDINATE, "m")
            check_magnitude(path, name, values, limit, "values within +-{:g} " + unit)
        cols[name] = values
    return cols


def _roles(
    path: Path, types: np.ndarray, agent: np.ndarray, first_row: np.ndarray, track_ids: np.ndarray
) -> np.ndarray:
    """``[N]`` OBJECT_TYPE per track, checked: known values, one per track, one AGENT, at most one AV."""
    unknown = sorted(set(np.unique(types).tolist()) - set(_OBJECT_TYPES))
    if unknown:
        raise FiMDataError(path, "OBJECT_TYPE", "one of " + ", ".join(_OBJECT_TYPES), ", ".join(map(repr, unknown)))
    roles = types[first_row]
    if (types != roles[agent]).any():
        row = int(np.argmax(types != roles[agent]))
        raise FiMDataError(path, "OBJECT_TYPE", "one value per track", f"several for track {track_ids[agent[row]]}")
    num_agents, num_av = int((roles == "AGENT").sum()), int((roles == "AV").sum())
    if num_agents != 1:
        raise FiMDataError(path, "OBJECT_TYPE", "exactly one AGENT track", f"{num_agents}")
    if num_av > 1:
        raise FiMDataError(path, "OBJECT_TYPE", "at most one AV track", f"{num_av}")
    return roles


def _kinematics(
    positions: np.ndarray, valid: np.ndarray, times: np.ndarray, current: int
) -> tuple[np.ndarray, np.ndarray]:
    """Headings ``[N, T]`` and velocities ``[N, T, 2]`` from positions ``[N, T, 2]``.

    Per track and separately over the observed steps ``[: current + 1]`` and the future ones, over the valid
    steps: velocity by finite differences in time (``np.gradient``: central inside, one-sided at the ends),
    heading of the forward difference (the last one repeated); where the agent moves slower than
    ``_STATIONARY_SPEED`` the previous heading is kept (the first moving heading before any movement, 0 if
    it never moves).
    """
    headings = np.zeros(valid.shape)
    velocities = np.zeros(positions.shape)
    parts = (slice(0, current + 1), slice(current + 1, valid.shape[1]))
    for i in range(valid.shape[0]):
        for part in parts:
            idx = np.flatnonzero(valid[i, part]) + part.start
            if idx.size < 2:
                continue
            p, t = positions[i, idx], times[idx]
            velocities[i, idx] = np.gradient(p, t, axis=0, edge_order=1)
            step = np.diff(p, axis=0)
            moving = np.linalg.norm(step, axis=1) >= _STATIONARY_SPEED * np.diff(t)
            if not moving.any():
                continue
            angle = np.arctan2(step[:, 1], step[:, 0])
            last = np.maximum.accumulate(np.where(moving, np.arange(moving.size), -1))
            angle = angle[np.where(last < 0, int(np.argmax(moving)), last)]
            headings[i, idx] = np.append(angle, angle[-1])
    return headings, velocities


# ---------------------------------------------------------------------------------------------------- map
def find_av1_map(map_dir: str | PathLike[str], city: str) -> Path:
    """Find the vector map of ``city`` in ``map_dir``.

    Looks for ``pruned_argoverse_{CITY}_{ID}_vector_map.xml``, else any ``*_{CITY}_*vector_map.xml``.

    Raises:
        FiMDataError: If the folder or the map is missing.

    """
    folder = Path(map_dir)
    if not folder.is_dir():
        raise FiMDataError(folder, "map_dir", "an existing folder with AV1 vector maps", "no such folder")
    exact = folder / f"pruned_argoverse_{city}_{AV1_CITY_IDS[city]}_vector_map.xml"
    found = [exact] if exact.is_file() else sorted(folder.glob(f"*_{city}_*vector_map.xml"))
    if not found:
        raise FiMDataError(folder, "map_dir", f"a vector map {exact.name} (or *_{city}_*vector_map.xml)", "none")
    return found[0]


def load_av1_map(
    map_xml: str | PathLike[str], near: np.ndarray | None = None, radius: float = 150.0
) -> tuple[SceneMap, dict[str, dict[str, object]]]:
    """Read an AV1 vector map, optionally keeping only the lanes near some points.

    Args:
        map_xml: The ``*_vector_map.xml`` file (parsed once per process and cached).
        near: ``[M, 2]`` points; a lane is kept when one of its centerline points lies within ``radius`` of one.
            ``None`` keeps every lane.
        radius: Metres.

    Returns:
        The map (lanes in file order, centerline = the way's node coordinates ``[P, 2]``, lane type
        ``"VEHICLE"``) and, per kept lane id, ``{"turn_direction": str, "has_traffic_control": bool}``.

    Raises:
        FiMDataError: On a missing file, malformed XML, a bad node or tag, or a way referring to a missing node.

    """
    path = Path(map_xml)
    if not path.is_file():
        raise FiMDataError(path, "map_xml", "an existing AV1 vector map file", "no such file")
    stat = path.stat()
    lanes, attributes = _parse_map(str(path.resolve()), stat.st_mtime_ns, stat.st_size)
    if near is not None and lanes:
        near = np.asarray(near, dtype=np.float64).reshape(-1, 2)
        if near.size == 0:
            lanes = ()
        else:
            points = np.concatenate([lane.centerline for lane in lanes])
            dist, _ = cKDTree(near).query(points, distance_upper_bound=radius)
            starts = np.cumsum([0] + [len(lane.centerline) for lane in lanes[:-1]])
            lanes = tuple(lane for lane, d in zip(lanes, np.minimum.reduceat(dist, starts), strict=True) if d <= radius)
    return SceneMap(lanes=lanes), {lane.lane_id: dict(attributes[lane.lane_id]) for lane in lanes}


@functools.lru_cache(maxsize=2)
def _parse_map(path: str, _mtime: int, _size: int) -> tuple[tuple[LaneSegment, ...], dict[str, dict[str, object]]]:
    nodes: dict[str, tuple[float, float]] = {}
    ways: list[tuple[str, list[str], dict[str, list[str]]]] = []
    try:
        for _, elem in ET.iterparse(path, events=("end",)):
            if elem.tag == "node":
                try:
                    nodes[elem.attrib["id"]] = (float(elem.attrib["x"]), float(elem.attrib["y"]))
                except (KeyError, ValueError) as exc:
                    raise FiMDataError(path, "node", "id, x and y attributes (numbers)", str(elem.attrib)) from exc
                elem.clear()
            elif elem.tag == "way":
                ways.append(_way_record(path, elem))
                elem.clear()
    except ET.ParseError as exc:
        raise FiMDataError(path, "xml", "well-formed XML", str(exc)) from exc
    lanes, attributes = [], {}
    for lane_id, refs, tags in ways:  # resolved after the parse: nodes may come after the ways using them
        lane, attributes[lane_id] = _lane(path, lane_id, refs, tags, nodes)
        lanes.append(lane)
    return tuple(lanes), attributes


def _way_record(path: str, elem: ET.Element) -> tuple[str, list[str], dict[str, list[str]]]:
    """``(lane_id, node refs, tag key -> values)`` of one ``<way>``."""
    lane_id = elem.attrib.get("lane_id")
    if not lane_id:
        raise FiMDataError(path, "way.lane_id", "a lane_id attribute on every way", str(elem.attrib))
    refs = [nd.attrib.get("ref", "") for nd in elem.iter("nd")]
    tags: dict[str, list[str]] = {}
    for tag in elem.iter("tag"):
        if "k" not in tag.attrib or "v" not in tag.attrib:
            raise FiMDataError(path, f"way[{lane_id}].tag", "k and v attributes", str(tag.attrib))
        tags.setdefault(tag.attrib["k"], []).append(tag.attrib["v"])
    return lane_id, refs, tags


def _lane(
    path: str, lane_id: str, refs: list[str], tags: dict[str, list[str]], nodes: dict[str, tuple[float, float]]
) -> tuple[LaneSegment, dict[str, object]]:
    where = f"way[{lane_id}]"
    missing = [r for r in refs if r not in nodes]
    if missing:
        raise FiMDataError(path, f"{where}.nd", "references to nodes of the map", f"missing {missing[0]!r}")
    if len(refs) < 2:
        raise FiMDataError(path, f"{where}.nd", "at least 2 nodes", str(len(refs)))

    def flag(key: str) -> bool:
        value = tags.get(key, ["False"])[0]
        if value not in ("True", "False"):
            raise FiMDataError(path, f"{where}.{key}", '"True" or "False"', repr(value))
        return value == "True"

    def neighbour(key: str) -> str | None:
        value = tags.get(key, ["None"])[0]
        return None if value == "None" else value

    centerline = np.asarray([nodes[r] for r in refs], dtype=np.float64)
    check_points(path, f"{where}.nd", centerline, min_points=2)  # float() reads "inf" and "nan" too
    centerline.flags.writeable = False  # shared between scenes through the parse cache
    lane = LaneSegment(
        lane_id=lane_id,
        centerline=centerline,
        lane_type="VEHICLE",
        is_intersection=flag("is_intersection"),
        left_neighbor=neighbour("l_neighbor_id"),
        right_neighbor=neighbour("r_neighbor_id"),
        predecessors=tuple(tags.get("predecessor", ())),
        successors=tuple(tags.get("successor", ())),
    )
    attrs = {
        "turn_direction": tags.get("turn_direction", ["NONE"])[0],
        "has_traffic_control": flag("has_traffic_control"),
    }
    return lane, attrs
