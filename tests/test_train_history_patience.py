"""History truncation (data.history_truncation) and early stopping (train.patience): rules, determinism, resume."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from test_model_support import one_torch_thread  # noqa: F401 (autouse fixture)
from test_train_config import tiny_yaml

from fim_predictor.checkpoint import load_checkpoint
from fim_predictor.data.dataset import ShardDataset, collate_samples
from fim_predictor.training import ConfigError, load_config, train
from fim_predictor.training.augment import truncate_history


@pytest.fixture(scope="module")
def cache(tmp_path_factory) -> Path:
    """A highway-env cache (24 train / 8 val scenes) built once for this module."""
    root = tmp_path_factory.mktemp("history")
    train(load_config(tiny_yaml(root / "c.yaml", root / "run0", root / "cache"), ["train.max_steps=1"]))
    return root / "cache"


@pytest.fixture(scope="module")
def batch(cache):
    ds = ShardDataset(cache / "train")
    return collate_samples([ds[i] for i in range(min(len(ds), 12))])


def _gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def test_probability_zero_is_the_identity(batch) -> None:
    assert truncate_history(batch, probability=0.0, min_steps=1, generator=_gen(0)) is batch


def test_every_cut_keeps_the_last_steps_and_pads_like_the_builder(batch) -> None:
    th = batch.agent_mask.shape[-1]
    before = batch.agent_mask.clone()
    out = truncate_history(batch, probability=1.0, min_steps=3, generator=_gen(1))
    assert out is not batch and out.checks is batch.checks
    assert torch.equal(batch.agent_mask, before)  # the input is unchanged
    kept = []
    for b in range(len(batch)):
        # the cut is one step for every agent: before it nothing, from it on the original mask
        cut = int(torch.nonzero(out.agent_mask[b].any(0))[0])
        assert not out.agent_mask[b, :, :cut].any() and not out.agent_features[b, :, :cut].any()
        assert torch.equal(out.agent_mask[b, :, cut:], batch.agent_mask[b, :, cut:])
        assert torch.equal(out.agent_features[b, :, cut:], batch.agent_features[b, :, cut:])
        assert bool(out.agent_mask[b, 0, -1]) and th - cut >= 3
        kept.append(th - cut)
    assert len(set(kept)) > 1  # lengths are drawn, not fixed
    assert not out.agent_features[~out.agent_mask].any()


def test_same_generator_same_cuts_and_the_rate_is_the_probability(batch) -> None:
    a = truncate_history(batch, probability=0.5, min_steps=1, generator=_gen(7))
    b = truncate_history(batch, probability=0.5, min_steps=1, generator=_gen(7))
    assert torch.equal(a.agent_mask, b.agent_mask) and torch.equal(a.agent_features, b.agent_features)
    cut = 0
    for seed in range(50):
        out = truncate_history(batch, probability=0.3, min_steps=1, generator=_gen(seed))
        cut += int((out.agent_mask.sum((1, 2)) < batch.agent_mask.sum((1, 2))).sum())
    # a cut to the full length changes nothing, so the observed rate is at most 0.3; it is near it
    assert 0.15 < cut / (50 * len(batch)) <= 0.36


@pytest.mark.parametrize(("p", "m"), [(-0.1, 1), (1.5, 1), (0.5, 0)])
def test_bad_arguments_are_refused(batch, p, m) -> None:
    with pytest.raises(ValueError, match="history truncation"):
        truncate_history(batch, probability=p, min_steps=m, generator=_gen(0))


def _config(tmp: Path, cache: Path, name: str, *sets: str) -> dict:
    return load_config(tiny_yaml(tmp / f"{name}.yaml", tmp / name, cache), list(sets))


def test_config_ranges(tmp_path, cache) -> None:
    for bad in ("data.history_truncation=1.5", "data.min_history=0", "train.patience=0", "train.patience=x"):
        with pytest.raises(ConfigError, match=bad.split("=")[0]):
            _config(tmp_path, cache, "bad", bad)


def test_truncated_training_is_deterministic_and_differs_from_plain(tmp_path, cache) -> None:
    sets = ("data.history_truncation=0.8", "data.min_history=2", "train.max_steps=3")
    a = train(_config(tmp_path, cache, "a", *sets))
    b = train(_config(tmp_path, cache, "b", *sets))
    plain = train(_config(tmp_path, cache, "plain", "train.max_steps=3"))
    assert a.param_hash == b.param_hash and a.param_hash != plain.param_hash


def test_patience_stops_and_a_resume_stops_where_it_did(tmp_path, cache) -> None:
    # validating every step at lr ~0 leaves the metric flat: no new best after the first, so patience 2 ends the
    # run after three validations
    sets = ("train.eval_every=1", "train.patience=2", "optim.lr=1e-12", "train.epochs=5")
    result = train(_config(tmp_path, cache, "stop", *sets))
    assert result.stopped_early and result.step < 5 * 6
    summary = json.loads((tmp_path / "stop" / "summary.json").read_text())
    assert summary["stopped_early"] is True and summary["step"] == result.step
    last = load_checkpoint(tmp_path / "stop" / "last.pt")
    assert last.step == result.step and last.data_state["stale"] >= 2
    assert load_checkpoint(tmp_path / "stop" / "best.pt").step == 1  # the one best: the first validation
    again = train(_config(tmp_path, cache, "stop", *sets), resume="auto")
    assert again.stopped_early and again.step == result.step
    free = train(_config(tmp_path, cache, "free", "train.eval_every=1", "optim.lr=1e-12", "train.max_steps=8"))
    assert not free.stopped_early and free.step == 8
