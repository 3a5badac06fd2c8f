"""SceneDataset over files of several scenes: Waymo shards, INTERACTION recordings, and what a folder scan skips."""

from __future__ import annotations

import shutil
from dataclasses import replace

import pytest
from scene_factory import straight_scene

from fim_env.envs import sources
from fim_env.envs.grid_env import FiMGridEnv
from fim_env.envs.sources import SceneDataset
from fim_env.errors import FiMDataError
from fim_env.grid import GridSpec
from fim_env.scenes.commonroad import load_commonroad
from fim_env.scenes.interaction import load_interaction
from fim_env.scenes.loader import count_scenes, is_scene_file, load_scenes
from fim_env.scenes.scene_io import save_scene_npz

_LOCATION = "DR_USA_Intersection_EP0"
_SHARD = "validation.tfrecord-00000-of-00150"


@pytest.fixture(scope="module")
def folder(tmp_path_factory, shared_data):
    """A dataset folder: a 2-record Waymo shard, an INTERACTION recording with its map, CommonRoad, an npz."""
    waymo = shared_data / "waymo_open_motion" / "motion_data_one_scenario.tfrecord"
    tracks = shared_data / "interaction" / "recorded_trackfiles" / _LOCATION / "vehicle_tracks_000.csv"
    osm = shared_data / "interaction" / "maps" / f"{_LOCATION}.osm"
    xml = shared_data / "commonroad_ngsim" / "USA_US101-4_1_T-1.xml"
    missing = [str(p) for p in (waymo, tracks, osm, xml) if not p.is_file()]
    if missing:
        pytest.skip(f"shared files not found: {missing}")
    root = tmp_path_factory.mktemp("scenes")
    (root / "waymo").mkdir()
    (root / "waymo" / _SHARD).write_bytes(waymo.read_bytes() * 2)
    (root / "interaction" / "recorded_trackfiles" / _LOCATION).mkdir(parents=True)
    (root / "interaction" / "maps").mkdir()
    shutil.copy(tracks, root / "interaction" / "recorded_trackfiles" / _LOCATION / tracks.name)
    shutil.copy(osm, root / "interaction" / "maps" / osm.name)  # not a scene file: skipped by the scan
    shutil.copy(xml, root / xml.name)
    save_scene_npz(replace(straight_scene(), scenario_id="npz-scene"), root / "a.npz")
    (root / "dataset_summary.pkl").write_bytes(b"not a scene")  # a ScenarioNet index pickle: skipped
    return root


def test_folder_scan_yields_every_scene_of_multi_scene_files(folder, monkeypatch):
    reads = []

    def counted(path):
        reads.append(path)
        return load_scenes(path)

    monkeypatch.setattr(sources, "load_scenes", counted)
    dataset = SceneDataset(folder, cache_size=4)
    tracks = folder / "interaction" / "recorded_trackfiles" / _LOCATION / "vehicle_tracks_000.csv"
    windows = load_interaction(tracks)
    assert len(windows) == 50
    # sorted paths: USA_US101 xml, a.npz, interaction/..., waymo/<shard>
    want = [load_commonroad(folder / "USA_US101-4_1_T-1.xml").scenario_id, "npz-scene"]
    want += [w.scenario_id for w in windows] + ["637f20cafde22ff8"] * 2
    assert len(dataset) == len(want) == 54
    assert [dataset[k].scenario_id for k in range(len(dataset))] == want
    assert [dataset[k].metadata["record"] for k in (52, 53)] == [0, 1]
    assert dataset[2 + 7].metadata["first_frame"] == windows[7].metadata["first_frame"]
    assert dataset.describe(53) == f"{folder / 'waymo' / _SHARD} scene 1 of 2"
    assert len(reads) == 1  # the recording was read once (to count its windows), not once per window
    assert len(SceneDataset(dataset)) == 54


def test_listed_multi_scene_files_expand_too(folder):
    shard = folder / "waymo" / _SHARD
    assert count_scenes(shard) == 2
    scene = straight_scene()
    dataset = SceneDataset([shard, scene])
    assert len(dataset) == 3 and dataset[1].metadata["record"] == 1 and dataset[2] is scene


def test_env_draws_interaction_windows_from_a_folder(folder):
    env = FiMGridEnv(dataset=folder / "interaction", grid=GridSpec(height=10, width=8, resolution=2.0), horizon=4)
    windows = load_interaction(folder / "interaction" / "recorded_trackfiles" / _LOCATION / "vehicle_tracks_000.csv")
    assert len(env.dataset) == len(windows)
    _, info = env.reset(seed=0, options={"scene_index": 30})
    assert info["scene_id"] == windows[30].scenario_id


def test_scan_rules_and_a_damaged_shard(tmp_path):
    ped = tmp_path / "pedestrian_tracks_000.csv"
    ped.write_text("track_id,frame_id,timestamp_ms\n")
    assert is_scene_file(ped)  # alone, it is its own recording
    (tmp_path / "vehicle_tracks_000.csv").write_text("track_id,frame_id,timestamp_ms\n")
    assert not is_scene_file(ped)  # read with the vehicle file beside it
    assert is_scene_file(tmp_path / "training.tfrecord-00003-of-01000")
    assert not is_scene_file(tmp_path / "dataset_mapping.pkl") and not is_scene_file(tmp_path / "map.osm")
    damaged = tmp_path / "d" / _SHARD
    damaged.parent.mkdir()
    damaged.write_bytes(b"\x05" * 40)
    with pytest.raises(FiMDataError, match=_SHARD):
        SceneDataset(damaged.parent)
