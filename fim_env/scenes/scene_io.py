"""Save a :class:`Scene` to a single ``.npz`` file and read it back (no pickle; arrays and JSON only)."""

from __future__ import annotations

import json
import os
from os import PathLike
from pathlib import Path

import numpy as np

from fim_env.errors import FiMDataError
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

    Raises:
        FiMDataError: If the file is missing, unreadable or not a scene file.
    """
    path = Path(path)
    if not path.is_file():
        raise FiMDataError(path, "file", "an existing .npz scene file")
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {k: data[k] for k in data.files}
        header = json.loads(str(arrays["header"]))
    except (OSError, ValueError, KeyError) as error:
        raise FiMDataError(path, "header", "a scene file written by save_scene_npz", str(error)) from error
    if header.get("format") != FORMAT:
        raise FiMDataError(path, "format", FORMAT, str(header.get("format")))
    lanes = tuple(
        LaneSegment(
            lane_id=info["lane_id"],
            centerline=arrays[f"lane{k}_centerline"],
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
    polygons = {g: tuple(arrays[f"{g}{k}"] for k in range(header["polygons"][g])) for g in _POLYGON_GROUPS}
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
        **{name: arrays[name] for name in _AGENT_ARRAYS},
    )


def _jsonable(value: object) -> object:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    return str(value)
