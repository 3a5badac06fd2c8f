"""Small valid inputs of every scene reader's format, to corrupt in the bad-input and fuzz tests."""

from __future__ import annotations

import json
import pickle
from dataclasses import replace
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from scene_factory import straight_scene

from fim_env.scenes import SceneMap, save_scene_npz

AV2_ID = "00000000-0000-4000-8000-00000000a0a2"
AV2_STEPS, AV2_CURRENT = 110, 49
AV1_TRACKS = {"AV": "00000000-0000-0000-0000-000000000000", "AGENT": "00000000-0000-0000-0000-000000000001"}


def av2_table() -> pa.Table:
    """Three tracks (``AV``, the focal ``1``, a scored ``2``) over 110 steps at 10 Hz, in the AV2 schema."""
    steps = np.arange(AV2_STEPS)
    rows: dict[str, list] = {k: [] for k in ("track_id", "object_type", "object_category", "timestep")}
    xy: list[np.ndarray] = []
    for k, (tid, kind, category) in enumerate([("AV", "vehicle", 1), ("1", "vehicle", 3), ("2", "cyclist", 2)]):
        rows["track_id"] += [tid] * AV2_STEPS
        rows["object_type"] += [kind] * AV2_STEPS
        rows["object_category"] += [category] * AV2_STEPS
        rows["timestep"] += steps.tolist()
        xy.append(np.stack([100.0 + (8 + k) * steps / 10.0, np.full(AV2_STEPS, -50.0 + 4 * k)], axis=1))
    pos = np.concatenate(xy)
    r = len(rows["track_id"])
    speed = np.repeat([8.0, 9.0, 10.0], AV2_STEPS)
    return pa.table(
        {
            "observed": pa.array(np.tile(steps <= AV2_CURRENT, 3)),
            "track_id": pa.array(rows["track_id"], pa.string()),
            "object_type": pa.array(rows["object_type"], pa.string()),
            "object_category": pa.array(rows["object_category"], pa.int64()),
            "timestep": pa.array(rows["timestep"], pa.int64()),
            "position_x": pa.array(pos[:, 0]),
            "position_y": pa.array(pos[:, 1]),
            "heading": pa.array(np.zeros(r)),
            "velocity_x": pa.array(speed),
            "velocity_y": pa.array(np.zeros(r)),
            "scenario_id": pa.array([AV2_ID] * r, pa.string()),
            "start_timestamp": pa.array(np.full(r, 3.15e17)),
            "end_timestamp": pa.array(np.full(r, 3.15e17 + 10.9e9)),
            "num_timestamps": pa.array(np.full(r, AV2_STEPS), pa.int64()),
            "focal_track_id": pa.array(["1"] * r, pa.string()),
            "city": pa.array(["austin"] * r, pa.string()),
            "map_id": pa.array(np.full(r, 7), pa.uint64()),
            "slice_id": pa.array(["slice"] * r, pa.string()),
        }
    )


def _av2_points(xs, y: float) -> list[dict]:
    return [{"x": float(x), "y": y, "z": 0.0} for x in xs]


def av2_map() -> dict:
    """Two parallel lanes, one drivable area and one crossing, in the AV2 map JSON schema."""
    xs = np.linspace(90.0, 130.0, 5)
    lanes = {}
    for k, lane_id in enumerate((11, 12)):
        lanes[str(lane_id)] = {
            "id": lane_id,
            "is_intersection": False,
            "lane_type": "VEHICLE",
            "left_lane_boundary": _av2_points(xs, -48.0 + 4 * k),
            "right_lane_boundary": _av2_points(xs, -52.0 + 4 * k),
            "centerline": _av2_points(xs, -50.0 + 4 * k),
            "left_neighbor_id": 12 if lane_id == 11 else None,
            "right_neighbor_id": 11 if lane_id == 12 else None,
            "predecessors": [],
            "successors": [13],
        }
    corners = [(90.0, -53.0), (130.0, -53.0), (130.0, -43.0), (90.0, -43.0)]
    return {
        "lane_segments": lanes,
        "drivable_areas": {"21": {"area_boundary": [{"x": x, "y": y, "z": 0.0} for x, y in corners]}},
        "pedestrian_crossings": {
            "31": {"edge1": _av2_points([110.0, 110.0], -53.0), "edge2": _av2_points([112.0, 112.0], -43.0)}
        },
    }


def write_av2(folder: Path, table: pa.Table | None = None, map_doc: dict | None = None) -> Path:
    """``scenario_<id>.parquet`` and ``log_map_archive_<id>.json`` in ``folder``; returns the parquet path."""
    folder.mkdir(parents=True, exist_ok=True)
    parquet = folder / f"scenario_{AV2_ID}.parquet"
    pq.write_table(av2_table() if table is None else table, parquet)
    (folder / f"log_map_archive_{AV2_ID}.json").write_text(json.dumps(av2_map() if map_doc is None else map_doc))
    return parquet


def av1_csv_text(steps: int = 50) -> str:
    """An AV1 sequence CSV: the AV, the AGENT and one other track at 10 Hz in Pittsburgh."""
    lines = ["TIMESTAMP,TRACK_ID,OBJECT_TYPE,X,Y,CITY_NAME"]
    for k in range(steps):
        t = 315969629.0 + 0.1 * k
        lines.append(f"{t!r},{AV1_TRACKS['AV']},AV,{90.0 + 0.8 * k!r},196.0,PIT")
        lines.append(f"{t!r},{AV1_TRACKS['AGENT']},AGENT,{100.0 + k!r},{200.0 + 0.02 * k * k!r},PIT")
        lines.append(f"{t!r},00000000-0000-0000-0000-0000000000aa,OTHERS,120.0,{204.0 - 0.1 * k!r},PIT")
    return "\n".join(lines) + "\n"


def scenarionet_dict(steps: int = 30) -> dict:
    """A Waymo-style ScenarioNet scenario: three tracks (ego ``7``), lanes, a road line, a crossing."""

    def track(kind: str, x0: float, vx: float) -> dict:
        t = np.arange(steps) * 0.1
        return {
            "type": kind,
            "state": {
                "position": np.stack([x0 + vx * t, np.zeros(steps), np.zeros(steps)], axis=1),
                "heading": np.zeros(steps),
                "velocity": np.tile([vx, 0.0], (steps, 1)),
                "valid": np.ones(steps, bool),
                "length": np.full(steps, 4.5),
                "width": np.full(steps, 2.0),
            },
            "metadata": {},
        }

    centre = np.array([[0.0, 0.0, 0.0], [25.0, 0.0, 0.0], [50.0, 0.0, 0.0]])
    return {
        "id": "fuzz",
        "version": "MetaDrive v0.3.0.1",
        "length": steps,
        "metadata": {
            "dataset": "waymo",
            "sdc_id": "7",
            "sample_rate": 0.1,
            "ts": 100.0 + np.arange(steps) * 0.1,
            "current_time_index": 10,
            "tracks_to_predict": {"12": {"track_index": 2}},
        },
        "tracks": {
            "7": track("VEHICLE", 0.0, 10.0),
            "9": track("PEDESTRIAN", 5.0, 1.0),
            "12": track("CYCLIST", -5.0, 4.0),
        },
        "map_features": {
            "100": {"type": "LANE_FREEWAY", "polyline": centre, "entry_lanes": [99], "exit_lanes": [101]},
            "101": {
                "type": "LANE_SURFACE_STREET",
                "polyline": [tuple(p) for p in centre + 4],
                "polygon": [[0, 0], [1, 0], [1, 1]],
            },
            "300": {"type": "ROAD_LINE_SOLID_SINGLE_WHITE", "polyline": centre[:, :2]},
            "400": {"type": "CROSSWALK", "polygon": np.array([[0, 0, 0], [2, 0, 0], [2, 2, 0], [0, 2, 0.0]])},
        },
    }


def write_scenarionet(path: Path, raw: object | None = None) -> Path:
    """``raw`` (default :func:`scenarionet_dict`) pickled to ``path``."""
    path.write_bytes(pickle.dumps(scenarionet_dict() if raw is None else raw, protocol=4))
    return path


def npz_scene():
    """A straight-road scene with lanes, boundaries and every polygon group, for ``save_scene_npz``."""
    scene = straight_scene(num_agents=3, steps=30, current_index=9, lanes=2)
    lane = replace(
        scene.map.lanes[0],
        left_boundary=scene.map.lanes[0].centerline + [0.0, 2.0],
        right_boundary=scene.map.lanes[0].centerline - [0.0, 2.0],
    )
    square = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0], [0.0, 10.0]])
    scene_map = SceneMap(
        lanes=(lane, *scene.map.lanes[1:]),
        drivable_areas=(square,),
        crosswalks=(square + 20,),
        road_lines=(square[:2],),
    )
    return replace(scene, map=scene_map, city="testville", metadata={"note": "seed"})


def write_npz(path: Path) -> Path:
    """:func:`npz_scene` saved to ``path``."""
    return save_scene_npz(npz_scene(), path)
