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
