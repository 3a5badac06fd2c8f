"""Argoverse 2 reader on the real shared sample, and every bad-input case on corrupted copies of it."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from fim_env.errors import FiMDataError
from fim_env.geometry import resample_polyline
from fim_env.scenes.agent_types import AgentType
from fim_env.scenes.av2 import load_av2, load_av2_map

SCENARIO = "0a1e6f0a-1817-4a98-b02e-db8c9327d151"


@pytest.fixture(scope="module")
def sample_dir(shared_data: Path) -> Path:
    folder = shared_data / "argoverse2" / "forecasting_scenarios" / SCENARIO
    if not folder.is_dir():
        pytest.skip(f"AV2 sample {folder} not found")
    return folder


@pytest.fixture(scope="module")
def parquet(sample_dir: Path) -> Path:
    return sample_dir / f"scenario_{SCENARIO}.parquet"


@pytest.fixture(scope="module")
def map_json(sample_dir: Path) -> Path:
    return sample_dir / f"log_map_archive_{SCENARIO}.json"


@pytest.fixture(scope="module")
def scene(parquet: Path):
    return load_av2(parquet)


@pytest.fixture(scope="module")
def table(parquet: Path) -> pa.Table:
    return pq.read_table(parquet)


@pytest.fixture
def sensor_maps(shared_data: Path) -> list[Path]:
    maps = sorted((shared_data / "argoverse2" / "sensor_logs").glob("*/map/log_map_archive_*.json"))
    if len(maps) != 2:
        pytest.skip("AV2 sensor-log maps not found")
    return maps


# ------------------------------------------------------------------------------------------------ real sample
def test_time_axis_and_focal(scene) -> None:
    assert scene.source == "av2" and scene.scenario_id == SCENARIO and scene.city == "austin"
    assert scene.num_steps == 110 and scene.frame_rate == 10.0 and scene.current_index == 49
    np.testing.assert_allclose(scene.timestamps, np.arange(110) / 10.0, atol=1e-6)
    assert scene.focal_track_id == "138951"
    f = scene.focal_index
    assert scene.valid[f, :50].sum() == 50 and scene.valid[f, 50:].sum() == 60
    assert scene.target_indices[0] == f
    assert scene.ego_index is not None and scene.track_ids[scene.ego_index] == "AV"
    assert scene.track_ids.dtype.kind == "U" and scene.sizes.shape == (scene.num_agents, 2)
    assert np.isnan(scene.sizes).all()


def test_agents_and_categories_match_the_parquet(scene, table: pa.Table) -> None:
    track = np.asarray(table.column("track_id").to_pylist())
    assert scene.num_agents == np.unique(track).size == 58
    category = np.asarray(table.column("object_category").to_pylist())
    scored = set(track[category == 2])
    assert set(scene.track_ids[scene.target_indices[1:]]) == scored
    cats = scene.metadata["object_category"]
    assert cats.dtype == np.int64 and cats[scene.focal_index] == 3
    assert scene.metadata["map_id"] == 74806 and scene.metadata["slice_id"] == table.column("slice_id")[0].as_py()
    ped = scene.agent_index(str(track[np.asarray(table.column("object_type").to_pylist()) == "pedestrian"][0]))
    assert scene.agent_types[ped] == AgentType.PEDESTRIAN
    assert scene.valid.sum() == table.num_rows


def test_sampled_rows_match_exactly(scene, table: pa.Table) -> None:
    rows = table.to_pylist()
    for r in (rows[0], rows[len(rows) // 3], rows[len(rows) // 2], rows[-1]):
        i, t = scene.agent_index(r["track_id"]), r["timestep"]
        assert scene.valid[i, t]
        assert scene.positions[i, t, 0] == r["position_x"] and scene.positions[i, t, 1] == r["position_y"]
        assert scene.headings[i, t] == r["heading"]
        assert tuple(scene.velocities[i, t]) == (r["velocity_x"], r["velocity_y"])
    assert (scene.positions[~scene.valid] == 0).all()


def test_map(scene, map_json: Path) -> None:
    data = json.loads(map_json.read_text())
    assert len(scene.map.lanes) == len(data["lane_segments"]) == 71
    assert len(scene.map.drivable_areas) == 2 and len(scene.map.crosswalks) == 6
    lane = scene.map.lane_by_id()["205119120"]
    raw = data["lane_segments"]["205119120"]
    assert lane.lane_type == "BIKE" and not lane.is_intersection
    assert lane.left_neighbor == "205119290" and lane.right_neighbor is None
    assert lane.predecessors == ("205119219",) and lane.successors == ("205119659",)
    np.testing.assert_array_equal(lane.centerline, [[p["x"], p["y"]] for p in raw["centerline"]])
    assert lane.left_boundary.shape == (3, 2) and lane.right_boundary.shape == (5, 2)
    cw = scene.map.crosswalks[0]
    raw_cw = next(iter(data["pedestrian_crossings"].values()))
    assert cw.shape == (4, 2)
    np.testing.assert_array_equal(cw[3], [raw_cw["edge2"][0]["x"], raw_cw["edge2"][0]["y"]])


def test_map_is_found_next_to_the_parquet_or_absent(parquet: Path, tmp_path: Path) -> None:
    shutil.copy(parquet, tmp_path / parquet.name)
    scene = load_av2(tmp_path / parquet.name)
    assert scene.map.lanes == () and scene.metadata["map_file"] is None


def _side(poly: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Signed distance of points [M, 2] to a polyline [P, 2] (> 0 on its left)."""
    a, d = poly[:-1], np.diff(poly, axis=0)
    ap = pts[:, None] - a[None]
    t = np.clip((ap * d).sum(-1) / np.maximum((d**2).sum(-1), 1e-12), 0, 1)
    dist = np.linalg.norm(ap - t[..., None] * d, axis=-1)
    k = dist.argmin(1)
    m = np.arange(len(pts))
    cross = d[k, 0] * ap[m, k, 1] - d[k, 1] * ap[m, k, 0]
    return np.sign(cross) * dist[m, k]


def test_sensor_log_maps_get_centerlines_between_boundaries(sensor_maps: list[Path]) -> None:
    counts = {}
    for path in sensor_maps:
        m = load_av2_map(path)
        counts[path.name.split("____")[1]] = len(m.lanes)
        for lane in m.lanes:
            c = lane.centerline
            assert c.ndim == 2 and c.shape[1] == 2 and len(c) >= 2 and np.isfinite(c).all()
            assert (_side(lane.left_boundary, c) < 0).all(), lane.lane_id  # right of the left boundary
            assert (_side(lane.right_boundary, c) > 0).all(), lane.lane_id  # left of the right boundary
    assert counts == {"PIT_city_57819.json": 199, "MIA_city_47894.json": 150}


def test_computed_centerline_matches_the_published_one(map_json: Path, tmp_path: Path) -> None:
    data = json.loads(map_json.read_text())
    for rec in data["lane_segments"].values():
        del rec["centerline"]
    stripped = tmp_path / map_json.name
    stripped.write_text(json.dumps(data))
    computed = load_av2_map(stripped).lane_by_id()
    for lane in load_av2_map(map_json).lanes:
        mine = computed[lane.lane_id].centerline
        assert len(mine) == max(len(lane.left_boundary), len(lane.right_boundary), 10)
        # the published centerline points lie within 10 cm of ours (chords on tight curves make up most of it)
        assert np.abs(_side(resample_polyline(mine, 200), lane.centerline)).max() < 0.1
        np.testing.assert_allclose(mine[[0, -1]], lane.centerline[[0, -1]], atol=0.02)


def test_against_av2_package(parquet: Path, scene) -> None:
    scenario_serialization = pytest.importorskip("av2.datasets.motion_forecasting.scenario_serialization")
    ref = scenario_serialization.load_argoverse_scenario_parquet(parquet)
    assert ref.focal_track_id == scene.focal_track_id and len(ref.tracks) == scene.num_agents
    for track in ref.tracks:
        i = scene.agent_index(track.track_id)
        for state in track.object_states:
            assert tuple(scene.positions[i, state.timestep]) == tuple(state.position)


# ------------------------------------------------------------------------------------------------ bad input
def _write(table: pa.Table, tmp_path: Path) -> Path:
    out = tmp_path / f"scenario_{SCENARIO}.parquet"
    pq.write_table(table, out)
    return out


def _replace(table: pa.Table, name: str, values) -> pa.Table:
    return table.set_column(table.column_names.index(name), name, pa.array(values))


def test_missing_files(parquet: Path, tmp_path: Path) -> None:
    with pytest.raises(FiMDataError, match="scenario_parquet"):
        load_av2(tmp_path / "nope.parquet")
    with pytest.raises(FiMDataError, match="map_json"):
        load_av2(parquet, tmp_path / "nope.json")


def test_garbage_parquet(tmp_path: Path) -> None:
    bad = tmp_path / "scenario_x.parquet"
    bad.write_bytes(b"\x00garbage, not parquet\xff" * 40)
    with pytest.raises(FiMDataError, match="'parquet'.*readable Apache Parquet"):
        load_av2(bad)


def test_missing_columns_are_named(table: pa.Table, tmp_path: Path) -> None:
    path = _write(table.drop_columns(["position_y", "focal_track_id"]), tmp_path)
    with pytest.raises(FiMDataError, match="'position_y, focal_track_id'.*missing"):
        load_av2(path)


def test_wrong_dtype(table: pa.Table, tmp_path: Path) -> None:
    path = _write(_replace(table, "position_x", [str(v) for v in table.column("position_x").to_pylist()]), tmp_path)
    with pytest.raises(FiMDataError, match="'position_x'.*float column.*string"):
        load_av2(path)
    path = _write(_replace(table, "timestep", np.asarray(table.column("timestep")).astype(float)), tmp_path)
    with pytest.raises(FiMDataError, match="'timestep'.*int column"):
        load_av2(path)


@pytest.mark.parametrize("value", [np.nan, np.inf])
def test_non_finite_observed_position(table: pa.Table, tmp_path: Path, value: float) -> None:
    y = np.asarray(table.column("position_y")).copy()
    y[np.flatnonzero(np.asarray(table.column("observed")))[5]] = value
    with pytest.raises(FiMDataError, match="'position_y'.*finite.*observed timestep"):
        load_av2(_write(_replace(table, "position_y", y), tmp_path))


def test_duplicate_rows(table: pa.Table, tmp_path: Path) -> None:
    path = _write(pa.concat_tables([table, table.slice(10, 1)]), tmp_path)
    with pytest.raises(FiMDataError, match=r"'\(track_id, timestep\)'.*one row per track"):
        load_av2(path)


def test_focal_track_missing(table: pa.Table, tmp_path: Path) -> None:
    path = _write(_replace(table, "focal_track_id", ["999999"] * table.num_rows), tmp_path)
    with pytest.raises(FiMDataError, match="'focal_track_id'.*track in the scenario.*999999"):
        load_av2(path)


def test_focal_track_absent_at_current_step(table: pa.Table, tmp_path: Path) -> None:
    track = np.asarray(table.column("track_id").to_pylist())
    step = np.asarray(table.column("timestep"))
    keep = ~((track == "138951") & (step == 49))
    with pytest.raises(FiMDataError, match="'focal_track_id'.*observed at the current step 49"):
        load_av2(_write(table.filter(pa.array(keep)), tmp_path))


def test_unknown_object_type(table: pa.Table, tmp_path: Path) -> None:
    types = table.column("object_type").to_pylist()
    path = _write(_replace(table, "object_type", ["spaceship" if t == "static" else t for t in types]), tmp_path)
    with pytest.raises(FiMDataError, match="'object_type'.*one of vehicle, pedestrian.*'spaceship'"):
        load_av2(path)


def test_null_values(table: pa.Table, tmp_path: Path) -> None:
    ids = table.column("track_id").to_pylist()
    ids[3] = None
    with pytest.raises(FiMDataError, match="'track_id'.*no null values"):
        load_av2(_write(_replace(table, "track_id", ids), tmp_path))


# ------------------------------------------------------------------------------------------------ bad maps
def _bad_map(map_json: Path, tmp_path: Path, edit) -> Path:
    data = json.loads(map_json.read_text())
    edit(data)
    out = tmp_path / "log_map_archive_bad.json"
    out.write_text(json.dumps(data))
    return out


def _first_lane(data: dict) -> dict:
    return next(iter(data["lane_segments"].values()))


@pytest.mark.parametrize(
    ("edit", "match"),
    [
        (lambda d: d.pop("pedestrian_crossings"), "'pedestrian_crossings'.*keyed by id.*missing"),
        (lambda d: _first_lane(d).pop("right_lane_boundary"), r"'lane_segments\[\d+\].right_lane_boundary'.*missing"),
        (lambda d: _first_lane(d).update(centerline=[{"x": 1.0, "y": 2.0}]), r"\.centerline'.*>= 2 points"),
        (lambda d: _first_lane(d).update(left_lane_boundary="abc"), r"\.left_lane_boundary'.*list of >= 2 points"),
        (lambda d: _first_lane(d)["left_lane_boundary"][0].pop("y"), r"\.left_lane_boundary'.*KeyError"),
        (lambda d: _first_lane(d)["right_lane_boundary"][1].update(x="east"), r"\.right_lane_boundary'.*ValueError"),
        (lambda d: _first_lane(d).update(successors=[1.5]), r"\.successors'.*lane id"),
        (lambda d: _first_lane(d).update(is_intersection="yes"), r"\.is_intersection'.*true or false"),
        (lambda d: next(iter(d["pedestrian_crossings"].values())).pop("edge2"), r"pedestrian_crossings\[\d+\]\.edge2"),
        (lambda d: next(iter(d["drivable_areas"].values())).update(area_boundary=[]), r"drivable_areas\[\d+\]"),
    ],
)
def test_malformed_map(map_json: Path, tmp_path: Path, edit, match: str) -> None:
    with pytest.raises(FiMDataError, match=match):
        load_av2_map(_bad_map(map_json, tmp_path, edit))


def test_map_not_json(parquet: Path, tmp_path: Path) -> None:
    bad = tmp_path / "log_map_archive_x.json"
    bad.write_bytes(b"\xff\xfe{not json")
    with pytest.raises(FiMDataError, match="'json'.*valid JSON"):
        load_av2(parquet, bad)
    bad.write_text("[1, 2]")
    with pytest.raises(FiMDataError, match="'json'.*lane_segments"):
        load_av2_map(bad)
