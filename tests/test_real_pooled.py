"""benchmarks/real_pooled.py: each dataset at its own history, three-way splits kept apart, the shipping rule."""

from __future__ import annotations

import json
import math

import pytest
from test_model_support import one_torch_thread  # noqa: F401 (autouse fixture)

from benchmarks import real_pooled as bench
from fim_env.sample import build_sample
from fim_predictor.checkpoint import load_checkpoint


@pytest.fixture(scope="module")
def splits(shared_data):
    return {name: bench.plan_dataset(name, shared_data) for name in bench.DATASETS}


def test_every_dataset_has_its_own_history_and_parts_apart(splits) -> None:
    for name, split in splits.items():
        assert split.train and split.eval and not split.skipped, name
        assert split.val or name == "av2", name
        for w in split.train + split.val + split.eval:
            assert w.scene.current_index == bench.HISTORY[name] - 1, name
            assert w.scene.num_steps == bench.HISTORY[name] + bench.FUTURE and w.targets.size, name
        train = {w.recording for w in split.train}
        for part in (split.val, split.eval):
            for w in part:  # a shared recording is split by time: no step of a later part was trained on
                if w.recording in train:
                    assert w.start >= max(t.stop for t in split.train if t.recording == w.recording), name
        for w in split.eval:
            assert all(w.start >= v.stop or w.recording != v.recording for v in split.val), name
    waymo = splits["waymo"]
    assert {w.recording for w in waymo.train} == {w.recording for w in waymo.val} == {bench.real.WAYMO_TRAIN}
    assert {w.recording for w in waymo.eval} == {bench.real.WAYMO_EVAL}
    assert {w.recording for w in splits["ngsim"].eval} == {bench.real.NGSIM_EVAL}


def test_a_training_stride_of_its_own_leaves_validation_and_evaluation_as_they_are(shared_data, splits) -> None:
    for name in bench.DATASETS:
        dense = bench.plan_dataset(name, shared_data, train_stride=2)
        base = splits[name]
        assert [w.key() for w in dense.val] == [w.key() for w in base.val], name
        assert [w.key() for w in dense.eval] == [w.key() for w in base.eval], name
        assert len(dense.train) > len(base.train), name
        first = min(w.start for w in dense.train)
        assert {(w.start - first) % 2 for w in dense.train} == {0}, name
        last = {w.recording: w.stop for w in dense.train}
        for w in dense.val + dense.eval:  # the parts stay apart in time
            assert w.recording not in last or w.start >= last[w.recording], name
        assert dense.description.endswith("training windows every 0.2 s"), name
    assert bench._train_stride_steps("own") is None and bench._train_stride_steps("0.2") == 2
    assert bench.make_parser().parse_args([]).train_stride == "0.2"  # the recipe's
    for bad in ("0", "0.25", "-1", "fast", "nan"):
        with pytest.raises(SystemExit, match="'own' or a positive multiple of 0.1 s"):
            bench._train_stride_steps(bad)


def test_a_short_history_is_padded_to_the_model_s(splits) -> None:
    config = bench.real.config_samples(bench.CONFIG)
    assert config.history_steps == 20
    w = splits["waymo"].eval[0]
    sample = build_sample(w.scene, int(w.targets[0]), config)
    assert not sample.agent_mask[:, : 20 - bench.HISTORY["waymo"]].any()  # 9 steps of padding
    assert sample.agent_mask[0, -bench.HISTORY["waymo"] :].all()  # the target's 1.1 s, as observed


def test_the_shipping_rule_reads_validation_only() -> None:
    runs = [
        {"variant": "scratch", "seed": 0, "val_best": 1.0, "test": 0.1},
        {"variant": "finetune", "seed": 2, "val_best": 1.0, "test": 9.0},
        {"variant": "finetune", "seed": 1, "val_best": 1.0, "test": 9.0},
        {"variant": "finetune", "seed": 0, "val_best": math.nan},
        {"variant": "finetune", "seed": 3, "val_best": 1.2},
    ]
    assert bench.choose_run(runs) == runs[2]
    with pytest.raises(ValueError, match="no run has a finite validation figure"):
        bench.choose_run([{"variant": "scratch", "seed": 0, "val_best": None}])


@pytest.mark.slow
def test_quick_run_scores_and_ships(shared_data, tmp_path) -> None:
    target = tmp_path / "real.pt"
    results = bench.main(
        ["--quick", "--ship", "--ship-to", str(target), "--out", str(tmp_path), "--data", str(shared_data)]
    )
    stored = json.loads((tmp_path / "results.json").read_text())
    assert set(stored["scores"]) == {*bench.DATASETS, "pooled"} == set(results["verdict"])
    for rows in stored["scores"].values():
        assert set(rows) >= {bench.ROWS["zeroshot"], bench.ROWS["scratch"], bench.ROWS["finetune"]}
        counts = {
            int(r["all"]["count"]["mean"] if isinstance(r["all"]["count"], dict) else r["all"]["count"])
            for r in rows.values()
        }
        assert len(counts) == 1  # every row on the same samples
    pooled = sum(int(d["samples"]["eval"]) for d in stored["datasets"].values())
    assert int(stored["scores"]["pooled"]["constant velocity"]["all"]["count"]) == pooled
    ship = json.loads((tmp_path / "ship.json").read_text())
    assert ship["run"] == bench.choose_run(stored["runs"]) and target.is_file()
    assert load_checkpoint(target).config.decoder.score_temperature != 1.0  # calibrated before export


def test_a_recording_that_cannot_be_read_counts_once_whatever_the_strides() -> None:
    calls: list[int] = []

    def broken(stride: int) -> list:
        calls.append(stride)
        raise OSError("truncated file")

    split = bench.PooledSplit("x", 10, "")
    assert bench._both_strides(split, "rec.csv", broken, 5, 2) == ([], [])
    assert split.skipped == {"recording: OSError": 1} and calls == [5]  # not read again at the training stride
    assert "rec.csv: truncated file" in split.examples[0]
    read = {5: ["a"], 2: ["a", "b"]}
    assert bench._both_strides(bench.PooledSplit("y", 10, ""), "r", read.__getitem__, 5, 2) == (["a"], ["a", "b"])
    assert bench._both_strides(bench.PooledSplit("z", 10, ""), "r", read.__getitem__, 5, 5) == (["a"], ["a"])
