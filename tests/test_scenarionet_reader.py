"""ScenarioNet reader on every shared nuScenes scene, keyframe handling, windows, and bad input."""

from __future__ import annotations

import os
import pickle
from pathlib import Path

import numpy as np
import pytest

from fim_env.errors import FiMDataError
from fim_env.scenes.agent_types import AgentType
from fim_env.scenes.safe_pickle import safe_load_pickle
from fim_env.scenes.scenarionet import load_scenarionet, nuscenes_prediction_targets, nuscenes_windows

_ROOT = Path(os.environ.get("FIM_SHARED_DATA") or Path(__file__).resolve().parent.parent.parent / "shared" / "data")
_DIR = "nuscenes_scenarionet"
# file -> (scene, steps, tracks, (vehicle, pedestrian, cyclist, static)) from the data README
EXPECTED = {
    "nuscenes_0/sd_nuscenes_v1.0-mini_scene-0061.pkl": ("scene-0061", 191, 226, (24, 60, 6, 136)),
    "nuscenes_1/sd_nuscenes_v1.0-mini_scene-0553.pkl": ("scene-0553", 201, 57, (28, 12, 1, 16)),
    "nuscenes_2/1.pkl": ("scene-0796", 196, 52, (39, 11, 1, 1)),
    "nuscenes_3/sd_nuscenes_v1.0-mini_scene-1077.pkl": ("scene-1077", 201, 73, (59, 0, 1, 13)),
    "nuscenes_4/sd_nuscenes_v1.0-mini_scene-1094.pkl": ("scene-1094", 196, 86, (26, 55, 5, 0)),
    "nuscenes_4/sd_nuscenes_v1.0-mini_scene-1100.pkl": ("scene-1100", 196, 33, (19, 11, 3, 0)),
}
FILES = sorted(p.relative_to(_ROOT / _DIR).as_posix() for p in (_ROOT / _DIR).rglob("*.pkl"))


@pytest.fixture(scope="module")
def loaded(shared_data):
    cache: dict[str, tuple] = {}

    def get(rel: str):
        if rel not in cache:
            path = shared_data / _DIR / rel
            cache[rel] = (
                path,
                safe_load_pickle(path),
                load_scenarionet(path),
                load_scenarionet(path, native_rate=True),
            )
        return cache[rel]

    return get


def test_every_listed_file_is_present():
    if not FILES:
        pytest.skip("shared data not found")
    assert set(EXPECTED) <= set(FILES)


@pytest.mark.parametrize("rel", FILES)
def test_reads_scene(loaded, rel):
    path, raw, scene, _ = loaded(rel)
    if rel in EXPECTED:
        name, steps, tracks, counts = EXPECTED[rel]
        assert scene.scenario_id == name
        assert scene.num_steps == steps
        assert scene.num_agents == tracks
        types = scene.agent_types
        assert tuple(int((types == t).sum()) for t in (0, 1, 2, 5)) == counts
    assert scene.num_steps == raw["length"]
    assert len(scene.map.lanes) == sum(f["type"].startswith("LANE_") for f in raw["map_features"].values())
    assert len(scene.map.road_lines) == sum(f["type"].startswith("ROAD_LINE_") for f in raw["map_features"].values())
    assert scene.ego_index is not None and scene.track_ids[scene.ego_index] == "ego"
    assert scene.focal_index == scene.ego_index == scene.target_indices[0]
    assert scene.frame_rate == pytest.approx(10.0)
    assert scene.timestamps[0] == 0.0 and np.all(np.diff(scene.timestamps) > 0)
    assert scene.timestamps[-1] == pytest.approx(0.1 * (scene.num_steps - 1), abs=1e-3)
    assert scene.current_index == 20
    assert scene.source == "scenarionet/nuscenes" and scene.city == raw["metadata"]["map"]
    assert scene.source_file == str(path)
    # arrays agree with the file for one track
    tid = scene.track_ids[1]
    st = raw["tracks"][tid]["state"]
    np.testing.assert_array_equal(scene.positions[1], np.where(st["valid"][:, None] > 0.5, st["position"][:, :2], 0))
    np.testing.assert_array_equal(scene.valid[1], st["valid"] > 0.5)
    first = np.flatnonzero(st["valid"])[0]
    np.testing.assert_array_equal(scene.sizes[1], [st["length"][first, 0], st["width"][first, 0]])


@pytest.mark.parametrize("rel", FILES)
def test_default_targets(loaded, rel):
    _, _, scene, _ = loaded(rel)
    cur = scene.current_index
    rest = scene.target_indices[1:]
    assert len(set(scene.target_indices.tolist())) == len(scene.target_indices)
    assert np.all(scene.agent_types[rest] == AgentType.VEHICLE)
    assert np.all(scene.valid[rest, cur])
    for i in rest:
        p = scene.positions[i, scene.valid[i]]
        assert np.linalg.norm(p - p[0], axis=1).max() > 2.0
    assert rest.size > 0


@pytest.mark.parametrize("rel", FILES)
def test_native_rate_keeps_keyframes(loaded, rel):
    _, _, scene, native = loaded(rel)
    assert native.frame_rate == pytest.approx(2.0)
    assert native.num_steps == (scene.num_steps - 1) // 5 + 1 == pytest.approx(scene.num_steps / 5, abs=1)
    assert native.current_index == 4
    np.testing.assert_array_equal(native.positions, scene.positions[:, ::5])
    np.testing.assert_array_equal(native.valid, scene.valid[:, ::5])
    np.testing.assert_allclose(native.timestamps, 0.5 * np.arange(native.num_steps), atol=1e-3)
    assert native.focal_index == scene.focal_index


@pytest.mark.parametrize("rel", FILES)
def test_keyframe_phase_is_zero(loaded, rel):
    """Non-ego positions between keyframes 0, 5, 10, ... are exactly their linear interpolation."""
    _, _, scene, _ = loaded(rel)
    others = np.setdiff1d(np.arange(scene.num_agents), [scene.ego_index])
    k = (scene.num_steps - 1) // 5
    pos = scene.positions[others, : 5 * k + 1]
    val = scene.valid[others, : 5 * k + 1]
    key = pos[:, ::5]
    frac = (np.arange(5 * k + 1) % 5 / 5.0)[None, :-1, None]
    interp = key[:, :-1].repeat(5, axis=1) * (1 - frac) + key[:, 1:].repeat(5, axis=1) * frac
    both = (val[:, ::5][:, :-1] & val[:, ::5][:, 1:]).repeat(5, axis=1)
    assert both.sum() > 100
    err = np.abs(pos[:, :-1] - interp).max(axis=-1)[both]
    assert err.max() < 1e-6
    # another phase would not fit: shifting by one step leaves visible errors
    shifted = np.abs(pos[:, 1:-4] - (pos[:, :-5] * 0.8 + pos[:, 5:] * 0.2)).max(axis=-1)
    assert shifted[(val[:, :-5] & val[:, 5:])[:, : shifted.shape[1]]].max() > 1e-3
    # every track starts and ends on a keyframe
    idx = np.arange(scene.num_steps)
    assert np.all(idx[scene.valid.argmax(axis=1)] % 5 == 0)
    assert np.all((scene.num_steps - 1 - scene.valid[:, ::-1].argmax(axis=1)) % 5 == 0)


@pytest.mark.parametrize("rel", FILES)
def test_nuscenes_windows(loaded, rel):
    _, _, scene, native = loaded(rel)
    windows = nuscenes_windows(scene)
    assert len(windows) == native.num_steps - 16
    assert [w.num_steps for w in windows] == [17] * len(windows)
    for k, w in enumerate(windows):
        assert w.current_index == 4 and w.frame_rate == pytest.approx(2.0)
        assert w.history_steps == 5 and w.future_steps == 12
        assert w.focal_index == scene.focal_index
        assert w.timestamps[0] == 0.0
        np.testing.assert_array_equal(w.positions, native.positions[:, k : k + 17])
    again = nuscenes_windows(native)
    assert len(again) == len(windows)
    np.testing.assert_array_equal(again[-1].positions, windows[-1].positions)
    assert len(nuscenes_windows(scene, stride=3)) == len(range(0, len(windows), 3))
    short = nuscenes_windows(scene, past=2, future=6)
    assert short[0].num_steps == 9 and short[0].current_index == 2


@pytest.mark.parametrize("rel", FILES)
def test_prediction_targets(loaded, rel):
    _, _, scene, _ = loaded(rel)
    window = nuscenes_windows(scene)[3]
    tgt = nuscenes_prediction_targets(window)
    assert tgt.dtype == np.int64 and tgt.size > 0
    assert np.all(window.agent_types[tgt] == AgentType.VEHICLE)
    assert np.all(window.valid[tgt, 4:])
    assert scene.ego_index in tgt
    no_ego = nuscenes_prediction_targets(window, include_ego=False)
    assert set(no_ego.tolist()) == set(tgt.tolist()) - {scene.ego_index}
    full = (window.agent_types == AgentType.VEHICLE) & window.valid[:, 4:].all(axis=1)
    assert set(tgt.tolist()) == set(np.flatnonzero(full).tolist())


def test_current_index_and_rate_arguments(loaded):
    if not FILES:
        pytest.skip("shared data not found")
    path = loaded(FILES[0])[0]
    assert load_scenarionet(path, current_index=35).current_index == 35
    assert load_scenarionet(path, current_index=35, native_rate=True).current_index == 7
    with pytest.raises(ValueError, match="keyframe"):
        load_scenarionet(path, current_index=23, native_rate=True)
    with pytest.raises(FiMDataError, match="current_index"):
        load_scenarionet(path, current_index=10_000)
    scene = load_scenarionet(path)
    with pytest.raises(ValueError, match="Hz"):
        nuscenes_windows(scene.subsample(3, offset=2))


# ------------------------------------------------------------------------------------ bad input
@pytest.fixture(scope="module")
def raw_scene(shared_data):
    path = shared_data / _DIR / "nuscenes_1/sd_nuscenes_v1.0-mini_scene-0553.pkl"
    if not path.exists():
        pytest.skip("shared data not found")
    return safe_load_pickle(path)


def _write(tmp_path: Path, raw: dict) -> Path:
    path = tmp_path / "corrupt.pkl"
    with open(path, "wb") as fh:
        pickle.dump(raw, fh)
    return path


def _copy(raw: dict) -> dict:
    return pickle.loads(pickle.dumps(raw))


def _first_other(raw: dict) -> str:
    return next(k for k in raw["tracks"] if k != "ego")


def _del_key(key):
    def edit(raw):
        del raw[key]

    return edit


def _set_state(field, func):
    def edit(raw):
        st = raw["tracks"][_first_other(raw)]["state"]
        st[field] = func(st[field])

    return edit


def _nan_at_valid(pos):
    pos = pos.copy()
    pos[np.flatnonzero(pos[:, 0] != 0)[0], 1] = np.nan
    return pos


def _set_type(raw):
    raw["tracks"][_first_other(raw)]["type"] = "SPACESHIP"


def _bad_sdc(raw):
    raw["metadata"]["sdc_id"] = "nobody"


def _bad_ts(raw):
    raw["metadata"]["ts"] = raw["metadata"]["ts"][:-3]


def _bad_length(raw):
    raw["length"] = "long"


def _del_heading(raw):
    del raw["tracks"][_first_other(raw)]["state"]["heading"]


def _bad_polyline(raw):
    key = next(k for k, f in raw["map_features"].items() if f["type"].startswith("LANE_"))
    raw["map_features"][key]["polyline"] = [(1.0, float("nan"), 0.0), (2.0, 2.0, 0.0)]


@pytest.mark.parametrize(
    ("edit", "match"),
    [
        (_del_key("tracks"), r"'tracks'.*missing"),
        (_del_key("metadata"), r"'metadata'.*missing"),
        (_del_key("map_features"), r"'map_features'.*missing"),
        (_del_key("length"), r"'length'"),
        (_bad_length, r"'length'"),
        (_del_heading, r"tracks\[.+\]\.state\.heading'.*missing"),
        (_set_state("position", lambda a: a[:-1]), r"tracks\[.+\]\.state\.position'.*length = 201"),
        (_set_state("velocity", lambda a: a[:, :1]), r"tracks\[.+\]\.state\.velocity'"),
        (_set_state("valid", lambda a: a[:50]), r"tracks\[.+\]\.state\.valid'.*length = 201"),
        (_set_state("position", _nan_at_valid), r"tracks\[.+\]\.state\.position'.*finite values at valid steps"),
        (_set_type, r"tracks\[.+\]\.type'.*SPACESHIP"),
        (_bad_sdc, r"metadata\.sdc_id"),
        (_bad_ts, r"metadata\.ts"),
        (_bad_polyline, r"map_features\[.+\]\.polyline"),
    ],
    ids=lambda v: getattr(v, "__name__", None) if callable(v) else None,
)
def test_bad_input_is_a_data_error(tmp_path, raw_scene, edit, match):
    raw = _copy(raw_scene)
    edit(raw)
    path = _write(tmp_path, raw)
    with pytest.raises(FiMDataError, match=match) as info:
        load_scenarionet(path)
    assert info.value.file == str(path)


def test_nan_at_invalid_steps_is_fine(tmp_path, raw_scene):
    raw = _copy(raw_scene)
    tid = next(k for k, t in raw["tracks"].items() if not (t["state"]["valid"] > 0.5).all())
    st = raw["tracks"][tid]["state"]
    st["position"][st["valid"] < 0.5] = np.nan
    scene = load_scenarionet(_write(tmp_path, raw))
    assert np.isfinite(scene.positions).all()


def test_no_lanes_is_not_an_error_at_read_time(tmp_path, raw_scene):
    raw = _copy(raw_scene)
    raw["map_features"] = {k: f for k, f in raw["map_features"].items() if not f["type"].startswith("LANE_")}
    scene = load_scenarionet(_write(tmp_path, raw))
    assert scene.map.lanes == () and scene.map.drivable_areas == ()
    with pytest.raises(FiMDataError, match="lane"):
        scene.require_lanes()


def test_unreadable_and_odd_files(tmp_path):
    garbage = tmp_path / "garbage.pkl"
    garbage.write_bytes(b"\x00\x01 not a pickle")
    with pytest.raises(FiMDataError, match="garbage.pkl"):
        load_scenarionet(garbage)
    with pytest.raises(FiMDataError, match="readable"):
        load_scenarionet(tmp_path / "missing.pkl")
    with pytest.raises(FiMDataError, match="scenario dict"):
        load_scenarionet(_write(tmp_path, [1, 2, 3]))


# ------------------------------------------------------------------------------------ other datasets
def _waymo_like(t: int = 91) -> dict:
    def track(kind, x0, vx, valid=None):
        steps = np.arange(t) * 0.1
        pos = np.stack([x0 + vx * steps, np.zeros(t), np.zeros(t)], axis=1)
        return {
            "type": kind,
            "state": {
                "position": pos,
                "heading": np.zeros(t),
                "velocity": np.tile([vx, 0.0], (t, 1)),
                "valid": np.ones(t, bool) if valid is None else valid,
                "length": np.full(t, 4.5),
                "width": np.full(t, 2.0),
                "height": np.full(t, 1.5),
            },
            "metadata": {},
        }

    late = np.zeros(t, bool)
    late[30:] = True
    centre = np.array([[0.0, 0.0, 0.0], [50.0, 0.0, 0.0]])
    return {
        "id": "wx",
        "length": t,
        "dynamic_map_states": {},
        "metadata": {
            "dataset": "waymo",
            "sdc_id": "7",
            "sample_rate": 0.1,
            "ts": 100.0 + np.arange(t) * 0.1,
            "current_time_index": 10,
            "tracks_to_predict": {"12": {"track_index": 2}, "7": {"track_index": 0}},
        },
        "tracks": {
            "7": track("VEHICLE", 0.0, 10.0),
            "9": track("TRAFFIC_CONE", 5.0, 0.0),
            "12": track("CYCLIST", -5.0, 4.0),
            "13": track("OTHER", 3.0, 0.0, late),
            "14": track("UNSET", 3.0, 0.0),
        },
        "map_features": {
            "100": {
                "type": "LANE_FREEWAY",
                "polyline": centre,
                "entry_lanes": [99],
                "exit_lanes": [101, 102],
                "left_neighbor": [{"feature_id": 200, "self_start_index": 0}],
                "right_neighbor": [201],
            },
            "101": {"type": "LANE_BIKE_LANE", "polyline": centre + 4, "polygon": [[0, 0], [1, 0], [1, 1]]},
            "102": {"type": "LANE_UNKNOWN", "polyline": centre[:1]},
            "300": {"type": "ROAD_EDGE_BOUNDARY", "polyline": centre},
            "301": {"type": "ROAD_LINE_BROKEN_SINGLE_WHITE", "polyline": centre[:, :2]},
            "400": {"type": "CROSSWALK", "polygon": np.array([[0, 0, 0], [2, 0, 0], [2, 2, 0], [0, 2, 0]])},
            "500": {"type": "DRIVEWAY", "polygon": np.array([[5, 5], [6, 5], [6, 6]])},
            "600": {"type": "STOP_SIGN", "position": np.zeros(3), "lane": [100]},
        },
    }


def test_waymo_style_conversion(tmp_path):
    path = _write(tmp_path, _waymo_like())
    scene = load_scenarionet(path)
    assert scene.source == "scenarionet/waymo" and scene.frame_rate == pytest.approx(10.0)
    assert scene.current_index == 10 and scene.timestamps[0] == 0.0
    assert scene.track_ids.tolist() == ["7", "9", "12", "13", "14"]
    assert scene.agent_types.tolist() == [
        AgentType.VEHICLE,
        AgentType.STATIC,
        AgentType.CYCLIST,
        AgentType.UNKNOWN,
        AgentType.UNKNOWN,
    ]
    assert scene.focal_index == 2 and scene.target_indices.tolist() == [2, 0]
    assert scene.ego_index == 0
    np.testing.assert_array_equal(scene.sizes[0], [4.5, 2.0])
    assert not scene.valid[3, :30].any() and scene.valid[3, 30:].all()
    lanes = scene.map.lane_by_id()
    assert set(lanes) == {"100", "101"} and scene.metadata["dropped_lanes"] == 1
    assert lanes["100"].predecessors == ("99",) and lanes["100"].successors == ("101", "102")
    assert lanes["100"].left_neighbor == "200" and lanes["100"].right_neighbor == "201"
    assert lanes["100"].lane_type == "VEHICLE" and lanes["101"].lane_type == "BIKE"
    assert len(scene.map.road_lines) == 2 and len(scene.map.crosswalks) == 1
    assert len(scene.map.drivable_areas) == 2
    native = load_scenarionet(path, native_rate=True)
    assert native.num_steps == scene.num_steps and native.frame_rate == scene.frame_rate


def test_without_tracks_to_predict_targets_are_moving_vehicles(tmp_path):
    raw = _waymo_like()
    del raw["metadata"]["tracks_to_predict"], raw["metadata"]["current_time_index"]
    raw["tracks"]["15"] = _waymo_like()["tracks"]["7"]
    raw["tracks"]["15"]["state"]["position"][:, 0] = 1.0 + np.linspace(0, 1.5, 91)  # moves only 1.5 m
    scene = load_scenarionet(_write(tmp_path, raw))
    assert scene.current_index == 20  # 2 s of history at 10 Hz
    assert scene.focal_index == scene.ego_index == 0
    assert scene.target_indices.tolist() == [0]  # the cyclist and the barely moving vehicle are not targets
