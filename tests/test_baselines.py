import dataclasses
import math

import numpy as np
import pytest
import torch
from scene_factory import straight_scene
from test_model_support import one_torch_thread  # noqa: F401 - autouse fixture

from fim_env.sample import build_sample
from fim_predictor.baselines import constant_velocity, step_seconds
from fim_predictor.data.dataset import collate_samples
from fim_predictor.data.presets import preset
from fim_predictor.metrics import ArgoverseAccumulator

CONFIG = dataclasses.replace(preset("highway"), max_agents=4, max_lanes=8)


def straight_batch(heading: float = 0.7, speed: float = 12.0, **scene_kwargs):
    scenes = [straight_scene(num_agents=3, seed=s, speed=speed, heading=heading, **scene_kwargs) for s in range(2)]
    return collate_samples([build_sample(scene, t, CONFIG) for scene in scenes for t in range(3)])


def test_constant_velocity_is_exact_on_a_constant_velocity_scene():
    batch = straight_batch()
    traj, prob = constant_velocity(batch)
    assert traj.shape == (6, 1, 30, 2) and prob.shape == (6, 1)
    assert torch.allclose(prob, torch.ones_like(prob))
    assert torch.allclose(traj[:, 0], batch.future, atol=1e-4)
    acc = ArgoverseAccumulator(k=6)
    acc.update(traj, prob, batch.future, batch.future_mask)
    result = acc.compute()
    assert result.count == 6 and result.min_fde < 1e-4 and result.min_ade < 1e-4 and result.miss_rate == 0.0


def test_finite_difference_fallback_when_velocity_missing():
    batch = straight_batch(heading=-2.0, speed=8.0)
    batch.agent_features[..., 4:6] = 0.0  # a source without velocities
    traj, _ = constant_velocity(batch)
    assert torch.allclose(traj[:, 0], batch.future, atol=1e-4)


def test_a_standing_agent_stays():
    batch = straight_batch(speed=0.0)
    traj, _ = constant_velocity(batch)
    assert torch.allclose(traj, torch.zeros_like(traj), atol=1e-6)


def test_time_step_follows_the_source_and_can_be_overridden():
    assert step_seconds("scenarionet/nuscenes") == 0.5 and step_seconds("av2") == 0.1
    batch = straight_batch(speed=10.0)
    slow, _ = constant_velocity(batch, dt=0.05)
    assert torch.allclose(slow[:, 0, 1], batch.future[:, 0], atol=1e-4)  # half the step: step 2 = true step 1
    batch.source[0] = "scenarionet/nuscenes"
    traj, _ = constant_velocity(batch)
    assert torch.allclose(traj[0, 0, 0], batch.future[0, 4], atol=1e-4)  # 0.5 s per step = 5 steps at 10 Hz
    with pytest.raises(ValueError, match="dt"):
        constant_velocity(batch, dt=0.0)


def test_heading_spread_modes():
    batch = straight_batch()
    traj, prob = constant_velocity(batch, num_modes=5, spread=math.radians(30))
    assert traj.shape == (6, 5, 30, 2)
    assert torch.allclose(prob.sum(dim=1), torch.ones(6))
    assert int(prob[0].argmax()) == 0
    assert torch.allclose(traj[:, 0], batch.future, atol=1e-4)  # mode 0 is straight ahead
    end = traj[0, :, -1].numpy()
    angles = np.degrees(np.arctan2(end[:, 1], end[:, 0]))
    assert np.allclose(sorted(angles), [-30, -15, 0, 15, 30], atol=1e-3)
    speeds = np.linalg.norm(end, axis=-1)
    assert np.allclose(speeds, speeds[0])  # same speed, other headings
    with pytest.raises(ValueError, match="num_modes"):
        constant_velocity(batch, num_modes=0)


# ---------------------------------------------------------------------- lane-following constant velocity
from fim_env.scenes import AgentType, LaneSegment, Scene, SceneMap  # noqa: E402
from fim_predictor.baselines import lane_branch_paths, lane_constant_velocity  # noqa: E402

LANE_CONFIG = dataclasses.replace(preset("highway"), max_agents=2, max_lanes=64, lane_radius=150.0)


def track_scene(track: np.ndarray, lanes: list[np.ndarray], *, source: str = "test", rate: float = 10.0) -> Scene:
    """One agent on ``track`` ``[T, 2]`` (heading and velocity from the track) with the given lane centerlines."""
    steps = len(track)
    vel = np.gradient(track, 1.0 / rate, axis=0)
    heading = np.arctan2(vel[:, 1], vel[:, 0])
    return Scene(
        scenario_id="track",
        source=source,
        frame_rate=rate,
        timestamps=np.arange(steps) / rate,
        current_index=19,
        track_ids=np.asarray(["a0"]),
        agent_types=np.full(1, int(AgentType.VEHICLE), np.int8),
        positions=track[None],
        headings=heading[None],
        velocities=vel[None],
        valid=np.ones((1, steps), bool),
        sizes=np.array([[4.5, 2.0]]),
        focal_index=0,
        target_indices=np.arange(1, dtype=np.int64),
        map=SceneMap(lanes=tuple(LaneSegment(lane_id=str(k), centerline=c) for k, c in enumerate(lanes))),
    )


def arc(radius: float, start: float, stop: float, n: int) -> np.ndarray:
    angle = np.linspace(start, stop, n)
    return radius * np.stack([np.cos(angle), np.sin(angle)], axis=1)


def circle_batch(speed: float = 10.0, radius: float = 30.0, offset: float = 0.0):
    """An agent driving counter-clockwise around a circular lane at constant speed (50 steps at 10 Hz)."""
    omega = speed / radius
    angle = -1.0 + omega * np.arange(50) / 10.0
    track = (radius + offset) * np.stack([np.cos(angle), np.sin(angle)], axis=1)
    lane = arc(radius, -1.5, 2 * np.pi - 1.6, 400)
    return collate_samples([build_sample(track_scene(track, [lane]), 0, LANE_CONFIG)])


def test_lane_cv_follows_a_curved_lane_where_cv_goes_straight():
    batch = circle_batch()
    traj, prob = lane_constant_velocity(batch)
    cv, _ = constant_velocity(batch)
    assert traj.shape == (1, 1, 30, 2) and torch.allclose(prob, torch.ones(1, 1))
    lane_fde = float((traj[0, 0, -1] - batch.future[0, -1]).norm())
    cv_fde = float((cv[0, 0, -1] - batch.future[0, -1]).norm())
    # 30 m of arc on a 30 m radius: constant speed along the chord-sampled lane is within ~0.1 m, CV misses by ~13 m
    assert lane_fde < 0.3 and cv_fde > 10.0
    speeds = traj[0, 0].diff(dim=0).norm(dim=-1)
    assert torch.allclose(speeds, torch.full_like(speeds, 1.0), atol=0.02)  # 10 m/s at 10 Hz, along the lane


def test_lane_branch_paths_are_the_lane_cv_modes_and_fall_back_to_cv():
    batch = circle_batch()
    paths, count = lane_branch_paths(batch, max_branches=3)
    assert paths.shape == (1, 3, 30, 2) and count.tolist() == [1]
    torch.testing.assert_close(paths[:, :1], lane_constant_velocity(batch)[0])
    torch.testing.assert_close(paths[:, 1:], paths[:, :1].expand(-1, 2, -1, -1))  # the slots repeat branch 0
    batch.lane_count[:] = 0
    paths, count = lane_branch_paths(batch, max_branches=2)
    assert count.tolist() == [0]
    torch.testing.assert_close(paths, constant_velocity(batch)[0].expand(-1, 2, -1, -1))
    with pytest.raises(ValueError, match="max_branches"):
        lane_branch_paths(batch, max_branches=0)


def test_lane_branch_paths_cache_and_reach_keep_the_values():
    from fim_predictor.model.anchors import LruCache

    batch = circle_batch()
    plain, count = lane_branch_paths(batch, max_branches=3)
    cache = LruCache(4)
    for _ in range(2):  # a miss, then a hit
        cached, cached_count = lane_branch_paths(batch, max_branches=3, cache=cache)
        assert torch.equal(cached, plain) and torch.equal(cached_count, count) and len(cache) == 1
    near, _ = lane_branch_paths(batch, max_branches=3, reach_margin=20.0)  # 30 m driven + 20 m of chain suffice
    torch.testing.assert_close(near, plain)
    lane_branch_paths(batch, max_branches=2, cache=cache)  # other arguments, another entry
    assert len(cache) == 2
    for key in range(5):
        cache[key] = (np.zeros(1), 0)
    assert len(cache) == 4 and 0 not in cache and 4 in cache


def test_lane_cv_lateral_offset_settles_on_the_centre():
    batch = circle_batch(offset=1.0)  # the agent drives 1 m outside the lane centre
    traj, _ = lane_constant_velocity(batch, settle_seconds=1.0)
    start = traj[0, 0, 0].double().numpy()
    end = traj[0, 0, -1].double().numpy()
    origin = batch.origin[0].numpy()
    theta = float(batch.theta[0])
    rot = np.array([[np.cos(theta), -np.sin(theta)], [np.sin(theta), np.cos(theta)]])
    radius_end = np.linalg.norm(rot @ end + origin)
    radius_start = np.linalg.norm(rot @ start + origin)
    assert abs(radius_end - 30.0) < 0.1  # on the centre after settle_seconds
    assert 30.5 < radius_start < 31.0  # still offset one step in
    with pytest.raises(ValueError, match="settle_seconds"):
        lane_constant_velocity(batch, settle_seconds=0.0)


def test_lane_cv_falls_back_to_cv_without_a_compatible_lane():
    batch = straight_batch()
    cv, cv_prob = constant_velocity(batch, num_modes=3)
    batch.lane_features[..., 2:] *= -1.0  # every lane now points against the traffic
    batch.lane_features[..., :2] = batch.lane_features[..., :2].flip(dims=[2])
    traj, prob = lane_constant_velocity(batch, num_modes=3)
    assert torch.allclose(traj, cv) and torch.allclose(prob, cv_prob)
    batch.lane_count[:] = 0
    traj, _ = lane_constant_velocity(batch)
    assert torch.allclose(traj, constant_velocity(batch)[0])
    with pytest.raises(ValueError, match="num_modes"):
        lane_constant_velocity(batch, num_modes=0)
    with pytest.raises(ValueError, match="dt"):
        lane_constant_velocity(batch, dt=-1.0)


def test_lane_cv_equals_cv_on_a_straight_lane_and_modes_follow_forks():
    batch = straight_batch()
    traj, _ = lane_constant_velocity(batch)
    assert torch.allclose(traj, batch.future[:, None], atol=1e-3)
    # A fork: the straight lane and a branch curving left from x = 0; the agent drives straight at 10 m/s.
    straight = np.stack([np.linspace(-60, 100, 81), np.zeros(81)], axis=1)
    left = np.stack([np.linspace(0, 60, 31), 0.01 * np.linspace(0, 60, 31) ** 2], axis=1)
    track = np.stack([-19.0 + np.arange(50.0), np.zeros(50)], axis=1)
    fork = collate_samples([build_sample(track_scene(track, [straight, left]), 0, LANE_CONFIG)])
    traj, prob = lane_constant_velocity(fork, num_modes=4)
    assert traj.shape == (1, 4, 30, 2)
    assert torch.allclose(prob[0], torch.tensor([8, 4, 2, 1]) / 15.0)
    assert torch.allclose(traj[0, 0], fork.future[0], atol=1e-3)  # the straightest branch first
    assert float(traj[0, 1, -1, 1]) > 5.0  # then the left branch
    assert float(traj[0, 2, -1].norm()) == pytest.approx(30.0, abs=1e-3)  # then CV heading-spread modes
    assert not torch.allclose(traj[0, 2], traj[0, 3])


# ---------------------------------------------------------------------- manoeuvre labels
from fim_predictor.data.labels import LaneGeometry, maneuver_labels, polyline_distance, scenario_type  # noqa: E402


def straight_lanes(*ys: float) -> list[np.ndarray]:
    return [np.stack([np.linspace(-100, 300, 201), np.full(201, y)], axis=1) for y in ys]


def labelled(track: np.ndarray, lanes: list[np.ndarray], source: str = "test"):
    batch = collate_samples([build_sample(track_scene(track, lanes, source=source), 0, LANE_CONFIG)])
    return maneuver_labels(batch)


def smoothstep(t: np.ndarray) -> np.ndarray:
    t = np.clip(t, 0.0, 1.0)
    return t * t * (3 - 2 * t)


def test_labels_straight_driving_is_no_maneuver():
    track = np.stack([np.arange(50.0) * 2.0, np.zeros(50)], axis=1)
    labels = labelled(track, straight_lanes(0.0, 4.0), source="highway-env/highway-v0")
    assert labels.lane_known.tolist() == [True]
    assert not labels.lane_change[0] and not labels.turn[0] and not labels.maneuver[0]
    assert labels.scenario.tolist() == ["highway-v0"]
    assert labels.lateral_deviation[0] < 1e-6 and abs(labels.heading_change[0]) < 1e-6


def test_labels_lane_change_and_settling_back():
    x = np.arange(50.0) * 2.0
    change = np.stack([x, 4.0 * smoothstep((np.arange(50) - 22) / 20.0)], axis=1)  # lane 0 -> lane 4 m in 2 s
    labels = labelled(change, straight_lanes(0.0, 4.0))
    assert labels.lane_change[0] and not labels.turn[0] and labels.maneuver[0]
    assert labels.lateral_deviation[0] == pytest.approx(4.0, abs=0.05)
    half = np.stack([x, 1.9 * smoothstep((np.arange(50) - 22) / 20.0)], axis=1)  # drifts 1.9 m: under half a lane
    assert not labelled(half, straight_lanes(0.0, 4.0)).lane_change[0]
    # Off the centre by 1.5 m now and settling on it: not a lane change, though the future moves 1.5 m sideways.
    settle = np.stack([x, 1.5 * (1.0 - smoothstep((np.arange(50) - 19) / 15.0))], axis=1)
    assert not labelled(settle, straight_lanes(0.0, 4.0)).lane_change[0]
    # A wider lane raises the bar.
    batch = collate_samples([build_sample(track_scene(change, straight_lanes(0.0, 4.0)), 0, LANE_CONFIG)])
    assert not maneuver_labels(batch, lane_width=9.0).lane_change[0]


def test_labels_turn_on_a_curved_lane_is_a_turn_not_a_lane_change():
    labels = maneuver_labels(circle_batch())  # 3 s at 10 m/s on a 30 m radius: 57 deg
    assert labels.turn[0] and not labels.lane_change[0]
    assert labels.heading_change[0] == pytest.approx(57.3 - 0.5 * 4 / 30 * 57.3, abs=3.0)
    gentle = maneuver_labels(circle_batch(speed=4.0))  # 23 deg
    assert not gentle.turn[0] and not gentle.maneuver[0]


def test_labels_following_a_fork_is_no_lane_change():
    straight = np.stack([np.linspace(-60, 100, 81), np.zeros(81)], axis=1)
    left = np.stack([np.linspace(0, 60, 61), 0.004 * np.linspace(0, 60, 61) ** 2], axis=1)
    s = np.arange(50.0) - 19.0
    on_left = np.stack([s, np.where(s > 0, 0.004 * np.clip(s, 0, None) ** 2, 0.0)], axis=1)
    assert not labelled(on_left, [straight, left]).lane_change[0]
    assert labelled(on_left, [straight]).lane_change[0]  # without the branch the same path leaves the lane


def test_labels_without_a_lane_and_bad_arguments():
    track = np.stack([np.arange(50.0), np.zeros(50)], axis=1)
    labels = labelled(track, straight_lanes(20.0))  # the only lane is 20 m away
    assert not labels.lane_known[0] and not labels.lane_change[0] and np.isnan(labels.lateral_deviation[0])
    batch = collate_samples([build_sample(track_scene(track, straight_lanes(0.0)), 0, LANE_CONFIG)])
    for kwargs, name in (
        ({"lane_width": 0.0}, "lane_width"),
        ({"turn_degrees": -1.0}, "turn_degrees"),
        ({"chord_steps": 0}, "chord_steps"),
    ):
        with pytest.raises(ValueError, match=name):
            maneuver_labels(batch, **kwargs)
    with pytest.raises(ValueError, match="max_distance"):
        LaneGeometry(max_distance=0.0)
    assert scenario_type("highway-env/roundabout-v0") == "roundabout-v0" and scenario_type("av2") == "av2"
    line = np.array([[0.0, 0.0], [10.0, 0.0]])
    assert np.allclose(polyline_distance(np.array([[5.0, 2.0], [20.0, -3.0], [-4.0, 3.0]]), line), [2.0, 3.0, 5.0])


def offset_batch(speed: float, offset: float = 1.2):
    """An agent at ``offset`` m left of a straight lane along +x, driving along it at ``speed`` (50 steps, 10 Hz)."""
    x = speed * (np.arange(50) - 19) / 10.0
    track = np.stack([x, np.full(50, offset)], axis=1)
    lane = np.stack([np.linspace(-200.0, 300.0, 501), np.zeros(501)], axis=1)
    return collate_samples([build_sample(track_scene(track, [lane]), 0, LANE_CONFIG)])


def test_lateral_rate_keeps_a_stopped_vehicle_where_it_is():
    parked = offset_batch(speed=0.0)
    drift, count = lane_branch_paths(parked, max_branches=1)
    assert count.tolist() == [1]
    torch.testing.assert_close(drift[0, 0, -1], torch.tensor([0.0, -1.2]), atol=1e-5, rtol=0)  # slid onto the lane
    still, _ = lane_branch_paths(parked, max_branches=1, lateral_per_metre=0.5)
    torch.testing.assert_close(still, torch.zeros_like(still), atol=1e-6, rtol=0)  # it stays where it stands
    slow = offset_batch(speed=0.5)  # 1.5 m driven in 3 s allow 0.75 m of the 1.2 m back to the lane
    paths, _ = lane_branch_paths(slow, max_branches=1, lateral_per_metre=0.5)
    torch.testing.assert_close(paths[0, 0, -1], torch.tensor([1.5, -0.75]), atol=1e-4, rtol=0)
    fast = offset_batch(speed=10.0)  # the 2 s decay is slower than the rate allows: nothing changes
    torch.testing.assert_close(
        lane_branch_paths(fast, max_branches=1, lateral_per_metre=0.5)[0], lane_branch_paths(fast, max_branches=1)[0]
    )
    with pytest.raises(ValueError, match="lateral_per_metre"):
        lane_branch_paths(parked, max_branches=1, lateral_per_metre=0.0)
