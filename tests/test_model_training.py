"""Overfitting one batch, determinism and the reward-source interface of the FiM model."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scene_factory import straight_scene
from test_model_support import HAS_MAMBA, one_torch_thread, tiny_batch, tiny_config, tiny_decoder  # noqa: F401 (autouse fixture)

from fim_env.sample import build_sample
from fim_predictor.data.dataset import collate_samples
from fim_predictor.model.fim import FiMModel


def test_one_batch_overfits() -> None:
    torch.manual_seed(0)
    head = "bimamba" if HAS_MAMBA else "mlp"  # the paper's head when it is there
    config = tiny_config(decoder=tiny_decoder(head=head, mamba_layers=1))
    batch = tiny_batch(config)
    model = FiMModel(config)
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    history = []  # the regression terms: the trajectories must fit the batch
    for step in range(80):
        opt.zero_grad()
        out = model(batch, generator=torch.Generator().manual_seed(step))
        losses = model.loss(batch, out)
        losses.total.backward()
        opt.step()
        history.append((losses.reg_proposal + losses.reg_all + losses.reg_refined).item())
        if history[-1] <= 0.1 * history[0]:
            break
    # the winner cross-entropy keeps the total from 0 while modes tie on a batch this small, so the total is not used
    assert min(history) <= 0.1 * history[0], history[::10]


def _outputs_equal(a, b) -> bool:
    return all(
        (x is None and y is None) or torch.equal(x, y) for x, y in zip(vars(a).values(), vars(b).values(), strict=True)
    )


def test_same_seed_same_output() -> None:
    config = tiny_config()
    batch = tiny_batch(config)
    torch.manual_seed(3)
    m1 = FiMModel(config)
    torch.manual_seed(3)
    m2 = FiMModel(config)
    o1 = m1(batch, generator=torch.Generator().manual_seed(5))
    o2 = m2(batch, generator=torch.Generator().manual_seed(5))
    assert _outputs_equal(o1, o2)
    o3 = m1(batch, generator=torch.Generator().manual_seed(6))
    assert not torch.equal(o1.grt_cells, o3.grt_cells)
    # training without a generator follows torch's global seed
    torch.manual_seed(11)
    o4 = m1(batch)
    torch.manual_seed(11)
    o5 = m1(batch)
    assert _outputs_equal(o4, o5)
    # eval mode without a generator is reproducible (fixed eval seed)
    m1.eval()
    with torch.no_grad():
        e1, e2 = m1(batch), m1(batch)
    assert _outputs_equal(e1, e2) and e1.grt_cells.shape[1] == config.qirl.num_rollouts_eval


def test_reward_map_is_a_reward_source() -> None:
    torch.manual_seed(0)
    config = tiny_config()
    model = FiMModel(config).train()
    scene = straight_scene(num_agents=3, seed=1)
    reward = model.reward_map(scene, 0)
    assert isinstance(reward, np.ndarray) and reward.shape == (12, 12) and reward.dtype == np.float32
    assert np.isfinite(reward).all()
    assert model.training  # restored
    batch = collate_samples([build_sample(scene, 0, config.sample_config())])
    with torch.no_grad():
        model.eval()
        out = model(batch)
    np.testing.assert_allclose(out.reward[0].numpy(), model.reward_map(scene, 0), rtol=1e-5, atol=1e-5)


def test_reward_map_needs_qirl() -> None:
    model = FiMModel(tiny_config(reasoner="none"))
    with pytest.raises(ValueError, match="reasoner='qirl'"):
        model.reward_map(straight_scene(num_agents=3), 0)


def test_proposals_follow_the_grts() -> None:
    torch.manual_seed(0)
    config = tiny_config()
    model = FiMModel(config)
    batch = tiny_batch(config, scenes=1, targets=2)
    a = model(batch, generator=torch.Generator().manual_seed(0))
    b = model(batch, generator=torch.Generator().manual_seed(1))
    assert not torch.equal(a.grt_cells, b.grt_cells)
    assert not torch.allclose(a.all_proposals, b.all_proposals)


def test_model_is_a_reward_source_for_the_grid_env() -> None:
    from fim_env.envs.grid_env import FiMGridEnv

    torch.manual_seed(0)
    config = tiny_config()
    model = FiMModel(config)
    scene = straight_scene(num_agents=3, seed=2)
    env = FiMGridEnv(scene, target=0, grid=config.grid.spec, horizon=config.grid.plan_horizon, reward=model)
    env.reset(seed=0)
    _, reward, *_ = env.step(0)
    np.testing.assert_allclose(env.reward_map, model.reward_map(scene, 0), rtol=1e-5, atol=1e-6)
    assert np.isfinite(reward)
    env.close()
