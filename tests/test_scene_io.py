import numpy as np
import pytest
from scene_factory import straight_scene

from fim_env.errors import FiMDataError
from fim_env.scenes.loader import load_scene
from fim_env.scenes.scene_io import load_scene_npz, save_scene_npz


def _assert_same(a, b):
    for name in ("timestamps", "track_ids", "agent_types", "positions", "headings", "velocities", "valid", "sizes"):
        assert np.array_equal(getattr(a, name), getattr(b, name), equal_nan=name == "sizes"), name
    assert (a.scenario_id, a.source, a.current_index, a.focal_index, a.ego_index, a.city) == (
        b.scenario_id, b.source, b.current_index, b.focal_index, b.ego_index, b.city)  # fmt: skip
    assert np.array_equal(a.target_indices, b.target_indices)
    assert len(a.map.lanes) == len(b.map.lanes)
    for la, lb in zip(a.map.lanes, b.map.lanes, strict=True):
        assert np.array_equal(la.centerline, lb.centerline)
        assert (la.lane_id, la.successors, la.left_neighbor) == (lb.lane_id, lb.successors, lb.left_neighbor)
    for group in ("drivable_areas", "crosswalks", "road_lines"):
        assert len(getattr(a.map, group)) == len(getattr(b.map, group))


def test_roundtrip_synthetic(tmp_path):
    scene = straight_scene()
    back = load_scene(save_scene_npz(scene, tmp_path / "s.npz"))
    _assert_same(scene, back)
    assert not list(tmp_path.glob(".*.tmp"))


def test_roundtrip_real_av2(shared_data, tmp_path):
    from fim_env.scenes.av2 import load_av2

    scene = load_av2(next((shared_data / "argoverse2" / "forecasting_scenarios").glob("*/scenario_*.parquet")))
    back = load_scene_npz(save_scene_npz(scene, tmp_path / "av2.npz"))
    _assert_same(scene, back)
    assert back.metadata["city"] == scene.metadata["city"]


def test_bad_files(tmp_path):
    with pytest.raises(FiMDataError, match="'file'"):
        load_scene_npz(tmp_path / "missing.npz")
    (tmp_path / "junk.npz").write_bytes(b"junk")
    with pytest.raises(FiMDataError, match="'header'"):
        load_scene_npz(tmp_path / "junk.npz")
    np.savez(tmp_path / "other.npz", header=np.asarray('{"format": "x"}'))
    with pytest.raises(FiMDataError, match="'format'"):
        load_scene_npz(tmp_path / "other.npz")
    with pytest.raises(FiMDataError, match="'suffix'"):
        load_scene(tmp_path / "scene.txt")
