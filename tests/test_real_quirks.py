"""Each real dataset's quirks where they arise (issue 30), on the shared files.

* Waymo: the ``tracks_to_predict`` are the scene's targets in both readers (Scenario-proto TFRecord and
  ScenarioNet pickle), ``fim data build --targets`` selects them, and the object types map onto ``AgentType``.
  The raw files are read here a second time without the readers (TFRecord framing and protobuf wire format by
  hand; the pickle with :mod:`pickle`).
* INTERACTION: pedestrians (``pedestrian_tracks_NNN.csv``) are context, never targets unless asked; the Lanelet2
  map covers every recorded position.
* NGSIM (CommonRoad): a target without a lane within the sample's lane radius (a ramp whose lanelets are missing)
  still makes a valid sample, and the lane anchors fall back to the straight constant-velocity path.
"""

from __future__ import annotations

import collections
import csv
import dataclasses
import json
import math
import pickle
import struct
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree

from benchmarks import accuracy_real as real
from benchmarks import real_pooled
from fim_env.geometry import resample_polyline
from fim_env.sample import build_sample
from fim_env.scenes.agent_types import AgentType
from fim_env.scenes.commonroad import load_commonroad
from fim_env.scenes.interaction import load_interaction, load_lanelet2_map
from fim_env.scenes.scenarionet import load_scenarionet
from fim_env.scenes.womd import load_womd, parse_womd_scenario
from fim_env.scenes.womd_schema import Scenario
from fim_predictor.baselines import lane_branch_paths
from fim_predictor.data.builder import sample_problem
from fim_predictor.data.cli import default_preset
from fim_predictor.data.cli import main as data_cli
from fim_predictor.data.dataset import ShardDataset, collate_samples
from fim_predictor.data.presets import preset
from fim_predictor.data.sources import SourceOptions, plan_units, unit_scenes
from fim_predictor.model.anchors import LANE_BRANCHES, LANE_REACH_MARGIN, cv_anchor, lane_anchors
from fim_predictor.model.config import DecoderConfig, QIRLConfig, preset_config
from fim_predictor.model.fim import FiMModel

_WOMD = "waymo_open_motion/motion_data_one_scenario.tfrecord"
_SCENARIONET = "waymo_scenarionet/sd_waymo_2a1e44d405a6833f.pkl"
_LOCATION = "DR_USA_Intersection_EP0"
_INTERACTION = f"interaction/recorded_trackfiles/{_LOCATION}/vehicle_tracks_000.csv"
_INTERACTION_MAP = f"interaction/maps/{_LOCATION}.osm"
_NGSIM = ("USA_US101-4_1_T-1", "USA_Lanker-1_1_T-1")

# Waymo's Track.ObjectType enum (scenario.proto) and the AgentType each name must become.
_WAYMO_TYPE_NAMES = {0: "UNSET", 1: "VEHICLE", 2: "PEDESTRIAN", 3: "CYCLIST", 4: "OTHER"}
_WAYMO_AGENT_TYPES = {
    "VEHICLE": AgentType.VEHICLE,
    "PEDESTRIAN": AgentType.PEDESTRIAN,
    "CYCLIST": AgentType.CYCLIST,
    "OTHER": AgentType.UNKNOWN,
    "UNSET": AgentType.UNKNOWN,
}


def _shared(shared_data: Path, relative: str) -> Path:
    path = shared_data / relative
    if not path.is_file():
        pytest.skip(f"{path} not found")
    return path


# ---------------------------------------------------------------------------------------------------- Waymo
def _varint(buf: bytes, i: int) -> tuple[int, int]:
    value = shift = 0
    while True:
        byte = buf[i]
        value |= (byte & 0x7F) << shift
        i += 1
        if byte < 0x80:
            return value, i
        shift += 7


def _fields(buf: bytes) -> dict[int, list]:
    """``{field number: [values]}`` of a protobuf message: ints for varints, bytes for the other wire types."""
    out: dict[int, list] = {}
    i = 0
    while i < len(buf):
        key, i = _varint(buf, i)
        wire = key & 7
        if wire == 0:
            value, i = _varint(buf, i)
        elif wire == 2:
            size, i = _varint(buf, i)
            value, i = buf[i : i + size], i + size
        else:
            size = {1: 8, 5: 4}[wire]
            value, i = buf[i : i + size], i + size
        out.setdefault(key >> 3, []).append(value)
    return out


def _raw_womd(path: Path) -> dict:
    """The Waymo fields under test, from the file's only TFRecord record (``scenario.proto`` field numbers)."""
    blob = path.read_bytes()
    (size,) = struct.unpack_from("<Q", blob, 0)
    assert len(blob) == size + 16  # one record: length, its CRC, the bytes, their CRC
    scenario = _fields(blob[12 : 12 + size])
    tracks = [_fields(t) for t in scenario[2]]
    predict = [_fields(p) for p in scenario.get(11, [])]
    return {
        "id": scenario[5][0].decode(),
        "current": scenario[10][0],
        "sdc": scenario[6][0],
        "track_ids": [str(t[1][0]) for t in tracks],
        "types": [_WAYMO_TYPE_NAMES[t.get(2, [0])[0]] for t in tracks],  # proto3: 0 (UNSET) is not written
        "predict": [p.get(1, [0])[0] for p in predict],
        "difficulty": [p.get(2, [0])[0] for p in predict],
        "record": blob[12 : 12 + size],
    }


def _raw_scenarionet(path: Path) -> dict:
    with open(path, "rb") as fh:
        raw = pickle.load(fh)  # the shared file is trusted; the reader under test uses its restricted unpickler
    meta = raw["metadata"]
    ids = list(raw["tracks"])
    return {
        "id": raw["id"],
        "current": meta["current_time_index"],
        "sdc": meta["sdc_track_index"],
        "track_ids": ids,
        "types": [raw["tracks"][k]["type"] for k in ids],
        # ScenarioNet keeps each entry's index into the Waymo proto's tracks: the pickle keeps Waymo's track order
        "predict": [entry["track_index"] for entry in meta["tracks_to_predict"].values()],
        "predict_ids": list(meta["tracks_to_predict"]),
        "predict_types": [entry["object_type"] for entry in meta["tracks_to_predict"].values()],
        "pickle": raw,
    }


@pytest.fixture(scope="module")
def waymo(shared_data) -> dict[str, tuple[dict, object]]:
    """``{"tfrecord": (raw, scene), "scenarionet": (raw, scene)}`` of the two shared Waymo scenarios."""
    womd, pkl = _shared(shared_data, _WOMD), _shared(shared_data, _SCENARIONET)
    return {
        "tfrecord": (_raw_womd(womd), load_womd(womd)[0]),
        "scenarionet": (_raw_scenarionet(pkl), load_scenarionet(pkl)),
    }


# Per file: scenario id, targets (track indices), their track ids, their AgentTypes, ego index, type counts.
_WAYMO_EXPECTED = {
    "tfrecord": (
        "637f20cafde22ff8",
        [72, 43, 42],
        ["2320", "1676", "1675"],
        [AgentType.PEDESTRIAN, AgentType.VEHICLE, AgentType.VEHICLE],
        82,
        {"VEHICLE": 70, "PEDESTRIAN": 10, "CYCLIST": 3},
    ),
    "scenarionet": (
        "2a1e44d405a6833f",
        [3, 49, 183, 208, 2, 41, 60],
        ["333", "490", "752", "1624", "332", "469", "507"],
        [AgentType.VEHICLE] * 2 + [AgentType.PEDESTRIAN, AgentType.CYCLIST] + [AgentType.VEHICLE] * 3,
        210,
        {"VEHICLE": 184, "PEDESTRIAN": 25, "CYCLIST": 2},
    ),
}


@pytest.mark.parametrize("kind", ["tfrecord", "scenarionet"])
def test_waymo_targets_are_the_tracks_to_predict(waymo, kind):
    """Both readers: targets = ``tracks_to_predict`` in file order (focal first), ego = ``sdc_track_index``.

    The two shared files are different scenarios (no scene to compare reader against reader), so each reader is
    held to the same convention against its own raw file.
    """
    raw, scene = waymo[kind]
    scenario_id, targets, target_ids, target_types, ego, _ = _WAYMO_EXPECTED[kind]
    assert scene.scenario_id == raw["id"] == scenario_id
    assert scene.track_ids.tolist() == raw["track_ids"]
    assert scene.target_indices.tolist() == raw["predict"] == targets
    assert scene.track_ids[scene.target_indices].tolist() == target_ids
    assert scene.focal_index == targets[0]
    assert scene.agent_types[scene.target_indices].tolist() == [int(t) for t in target_types]
    assert scene.ego_index == raw["sdc"] == ego and ego not in targets
    assert scene.current_index == raw["current"] == 10 and scene.frame_rate == 10.0
    assert scene.valid[scene.target_indices, scene.current_index].all()
    if kind == "scenarionet":
        assert raw["predict_ids"] == target_ids  # the entry's key and its track_index name the same track
        assert raw["predict_types"] == [raw["types"][i] for i in targets]
    else:
        # LEVEL_1, LEVEL_1, LEVEL_2 (RequiredPrediction.DifficultyLevel)
        assert raw["difficulty"] == [1, 1, 2] and scene.metadata["difficulty"] == ["LEVEL_1", "LEVEL_1", "LEVEL_2"]
    assert waymo["tfrecord"][1].scenario_id != waymo["scenarionet"][1].scenario_id


@pytest.mark.parametrize(("kind", "source"), [("tfrecord", "waymo"), ("scenarionet", "scenarionet")])
def test_build_targets_select_the_tracks_to_predict(shared_data, waymo, tmp_path, capsys, kind, source):
    """``fim data build --targets all`` builds exactly the ``tracks_to_predict``, ``--targets focal`` the first."""
    raw, _ = waymo[kind]
    _, _, target_ids, target_types, _, _ = _WAYMO_EXPECTED[kind]
    path = _shared(shared_data, _WOMD if kind == "tfrecord" else _SCENARIONET)
    built = {}
    for targets in ("all", "focal"):
        out = tmp_path / targets
        args = ["build", "--source", source, "--input", str(path), "--out", str(out), "--targets", targets]
        # no --preset: a 10 Hz Waymo scenario takes the 10 Hz av2 settings, from TFRecord and ScenarioNet alike
        assert data_cli([*args, "--no-progress"]) == 0
        summary = json.loads(capsys.readouterr().out)
        assert summary["skipped"] == {}
        data = ShardDataset(out)
        assert data.config == preset("av2")
        built[targets] = [(str(data[i].track_id), int(data[i].agent_types[0])) for i in range(len(data))]
    assert built["all"] == [(t, int(k)) for t, k in zip(target_ids, target_types, strict=True)]
    assert built["focal"] == built["all"][:1]
    assert [raw["track_ids"][i] for i in raw["predict"]] == [t for t, _ in built["all"]]


@pytest.mark.parametrize("kind", ["tfrecord", "scenarionet"])
def test_waymo_object_types(waymo, kind):
    """Vehicles, pedestrians and cyclists keep their type; the shared files hold no OTHER or UNSET track."""
    raw, scene = waymo[kind]
    counts = _WAYMO_EXPECTED[kind][5]
    assert dict(collections.Counter(raw["types"])) == counts
    assert scene.agent_types.tolist() == [int(_WAYMO_AGENT_TYPES[name]) for name in raw["types"]]
    found = collections.Counter(AgentType(int(t)).name for t in scene.agent_types)
    assert dict(found) == counts


def test_waymo_other_and_unset_tracks_read_as_unknown(waymo, tmp_path):
    """The real scenarios with two tracks retyped OTHER / UNSET: both readers give UNKNOWN, and only to those."""
    raw, scene = waymo["tfrecord"]
    msg = Scenario()
    msg.ParseFromString(raw["record"])
    msg.tracks[0].object_type = 4  # TYPE_OTHER
    msg.tracks[1].object_type = 0  # TYPE_UNSET
    retyped = parse_womd_scenario(msg.SerializeToString())
    expected = scene.agent_types.copy()
    expected[:2] = AgentType.UNKNOWN
    np.testing.assert_array_equal(retyped.agent_types, expected)
    assert scene.agent_types[:2].tolist() == [int(AgentType.VEHICLE)] * 2

    raw, scene = waymo["scenarionet"]
    data = raw["pickle"]
    first, second = raw["track_ids"][:2]
    tracks = {**data["tracks"], first: {**data["tracks"][first], "type": "OTHER"}}
    tracks[second] = {**data["tracks"][second], "type": "UNSET"}
    path = tmp_path / "retyped.pkl"
    path.write_bytes(pickle.dumps({**data, "tracks": tracks}))
    expected = scene.agent_types.copy()
    expected[:2] = AgentType.UNKNOWN
    np.testing.assert_array_equal(load_scenarionet(path).agent_types, expected)


# ---------------------------------------------------------------------------------------------------- INTERACTION
@pytest.fixture(scope="module")
def interaction(shared_data) -> tuple[Path, Path, list[dict]]:
    """The shared track CSV, its map and its rows."""
    tracks, osm = _shared(shared_data, _INTERACTION), _shared(shared_data, _INTERACTION_MAP)
    with open(tracks, newline="") as fh:
        rows = list(csv.DictReader(fh))
    return tracks, osm, rows


def _pedestrian_recording(tmp_path: Path, tracks: Path, osm: Path, rows: list[dict]) -> Path:
    """The shared recording and map in the dataset's layout, with a ``pedestrian_tracks_000.csv`` beside them.

    The shared sample has no pedestrian file, so two pedestrians are written in the dataset's pedestrian format
    (no ``psi_rad``/``length``/``width`` columns, ``agent_type`` ``pedestrian/bicycle``), walking through the
    intersection at every frame of the recording: were they vehicles, every window would make them targets.
    """
    folder = tmp_path / "recorded_trackfiles" / _LOCATION
    folder.mkdir(parents=True)
    (tmp_path / "maps").mkdir()
    (tmp_path / "maps" / osm.name).symlink_to(osm)
    (folder / tracks.name).symlink_to(tracks)
    frames = sorted({int(r["frame_id"]) for r in rows})
    lines = ["track_id,frame_id,timestamp_ms,agent_type,x,y,vx,vy"]
    for k, frame in enumerate(range(frames[0], frames[-1] + 1)):
        t = 0.1 * k
        lines.append(f"P1,{frame},{100 * frame},pedestrian/bicycle,{960.0 + 0.5 * t:.3f},990.000,0.500,0.000")
        lines.append(f"P2,{frame},{100 * frame},pedestrian/bicycle,1000.000,{1020.0 - 0.3 * t:.3f},0.000,-0.300")
    (folder / "pedestrian_tracks_000.csv").write_text("\n".join(lines) + "\n")
    return folder / tracks.name


def test_interaction_shared_recording_is_all_cars(interaction):
    tracks, _, rows = interaction
    assert collections.Counter(r["agent_type"] for r in rows) == {"car": 9121}
    assert len({r["track_id"] for r in rows}) == 49
    assert not (tracks.parent / "pedestrian_tracks_000.csv").exists()  # hence the written one below
    windows = load_interaction(tracks)
    assert len(windows) == 50
    assert all((w.agent_types == AgentType.VEHICLE).all() for w in windows)


def test_interaction_pedestrians_are_context_never_targets(interaction, tmp_path):
    tracks, osm, rows = interaction
    recording = _pedestrian_recording(tmp_path, tracks, osm, rows)
    cars_only = load_interaction(tracks)
    windows = load_interaction(recording)  # finds the pedestrian file and the map by the dataset's layout
    assert len(windows) == len(cars_only) == 50
    files = sorted([str(recording), str(recording.parent / "pedestrian_tracks_000.csv")])
    for w, ref in zip(windows, cars_only, strict=True):
        assert w.metadata["track_files"] == files
        assert w.track_ids[w.target_indices].tolist() == ref.track_ids[ref.target_indices].tolist()
        peds = [w.agent_index("P1"), w.agent_index("P2")]
        assert w.valid[peds].all()  # seen at every step: only their type keeps them from being targets
        assert w.agent_types[peds].tolist() == [int(AgentType.PEDESTRIAN)] * 2
        assert np.isnan(w.sizes[peds]).all()
        np.testing.assert_allclose(w.headings[peds[0]], 0.0)  # no psi_rad: the direction of motion
        np.testing.assert_allclose(w.headings[peds[1]], -math.pi / 2)
        # the benchmark's windows: vehicles only, unless pedestrians are asked for
        assert not set(real.window_targets(w).tolist()) & set(peds)
        assert real.window_targets(w, types=(AgentType.PEDESTRIAN,)).tolist() == sorted(peds)
    assert sum(len(w.target_indices) for w in windows) == 184

    options = SourceOptions(source="interaction", inputs=(str(tmp_path),), targets="all")
    units = plan_units(options)
    assert units == [{"path": str(recording)}]  # the pedestrian file is read with its vehicle file
    built = [str(s.track_ids[t]) for s, targets in unit_scenes(options, units[0]) for t in targets]
    assert len(built) == 184 and not any(tid.startswith("P") for tid in built)
    sample = build_sample(windows[0], int(windows[0].target_indices[0]), preset("highway"))
    assert int(AgentType.PEDESTRIAN) in sample.agent_types[: int(sample.agent_count)].tolist()


def test_interaction_map_covers_every_recorded_position(interaction):
    """The Lanelet2 map is not clipped and needs no clipping: every row lies within 3 m of a lane centerline."""
    tracks, osm, rows = interaction
    scene_map = load_lanelet2_map(osm)
    assert len(scene_map.lanes) == 59
    xy = np.asarray([(float(r["x"]), float(r["y"])) for r in rows])  # [R, 2]
    bounds = np.concatenate([np.concatenate([lane.left_boundary, lane.right_boundary]) for lane in scene_map.lanes])
    assert (xy.min(axis=0) >= bounds.min(axis=0)).all() and (xy.max(axis=0) <= bounds.max(axis=0)).all()
    points = []
    for lane in scene_map.lanes:
        length = float(np.linalg.norm(np.diff(lane.centerline, axis=0), axis=1).sum())
        points.append(resample_polyline(lane.centerline, max(2, math.ceil(length / 0.25) + 1)))  # every 0.25 m
    distance, _ = cKDTree(np.concatenate(points)).query(xy)
    assert distance.max() < 3.0 and np.median(distance) < 0.6  # 2.67 m and 0.46 m on the shared file
    config = real.config_samples(real_pooled.CONFIG)
    windows = load_interaction(tracks, osm)
    for w in windows:
        assert w.map.lanes == scene_map.lanes  # every window keeps the whole map
        for target in w.target_indices:
            assert int(build_sample(w, int(target), config).lane_count) > 0


# ---------------------------------------------------------------------------------------------------- NGSIM
def _distance_to(line: np.ndarray, point: np.ndarray) -> float:
    """Metres from ``point`` to the polyline ``line`` ``[P, 2]`` (its segments, not only its vertices)."""
    a, b = line[:-1], line[1:]
    d = b - a
    u = np.clip(((point - a) * d).sum(axis=1) / np.maximum((d * d).sum(axis=1), 1e-12), 0.0, 1.0)
    return float(np.linalg.norm(a + u[:, None] * d - point, axis=1).min())


@pytest.mark.parametrize(("name", "bound"), [(_NGSIM[0], 1.85), (_NGSIM[1], 1.81)])
def test_ngsim_every_recorded_position_has_a_lane(shared_data, name, bound):
    """No recorded NGSIM vehicle of the shared files is off the lanelets (hence the cropped map below)."""
    scene = load_commonroad(_shared(shared_data, f"commonroad_ngsim/{name}.xml"))
    points = np.concatenate([resample_polyline(lane.centerline, 200) for lane in scene.map.lanes])
    distance, _ = cKDTree(points).query(scene.positions[scene.valid])
    assert 1.7 < distance.max() < bound


@pytest.fixture(scope="module")
def laneless(shared_data):
    """Lankershim's benchmark window 0, its target 1257, the real sample config, and that map cropped twice.

    No shared target is off the lanelets, so the situation of a ramp without lanelets is made by removing the
    lanelets that pass within ``r`` of the target's current position: ``r = lane_radius`` (80 m) leaves 26 of the
    91, all beyond the radius (no lane piece in the sample); ``r = 6 m`` keeps lanes in the sample but none near
    enough to match (``LaneGeometry.max_distance`` 3 m).
    """
    name = _NGSIM[1]
    scene = load_commonroad(_shared(shared_data, f"commonroad_ngsim/{name}.xml"))
    windows = real.native_windows(scene, name, real_pooled.HISTORY["ngsim"], real_pooled.FUTURE, 10.0)
    window = windows[0].scene
    target = window.agent_index("1257")
    config = real.config_samples(real_pooled.CONFIG)
    position = window.positions[target, window.current_index]
    distance = np.asarray([_distance_to(lane.centerline, position) for lane in window.map.lanes])

    def cropped(radius: float):
        lanes = tuple(lane for lane, d in zip(window.map.lanes, distance, strict=True) if d > radius)
        return dataclasses.replace(window, map=dataclasses.replace(window.map, lanes=lanes))

    return window, target, config, distance, cropped(config.lane_radius), cropped(6.0)


def test_ngsim_target_without_a_lane_nearby_makes_a_valid_sample(laneless):
    window, target, config, distance, far, near = laneless
    assert target in window.target_indices.tolist()
    assert (len(distance), int((distance <= config.lane_radius).sum()), len(far.map.lanes)) == (91, 65, 26)
    assert config.lane_radius == 80.0 and distance.min() < 0.3
    full = build_sample(window, target, config)
    sample = build_sample(far, target, config)  # the scene has lanes (require_lanes holds), none within 80 m
    assert int(full.lane_count) == config.max_lanes == 48
    assert int(sample.lane_count) == 0 and sample_problem(sample) is None  # kept by the builder and benchmark
    assert not sample.lane_features.any() and not sample.lane_types.any() and not sample.lane_intersection.any()
    assert sample.lane_features.shape == (48, config.lane_points, 4)
    for name in ("agent_features", "agent_mask", "future", "future_mask", "demo_path", "occupancy"):
        np.testing.assert_array_equal(getattr(sample, name), getattr(full, name))
    assert int(build_sample(near, target, config).lane_count) == 48  # lanes 6 to 80 m away fill the sample


def test_ngsim_lane_anchors_fall_back_to_straight(laneless, single_torch_thread):
    window, target, config, _, far, near = laneless
    batch = collate_samples([build_sample(s, target, config) for s in (window, far, near)])
    assert batch.lane_count.tolist() == [48, 0, 48]
    _, branches = lane_branch_paths(batch, max_branches=LANE_BRANCHES, reach_margin=LANE_REACH_MARGIN)
    assert branches.tolist()[0] > 0 and branches.tolist()[1:] == [0, 0]
    anchors, straight = lane_anchors(batch), cv_anchor(batch)  # [B, M, Tf, 2], [B, Tf, 2]
    for i in (1, 2):  # no lane piece / no matching lane: the straight path in every slot
        torch.testing.assert_close(anchors[i], straight[i].expand_as(anchors[i]), rtol=0, atol=0)
    assert float((anchors[0, 0] - straight[0]).abs().max()) > 0.1  # along the lane where there is one

    # the model's lane-following anchor on the same batch; an all-masked lane row must stay finite
    torch.manual_seed(0)
    model = FiMModel(
        preset_config(
            "highway",
            hidden_size=32,
            qirl=QIRLConfig(num_rollouts_train=16, num_rollouts_eval=32),
            decoder=DecoderConfig(num_modes=6, head="mlp", anchor="cv", lane_anchor=True),
        )
    ).eval()
    with torch.no_grad():
        out = model(batch, generator=torch.Generator().manual_seed(0))
    assert out.trajectories.shape == (3, 6, 30, 2) and torch.isfinite(out.trajectories).all()
    torch.testing.assert_close(model.anchors(batch, None)[1:, 0], straight[1:], rtol=0, atol=0)


def test_scenarionet_default_preset_follows_the_dataset(shared_data):
    """Without ``--preset`` a ScenarioNet build takes the settings of its first scenario's rate."""
    assert default_preset("scenarionet", [str(_shared(shared_data, _SCENARIONET))]) == "av2"  # Waymo, 10 Hz
    nuscenes = shared_data / "nuscenes_scenarionet" / "nuscenes_0"
    if not nuscenes.is_dir():
        pytest.skip(f"{nuscenes} not found")
    assert default_preset("scenarionet", [str(nuscenes)]) == "nuscenes"  # 2 Hz keyframes
    assert default_preset("waymo", []) == "av2" and default_preset("interaction", []) == "highway"
