"""The data contract: one check_compatible for sample configs and batches, called by training, inference, evaluation."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch
from test_model_support import one_torch_thread, tiny_batch, tiny_config  # noqa: F401 (autouse fixture)

import fim_predictor.evaluate as evaluate
import fim_predictor.model.fim as fim
import fim_predictor.training.data as training_data
from fim_predictor.inference import run_model
from fim_predictor.model import contract
from fim_predictor.model.config import GridConfig
from fim_predictor.model.contract import check_compatible, mismatches, requirements
from fim_predictor.model.fim import FiMModel

# (changes to the tiny model config that made the data, the message naming the field, expected vs got)
MISMATCHES = {
    "grid": (
        {"grid": GridConfig(height=16, width=12, resolution=2.0, plan_horizon=8)},
        r"grid.shape: expected \(12, 12\), got \(16, 12\)",
    ),
    "history": ({"history_steps": 6}, r"history_steps: expected 10, got 6"),
    "future": ({"future_steps": 10}, r"future_steps: expected 8, got 10"),
}


@pytest.fixture(scope="module")
def config():
    return tiny_config()


@pytest.mark.parametrize("kind", ["sample", "batch"])
def test_matching_data_passes(config, kind: str) -> None:
    data = config.sample_config() if kind == "sample" else tiny_batch(config, scenes=1, targets=1)
    assert mismatches(config, data) == []
    check_compatible(config, data)


@pytest.mark.parametrize("kind", ["sample", "batch"])
@pytest.mark.parametrize("name", sorted(MISMATCHES))
def test_mismatched_data_is_rejected_naming_the_field(config, name: str, kind: str) -> None:
    changes, message = MISMATCHES[name]
    other = tiny_config(**changes)
    data = other.sample_config() if kind == "sample" else tiny_batch(other, scenes=1, targets=1)
    where = "the data" if kind == "sample" else "the batch"
    with pytest.raises(ValueError, match=f"{where} does not match the model config: .*{message}"):
        check_compatible(config, data)
    with pytest.raises(ValueError, match=rf"^my data does not match .*{message}.*sample_config\(\)"):
        check_compatible(config, data, where="my data")


def test_every_mismatch_is_named_and_only_read_fields_are_required(config) -> None:
    other = tiny_config(history_steps=6, future_steps=10, grid=GridConfig(height=12, width=12, resolution=3.0))
    bad = mismatches(config, other.sample_config())
    assert [b.split(":")[0] for b in bad] == [
        "history_steps",
        "future_steps",
        "grid.resolution",
        "plan_horizon",
        "demo_future_steps",
    ]
    # a batch does not record its resolution or its demo horizon
    assert [b.split(":")[0] for b in mismatches(config, tiny_batch(other, scenes=1, targets=1))] == [
        "history_steps",
        "future_steps",
        "plan_horizon",
    ]
    # without grid tokens the grid, its horizon and the occupancy frames are not needed
    vanilla = tiny_config(reasoner="none", use_ogm=False)
    assert [r.field for r in requirements(vanilla)] == ["history_steps", "future_steps"]
    check_compatible(vanilla, dataclasses.replace(config.sample_config(), grid=None, ogm_steps=1))
    with pytest.raises(ValueError, match="grid.shape: expected \\(12, 12\\), got None"):
        check_compatible(config, dataclasses.replace(config.sample_config(), grid=None))


def test_a_long_enough_future_serves_a_longer_grt_horizon(config) -> None:
    longer = tiny_config(grt_horizon="L")
    data = longer.sample_config()
    assert data.long_future_steps == data.demo_future_steps == 16
    check_compatible(longer, tiny_batch(longer, scenes=1, targets=1))
    with pytest.raises(ValueError, match=r"long_future_steps: expected >= 16, got 8 \(grt_horizon='L'"):
        check_compatible(longer, tiny_batch(config, scenes=1, targets=1))
    with pytest.raises(ValueError, match=r"demo_future_steps: expected 8, got 16"):  # a demo of GRT-L for GRT-S
        check_compatible(config, data)


def test_training_inference_and_evaluation_call_the_same_check() -> None:
    for module in (fim, training_data, evaluate):
        assert module.check_compatible is contract.check_compatible, module.__name__


@pytest.fixture
def spy(monkeypatch):
    """Wraps ``check_compatible`` where training, inference (the forward pass) and evaluation look it up."""
    calls: list[tuple[str, object]] = []

    def wrap(where: str):
        def recorded(config, data, **kwargs):
            calls.append((where, data))
            return contract.check_compatible(config, data, **kwargs)

        return recorded

    for module in (fim, training_data, evaluate):
        monkeypatch.setattr(module, "check_compatible", wrap(module.__name__))
    return calls


def test_inference_checks_each_batch(config, spy) -> None:
    torch.manual_seed(0)
    model = FiMModel(config)
    run_model(model, tiny_batch(config, scenes=1, targets=1))
    assert [where for where, _ in spy] == ["fim_predictor.model.fim"]
    with pytest.raises(ValueError, match="the batch does not match the model config: future_steps: expected 8"):
        run_model(model, tiny_batch(tiny_config(future_steps=10), scenes=1, targets=1))


def test_training_checks_each_split(config, spy, monkeypatch, tmp_path) -> None:
    built = tiny_config(history_steps=6).sample_config()
    monkeypatch.setattr(training_data, "ShardDataset", lambda root, cache_shards: _FakeSplit(built, root))
    with pytest.raises(ValueError, match=r"data split 'train' \(.*\) does not match .*history_steps: expected 10"):
        training_data._open_split("train", tmp_path, config, 4)
    assert spy == [("fim_predictor.training.data", built)]


def test_evaluation_checks_the_data(config, spy, monkeypatch, tmp_path, capsys) -> None:
    built = tiny_config(grid=GridConfig(height=16, width=12, resolution=2.0, plan_horizon=8)).sample_config()
    monkeypatch.setattr(evaluate, "open_split", lambda data, split: _FakeSplit(built, Path(data)))
    monkeypatch.setattr(evaluate, "load_predictor", lambda checkpoint, device: (FiMModel(config), Path("x.pt")))
    assert evaluate.main(["--data", str(tmp_path), "--device", "cpu", "--no-progress"]) == 1
    err = capsys.readouterr().err
    assert f"the data in {tmp_path} does not match the model config: grid.shape: expected (12, 12)" in err
    assert spy == [("fim_predictor.evaluate", built)]


class _FakeSplit(SimpleNamespace):
    """A dataset that is only its sample config (what the checks read) and one sample."""

    def __init__(self, config, root) -> None:
        super().__init__(config=config, root=root)

    def __len__(self) -> int:
        return 1
