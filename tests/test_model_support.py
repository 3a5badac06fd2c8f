"""Tiny FiM configs and batches shared by the model tests (plus a check that they agree)."""

from __future__ import annotations

import dataclasses
import importlib.util

import pytest
import torch
from scene_factory import straight_scene

from fim_env.sample import build_sample
from fim_predictor.data.dataset import Batch, collate_samples
from fim_predictor.data.presets import preset
from fim_predictor.model.config import (
    DecoderConfig,
    EncoderConfig,
    FiMConfig,
    GridConfig,
    OGMConfig,
    QIRLConfig,
)
from fim_predictor.model.contract import check_compatible

HAS_MAMBA = importlib.util.find_spec("fim_predictor.model.mamba") is not None
needs_mamba = pytest.mark.skipif(not HAS_MAMBA, reason="fim_predictor.model.mamba is not there yet")


@pytest.fixture(autouse=True)
def one_torch_thread():
    """Run each model test on one intra-op thread (restored afterwards).

    These tensors are tiny: a second OpenMP thread buys nothing, and on a loaded 2-core machine its spin-waits
    made the suite ~10x slower (150 s instead of 15 s).
    """
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


def tiny_config(**changes: object) -> FiMConfig:
    """hidden 32, grid 12 x 12 (H_plan 8), L 16, K 3, Tf 8, Th 10, T_ogm 3; dropout 0 (deterministic)."""
    decoder = changes.pop("decoder", None) or DecoderConfig(num_modes=3, head="mlp", mamba_layers=1, mamba_state=4)
    kwargs: dict[str, object] = dict(
        hidden_size=32,
        history_steps=10,
        future_steps=8,
        ogm_steps=3,
        encoder=EncoderConfig(agent_scales=2, agent_blocks=1, map_layers=2, context_layers=1, dropout=0.0),
        grid=GridConfig(height=12, width=12, resolution=2.0, plan_horizon=8),
        qirl=QIRLConfig(num_rollouts_train=16, num_rollouts_eval=24, reward_layers=2),
        ogm=OGMConfig(base_channels=8, levels=2),
        decoder=decoder,
    )
    kwargs.update(changes)
    return FiMConfig(**kwargs)  # type: ignore[arg-type]


def tiny_decoder(**changes: object) -> DecoderConfig:
    """The tiny decoder with changes."""
    base = dict(num_modes=3, head="mlp", mamba_layers=1, mamba_state=4)
    base.update(changes)
    return DecoderConfig(**base)  # type: ignore[arg-type]


def tiny_batch(config: FiMConfig, *, scenes: int = 2, targets: int = 2, speed: float = 5.0) -> Batch:
    """Synthetic straight-road samples made with the config's sample settings (few agents and lanes)."""
    base = dataclasses.replace(preset("highway"), max_agents=6, max_lanes=12)
    sample_config = config.sample_config(base)
    samples = [
        build_sample(straight_scene(num_agents=4, seed=s, speed=speed + s), t, sample_config)
        for s in range(scenes)
        for t in range(targets)
    ]
    return collate_samples(samples)


def assert_gradients_reach_every_parameter(model: torch.nn.Module) -> None:
    """After a backward pass: every trainable parameter has a finite gradient (no documented exceptions)."""
    missing = [n for n, p in model.named_parameters() if p.requires_grad and p.grad is None]
    assert not missing, missing
    bad = [n for n, p in model.named_parameters() if p.grad is not None and not torch.isfinite(p.grad).all()]
    assert not bad, bad


def train_steps_stay_finite(model: torch.nn.Module, batch: Batch, steps: int) -> None:
    """``steps`` Adam steps on one batch, every loss term finite at each."""
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    for step in range(steps):
        opt.zero_grad()
        losses = model.loss(batch, model(batch, generator=torch.Generator().manual_seed(step)))
        for key, value in losses.as_dict().items():
            assert torch.isfinite(torch.tensor(value)), (key, value)
        losses.total.backward()
        opt.step()


def test_tiny_batch_matches_tiny_config() -> None:
    config = tiny_config()
    batch = tiny_batch(config)
    check_compatible(config, batch)
    assert batch.demo_path.shape == (4, 9, 2)
    assert batch.occupancy.shape == (4, 3, 12, 12)
    assert torch.equal(batch.demo_path[:, 0], torch.tensor([[3, 6]]).expand(4, 2))
