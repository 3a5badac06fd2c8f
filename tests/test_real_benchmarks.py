"""The real-data benchmarks (benchmarks/accuracy_nuscenes.py, benchmarks/av2_smoke.py) at smoke scale."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest
import torch
from test_model_support import one_torch_thread  # noqa: F401 (autouse fixture)

BENCH = Path(__file__).resolve().parent.parent / "benchmarks"
sys.path.insert(0, str(BENCH))

import accuracy_nuscenes as bench  # noqa: E402
import av2_smoke  # noqa: E402

from fim_predictor.baselines import constant_velocity  # noqa: E402
from fim_predictor.data.dataset import ShardDataset  # noqa: E402


def test_split_checks_name_the_problem() -> None:
    available = ["scene-a", "scene-b", "scene-c"]
    bench.check_split(["scene-a", "scene-b"], ["scene-c"], available)
    with pytest.raises(ValueError, match=r"\['scene-b'\] are in both the training and the evaluation split"):
        bench.check_split(["scene-a", "scene-b"], ["scene-b"], available)
    with pytest.raises(ValueError, match=r"unknown scene\(s\) \['scene-x'\]; the data folder holds"):
        bench.check_split(["scene-a"], ["scene-x"], available)
    with pytest.raises(ValueError, match="needs training and evaluation scenes"):
        bench.check_split([], ["scene-a"], available)
    with pytest.raises(ValueError, match="lists a scene twice"):
        bench.check_split(["scene-a", "scene-a"], ["scene-b"], available)


def test_default_split_is_disjoint_and_covers_the_shared_scenes(shared_data) -> None:
    scenes = bench.find_scenes(shared_data / "nuscenes_scenarionet")
    assert set(bench.DEFAULT_TRAIN) | set(bench.DEFAULT_EVAL) == set(scenes)
    assert not set(bench.DEFAULT_TRAIN) & set(bench.DEFAULT_EVAL)
    bench.check_split(bench.DEFAULT_TRAIN, bench.DEFAULT_EVAL, list(scenes))


def _value(v: float | dict) -> float:
    """A baseline's number, or the mean of a FiM row's per-seed values."""
    return float(v["mean"]) if isinstance(v, dict) else float(v)


@pytest.fixture(scope="module")
def quick(tmp_path_factory, shared_data) -> tuple[Path, dict]:
    """One ``--quick`` run of the nuScenes benchmark (1 train / 1 eval scene, 2 steps, seed 0, 48 samples)."""
    out = tmp_path_factory.mktemp("bench")
    results = bench.main(["--quick", "--out", str(out), "--data", str(shared_data / "nuscenes_scenarionet")])
    return out, results


def test_quick_run_writes_every_row_on_the_same_samples(quick) -> None:
    out, results = quick
    assert json.loads((out / "results.json").read_text())["rows"].keys() == results["rows"].keys()
    md = (out / "results.md").read_text()
    assert "| row | minADE_5 | MR_5 | minADE_10 | MR_10 |" in md and "Split by scene" in md
    rows = results["rows"]
    assert set(rows) == {*bench.ROW_NAMES.values(), *bench.baseline_predictors()}
    assert {_value(r["all"]["count"]) for r in rows.values()} == {48.0}  # --quick scores 48 samples
    moving = {_value(r["moving"]["count"]) for r in rows.values()}
    assert len(moving) == 1 and 0 < moving.pop() < 48  # the moving subset is the same for every row
    split = results["split"]
    assert set(split["train"]) == set(bench.QUICK_TRAIN) and set(split["eval"]) == set(bench.QUICK_EVAL)
    assert not set(split["train"]) & set(split["eval"])
    runs = {r["variant"]: r for r in results["runs"]}
    assert runs["scratch"]["init_from"] is None and runs["scratch"]["steps"] == 2
    init = runs["finetune"]["init_from"]
    assert init["loaded"] > 300 and "grid_queries.queries" in init["shape_mismatch"]  # 32x32 vs 25x25 grid
    for row in rows.values():
        for key in ("minADE_5", "MR_10", "brier-minFDE_10", "ECE_10"):
            assert torch.isfinite(torch.tensor(_value(row["all"][key])))
    assert rows["constant velocity"]["all"]["ECE_10"] == 0.0  # one mode, probability 1: trivially calibrated


def test_a_copy_of_a_baseline_scores_exactly_like_it(quick) -> None:
    out, _ = quick
    eval_dir = next((out / "data").glob("eval_*"))
    dataset = ShardDataset(eval_dir)
    copy = {"copy": lambda b: constant_velocity(b, num_modes=1), **bench.baseline_predictors()}
    scored = bench.score(dataset, copy, batch_size=7, limit=20)
    assert json.dumps(scored["copy"], sort_keys=True) == json.dumps(scored["constant velocity"], sort_keys=True)
    assert scored["constant velocity"]["all"]["count"] == 20
    assert scored["constant velocity"]["all"] != scored["lane constant velocity, 10 modes"]["all"]


def test_av2_smoke_scores_the_focal_and_scored_agents(shared_data, tmp_path) -> None:
    results = av2_smoke.main(["--data", str(shared_data / "argoverse2"), "--out", str(tmp_path)])
    assert results["future_steps_scored"] == 30 and results["history_steps_used"] == 20
    focal = results["tables"]["focal+scored"]
    assert len(focal) == 5 and {r["count"] for r in focal.values()} == {len(results["targets"]["focal+scored"])}
    assert results["targets"]["focal+scored"][0] == "138951"  # the focal track first
    assert "SMOKE RESULT" in (tmp_path / "av2_smoke.md").read_text()
    assert len(results["targets"]["all vehicles"]) >= len(results["targets"]["focal+scored"])
