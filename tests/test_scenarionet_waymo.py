"""ScenarioNet pickles beyond nuScenes: the shared Waymo conversion, and the containers other converter versions
pickle (``defaultdict`` summaries, ``ScenarioDescription`` instances) while code stays refused."""

from __future__ import annotations

import collections
import pickle
import sys
import types

import numpy as np
import pytest

from fim_env.errors import FiMDataError
from fim_env.scenes.frame_rate import nominal_frame_rate
from fim_env.scenes.loader import load_scene
from fim_env.scenes.safe_pickle import safe_load_pickle
from fim_env.scenes.scenarionet import load_scenarionet

_FILE = "waymo_scenarionet/sd_waymo_2a1e44d405a6833f.pkl"


@pytest.fixture(scope="module")
def waymo(shared_data):
    path = shared_data / _FILE
    if not path.is_file():
        pytest.skip(f"{path} not found")
    with open(path, "rb") as fh:
        raw = pickle.load(fh)  # the shared file is trusted; the reader under test uses the restricted unpickler
    return path, raw, load_scenarionet(path)


def test_waymo_conversion_reads(waymo):
    path, raw, scene = waymo
    meta = raw["metadata"]
    assert scene.source == "scenarionet/waymo" and scene.scenario_id == "2a1e44d405a6833f"
    assert scene.num_steps == raw["length"] == 91 and scene.num_agents == len(raw["tracks"]) == 211
    assert scene.current_index == meta["current_time_index"] == 10
    assert scene.frame_rate == 10.0  # the logged steps jitter around 0.1 s
    assert scene.track_ids[scene.target_indices].tolist() == list(meta["tracks_to_predict"])
    assert scene.track_ids[scene.ego_index] == meta["sdc_id"]
    lanes = [k for k, f in raw["map_features"].items() if f["type"].startswith("LANE_")]
    assert len(scene.map.lanes) == len(lanes)
    by_id = scene.map.lane_by_id()
    for key in lanes:
        feature = raw["map_features"][key]
        if key in by_id:
            assert list(by_id[key].successors) == [str(v) for v in feature.get("exit_lanes", [])]
    assert load_scene(path).scenario_id == scene.scenario_id


@pytest.mark.parametrize("step", [0, 10, 11, 45, 90])
def test_waymo_states_agree_with_the_pickle(waymo, step):
    _, raw, scene = waymo
    for i, tid in enumerate(scene.track_ids):
        state = raw["tracks"][tid]["state"]
        valid = bool(state["valid"][step])
        assert scene.valid[i, step] == valid
        if valid:
            np.testing.assert_array_equal(scene.positions[i, step], state["position"][step, :2])
            assert scene.headings[i, step] == state["heading"][step]
            np.testing.assert_array_equal(scene.velocities[i, step], state["velocity"][step, :2])


def test_nominal_frame_rate():
    assert nominal_frame_rate(np.arange(91) * 0.09999) == 10.0
    assert nominal_frame_rate(np.arange(5) * 0.5) == 2.0
    assert nominal_frame_rate(np.arange(5) * 0.08) == 12.5
    assert nominal_frame_rate(np.arange(5) * 0.0977) == pytest.approx(1 / 0.0977)
    with pytest.raises(ValueError):
        nominal_frame_rate(np.zeros(3))


@pytest.fixture
def fake_metadrive(monkeypatch):
    """A stand-in ``metadrive.scenario.scenario_description.ScenarioDescription`` to pickle instances of."""
    names = ("metadrive", "metadrive.scenario", "metadrive.scenario.scenario_description")
    for name in names:
        monkeypatch.setitem(sys.modules, name, types.ModuleType(name))
    cls = type("ScenarioDescription", (dict,), {"__module__": names[-1]})
    sys.modules[names[-1]].ScenarioDescription = cls
    return cls


@pytest.mark.parametrize("protocol", [2, 4, 5])
def test_converter_containers_load_as_plain_data(tmp_path, fake_metadrive, protocol):
    summary = {
        "num_moving_objects_each_type": collections.defaultdict(int, {"VEHICLE": 52, "CYCLIST": 2}),
        "by_type": collections.defaultdict(list, {"VEHICLE": ["1", "2"]}),
        "object_types": {"VEHICLE", "CYCLIST"},
        "distance": np.float64(12.5),
    }
    scenario = fake_metadrive(id="s", metadata=fake_metadrive(number_summary=summary), length=3, ts=np.arange(3.0))
    path = tmp_path / "sd.pkl"
    path.write_bytes(pickle.dumps(scenario, protocol=protocol))
    back = safe_load_pickle(path)
    assert type(back) is dict and type(back["metadata"]) is dict
    counts = back["metadata"]["number_summary"]["num_moving_objects_each_type"]
    assert type(counts) is dict and counts == {"VEHICLE": 52, "CYCLIST": 2}
    assert back["metadata"]["number_summary"]["by_type"] == {"VEHICLE": ["1", "2"]}
    np.testing.assert_array_equal(back["ts"], np.arange(3.0))


def _global(module: str, name: str) -> bytes:
    return b"c" + module.encode() + b"\n" + name.encode() + b"\n"


@pytest.mark.parametrize(
    ("stream", "reason"),
    [
        # a default factory stand-in is not callable: builtins.int("7")
        (_global("builtins", "int") + b"(V7\ntR.", "only as a defaultdict factory"),
        # a defaultdict whose factory is code
        (_global("collections", "defaultdict") + _global("os", "system") + b"\x85R.", "os.system"),
        # a defaultdict called with more than a factory
        (_global("collections", "defaultdict") + _global("builtins", "int") + b"K\x01\x86R.", r"defaultdict\("),
    ],
)
def test_code_stays_refused(tmp_path, stream, reason):
    path = tmp_path / "evil.pkl"
    path.write_bytes(b"\x80\x02" + stream)
    with pytest.raises(FiMDataError, match=reason) as info:
        safe_load_pickle(path)
    assert info.value.file == str(path)
