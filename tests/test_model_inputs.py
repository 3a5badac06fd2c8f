"""Bad inputs and configs: clear ValueErrors, no silent NaN losses."""

from __future__ import annotations

import dataclasses

import pytest
import torch
from test_model_support import one_torch_thread, tiny_batch, tiny_config  # noqa: F401 (autouse fixture)

from fim_predictor.data.presets import PRESETS
from fim_predictor.model.config import DecoderConfig, EncoderConfig, FiMConfig, GridConfig, QIRLConfig, preset_config
from fim_predictor.model.fim import FiMModel


@pytest.fixture(scope="module")
def model_and_batch():
    torch.manual_seed(0)
    config = tiny_config()
    return FiMModel(config), tiny_batch(config, scenes=1, targets=2)


def test_grid_size_mismatch(model_and_batch) -> None:
    model, _ = model_and_batch
    other = tiny_config(grid=GridConfig(height=16, width=12, plan_horizon=8))
    with pytest.raises(ValueError, match=r"grid.shape: expected \(12, 12\), got \(16, 12\)"):
        model(tiny_batch(other, scenes=1, targets=1))


def test_plan_horizon_mismatch(model_and_batch) -> None:
    model, _ = model_and_batch
    other = tiny_config(grid=GridConfig(height=12, width=12, plan_horizon=10))
    with pytest.raises(ValueError, match="plan_horizon: expected 8, got 10"):
        model(tiny_batch(other, scenes=1, targets=1))


def test_agent_cell_mismatch(model_and_batch) -> None:
    model, _ = model_and_batch
    other = tiny_config(grid=GridConfig(height=12, width=12, plan_horizon=8, agent_cell=(6, 6)))
    with pytest.raises(ValueError, match=r"grid.agent_cell: expected \(3, 6\), got \(6, 6\)"):
        model(tiny_batch(other, scenes=1, targets=1))


def test_future_and_history_mismatch(model_and_batch) -> None:
    model, _ = model_and_batch
    with pytest.raises(ValueError, match="future_steps: expected 8, got 10"):
        model(tiny_batch(tiny_config(future_steps=10), scenes=1, targets=1))
    with pytest.raises(ValueError, match="history_steps: expected 10, got 6"):
        model(tiny_batch(tiny_config(history_steps=6), scenes=1, targets=1))


def test_grt_horizon_longer_than_the_data(model_and_batch) -> None:
    _, batch = model_and_batch
    model = FiMModel(tiny_config(grt_horizon="L"))
    with pytest.raises(ValueError, match="long_future_steps: expected >= 16, got 8 \\(grt_horizon='L'"):
        model(batch)


def test_ogm_frames_mismatch(model_and_batch) -> None:
    model, _ = model_and_batch
    with pytest.raises(ValueError, match="ogm_steps: expected 3, got 4"):
        model(tiny_batch(tiny_config(ogm_steps=4), scenes=1, targets=1))


@pytest.mark.parametrize("field", ["agent_features", "lane_features", "future", "long_future", "origin"])
@pytest.mark.parametrize("value", [float("nan"), float("inf")])
def test_non_finite_inputs_are_rejected(model_and_batch, field: str, value: float) -> None:
    model, batch = model_and_batch
    tensor = getattr(batch, field).clone()
    tensor.view(-1)[3] = value
    bad = dataclasses.replace(batch, **{field: tensor})
    with pytest.raises(ValueError, match=field):
        model(bad)


def test_unobserved_target_is_rejected(model_and_batch) -> None:
    model, batch = model_and_batch
    mask = batch.agent_mask.clone()
    mask[0, 0, -1] = False
    with pytest.raises(ValueError, match="agent 0"):
        model(dataclasses.replace(batch, agent_mask=mask))


@pytest.mark.parametrize(
    "make, match",
    [
        (lambda: FiMConfig(hidden_size=30), "multiple of num_heads"),
        (lambda: FiMConfig(reasoner="irl"), "reasoner"),
        (lambda: FiMConfig(grt_horizon="XL"), "grt_horizon"),
        (lambda: DecoderConfig(head="lstm"), "head"),
        (lambda: DecoderConfig(num_modes=0), "num_modes"),
        (lambda: GridConfig(height=4, width=4, agent_cell=(5, 0)), "outside"),
        (lambda: GridConfig(plan_horizon=0), "plan_horizon"),
        (lambda: EncoderConfig(num_heads=0), ">= 1"),
    ],
)
def test_bad_configs(make, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        make()


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_presets_match_the_data_presets(name: str) -> None:
    config = preset_config(name, hidden_size=64)
    data = PRESETS[name]
    assert config.sample_config() == data
    assert config.grid.spec == data.grid and config.grid.plan_horizon == data.plan_horizon
    assert config.future_steps == data.future_steps and config.history_steps == data.history_steps
    assert config.hidden_size == 64
    assert preset_config(name, grt_horizon="L").sample_config().demo_future_steps == 2 * data.future_steps
    with pytest.raises(ValueError, match="unknown preset"):
        preset_config("waymo")


def test_replace_recomputes_derived_values() -> None:
    config = tiny_config()
    longer = config.replace(grt_horizon="M")
    assert longer.demo_future_steps == 12 and config.demo_future_steps == 8
    assert longer.grid == config.grid and longer.grid is not config.grid


def test_shared_sub_configs_are_not_mutated() -> None:
    decoder = DecoderConfig(num_modes=3)
    a = FiMConfig(future_steps=8, decoder=decoder)
    b = FiMConfig(future_steps=12, decoder=decoder, qirl=QIRLConfig(num_rollouts_train=8))
    assert decoder == DecoderConfig(num_modes=3) and decoder.num_proposal_queries is None
    assert a.num_proposal_queries == 64 and b.num_proposal_queries == 8  # derived: the training rollouts
    assert FiMConfig(decoder=DecoderConfig(num_proposal_queries=5)).num_proposal_queries == 5
    assert b.replace(qirl=QIRLConfig(num_rollouts_train=16)).num_proposal_queries == 16  # not a stale copy
