from dataclasses import replace

import numpy as np
import pytest
from scene_factory import straight_scene

from fim_env.errors import FiMDataError
from fim_env.grid import GridSpec
from fim_env.rewards import (
    FEATURE_NAMES,
    FeatureReward,
    _nearest_segment,
    lane_features,
    resolve_target,
    scene_grid_frame,
)
from fim_env.sample import SampleConfig, build_sample
from fim_env.scenes import SceneMap

GRID = GridSpec(height=16, width=12, resolution=2.0)


def test_features_shape_dtype_and_ranges():
    scene = straight_scene(heading=0.7)
    f = FeatureReward().features(scene, None, GRID)
    assert f.shape == (len(FEATURE_NAMES), 16, 12) and f.dtype == np.float32
    lane, off, head, prog, occ = f
    assert 0 <= lane.min() and lane.max() <= 1 and set(np.unique(off)) <= {0.0, 1.0}
    assert -1 <= head.min() and head.max() <= 1 and set(np.unique(occ)) <= {0.0, 1.0}
    assert np.all(np.diff(prog, axis=0) > 0)  # progress grows along +x (i)
    assert np.isclose(prog[GRID.agent_cell], 0.0)


def test_lane_features_follow_the_target_frame():
    # lanes at y = 0, 4, 8 in the scene's local frame; the focal agent a0 drives on y = 0 with heading 0.7
    scene = straight_scene(heading=0.7)
    maps = lane_features(scene, "a0", GRID)
    i0, j0 = GRID.agent_cell
    lane_cols = [j0, j0 + 2, j0 + 4]  # 0, 4, 8 m to the left at 2 m cells
    assert np.allclose(maps["lane"][:, lane_cols], 1.0, atol=1e-5)
    assert np.allclose(maps["heading"][:, lane_cols], 1.0, atol=1e-5)  # lanes run along the target's heading
    assert maps["offroad"][:, lane_cols].max() == 0.0
    assert maps["offroad"][:, j0 - 2].min() == 1.0  # 4 m to the right of the rightmost lane: off the road


def test_heading_feature_is_minus_one_on_an_oncoming_lane():
    scene = straight_scene()
    lanes = list(scene.map.lanes)
    lanes[1] = replace(lanes[1], centerline=lanes[1].centerline[::-1].copy())
    scene = replace(scene, map=SceneMap(lanes=tuple(lanes)))
    maps = lane_features(scene, 0, GRID)
    j0 = GRID.agent_cell[1]
    assert np.allclose(maps["heading"][:, j0 + 2], -1.0, atol=1e-5)
    assert np.allclose(maps["heading"][:, j0], 1.0, atol=1e-5)


def test_occupancy_marks_other_agents_not_the_target():
    scene = straight_scene(num_agents=3)
    occ = FeatureReward().features(scene, 0, GRID)[FEATURE_NAMES.index("occupancy")]
    frame = scene_grid_frame(scene, 0)
    cur = scene.current_index
    for k in (1, 2):
        cell = GRID.metres_to_cells(frame.to_local(scene.positions[k, cur]))
        if GRID.contains(cell):
            assert occ[tuple(cell)] == 1.0
    alone = FeatureReward().features(straight_scene(num_agents=1), 0, GRID)[FEATURE_NAMES.index("occupancy")]
    assert alone.max() == 0.0  # the target itself is never an obstacle


def test_frame_matches_build_sample():
    scene = straight_scene(heading=-1.1)
    sample = build_sample(scene, 1, SampleConfig())
    frame = scene_grid_frame(scene, 1)
    assert np.allclose(frame.origin, sample.origin) and np.isclose(frame.theta, float(sample.theta))


def test_reward_map_is_the_weighted_feature_sum():
    scene = straight_scene()
    reward = FeatureReward(lane=2.0, offroad=-3.0, heading=0.1, progress=0.5, occupancy=-4.0, grid=GRID)
    f = reward.features(scene, 0)
    expected = np.tensordot(reward.weights, f, axes=1)
    assert np.allclose(reward.reward_map(scene, 0), expected, atol=1e-6)
    assert np.allclose(reward(scene, 0), expected, atol=1e-6)


def test_nearest_segment_matches_brute_force():
    rng = np.random.default_rng(0)
    points = rng.uniform(-30, 30, (300, 2))
    segs = rng.uniform(-30, 30, (257, 2, 2))
    dist, idx = _nearest_segment(points, segs)
    a, b = segs[:, 0], segs[:, 1] - segs[:, 0]
    ap = points[:, None] - a[None]
    t = np.clip((ap * b).sum(-1) / (b * b).sum(-1), 0, 1)
    d = np.linalg.norm(ap - t[..., None] * b, axis=-1)
    assert np.allclose(dist, d.min(axis=1)) and np.array_equal(idx, d.argmin(axis=1))


def test_drivable_areas_count_as_road_without_lanes():
    scene = straight_scene()
    box = np.array([[-1e3, -1e3], [1e3, -1e3], [1e3, 1e3], [-1e3, 1e3]])
    scene = replace(scene, map=SceneMap(drivable_areas=(box,)))
    maps = lane_features(scene, 0, GRID, require_lanes=False)
    assert maps["offroad"].max() == 0.0 and maps["lane"].max() == 0.0
    FeatureReward(lane=0.0, heading=0.0).reward_map(scene, 0)  # off-road only needs the drivable areas


def test_no_lanes_raises_when_lane_features_are_needed():
    scene = replace(straight_scene(), map=SceneMap())
    with pytest.raises(FiMDataError, match="map.lanes"):
        FeatureReward().reward_map(scene, 0)
    with pytest.raises(FiMDataError, match="map.lanes"):
        FeatureReward().features(scene, 0, GRID)
    with pytest.raises(FiMDataError, match="'map'"):
        FeatureReward(lane=0.0, heading=0.0).reward_map(scene, 0)
    r = FeatureReward(lane=0.0, heading=0.0, offroad=0.0).reward_map(scene, 0)  # progress + occupancy only
    assert np.isfinite(r).all()


def test_resolve_target_errors():
    scene = straight_scene()
    assert resolve_target(scene, None) == scene.focal_index
    assert resolve_target(scene, "a2") == 2
    with pytest.raises(FiMDataError, match="track id"):
        resolve_target(scene, "nobody")
    with pytest.raises(FiMDataError, match="target"):
        resolve_target(scene, 7)
    valid = scene.valid.copy()
    valid[1, scene.current_index] = False
    with pytest.raises(FiMDataError, match="observed at the current step"):
        resolve_target(replace(scene, valid=valid), 1)


@pytest.mark.parametrize("weight", [float("nan"), float("inf"), 1e39, -1e39])
def test_bad_weights_rejected(weight):
    with pytest.raises(ValueError, match="lane"):  # 1e39 is finite but float32 weights would hold inf
        FeatureReward(lane=weight)
