"""INTERACTION dataset reader: track CSVs + a Lanelet2 OSM map -> prediction windows as :class:`Scene` objects.

Tracks: the INTERACTION CSV format, ``track_id, frame_id, timestamp_ms, agent_type, x, y, vx, vy, psi_rad,
length, width`` at 10 Hz in the map's metric frame; pedestrian files (``pedestrian_tracks_NNN.csv``) leave
``psi_rad``, ``length`` and ``width`` empty. A *recorded* track file covers minutes of one location and is cut
into windows the way the INTERACTION prediction benchmark cuts its cases: 1 s of history (10 steps, the last
being the current one) and 3 s of future (30 steps), both configurable. The benchmark's own CSVs (with a
``case_id`` column, and for the test sets ``track_to_predict``) are read one scene per case.

Map: Lanelet2 OSM XML. Chosen: a plain XML reader (``xml.etree``) with ``pyproj`` for the projection, not the
``lanelet2`` package. Lanelet2 ships compiled wheels for Linux x86-64 only (manylinux 2.31) and would bring a
C++ map library, routing graph and traffic rules where the reader needs points, ways and lanelet relations;
``pyproj`` has wheels for every platform and is the reference implementation of the projection. Lanelet2's
conventions are kept: nodes' ``lat``/``lon`` are projected with UTM (WGS84) in the zone of the map origin and
the origin's projection is subtracted (INTERACTION maps use the origin (0, 0): UTM zone 31), which is the
frame of the track CSVs; each lanelet's left and right bounds are first oriented so that the left bound lies
to the left of the right one (a way may be stored in either direction); a lanelet follows another where both
bounds continue through the same end nodes, and two lanelets are neighbours where one's left bound is the
other's right bound in the same direction.
"""

from __future__ import annotations

import csv
import functools
import math
import re
import xml.etree.ElementTree as ET
from collections.abc import Sequence
from os import PathLike
from pathlib import Path
from typing import Any

import numpy as np
from pyproj import Proj

from fim_env.errors import FiMDataError
from fim_env.geometry import resample_polyline
from fim_env.scenes.agent_types import AgentType
from fim_env.scenes.checks import MAX_STEPS, check_count, check_file_size, check_scene_size, xml_root
from fim_env.scenes.frame_rate import nominal_frame_rate
from fim_env.scenes.scene import LaneSegment, Scene, SceneMap

__all__ = [
    "INTERACTION_AGENT_TYPES",
    "find_interaction_map",
    "load_interaction",
    "load_lanelet2_map",
]

INTERACTION_AGENT_TYPES: dict[str, AgentType] = {
    "car": AgentType.VEHICLE,
    "truck": AgentType.VEHICLE,
    "bus": AgentType.BUS,
    "motorcycle": AgentType.MOTORCYCLIST,
    "bicycle": AgentType.CYCLIST,
    "pedestrian": AgentType.PEDESTRIAN,
    # INTERACTION does not tell pedestrians from cyclists; both are vulnerable road users at walking to
    # cycling speed, read as pedestrians.
    "pedestrian/bicycle": AgentType.PEDESTRIAN,
}
"""``agent_type`` values and the :class:`AgentType` each maps to."""

HISTORY_STEPS = 10
"""Steps of history including the current one (1 s at 10 Hz, as the INTERACTION prediction benchmark)."""
FUTURE_STEPS = 30
"""Steps after the current one (3 s at 10 Hz)."""

_REQUIRED = ("track_id", "frame_id", "timestamp_ms", "agent_type", "x", "y", "vx", "vy")
_OPTIONAL_NUMBERS = ("psi_rad", "length", "width")
_TARGET_TYPES = frozenset({AgentType.VEHICLE, AgentType.BUS, AgentType.MOTORCYCLIST})
_TIME_TOLERANCE_MS = 1.0
_SPLIT_SUFFIX = re.compile(r"_(train|val|obs|test|test_conditional|test_single|test_multi)$")

# Lanelet2 vocabulary
_VEHICLE_SUBTYPES = {
    "road": "VEHICLE",
    "highway": "VEHICLE",
    "play_street": "VEHICLE",
    "emergency_lane": "VEHICLE",
    "parking": "VEHICLE",
    "bus_lane": "BUS",
    "bicycle_lane": "BIKE",
}
_PEDESTRIAN_SUBTYPES = frozenset({"walkway", "stairs", "exit"})
_ROAD_LINE_TYPES = frozenset(
    {
        "line_thin",
        "line_thick",
        "curbstone",
        "road_border",
        "guard_rail",
        "wall",
        "fence",
        "stop_line",
        "pedestrian_marking",
        "zebra_marking",
        "bike_marking",
    }
)
_MIN_CENTERLINE_POINTS = 10


def load_interaction(
    tracks_csv: str | PathLike[str] | Sequence[str | PathLike[str]],
    map_osm: str | PathLike[str] | None = None,
    *,
    history_steps: int = HISTORY_STEPS,
    future_steps: int = FUTURE_STEPS,
    stride: int | None = None,
    with_pedestrians: bool = True,
    origin: tuple[float, float] = (0.0, 0.0),
) -> list[Scene]:
    """Read INTERACTION tracks and their Lanelet2 map as prediction windows.

    A recorded track file (no ``case_id`` column) is cut into windows of ``history_steps + future_steps``
    consecutive frames, starting at the first frame and every ``stride`` frames after it; a window's
    ``current_index`` is ``history_steps - 1``. Its agents are the tracks seen in it, its targets the
    vehicles (``car``, ``truck``, ...) seen at every one of its steps (a complete history and future), in
    order of first appearance, the first one focal; windows without such a vehicle are left out. A benchmark
    CSV (with ``case_id``) gives one scene per case, current step ``history_steps - 1`` of the case; its
    targets are the ``track_to_predict`` tracks where that column exists.

    Arrays: positions ``x, y``, velocities ``vx, vy``, headings ``psi_rad`` (rows without one, i.e.
    pedestrians, take the direction of their velocity), sizes (``length``, ``width``) of the track's first row
    (NaN where empty), ``valid`` where the track has a row. Timestamps are seconds from the window's first
    frame, ``frame_rate`` the rate of ``timestamp_ms`` (10 Hz). No agent is the recording vehicle
    (``ego_index`` is None: the data come from drones and fixed cameras).

    Args:
        tracks_csv: One track CSV, or several of one recording (e.g. its vehicle and pedestrian files).
        map_osm: The Lanelet2 map; ``None`` looks for it with :func:`find_interaction_map`.
        history_steps: Steps up to and including the current one.
        future_steps: Steps after the current one.
        stride: Frames between the starts of consecutive windows (default: the window length, so that
            windows do not overlap, as the benchmark's cases).
        with_pedestrians: With a single ``vehicle_tracks_NNN.csv``, also read ``pedestrian_tracks_NNN.csv``
            next to it where it exists.
        origin: The map's (lat, lon) origin (INTERACTION: (0, 0)).

    Returns:
        The windows (or cases), in time order.

    Raises:
        FiMDataError: For a missing file or map, a missing column, a value that is not a number, duplicate
            (track, frame) rows, a track whose agent type changes, an unknown agent type, timestamps that are
            not ``frame_id`` times a fixed step, or a malformed map (see :func:`load_lanelet2_map`).
        ValueError: For ``history_steps < 1``, ``future_steps < 0`` or ``stride < 1``.

    """
    if history_steps < 1 or future_steps < 0 or (stride is not None and stride < 1):
        raise ValueError(
            f"need history_steps >= 1, future_steps >= 0, stride >= 1; got {history_steps}, {future_steps}, {stride}"
        )
    files = [Path(tracks_csv)] if isinstance(tracks_csv, str | PathLike) else [Path(p) for p in tracks_csv]
    if not files:
        raise ValueError("tracks_csv names no file")
    if with_pedestrians and len(files) == 1:
        match = re.fullmatch(r"vehicle_tracks_(\d+)\.csv", files[0].name)
        sibling = files[0].with_name(f"pedestrian_tracks_{match.group(1)}.csv") if match else None
        if sibling is not None and sibling.is_file():
            files.append(sibling)
    map_path = find_interaction_map(files[0]) if map_osm is None else Path(map_osm)
    scene_map = load_lanelet2_map(map_path, origin=origin)
    table = _read_tracks(files)
    location = map_path.stem
    where = str(files[0])
    length = history_steps + future_steps
    if table["case_id"] is not None:
        cases = table["case_id"]
        order = np.argsort(cases, kind="stable")  # a case's rows stay in file order
        ids, starts = np.unique(cases[order], return_index=True)
        rows_of = dict(zip(ids.tolist(), np.split(order, starts[1:]), strict=True))
        return [
            _case_scene(table, case, rows_of[case], scene_map, location, where, history_steps, map_path)
            for case in dict.fromkeys(cases.tolist())
        ]
    grid = _Grid(table, where)
    step = length if stride is None else stride
    scenes = []
    for start in range(0, grid.num_frames - length + 1, step):
        scene = grid.window(start, start + length, history_steps - 1, scene_map, location, map_path)
        if scene is not None:
            scenes.append(scene)
    return scenes


def find_interaction_map(tracks_csv: str | PathLike[str]) -> Path:
    """The Lanelet2 map of a track CSV in the INTERACTION folder layout.

    Looks for ``<location>.osm`` next to the CSV, in ``../maps`` and in ``../../maps``, where the location is
    the CSV's folder name (``recorded_trackfiles/<location>/vehicle_tracks_000.csv``) or its stem without a
    split suffix (``train/<location>_train.csv``); failing that, the only ``.osm`` file next to the CSV.

    Raises:
        FiMDataError: If no map is found.
    """
    path = Path(tracks_csv)
    folder = path.parent
    names = dict.fromkeys([folder.name, _SPLIT_SUFFIX.sub("", path.stem)])
    dirs = [folder, folder.parent / "maps", folder.parent.parent / "maps"]
    for name in names:
        for d in dirs:
            candidate = d / f"{name}.osm"
            if candidate.is_file():
                return candidate
    local = sorted(folder.glob("*.osm"))
    if len(local) == 1:
        return local[0]
    tried = ", ".join(str(d / f"{n}.osm") for n in names for d in dirs)
    raise FiMDataError(path, "map_osm", f"a Lanelet2 map (pass map_osm, or place it at one of: {tried})", "none found")


# ---------------------------------------------------------------------------------------------------- tracks
def _read_tracks(files: list[Path]) -> dict[str, Any]:
    """All rows of the CSVs as column arrays (numbers float64, ids and types str)."""
    cols: dict[str, list] = {name: [] for name in (*_REQUIRED, *_OPTIONAL_NUMBERS, "case_id", "track_to_predict")}
    source_rows: list[tuple[str, int]] = []
    has_case = has_ttp = None
    for path in files:
        check_file_size(path, "tracks_csv", "INTERACTION track CSV")
        try:
            with open(path, newline="", encoding="utf-8") as fh:
                reader = csv.reader(fh)
                header = [h.strip() for h in next(reader, [])]
                missing = [c for c in _REQUIRED if c not in header]
                if missing:
                    raise FiMDataError(
                        path, ", ".join(missing), "the INTERACTION columns " + ", ".join(_REQUIRED), "missing"
                    )
                file_case, file_ttp = "case_id" in header, "track_to_predict" in header
                if has_case is None:
                    has_case, has_ttp = file_case, file_ttp
                elif (has_case, has_ttp) != (file_case, file_ttp):
                    raise FiMDataError(path, "case_id", "the same columns as " + str(files[0]), "other columns")
                index = {name: header.index(name) for name in cols if name in header}
                for r, row in enumerate(reader, start=2):
                    if not row:
                        continue
                    if len(row) != len(header):
                        raise FiMDataError(path, f"row {r}", f"{len(header)} comma-separated values", f"{len(row)}")
                    for name, k in index.items():
                        cols[name].append(row[k].strip())
                    source_rows.append((str(path), r))
        except (OSError, UnicodeDecodeError, csv.Error) as exc:
            raise FiMDataError(path, "csv", "a readable UTF-8 CSV file", f"{type(exc).__name__}: {exc}") from exc
    if not source_rows:
        raise FiMDataError(files[0], "rows", "at least one track row", "none")
    out: dict[str, Any] = {"track_id": np.asarray(cols["track_id"], dtype=str), "rows": source_rows}
    for name in ("frame_id", "timestamp_ms", "x", "y", "vx", "vy"):
        out[name] = _numbers(cols[name], name, source_rows, required=True)
    for name in _OPTIONAL_NUMBERS:
        out[name] = _numbers(cols[name], name, source_rows, required=False) if cols[name] else None
    out["agent_type"] = np.asarray(cols["agent_type"], dtype=str)
    unknown = sorted(set(out["agent_type"].tolist()) - set(INTERACTION_AGENT_TYPES))
    if unknown:
        row = source_rows[int(np.flatnonzero(out["agent_type"] == unknown[0])[0])]
        raise FiMDataError(
            row[0], f"agent_type (row {row[1]})", "one of " + ", ".join(INTERACTION_AGENT_TYPES), repr(unknown[0])
        )
    frames = out["frame_id"]
    if not np.array_equal(frames, np.round(frames)):
        row = source_rows[int(np.flatnonzero(frames != np.round(frames))[0])]
        raise FiMDataError(row[0], f"frame_id (row {row[1]})", "an integer frame number")
    out["frame_id"] = frames.astype(np.int64)
    out["case_id"] = _numbers(cols["case_id"], "case_id", source_rows, True).astype(np.int64) if has_case else None
    out["track_to_predict"] = (
        _numbers(cols["track_to_predict"], "track_to_predict", source_rows, True) > 0 if has_ttp else None
    )
    return out


def _numbers(values: list[str], name: str, rows: list[tuple[str, int]], required: bool) -> np.ndarray:
    out = np.empty(len(values), dtype=np.float64)
    for k, text in enumerate(values):
        if not text and not required:
            out[k] = np.nan
            continue
        try:
            out[k] = float(text)
        except ValueError:
            out[k] = np.nan
        if not math.isfinite(out[k]):
            path, r = rows[k]
            raise FiMDataError(
                path, f"{name} (row {r})", "a finite number" + ("" if required else " or empty"), repr(text)
            )
    return out


class _Grid:
    """The rows of one recording (or case), indexed by track and frame, cut into windows on demand.

    Only a window's ``[tracks, steps]`` arrays are ever allocated, never the whole recording's.
    """

    def __init__(self, table: dict[str, Any], where: str, rows: np.ndarray | None = None) -> None:
        sel = np.arange(len(table["rows"])) if rows is None else rows
        self.table, self.sel, self.where = table, sel, where
        frames = table["frame_id"][sel]
        uniq, first, inverse = np.unique(table["track_id"][sel], return_index=True, return_inverse=True)
        order = np.argsort(first, kind="stable")
        rank = np.empty_like(order)
        rank[order] = np.arange(order.size)
        self.agent = rank[inverse.reshape(-1)]
        self.track_ids = uniq[order]
        self.first_row = sel[first[order]]
        self.f0 = int(frames.min())
        self.frame = frames - self.f0
        self.num_frames = int(self.frame.max()) + 1
        check_count(where, "frame_id", self.num_frames, MAX_STEPS, "frames from the first to the last")
        self._check()
        self.dt_ms = self._step_ms()
        self.by_frame = np.argsort(self.frame, kind="stable")
        self.sorted_frames = self.frame[self.by_frame]
        psi = table["psi_rad"][sel] if table["psi_rad"] is not None else np.full(sel.size, np.nan)
        vx, vy = table["vx"][sel], table["vy"][sel]
        self.pos = np.stack([table["x"][sel], table["y"][sel]], axis=1)
        self.vel = np.stack([vx, vy], axis=1)
        self.head = np.where(np.isfinite(psi), psi, np.arctan2(vy, vx))
        types = table["agent_type"]
        self.types = np.asarray([int(INTERACTION_AGENT_TYPES[types[r]]) for r in self.first_row], dtype=np.int8)
        sizes = [
            np.full(uniq.size, np.nan) if table[k] is None else table[k][self.first_row] for k in ("length", "width")
        ]
        self.sizes = np.stack(sizes, axis=1)
        self.sizes[~(self.sizes > 0)] = np.nan
        self.files = sorted({table["rows"][int(r)][0] for r in self.first_row})

    def _row(self, k: int) -> tuple[str, int]:
        return self.table["rows"][int(self.sel[k])]

    def _check(self) -> None:
        keys = self.agent * self.num_frames + self.frame
        uniq, counts = np.unique(keys, return_counts=True)
        if (counts > 1).any():
            key = int(uniq[np.argmax(counts > 1)])
            path, r = self._row(int(np.flatnonzero(keys == key)[1]))
            raise FiMDataError(
                path,
                f"(track_id, frame_id) (row {r})",
                "one row per track and frame",
                f"two for track {self.track_ids[key // self.num_frames]} at frame {self.f0 + key % self.num_frames}",
            )
        types = self.table["agent_type"][self.sel]
        changed = types != types[np.searchsorted(self.sel, self.first_row)][self.agent]
        if changed.any():
            path, r = self._row(int(np.flatnonzero(changed)[0]))
            raise FiMDataError(path, f"agent_type (row {r})", "one agent type per track", "a changed type")

    def _step_ms(self) -> float:
        stamps = self.table["timestamp_ms"][self.sel]
        frames, first = np.unique(self.frame, return_index=True)
        if frames.size < 2:
            return 100.0
        dt = float(np.median(np.diff(stamps[first]) / np.diff(frames)))
        off = np.abs(stamps - (stamps[first[0]] + self.frame * dt))
        if not dt > 0 or (off > _TIME_TOLERANCE_MS).any():
            path, r = self._row(int(np.argmax(off)))
            raise FiMDataError(
                path,
                f"timestamp_ms (row {r})",
                f"frame_id times a fixed step ({dt:g} ms) from the first frame",
                f"{off.max():g} ms off",
            )
        return dt

    def window(
        self,
        start: int,
        stop: int,
        current: int,
        scene_map: SceneMap,
        location: str,
        map_path: Path,
        *,
        scenario_id: str | None = None,
        targets: np.ndarray | None = None,
    ) -> Scene | None:
        """The scene of frames ``[start, stop)`` (offsets from the first frame), or None without a target.

        ``targets`` are indices into the recording's tracks; None picks the vehicles seen at every step.
        """
        lo, hi = np.searchsorted(self.sorted_frames, [start, stop])
        rows = self.by_frame[lo:hi]
        present = np.unique(self.agent[rows])
        steps = stop - start
        check_scene_size(self.where, "frame_id", present.size, steps)
        local = np.searchsorted(present, self.agent[rows])
        step = self.frame[rows] - start
        valid = np.zeros((present.size, steps), dtype=bool)
        valid[local, step] = True
        if targets is None:
            full = valid.all(axis=1) & np.isin(self.types[present], [int(t) for t in _TARGET_TYPES])
            keep = np.flatnonzero(full)
        else:
            keep = np.flatnonzero(np.isin(present, targets))
        if keep.size == 0:
            return None
        pos, vel = np.zeros((present.size, steps, 2)), np.zeros((present.size, steps, 2))
        head = np.zeros((present.size, steps))
        pos[local, step], vel[local, step], head[local, step] = self.pos[rows], self.vel[rows], self.head[rows]
        timestamps = np.arange(steps) * self.dt_ms / 1000.0
        return Scene(
            scenario_id=scenario_id or f"{location}/{Path(self.files[0]).stem}@{self.f0 + start}",
            source="interaction",
            frame_rate=nominal_frame_rate(timestamps) if steps > 1 else 1000.0 / self.dt_ms,
            timestamps=timestamps,
            current_index=current,
            track_ids=self.track_ids[present],
            agent_types=self.types[present],
            positions=pos,
            headings=head,
            velocities=vel,
            valid=valid,
            sizes=self.sizes[present],
            focal_index=int(keep[0]),
            target_indices=keep.astype(np.int64),
            map=scene_map,
            city=location,
            source_file=self.where,
            metadata={
                "dataset": "interaction",
                "location": location,
                "first_frame": self.f0 + start,
                "map_file": str(map_path),
                "track_files": self.files,
            },
        )


def _case_scene(
    table: dict[str, Any],
    case: int,
    rows: np.ndarray,
    scene_map: SceneMap,
    location: str,
    where: str,
    history: int,
    map_path: Path,
) -> Scene:
    grid = _Grid(table, where, rows)
    current = min(history, grid.num_frames) - 1
    args = (0, grid.num_frames, current, scene_map, location, map_path)
    name = f"{location}/{Path(where).stem}#case{case}"
    if table["track_to_predict"] is not None:
        flagged = sorted(set(table["track_id"][rows][table["track_to_predict"][rows]].tolist()))
        scene = grid.window(*args, scenario_id=name, targets=np.flatnonzero(np.isin(grid.track_ids, flagged)))
        if scene is None:
            raise FiMDataError(where, f"track_to_predict (case {case})", "at least one track to predict", "none")
        return scene
    scene = grid.window(*args, scenario_id=name)
    if scene is None:  # a test case has no future: any agent seen at the current step
        scene = grid.window(*args, scenario_id=name, targets=np.unique(grid.agent[grid.frame == current]))
    if scene is None:
        raise FiMDataError(where, f"case_id {case}", "a track observed at the current step", "none")
    return scene


# ---------------------------------------------------------------------------------------------------- map
def load_lanelet2_map(map_osm: str | PathLike[str], *, origin: tuple[float, float] = (0.0, 0.0)) -> SceneMap:
    """Read a Lanelet2 OSM map into a :class:`SceneMap` (cached per file, modification time and origin).

    Lanes: every ``type=lanelet`` relation of a road-user subtype (``road``, ``highway``, ``bus_lane``,
    ``bicycle_lane``, ...; a missing subtype is ``road``) becomes a :class:`LaneSegment` with the relation id as
    its id, its oriented left/right bounds, the centerline from its ``centerline`` member where it has one and
    otherwise the mean of the two bounds resampled by arc length to ``max(Pl, Pr, 10)`` points, successors and
    predecessors by shared end nodes, and same-direction neighbours by shared bounds. A lanelet tagged
    ``one_way=no`` is also read backwards, as the lane ``<id>_rev``. ``crosswalk`` lanelets become crosswalk
    polygons; ``walkway``/``stairs`` lanelets are left out. Drivable areas are the lanes' polygons; road lines
    are the painted and physical ways (``line_thin``, ``line_thick``, ``curbstone``, ``stop_line``, ...).

    Args:
        map_osm: The ``.osm`` file.
        origin: (lat, lon) of the map origin; the UTM zone is the origin's.

    Raises:
        FiMDataError: For a missing or malformed file, a node without numeric ``lat``/``lon``, a way naming a
            node that does not exist, or a lanelet without exactly one left and one right bound way (or with a
            bound of fewer than two nodes).

    """
    path = Path(map_osm)
    check_file_size(path, "map_osm", "Lanelet2 OSM map")
    stat = path.stat()
    return _parse_lanelet2(str(path.resolve()), stat.st_mtime_ns, stat.st_size, (float(origin[0]), float(origin[1])))


@functools.lru_cache(maxsize=8)
def _parse_lanelet2(path: str, _mtime: int, _size: int, origin: tuple[float, float]) -> SceneMap:
    root = xml_root(path, "osm", "Lanelet2 OSM XML file")
    xy = _project_nodes(root, path, origin)
    ways: dict[str, tuple[list[str], dict[str, str]]] = {}
    for way in root.iter("way"):
        wid = way.get("id")
        refs = [nd.get("ref", "") for nd in way.iter("nd")]
        missing = [r for r in refs if r not in xy]
        if wid is None or missing:
            raise FiMDataError(
                path, f"way {wid}.nd", "references to nodes of the file", repr(missing[0]) if missing else "no id"
            )
        ways[wid] = (refs, _tags(way))
    lanelets, crosswalks = [], []
    for rel in root.iter("relation"):
        tags = _tags(rel)
        if tags.get("type") != "lanelet":
            continue
        oriented = _oriented_bounds(rel, ways, xy, path)
        subtype = tags.get("subtype", "road")
        if subtype == "crosswalk":
            left, right = (_xy(ids, xy) for ids in (oriented["left"][0], oriented["right"][0]))
            crosswalks.append(np.concatenate([left, right[::-1]]))
        elif subtype not in _PEDESTRIAN_SUBTYPES:
            lane_type = _VEHICLE_SUBTYPES.get(subtype, subtype.upper())
            lanelets.append((rel.get("id"), lane_type, oriented))
            if tags.get("one_way") == "no":
                back = {
                    "left": (oriented["right"][0][::-1], oriented["right"][1], not oriented["right"][2]),
                    "right": (oriented["left"][0][::-1], oriented["left"][1], not oriented["left"][2]),
                    "centerline": None if oriented["centerline"] is None else oriented["centerline"][::-1],
                }
                lanelets.append((f"{rel.get('id')}_rev", lane_type, back))
    lanes = _connect(lanelets, xy)
    lines = tuple(
        _xy(refs, xy) for refs, tags in ways.values() if tags.get("type") in _ROAD_LINE_TYPES and len(refs) >= 2
    )
    drivable = tuple(np.concatenate([lane.left_boundary, lane.right_boundary[::-1]]) for lane in lanes)
    return SceneMap(lanes=lanes, drivable_areas=drivable, crosswalks=tuple(crosswalks), road_lines=lines)


def _tags(elem: ET.Element) -> dict[str, str]:
    return {t.get("k", ""): t.get("v", "") for t in elem.iter("tag")}


def _project_nodes(root: ET.Element, path: str, origin: tuple[float, float]) -> dict[str, np.ndarray]:
    ids, lat, lon = [], [], []
    for node in root.iter("node"):
        nid = node.get("id")
        try:
            la, lo = float(node.get("lat", "")), float(node.get("lon", ""))
        except ValueError as exc:
            raise FiMDataError(path, f"node {nid}.lat/lon", "numeric lat and lon attributes", str(exc)) from exc
        if nid is None or not (math.isfinite(la) and math.isfinite(lo)):
            raise FiMDataError(path, f"node {nid}", "an id and finite lat/lon", f"lat={la}, lon={lo}")
        ids.append(nid)
        lat.append(la)
        lon.append(lo)
    lat0, lon0 = origin
    zone = int(math.floor((lon0 + 180.0) / 6.0)) % 60 + 1
    proj = Proj(proj="utm", zone=zone, ellps="WGS84", south=lat0 < 0)
    x0, y0 = proj(lon0, lat0)
    if not ids:
        return {}
    x, y = proj(np.asarray(lon), np.asarray(lat))
    pts = np.stack([np.asarray(x) - x0, np.asarray(y) - y0], axis=1)
    return dict(zip(ids, pts, strict=True))


def _xy(refs: Sequence[str], xy: dict[str, np.ndarray]) -> np.ndarray:
    return np.stack([xy[r] for r in refs])


def _side(line: np.ndarray, point: np.ndarray) -> float:
    """> 0 where ``point`` lies left of the polyline (at its nearest segment), < 0 right of it."""
    a, d = line[:-1], np.diff(line, axis=0)
    norm = np.maximum((d * d).sum(axis=1), 1e-12)
    u = np.clip(((point - a) * d).sum(axis=1) / norm, 0.0, 1.0)
    k = int(np.argmin(((a + u[:, None] * d - point) ** 2).sum(axis=1)))
    return float(d[k, 0] * (point[1] - a[k, 1]) - d[k, 1] * (point[0] - a[k, 0]))


def _oriented_bounds(rel: ET.Element, ways: dict, xy: dict, path: str) -> dict[str, Any]:
    """``{"left"|"right": (node ids, way id, reversed?), "centerline": points or None}``, bounds oriented."""
    rid = rel.get("id")
    found: dict[str, list[str]] = {"left": [], "right": [], "centerline": []}
    for member in rel.iter("member"):
        role = member.get("role", "")
        if role in found and member.get("type") == "way":
            found[role].append(member.get("ref", ""))
    out: dict[str, Any] = {}
    for role in ("left", "right"):
        refs = found[role]
        if len(refs) != 1 or refs[0] not in ways:
            what = f"{len(refs)} members" if len(refs) != 1 else f"way {refs[0]!r}, not in the file"
            raise FiMDataError(path, f"relation {rid}.{role}", f"exactly one existing way with role {role!r}", what)
        nodes = ways[refs[0]][0]
        if len(nodes) < 2:
            raise FiMDataError(path, f"relation {rid}.{role}", "a bound way of at least two nodes", f"{len(nodes)}")
        out[role] = (nodes, refs[0], False)
    left, right = _xy(out["left"][0], xy), _xy(out["right"][0], xy)
    if _side(left, resample_polyline(right, 3)[1]) > 0:
        out["left"] = (out["left"][0][::-1], out["left"][1], True)
        left = left[::-1]
    if _side(right, resample_polyline(left, 3)[1]) < 0:
        out["right"] = (out["right"][0][::-1], out["right"][1], True)
    center = None
    if found["centerline"] and found["centerline"][0] in ways and len(ways[found["centerline"][0]][0]) >= 2:
        center = _xy(ways[found["centerline"][0]][0], xy)
        if np.linalg.norm(center[0] - left[0]) > np.linalg.norm(center[-1] - left[0]):
            center = center[::-1]
    out["centerline"] = center
    return out


def _connect(lanelets: list[tuple[str, str, dict]], xy: dict) -> tuple[LaneSegment, ...]:
    starts: dict[tuple[str, str], list[str]] = {}
    ends: dict[tuple[str, str], list[str]] = {}
    right_of: dict[tuple[str, bool], str] = {}
    left_of: dict[tuple[str, bool], str] = {}
    for lid, _, b in lanelets:
        starts.setdefault((b["left"][0][0], b["right"][0][0]), []).append(lid)
        ends.setdefault((b["left"][0][-1], b["right"][0][-1]), []).append(lid)
        right_of[(b["right"][1], b["right"][2])] = lid
        left_of[(b["left"][1], b["left"][2])] = lid
    lanes = []
    for lid, lane_type, b in lanelets:
        left, right = _xy(b["left"][0], xy), _xy(b["right"][0], xy)
        center = b["centerline"]
        if center is None:
            num = max(len(left), len(right), _MIN_CENTERLINE_POINTS)
            center = 0.5 * (resample_polyline(left, num) + resample_polyline(right, num))
        lanes.append(
            LaneSegment(
                lane_id=str(lid),
                centerline=center,
                lane_type=lane_type,
                left_neighbor=right_of.get((b["left"][1], b["left"][2])),
                right_neighbor=left_of.get((b["right"][1], b["right"][2])),
                predecessors=tuple(p for p in ends.get((b["left"][0][0], b["right"][0][0]), []) if p != lid),
                successors=tuple(s for s in starts.get((b["left"][0][-1], b["right"][0][-1]), []) if s != lid),
                left_boundary=left,
                right_boundary=right,
            )
        )
    return tuple(lanes)
