"""benchmarks/accuracy_real.py: the splits never let an evaluation window overlap training; the --quick run."""

from __future__ import annotations

import json
import math
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from scene_factory import straight_scene
from test_model_support import one_torch_thread  # noqa: F401 (autouse fixture)

BENCH = Path(__file__).resolve().parent.parent / "benchmarks"
sys.path.insert(0, str(BENCH))

import accuracy_real as bench  # noqa: E402

from fim_predictor.data.dataset import ShardDataset  # noqa: E402

nus = bench.nus  # benchmarks/accuracy_nuscenes.py, whose scoring and training helpers the benchmark uses


# ------------------------------------------------------------------------------------------------ split logic
def test_windows_and_time_split_never_overlap() -> None:
    scene = straight_scene(num_agents=3, steps=100, current_index=9)
    windows = bench.cut_windows(scene, "rec", history=10, future=30, stride=5)
    assert [w.start for w in windows] == list(range(0, 61, 5))
    assert all(w.stop - w.start == 40 and w.scene.num_steps == 40 and w.scene.current_index == 9 for w in windows)
    assert windows[2].scene.scenario_id == "rec@10" and windows[2].scene.metadata["window"] == (10, 50)
    train, evaluate, dropped = bench.split_by_time(windows, boundary=50)
    assert [w.start for w in train] == [0, 5, 10] and [w.start for w in evaluate] == [50, 55, 60]
    assert dropped == len(windows) - 6  # the windows starting at 15 ... 45 reach across step 50
    bench.check_disjoint(train, evaluate, "time")
    assert max(w.stop for w in train) <= min(w.start for w in evaluate)
    with pytest.raises(ValueError, match=r"evaluation window rec \[15, 55\) overlaps training window \[0, 40\)"):
        bench.check_disjoint(train, [windows[3]], "time")
    with pytest.raises(ValueError, match=r"recording\(s\) \['rec'\] have windows in both"):
        bench.check_disjoint(train, evaluate, "scene")
    other = bench.cut_windows(replace(scene, scenario_id="other"), "other", 10, 30, 20)
    bench.check_disjoint(train, other, "scene")


def test_window_targets_are_observed_over_the_whole_future() -> None:
    scene = straight_scene(num_agents=3, steps=40, current_index=9)
    valid = scene.valid.copy()
    valid[1, 30] = False  # a gap in agent 1's future
    valid[2, :5] = False  # agent 2 misses part of its history only
    targets = bench.window_targets(replace(scene, valid=valid))
    assert targets.tolist() == [0, 2]


def test_write_windows_counts_bad_samples_and_reuses_the_build(tmp_path) -> None:
    scene = straight_scene(num_agents=3, steps=60, current_index=9)
    windows = bench.cut_windows(scene, "rec", 10, 30, 10)
    valid = windows[0].scene.valid.copy()
    valid[1, 9] = False  # target 1 of the first window is not observed at its current step: a bad sample
    windows[0] = replace(windows[0], scene=replace(windows[0].scene, valid=valid))
    config = bench.config_samples(bench.CONFIG_10HZ)
    folder, info = bench.write_windows(windows, config, tmp_path, "train")
    assert info["windows"] == len(windows) and info["samples"] == 3 * len(windows) - 1
    assert sum(info["skipped"].values()) == 1 and next(iter(info["skipped"])).startswith("sample: ")
    assert len(ShardDataset(folder)) == info["samples"]
    again, info_again = bench.write_windows(windows, config, tmp_path, "train")
    assert again == folder and info_again == info
    other, _ = bench.write_windows(windows[1:], config, tmp_path, "train")
    assert other != folder  # another set of windows: another folder, so no run trained on the old one is reused


def test_every_shared_split_keeps_evaluation_apart_from_training(shared_data) -> None:
    splits = {name: bench.plan_split(name, shared_data)[0] for name in bench.DATASETS}
    for name, split in splits.items():
        assert split.train and split.eval and not split.skipped, name
        assert all(w.targets.size for w in split.train + split.eval), name
        train_recordings = {w.recording for w in split.train}
        eval_recordings = {w.recording for w in split.eval}
        if split.by == "scene":
            assert not train_recordings & eval_recordings, name
        else:
            for recording in train_recordings & eval_recordings:
                last_train = max(w.stop for w in split.train if w.recording == recording)
                first_eval = min(w.start for w in split.eval if w.recording == recording)
                assert last_train <= first_eval, (name, recording)
    assert {w.recording for w in splits["nuscenes"].train} == set(nus.DEFAULT_TRAIN)
    assert {w.recording for w in splits["nuscenes"].eval} == set(nus.DEFAULT_EVAL)
    assert splits["interaction"].by == "time" and splits["interaction"].dropped > 0
    assert {split.by for name, split in splits.items() if name != "interaction"} == {"scene"}


# ----------------------------------------------------------------------------------------------------- --quick
def _values(value: float | dict) -> list[float]:
    return [float(v) for v in value["values"]] + [float(value["mean"])] if isinstance(value, dict) else [float(value)]


@pytest.mark.slow
def test_quick_run_scores_every_dataset(shared_data, tmp_path) -> None:
    results = bench.main(["--quick", "--out", str(tmp_path), "--data", str(shared_data)])
    stored = json.loads((tmp_path / "results.json").read_text())
    md = (tmp_path / "results.md").read_text()
    assert set(stored["datasets"]) == set(bench.DATASETS) == set(results["datasets"])
    for name, spec in bench.DATASETS.items():
        res = stored["datasets"][name]
        assert "error" not in res, res.get("error")
        assert res["samples"]["train"] > 0 and res["samples"]["eval"] > 0
        assert f"## {spec.title}" in md
        rows = res["rows"]
        baselines = nus.baseline_predictors(spec.k)
        assert set(rows) == {*nus.ROW_NAMES.values(), *baselines}
        counts = {_values(row[part]["count"])[-1] for row in rows.values() for part in ("all",)}
        assert counts == {float(res["samples"]["eval"])}  # every row on the same evaluation samples
        for row in rows.values():
            for part in ("all", "moving"):
                for key in bench.key_metrics(spec):
                    assert all(math.isfinite(v) for v in _values(row[part][key])), (name, key)
        # the baseline rows are those of the evaluation shards alone, whichever FiM rows were scored beside them
        again = nus.score(
            ShardDataset(res["data"]["eval"]),
            baselines,
            nuscenes_ks=spec.nuscenes_ks,
            argoverse_ks=spec.argoverse_ks,
        )
        for baseline in baselines:
            assert json.dumps(again[baseline], sort_keys=True) == json.dumps(rows[baseline], sort_keys=True)
        runs = {r["variant"]: r for r in res["runs"]}
        assert runs["scratch"]["init_from"] is None and runs["scratch"]["steps"] == 2
        assert runs["finetune"]["init_from"]["loaded"] > 300
        assert set(res["verdict"]) == set(nus.ROW_NAMES.values())
    assert np.isfinite(stored["wall_seconds"])
