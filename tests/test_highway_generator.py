"""The highway-env scene generator: shapes, physics consistency, map, determinism, drivers, config errors."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from fim_env.errors import FiMDataError
from fim_env.geometry import wrap_angle
from fim_env.scenes import AgentType
from fim_env.scenes.highway import (
    HighwayConfig,
    focal_lane_changed,
    generate_many,
    generate_scene_list,
    generate_scenes,
    make_env,
)
from fim_env.scenes.highway_drivers import DriverAssigner, make_ego_autonomous

ENVS = ("highway-v0", "merge-v0", "roundabout-v0", "intersection-v0")


def small_config(env_id: str, **kw) -> HighwayConfig:
    """Short episodes so the tests stay fast."""
    extra = {"env_ranges": {"vehicles_count": (12, 16), "lanes_count": (3, 3)}} if env_id.startswith("highway") else {}
    if env_id.startswith("intersection"):
        extra["episode_seconds"] = 12.0
    return HighwayConfig(**{"env_id": env_id, "episode_seconds": 9.0, "window_stride_seconds": 2.0, **extra, **kw})


@pytest.fixture(scope="module", params=ENVS)
def scenes(request):
    out = generate_scene_list(small_config(request.param), seed=7, num_episodes=1)
    assert len(out) >= 2, f"{request.param}: expected at least two scenes, got {len(out)}"
    return out


def test_shapes_and_ids(scenes):
    for s in scenes:
        assert s.num_steps == 50 and s.current_index == 19 and s.frame_rate == 10.0
        assert np.allclose(np.diff(s.timestamps), 0.1)
        assert s.source.startswith("highway-env/")
        env_id = s.source.split("/", 1)[1]
        assert s.scenario_id.startswith(f"{env_id}-s7-e0-w")
        assert s.valid[s.target_indices].all(), "targets are valid over the whole window"
        assert s.agent_types[s.focal_index] == AgentType.VEHICLE
        assert np.isfinite(s.positions[s.valid]).all() and np.isfinite(s.headings[s.valid]).all()
        assert (s.sizes[s.agent_types == AgentType.VEHICLE] == [5.0, 2.0]).all()
        assert len(set(s.track_ids.tolist())) == s.num_agents


def test_velocity_and_heading_match_motion(scenes):
    """p[t + 1] ~ p[t] + v[t] dt; headings are the body axis, off the motion by highway-env's slip angle only."""
    offs, slips = [], []
    for s in scenes:
        for i in np.flatnonzero(s.agent_types == AgentType.VEHICLE):
            both = s.valid[i, :-1] & s.valid[i, 1:]
            step = (s.positions[i, 1:] - s.positions[i, :-1])[both] * s.frame_rate
            speed = np.linalg.norm(s.velocities[i], axis=1)
            mean_speed = 0.5 * (speed[:-1] + speed[1:])[both]
            assert np.abs(np.linalg.norm(step, axis=1) - mean_speed).max(initial=0.0) < 1.0
            moving = np.linalg.norm(step, axis=1) > 2.0
            motion = np.arctan2(step[moving, 1], step[moving, 0])
            vel = s.velocities[i, :-1][both][moving]
            offs.append(np.abs(wrap_angle(motion - np.arctan2(vel[:, 1], vel[:, 0]))))
            slips.append(np.abs(wrap_angle(motion - s.headings[i, :-1][both][moving])))
    offs, slips = np.concatenate(offs), np.concatenate(slips)
    assert offs.size > 100
    # the steering command changes within a step (it jitters at 10 Hz), so a few steps are off
    assert np.quantile(offs, 0.95) < 0.1 and offs.max() < 0.8
    assert np.median(slips) < 0.05 and slips.max() < 0.8  # slip angle atan(tan(60 deg) / 2) = 0.71 rad at most


def _distance_to_polyline(points: np.ndarray, line: np.ndarray) -> np.ndarray:
    a, b = line[:-1], line[1:]
    ab = b - a
    t = np.clip(np.einsum("psk,sk->ps", points[:, None] - a[None], ab) / np.maximum((ab**2).sum(1), 1e-12), 0, 1)
    closest = a[None] + t[..., None] * ab[None]
    return np.linalg.norm(points[:, None] - closest, axis=-1).min(axis=1)


def test_lanes_and_focal_on_them(scenes):
    for s in scenes:
        assert s.map.lanes
        ids = {lane.lane_id for lane in s.map.lanes}
        for lane in s.map.lanes:
            assert lane.lane_type == "VEHICLE"
            assert set(lane.successors) <= ids and set(lane.predecessors) <= ids
            assert lane.left_neighbor in ids | {None} and lane.right_neighbor in ids | {None}
            assert lane.left_boundary.shape == lane.centerline.shape
            width = np.linalg.norm(lane.left_boundary - lane.right_boundary, axis=1)
            assert np.allclose(width, s.metadata["lane_widths"][lane.lane_id], atol=1e-6)
        focal = s.positions[s.focal_index]
        dist = np.min([_distance_to_polyline(focal, lane.centerline) for lane in s.map.lanes], axis=0)
        assert dist.max() < 3.0, f"{s.scenario_id}: focal {dist.max():.2f} m from every lane"


def test_topology_is_right():
    """Right-hand traffic by default: lane index i + 1 (highway-env's "right") is on the right (-y) of lane i;
    unmirrored, it is on the left (+y). Merge has successors."""
    merge = generate_scene_list(small_config("merge-v0"), seed=0, num_episodes=1)[0]
    lanes = {lane.lane_id: lane for lane in merge.map.lanes}
    assert lanes["a->b#0"].right_neighbor == "a->b#1" and lanes["a->b#1"].left_neighbor == "a->b#0"
    assert lanes["a->b#1"].centerline[:, 1].mean() < lanes["a->b#0"].centerline[:, 1].mean()
    assert "b->c#0" in lanes["a->b#0"].successors and "a->b#0" in lanes["b->c#0"].predecessors
    assert not any(lane.is_intersection for lane in merge.map.lanes)
    inter = generate_scene_list(small_config("intersection-v0"), seed=0, num_episodes=1)[0]
    flagged = {lane.lane_id for lane in inter.map.lanes if lane.is_intersection}
    assert flagged and all(lid.startswith("ir") for lid in flagged)
    assert all(lane.is_intersection for lane in inter.map.lanes if lane.lane_id.startswith("ir"))


def test_determinism_and_seed_changes_everything():
    cfg = small_config("highway-v0")
    a = generate_scene_list(cfg, seed=3, num_episodes=1)
    b = generate_scene_list(cfg, seed=3, num_episodes=1)
    c = generate_scene_list(cfg, seed=4, num_episodes=1)
    assert [s.scenario_id for s in a] == [s.scenario_id for s in b]
    for x, y in zip(a, b, strict=True):
        for name in ("positions", "headings", "velocities", "valid"):
            np.testing.assert_array_equal(getattr(x, name), getattr(y, name))
        assert x.focal_index == y.focal_index
    assert a[0].positions.shape != c[0].positions.shape or not np.allclose(a[0].positions, c[0].positions)


def test_generate_many_matches_sequential_and_is_ordered():
    cfg = small_config("merge-v0")
    one = list(generate_scenes(cfg, seed=5, num_episodes=3))[:7]
    seq = generate_many(cfg, seed=5, num_scenes=7, workers=1)
    par = generate_many(cfg, seed=5, num_scenes=7, workers=2)
    assert len(par) == 7
    assert [s.scenario_id for s in seq] == [s.scenario_id for s in one] == [s.scenario_id for s in par]
    for x, y in zip(one, par, strict=True):
        np.testing.assert_array_equal(x.positions, y.positions)


def test_driver_profiles_set_instance_parameters():
    from highway_env.vehicle.behavior import IDMVehicle

    def parameters(kind: str) -> np.ndarray:
        cfg = small_config("highway-v0", driver_mix={kind: 1.0})
        env = make_env(cfg)
        u = env.unwrapped
        u.reset(seed=0)
        make_ego_autonomous(u)
        assigner = DriverAssigner(cfg, np.random.default_rng(0))
        assert all(assigner.assign(v) == kind for v in u.road.vehicles)
        assert isinstance(u.vehicle, IDMVehicle), "the ego drives itself"
        return np.array([[v.TIME_WANTED, v.COMFORT_ACC_MAX, v.POLITENESS] for v in u.road.vehicles])

    class_tw = IDMVehicle.TIME_WANTED
    aggressive, defensive = parameters("aggressive"), parameters("defensive")
    assert IDMVehicle.TIME_WANTED == class_tw, "class attributes stay untouched"
    assert aggressive[:, 0].max() < defensive[:, 0].min()
    assert aggressive[:, 1].min() > defensive[:, 1].max()
    assert aggressive[:, 2].max() < defensive[:, 2].min()
    assert len(np.unique(aggressive[:, 0])) == len(aggressive), "each vehicle draws its own values"


def test_spawned_vehicles_are_randomised_and_maneuvers_happen():
    from fim_env.scenes.highway import _record_episode

    cfg = small_config("intersection-v0", episode_seconds=15.0)
    rec, _, _, assigner = _record_episode(make_env(cfg), cfg, 1, 0)
    first_seen = rec.valid[: len(rec.objects)].argmax(axis=1)
    assert (first_seen > 0).sum() >= 2, "vehicles spawned during the episode"
    assert all(id(v) in assigner.kind_of for v in rec.objects), "every vehicle, spawned ones too, got a driver"
    assert len(set(assigner.kind_of.values())) >= 2
    highway = generate_scene_list(small_config("highway-v0", maneuver_focal_prob=1.0), seed=2, num_episodes=1)
    assert any(focal_lane_changed(s) for s in highway)


def _mean_speed(scenes) -> float:
    speeds = [np.linalg.norm(s.velocities[s.valid], axis=-1) for s in scenes]
    return float(np.concatenate(speeds).mean())


def test_traffic_speed_factor_slows_the_whole_episode():
    base = generate_scene_list(small_config("highway-v0"), seed=4, num_episodes=1)
    same = generate_scene_list(small_config("highway-v0", traffic_speed_factor=(1.0, 1.0)), seed=4, num_episodes=1)
    np.testing.assert_array_equal(same[0].positions, base[0].positions)  # the default draws nothing
    assert base[0].metadata["traffic_speed_factor"] == 1.0
    slow = generate_scene_list(small_config("highway-v0", traffic_speed_factor=(0.4, 0.5)), seed=4, num_episodes=1)
    factor = slow[0].metadata["traffic_speed_factor"]
    assert 0.4 <= factor <= 0.5
    assert all(s.metadata["traffic_speed_factor"] == factor for s in slow), "one factor per episode"
    ratio = _mean_speed(slow) / _mean_speed(base)
    assert 0.3 < ratio < 0.65, ratio  # speeds and target speeds both scaled: the traffic stays slow
    again = generate_scene_list(small_config("highway-v0", traffic_speed_factor=(0.4, 0.5)), seed=4, num_episodes=1)
    np.testing.assert_array_equal(again[0].positions, slow[0].positions)


def test_lane_speed_limit_gives_each_lane_its_own_speed():
    base = generate_scene_list(small_config("highway-v0"), seed=4, num_episodes=1)
    assert base[0].metadata["lane_speed_limits"] == ()  # the default draws nothing: the scenes above stay the same
    config = small_config("highway-v0", lane_speed_limit=(8.0, 30.0))
    lanes = generate_scene_list(config, seed=4, num_episodes=1)
    limits = lanes[0].metadata["lane_speed_limits"]
    assert len(limits) == 3 and all(8.0 <= v <= 30.0 for v in limits)
    assert all(s.metadata["lane_speed_limits"] == limits for s in lanes), "one draw per episode"
    # IDM caps the target speed at the lane's limit: above it only just after a lane change into a slower lane.
    excess, speeds = [], {}
    for scene in lanes:
        lane_of = scene.metadata["lane_index"]
        for k, t in zip(*np.nonzero(scene.valid & (lane_of >= 0)), strict=True):
            index = int(scene.metadata["lane_ids"][lane_of[k, t]].split("#")[1])
            speed = float(np.linalg.norm(scene.velocities[k, t]))
            excess.append(speed - limits[index])
            speeds.setdefault(index, []).append(speed)
    assert np.mean(np.asarray(excess) > 0.5) < 0.05
    slowest = int(np.argmin(limits))
    assert np.mean(speeds[slowest]) < min(np.mean(v) for i, v in speeds.items() if i != slowest) - 3.0
    again = generate_scene_list(config, seed=4, num_episodes=1)
    assert again[0].metadata["lane_speed_limits"] == limits
    np.testing.assert_array_equal(again[0].positions, lanes[0].positions)
    with pytest.raises(ValueError, match="lane_speed_limit must be None or a range above 0"):
        HighwayConfig(lane_speed_limit=(0.0, 10.0))
    with pytest.raises(ValueError, match="low <= high"):
        HighwayConfig(lane_speed_limit=(20.0, 10.0))


def test_mirror_y_flips_the_frame():
    a = generate_scene_list(small_config("merge-v0", mirror_y=False), seed=0, num_episodes=1)[0]
    b = generate_scene_list(small_config("merge-v0"), seed=0, num_episodes=1)[0]
    np.testing.assert_allclose(b.positions[..., 1], -a.positions[..., 1])
    np.testing.assert_allclose(b.headings[b.valid], -a.headings[a.valid])
    lanes = b.map.lane_by_id()
    assert lanes["a->b#0"].right_neighbor == "a->b#1"
    assert a.map.lane_by_id()["a->b#0"].left_neighbor == "a->b#1"


def test_mirrored_scene_is_the_other_traffic_side():
    left = generate_scene_list(small_config("merge-v0", mirror_y=False), seed=0, num_episodes=1)
    right = generate_scene_list(small_config("merge-v0"), seed=0, num_episodes=1)
    for a, b in zip(left, right, strict=True):  # reflecting the y-down recording is what mirror_y stores
        m = a.mirrored()
        assert m.scenario_id == a.scenario_id + "-mirrored" and m.metadata["mirrored"]
        np.testing.assert_allclose(m.positions, b.positions)
        np.testing.assert_allclose(m.velocities, b.velocities)
        np.testing.assert_allclose(wrap_angle(m.headings - b.headings)[b.valid], 0.0, atol=1e-9)
        for la, lb in zip(m.map.lanes, b.map.lanes, strict=True):
            sides = (la.lane_id, la.left_neighbor, la.right_neighbor)
            assert sides == (lb.lane_id, lb.left_neighbor, lb.right_neighbor)
            np.testing.assert_allclose(la.centerline, lb.centerline)
        back = m.mirrored()  # an involution: the original scene, id and all
        assert back.scenario_id == a.scenario_id and not back.metadata["mirrored"]
        np.testing.assert_array_equal(back.positions, a.positions)
        assert back.map.lanes[0].left_neighbor == a.map.lanes[0].left_neighbor


def test_both_sides_stores_each_window_twice():
    config = small_config("roundabout-v0")
    plain = generate_scene_list(config, seed=3, num_episodes=1)
    both = generate_scene_list(replace(config, both_sides=True), seed=3, num_episodes=1)
    assert len(both) == 2 * len(plain)
    for k, scene in enumerate(plain):  # the same simulation: the mirrored copy follows its original
        right, left = both[2 * k], both[2 * k + 1]
        np.testing.assert_array_equal(right.positions, scene.positions)
        assert left.scenario_id == scene.scenario_id + "-mirrored" and left.focal_index == scene.focal_index
        np.testing.assert_array_equal(left.positions[..., 1], -scene.positions[..., 1])


def test_lane_speed_limit_prob_draws_per_episode():
    config = small_config("highway-v0", lane_speed_limit=(8.0, 30.0), lane_speed_limit_prob=0.5)
    limited = [generate_scene_list(config, seed=s, num_episodes=1)[0].metadata["lane_speed_limits"] for s in range(8)]
    assert 0 < sum(bool(x) for x in limited) < 8  # some episodes keep highway-env's limits
    with pytest.raises(ValueError, match="lane_speed_limit_prob must lie in"):
        HighwayConfig(lane_speed_limit_prob=1.5)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"history_seconds": 0.0}, "history_seconds"),
        ({"future_seconds": -1.0}, "future_seconds"),
        ({"driver_mix": {"normal": 0.5, "aggressive": 0.3}}, "sum to 1"),
        ({"driver_mix": {"reckless": 1.0}}, "unknown driver kinds"),
        ({"record_hz": 0}, "record_hz"),
        ({"episode_seconds": 3.0}, "longer than an episode"),
        ({"initial_speed_factor": (1.2, 0.8)}, "low <= high"),
        ({"traffic_speed_factor": (0.0, 0.5)}, "traffic_speed_factor must lie above 0"),
        ({"traffic_speed_factor": (0.9, 0.5)}, "low <= high"),
    ],
)
def test_bad_config_is_rejected(kwargs, message):
    with pytest.raises(ValueError, match=message):
        HighwayConfig(**kwargs)


def test_unknown_env_id_is_rejected():
    with pytest.raises(ValueError, match="not a highway-env environment"):
        generate_scenes(HighwayConfig(env_id="no-such-env-v0"), seed=0, num_episodes=1)
    with pytest.raises(ValueError, match="not a highway-env environment"):
        generate_many(HighwayConfig(env_id="CartPole-v1"), seed=0, num_scenes=1, workers=1)


def test_lane_change_needs_metadata():
    s = generate_scene_list(small_config("merge-v0"), seed=0, num_episodes=1)[0]
    with pytest.raises(FiMDataError, match="lane_index"):
        focal_lane_changed(replace(s, metadata={}))


def test_idm_class_attributes_are_restored():
    from highway_env.vehicle.behavior import IDMVehicle

    before = (IDMVehicle.DISTANCE_WANTED, IDMVehicle.COMFORT_ACC_MAX, IDMVehicle.COMFORT_ACC_MIN)
    generate_scene_list(small_config("intersection-v0"), seed=0, num_episodes=1)  # sets them globally inside
    assert (IDMVehicle.DISTANCE_WANTED, IDMVehicle.COMFORT_ACC_MAX, IDMVehicle.COMFORT_ACC_MIN) == before
