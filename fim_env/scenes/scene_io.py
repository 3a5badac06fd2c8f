"""Save a :class:`Scene` to a single ``.npz`` file and read it back (no pickle; arrays and JSON only)."""

from __future__ import annotations

import json
import math
import os
import zipfile
from collections.abc import Callable
from os import PathLike
from pathlib import Path
from typing import IO, Any

import numpy as np
from numpy.lib import format as npy_format

from fim_env.errors import FiMDataError
from fim_env.scenes.checks import (
    MAX_AGENTS,
    MAX_FILE_BYTES,
    MAX_LANE_LINKS,
    MAX_LANES,
    MAX_MAP_FEATURES,
    check_count,
    describe,
    is_integer,
    is_real,
)
from fim_env.scenes.scene import LaneSegment, Scene, SceneMap

_AGENT_ARRAYS = ("timestamps", "track_ids", "agent_types", "positions", "headings", "velocities", "valid", "sizes")
_POLYGON_GROUPS = ("drivable_areas", "crosswalks", "road_lines")
FORMAT = "fim-scene-v1"


def save_scene_npz(scene: Scene, path: str | PathLike[str]) -> Path:
    """Write ``scene`` to ``path`` (``.npz``) atomically: a temporary file renamed into place.

    Metadata must be JSON-serialisable (numpy scalars and arrays are converted).
    """
    path = Path(path)
    arrays: dict[str, np.ndarray] = {name: np.asarray(getattr(scene, name)) for name in _AGENT_ARRAYS}
    arrays["track_ids"] = arrays["track_ids"].astype(str)
    lanes = []
    for k, lane in enumerate(scene.map.lanes):
        arrays[f"lane{k}_centerline"] = lane.centerline
        for side in ("left_boundary", "right_boundary"):
            if getattr(lane, side) is not None:
                arrays[f"lane{k}_{side}"] = getattr(lane, side)
        lanes.append(
            {
                "lane_id": lane.lane_id,
                "lane_type": lane.lane_type,
                "is_intersection": bool(lane.is_intersection),
                "left_neighbor": lane.left_neighbor,
                "right_neighbor": lane.right_neighbor,
                "predecessors": list(lane.predecessors),
                "successors": list(lane.successors),
            }
        )
    counts = {}
    for group in _POLYGON_GROUPS:
        polys = getattr(scene.map, group)
        counts[group] = len(polys)
        for k, poly in enumerate(polys):
            arrays[f"{group}{k}"] = poly
    header = {
        "format": FORMAT,
        "scenario_id": scene.scenario_id,
        "source": scene.source,
        "frame_rate": scene.frame_rate,
        "current_index": scene.current_index,
        "focal_index": scene.focal_index,
        "target_indices": [int(i) for i in scene.target_indices],
        "ego_index": scene.ego_index,
        "city": scene.city,
        "lanes": lanes,
        "polygons": counts,
        "metadata": json.loads(json.dumps(scene.metadata, default=_jsonable)),
    }
    arrays["header"] = np.asarray(json.dumps(header))
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with open(tmp, "wb") as handle:
        np.savez_compressed(handle, **arrays)
    os.replace(tmp, path)
    return path


def load_scene_npz(path: str | PathLike[str]) -> Scene:
    """Read a scene written by :func:`save_scene_npz`.

    The archive is checked before any array is unpacked: at most ``MAX_FILE_BYTES`` unpacked in all, and
    every array no larger than the bytes the archive declares for it. The header's fields must have their
    types (strings, integers, lists of lane ids, ...), and the scene :meth:`Scene.validate`'s bounds.

    Raises:
        FiMDataError: If the file is missing, unreadable or not a scene file, or a field or array is missing,
            of the wrong type or out of bounds.
    """
    path = Path(path)
    if not path.is_file():
        raise FiMDataError(path, "file", "an existing .npz scene file")
    arrays = _read_arrays(path)
    header = _read_header(path, arrays)
    lanes = tuple(
        LaneSegment(
            lane_id=info["lane_id"],
            centerline=_array(path, arrays, f"lane{k}_centerline"),
            lane_type=info["lane_type"],
            is_intersection=info["is_intersection"],
            left_neighbor=info["left_neighbor"],
            right_neighbor=info["right_neighbor"],
            predecessors=tuple(info["predecessors"]),
            successors=tuple(info["successors"]),
            left_boundary=arrays.get(f"lane{k}_left_boundary"),
            right_boundary=arrays.get(f"lane{k}_right_boundary"),
        )
        for k, info in enumerate(header["lanes"])
    )
    polygons = {
        g: tuple(_array(path, arrays, f"{g}{k}") for k in range(header["polygons"][g])) for g in _POLYGON_GROUPS
    }
    return Scene(
        scenario_id=header["scenario_id"],
        source=header["source"],
        frame_rate=header["frame_rate"],
        current_index=header["current_index"],
        focal_index=header["focal_index"],
        target_indices=np.asarray(header["target_indices"], np.int64),
        ego_index=header["ego_index"],
        city=header["city"],
        map=SceneMap(lanes=lanes, **polygons),
        source_file=str(path),
        metadata=header["metadata"],
        **{name: _array(path, arrays, name) for name in _AGENT_ARRAYS},
    )


# ---------------------------------------------------------------------------------------------------- reading
_MAX_ARRAYS = 1 + len(_AGENT_ARRAYS) + 3 * MAX_LANES + MAX_MAP_FEATURES


def _read_arrays(path: Path) -> dict[str, np.ndarray]:
    """Every array of the archive, after checking its declared size against the limits."""
    try:
        with zipfile.ZipFile(path) as archive:
            members = archive.infolist()
            check_count(path, "arrays", len(members), _MAX_ARRAYS, "arrays")
            unpacked = sum(m.file_size for m in members)
            check_count(path, "arrays", unpacked, MAX_FILE_BYTES, "bytes unpacked")
            _check_members(path, archive, members)
        with np.load(path, allow_pickle=False) as data:
            return {k: data[k] for k in data.files}
    except FiMDataError:
        raise
    except Exception as error:  # a damaged archive raises many kinds (BadZipFile, zlib.error, EOFError, ...)
        raise FiMDataError(
            path, "header", "a scene file written by save_scene_npz", f"{type(error).__name__}: {error}"
        ) from error


def check_npz_members(path: str | os.PathLike[str]) -> None:
    """Refuse an ``.npz`` archive whose members are not ``.npy`` arrays within their listed sizes.

    ``np.load`` allocates each array's declared shape before reading it; this reads only the zip directory and the
    ``.npy`` headers, so a small damaged file cannot ask for gigabytes.

    Raises:
        FiMDataError: Naming the member, or the archive if it is not a readable zip file.
    """
    p = Path(path)
    try:
        with zipfile.ZipFile(p) as archive:
            _check_members(p, archive, archive.infolist())
    except FiMDataError:
        raise
    except Exception as error:  # a damaged archive raises many kinds (BadZipFile, zlib.error, EOFError, ...)
        raise FiMDataError(p, "archive", "a readable .npz archive", f"{type(error).__name__}: {error}") from error


def _check_members(path: Path, archive: zipfile.ZipFile, members: list[zipfile.ZipInfo]) -> None:
    for member in members:
        with archive.open(member) as handle:
            _check_member(path, member, handle)


def _check_member(path: Path, member: zipfile.ZipInfo, handle: IO[bytes]) -> None:
    """Refuse an archive member that is not a ``.npy`` array or claims more bytes than the archive lists."""
    field = member.filename.removesuffix(".npy")
    if not member.filename.endswith(".npy"):
        raise FiMDataError(path, field, "a .npy array in the archive", member.filename)
    version = npy_format.read_magic(handle)
    if version not in ((1, 0), (2, 0)):
        raise FiMDataError(path, field, "an .npy array of format version 1.0 or 2.0", str(version))
    read_header = npy_format.read_array_header_1_0 if version == (1, 0) else npy_format.read_array_header_2_0
    shape, _, dtype = read_header(handle)
    size = math.prod(shape)
    # np.load allocates the header's shape before reading the data: it must fit the member's listed size
    if dtype.hasobject or size > member.file_size or size * dtype.itemsize > member.file_size:
        raise FiMDataError(
            path, field, f"an array within its {member.file_size} bytes", f"shape {list(shape)} of dtype {dtype}"
        )


def _array(path: Path, arrays: dict[str, np.ndarray], name: str) -> np.ndarray:
    if name not in arrays:
        raise FiMDataError(path, name, f"an array {name!r} in the archive", "missing")
    return arrays[name]


def _read_header(path: Path, arrays: dict[str, np.ndarray]) -> dict[str, Any]:
    """The JSON header, every field checked for its type (so that the scene gets what it expects)."""
    raw = arrays.get("header")
    if raw is None or raw.ndim != 0 or raw.dtype.kind != "U":
        found = "missing" if raw is None else f"dtype {raw.dtype}, shape {list(raw.shape)}"
        raise FiMDataError(path, "header", "a JSON text array 'header' written by save_scene_npz", found)
    try:
        header = json.loads(str(raw))
    except (ValueError, RecursionError) as error:
        raise FiMDataError(path, "header", "JSON text", f"{type(error).__name__}: {error}") from error
    if not isinstance(header, dict):
        raise FiMDataError(path, "header", "a JSON object", describe(header))
    if header.get("format") != FORMAT:
        raise FiMDataError(path, "format", FORMAT, describe(header.get("format")))
    for key, (check, expected) in _HEADER_FIELDS.items():
        if key not in header:
            raise FiMDataError(path, f"header.{key}", expected, "missing")
        if not check(header[key]):
            raise FiMDataError(path, f"header.{key}", expected, describe(header[key]))
    check_count(path, "header.lanes", len(header["lanes"]), MAX_LANES, "lanes")
    check_count(path, "header.target_indices", len(header["target_indices"]), MAX_AGENTS, "indices")
    for k, info in enumerate(header["lanes"]):
        if not isinstance(info, dict):
            raise FiMDataError(path, f"header.lanes[{k}]", "an object", describe(info))
        for key, (check, expected) in _LANE_FIELDS.items():
            if not check(info.get(key, _MISSING)):
                raise FiMDataError(path, f"header.lanes[{k}].{key}", expected, describe(info.get(key, "missing")))
    counts = header["polygons"]
    if set(counts) != set(_POLYGON_GROUPS) or not all(is_integer(counts[g]) and counts[g] >= 0 for g in counts):
        raise FiMDataError(path, "header.polygons", f"a count for each of {', '.join(_POLYGON_GROUPS)}")
    check_count(path, "header.polygons", sum(counts.values()), MAX_MAP_FEATURES, "polygons")
    return header


_MISSING = object()


def _optional_text(value: object) -> bool:
    return value is None or isinstance(value, str)


def _id_list(value: object) -> bool:
    return isinstance(value, list) and len(value) <= MAX_LANE_LINKS and all(isinstance(v, str) for v in value)


_HEADER_FIELDS: dict[str, tuple[Callable[[object], bool], str]] = {
    "scenario_id": (lambda v: isinstance(v, str), "a string"),
    "source": (lambda v: isinstance(v, str), "a string"),
    "frame_rate": (is_real, "a number of steps per second"),
    "current_index": (is_integer, "an integer step"),
    "focal_index": (is_integer, "an integer agent index"),
    "target_indices": (
        lambda v: isinstance(v, list) and all(is_integer(i) and 0 <= i < MAX_AGENTS for i in v),
        "a list of agent indices",
    ),
    "ego_index": (lambda v: v is None or is_integer(v), "an agent index or null"),
    "city": (_optional_text, "a string or null"),
    "lanes": (lambda v: isinstance(v, list), "a list of lane objects"),
    "polygons": (lambda v: isinstance(v, dict), "an object of polygon counts"),
    "metadata": (lambda v: isinstance(v, dict), "an object"),
}
_LANE_FIELDS: dict[str, tuple[Callable[[object], bool], str]] = {
    "lane_id": (lambda v: isinstance(v, str), "a string"),
    "lane_type": (lambda v: isinstance(v, str), "a string"),
    "is_intersection": (lambda v: isinstance(v, bool), "true or false"),
    "left_neighbor": (_optional_text, "a lane id or null"),
    "right_neighbor": (_optional_text, "a lane id or null"),
    "predecessors": (_id_list, f"a list of at most {MAX_LANE_LINKS} lane ids"),
    "successors": (_id_list, f"a list of at most {MAX_LANE_LINKS} lane ids"),
}


def _jsonable(value: object) -> object:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    return str(value)
