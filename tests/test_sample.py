from dataclasses import replace

import numpy as np
import pytest
from scene_factory import straight_scene

from fim_env.errors import FiMDataError
from fim_env.geometry import polyline_length
from fim_env.grid import GridSpec
from fim_env.sample import SampleConfig, TargetSample, build_sample
from fim_env.scenes import SceneMap

CONFIG = SampleConfig(history_steps=20, future_steps=30, long_future_steps=40, demo_future_steps=30, max_agents=4)


def test_target_frame_and_shapes():
    scene = straight_scene(num_agents=3, heading=0.9)
    s = build_sample(scene, 1, CONFIG)
    assert s.agent_features.shape == (4, 20, 6) and s.agent_mask.shape == (4, 20)
    assert int(s.agent_count) == 3 and not s.agent_mask[3].any()
    assert np.allclose(s.agent_features[0, -1], [0, 0, 1, 0, 10, 0], atol=1e-5)  # at origin, facing +x
    assert np.allclose(s.future[:, 0], 1.0 * np.arange(1, 31), atol=1e-4) and np.allclose(s.future[:, 1], 0, atol=1e-4)
    assert s.future_mask.all() and s.long_future_mask.sum() == 30  # the scene ends 30 steps after the current one
    assert str(s.track_id) == "a1" and np.allclose(s.origin, scene.positions[1, 19])
    assert s.demo_path.shape == (31, 2) and tuple(s.demo_path[0]) == CONFIG.grid.agent_cell
    assert (s.demo_path[1 : int(s.demo_length) + 1, 0] > s.demo_path[0, 0]).all()  # drives forward
    assert s.occupancy.shape == (6, 32, 32) and s.occupancy[0].any()


def test_rotation_invariance():
    a = build_sample(straight_scene(heading=0.0, seed=3), 0, CONFIG)
    b = build_sample(straight_scene(heading=2.1, seed=3), 0, CONFIG)
    for name in ("agent_features", "lane_features", "future", "demo_path", "occupancy"):
        assert np.allclose(getattr(a, name), getattr(b, name), atol=1e-4), name


def test_agents_nearest_first_and_radius():
    scene = straight_scene(num_agents=8, seed=1)
    s = build_sample(scene, 0, replace(CONFIG, max_agents=5))
    d = np.linalg.norm(s.agent_features[1 : int(s.agent_count), -1, :2], axis=1)
    assert (np.diff(d) >= 0).all() and int(s.agent_count) == 5
    far = build_sample(scene, 0, replace(CONFIG, agent_radius=0.1))
    assert int(far.agent_count) == 1


def test_lanes_split_resampled_and_sorted():
    s = build_sample(straight_scene(), 0, CONFIG)
    n = int(s.lane_count)
    assert n > 3 and not s.lane_features[n:].any()
    for piece in s.lane_features[:n]:
        assert polyline_length(piece[:, :2]) <= CONFIG.lane_piece_length + 1e-4
        assert np.allclose(np.linalg.norm(piece[:, 2:], axis=1), 1.0, atol=1e-5)
    d = np.linalg.norm(s.lane_features[:n, :, :2], axis=-1).min(axis=1)
    assert (np.diff(d) >= -1e-5).all()


def test_short_history_is_padded_at_the_front():
    scene = straight_scene(current_index=4)
    s = build_sample(scene, 0, CONFIG)
    assert not s.agent_mask[0, :15].any() and s.agent_mask[0, 15:].all()


def test_no_grid():
    s = build_sample(straight_scene(), 0, replace(CONFIG, grid=None))
    assert s.demo_path.shape == (0, 2) and s.occupancy.size == 0


def test_bad_scenes():
    scene = straight_scene()
    valid = scene.valid.copy()
    valid[0, 19] = False
    with pytest.raises(FiMDataError, match="'valid'.*current step"):
        build_sample(replace(scene, valid=valid), 0, CONFIG)
    with pytest.raises(FiMDataError, match="map.lanes"):
        build_sample(replace(scene, map=SceneMap()), 0, CONFIG)
    assert int(build_sample(replace(scene, map=SceneMap()), 0, replace(CONFIG, require_lanes=False)).lane_count) == 0
    valid = scene.valid.copy()
    valid[0, 20:] = False
    with pytest.raises(FiMDataError, match="after the current step"):
        build_sample(replace(scene, valid=valid), 0, CONFIG)


def test_scene_validation_names_fields():
    scene = straight_scene()
    pos = scene.positions.copy()
    pos[1, 3, 0] = np.nan
    with pytest.raises(FiMDataError, match="'positions'.*finite.*a1"):
        replace(scene, positions=pos)
    with pytest.raises(FiMDataError, match="'headings'.*shape"):
        replace(scene, headings=scene.headings[:, :-1])
    with pytest.raises(FiMDataError, match="'target_indices'"):
        replace(scene, target_indices=np.array([2, 0]))
    with pytest.raises(FiMDataError, match="'agent_types'"):
        replace(scene, agent_types=np.full(3, 42, np.int8))


def test_field_names_cover_dataclass():
    assert "occupancy" in TargetSample.field_names() and len(TargetSample.field_names()) == 20


def test_grid_resolution_changes_demo():
    coarse = build_sample(straight_scene(), 0, replace(CONFIG, grid=GridSpec(16, 16, 5.0), plan_horizon=20))
    assert int(coarse.demo_length) == 6  # 30 m straight ahead at 5 m per cell


def test_sample_and_grid_sizes_are_bounded_before_anything_is_allocated() -> None:
    from fim_env.grid import MAX_GRID_CELLS

    with pytest.raises(ValueError, match="agent steps"):
        SampleConfig(max_agents=10**6)
    with pytest.raises(ValueError, match="lane points"):
        SampleConfig(max_lanes=10**6, lane_points=10)
    with pytest.raises(ValueError, match="steps"):
        SampleConfig(history_steps=10**6)
    with pytest.raises(ValueError, match=f"more than {MAX_GRID_CELLS} cells"):
        GridSpec(height=1024, width=1024)
    assert GridSpec(height=512, width=512).shape == (512, 512)
