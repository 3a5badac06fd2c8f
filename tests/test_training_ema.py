"""The moving average of the weights (optim.ema_decay): its update rule, its checkpoints, its exact resume."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
import torch
from test_model_support import one_torch_thread  # noqa: F401 (autouse fixture)
from test_train_config import tiny_yaml
from torch import nn

from fim_predictor.checkpoint import CheckpointError, load_checkpoint, load_model
from fim_predictor.export import export_weights
from fim_predictor.training import ConfigError, load_config, train
from fim_predictor.training.ema import WeightAverage, averaged_weights


class _Net(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.linear = nn.Linear(3, 2)
        self.register_buffer("count", torch.zeros((), dtype=torch.int64))


def test_update_is_the_warmed_up_exponential_average() -> None:
    net = _Net()
    ema = WeightAverage(net, decay=0.9)
    start = net.linear.weight.detach().clone()
    factors = []
    for step in range(1, 101):
        with torch.no_grad():
            net.linear.weight.add_(1.0)
            net.count.add_(1)
        d = ema.factor()
        factors.append(d)
        expected = d * ema.shadow["linear.weight"] + (1 - d) * net.linear.weight
        ema.update(net)
        torch.testing.assert_close(ema.shadow["linear.weight"], expected)
        assert int(ema.shadow["count"]) == step  # integer buffers are copied, not averaged
    assert factors[0] == pytest.approx(2 / 11) and factors[-1] == pytest.approx(0.9)
    assert all(a <= b for a, b in zip(factors, factors[1:], strict=False))
    # weights rising by 1 per step: the average lags them by d / (1 - d) = 9 steps once d has reached 0.9
    lag = (net.linear.weight.detach() - ema.shadow["linear.weight"]).mean()
    assert float(lag) == pytest.approx(9.0, abs=0.5) and float((ema.shadow["linear.weight"] - start).mean()) > 80


def test_applied_swaps_in_the_average_and_restores_the_weights() -> None:
    net = _Net()
    ema = WeightAverage(net, decay=0.5)
    raw = {k: v.clone() for k, v in net.state_dict().items()}
    ema.shadow["linear.weight"].fill_(7.0)
    with ema.applied(net):
        assert torch.all(net.linear.weight == 7.0)
    assert all(torch.equal(net.state_dict()[k], v) for k, v in raw.items())


def test_state_round_trip_and_bad_input() -> None:
    net = _Net()
    ema = WeightAverage(net, decay=0.99)
    ema.update(net)
    ema.update(net)
    other = WeightAverage(_Net(), decay=0.99)
    other.load_state_dict(ema.state_dict())
    assert other.updates == 2 and all(torch.equal(other.shadow[k], v) for k, v in ema.shadow.items())
    assert set(averaged_weights(ema.state_dict())) == set(net.state_dict())
    for decay in (0.0, 1.0, -0.5):
        with pytest.raises(ValueError, match="ema_decay"):
            WeightAverage(net, decay=decay)
    with pytest.raises(ValueError, match="does not fit"):
        other.load_state_dict({"linear.weight": torch.zeros(2, 3)})
    with pytest.raises(ValueError, match="shape"):
        other.load_state_dict({**ema.state_dict(), "linear.bias": torch.zeros(5)})


@pytest.fixture(scope="module")
def cache(tmp_path_factory) -> Path:
    """A highway-env cache (24 train / 8 val scenes) built once for this module."""
    root = tmp_path_factory.mktemp("ema")
    train(load_config(tiny_yaml(root / "c.yaml", root / "run0", root / "cache"), ["train.max_steps=1"]))
    return root / "cache"


def _config(tmp: Path, cache: Path, name: str, *sets: str) -> dict:
    return load_config(tiny_yaml(tmp / f"{name}.yaml", tmp / name, cache), ["optim.ema_decay=0.8", *sets])


def test_run_validates_and_ships_the_average(tmp_path, cache) -> None:
    result = train(_config(tmp_path, cache, "run"))
    best = load_checkpoint(tmp_path / "run" / "best.pt")
    assert best.ema_state is not None and int(best.ema_state["__ema_updates__"]) == best.step
    weights = best.weights
    assert any(not torch.equal(weights[k], best.model_state[k]) for k in best.model_state)
    model = load_model(tmp_path / "run" / "best.pt")
    assert all(torch.equal(model.state_dict()[k], v) for k, v in weights.items())
    # the validation that chose best.pt saw the averaged weights: evaluating them again gives its figures
    from fim_predictor.training.data import build_loader, prepare_splits, val_batches
    from fim_predictor.training.evaluation import validate

    cfg = _config(tmp_path, cache, "run")
    splits = prepare_splits(cfg["data"], best.config, tmp_path / "run", is_main=True, progress=False)
    loader = build_loader(splits.val, val_batches(len(splits.val), cfg["train"]["batch_size"], 0, 1), num_workers=0)
    again = validate(model, loader, torch.device("cpu"), [3])
    assert again["brier-minFDE_3"] == pytest.approx(best.metrics["brier-minFDE_3"], rel=1e-5)
    assert result.best == pytest.approx(best.metrics["brier-minFDE_3"])
    slim = load_checkpoint(export_weights(tmp_path / "run" / "best.pt", tmp_path / "slim.pt"))
    assert slim.ema_state is None and all(torch.equal(slim.model_state[k], v) for k, v in weights.items())


def test_resume_continues_the_average_exactly(tmp_path, cache, monkeypatch) -> None:
    train(_config(tmp_path, cache, "full"))
    full = load_checkpoint(tmp_path / "full" / "last.pt")

    original = WeightAverage.update

    def stop_after_first_epoch(self: WeightAverage, model: nn.Module) -> None:
        if self.updates == 7:  # last.pt was written at the end of epoch 1 (step 6)
            raise KeyboardInterrupt
        original(self, model)

    monkeypatch.setattr(WeightAverage, "update", stop_after_first_epoch)
    with pytest.raises(KeyboardInterrupt):
        train(_config(tmp_path, cache, "cut"))
    monkeypatch.setattr(WeightAverage, "update", original)
    assert load_checkpoint(tmp_path / "cut" / "last.pt").step == 6
    train(_config(tmp_path, cache, "cut"), resume="auto")
    resumed = load_checkpoint(tmp_path / "cut" / "last.pt")
    assert resumed.step == full.step == 12
    for name, value in full.ema_state.items():
        assert torch.allclose(resumed.ema_state[name].float(), value.float(), atol=1e-6), name


def test_resume_without_an_average_and_bad_decay_are_refused(tmp_path, cache) -> None:
    plain = load_config(tiny_yaml(tmp_path / "p.yaml", tmp_path / "plain", cache), [])
    train(plain)
    shutil.copytree(tmp_path / "plain", tmp_path / "now_ema")
    with pytest.raises(CheckpointError, match="holds no weight average"), pytest.warns(UserWarning, match="ema_decay"):
        train(_config(tmp_path, cache, "now_ema"), resume="auto")
    for bad in ("1.0", "-0.1", "x"):
        with pytest.raises(ConfigError, match="ema_decay"):
            _config(tmp_path, cache, "bad", f"optim.ema_decay={bad}")
