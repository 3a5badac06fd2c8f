"""benchmarks/real_nuscenes.py: the three-way split by scene, the recipe, the ship rule, a ``--quick`` run."""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import pytest
import yaml
from test_model_support import one_torch_thread  # noqa: F401 (autouse fixture)

from benchmarks import accuracy_nuscenes as nus
from benchmarks import real_nuscenes as bench
from benchmarks._common import ROOT
from fim_predictor.checkpoint import SHIPPED, load_checkpoint, model_config_to_dict
from fim_predictor.metrics import ArgoverseAccumulator
from fim_predictor.model.fim import FiMModel
from fim_predictor.training.config import load_config, model_config
from fim_predictor.training.state import init_from_checkpoint

PROBE = ['data.train="-"', 'data.val="-"']
BASELINES = list(nus.baseline_predictors(bench.NUM_MODES))


def _flat(d: dict, prefix: str = "") -> dict:
    out: dict = {}
    for key, value in d.items():
        out |= _flat(value, f"{prefix}{key}.") if isinstance(value, dict) else {f"{prefix}{key}": value}
    return out


def _value(v: float | dict) -> float:
    """A baseline's number, or the mean of a FiM row's per-seed values."""
    return float(v["mean"]) if isinstance(v, dict) else float(v)


# ------------------------------------------------------------------------------------------------------ split
def test_the_split_is_by_scene_into_three_parts(shared_data) -> None:
    split = bench.plan_split(shared_data)
    assert bench.EVAL_SCENES == nus.DEFAULT_EVAL == ("scene-0796", "scene-1094")
    assert bench.TRAIN_SCENES == ("scene-0061", "scene-0553", "scene-1077") and bench.VAL_SCENES == ("scene-1100",)
    for part, scenes in (("train", bench.TRAIN_SCENES), ("val", bench.VAL_SCENES), ("eval", bench.EVAL_SCENES)):
        windows = getattr(split, part)
        assert {w.recording for w in windows} == set(scenes), part
        for w in windows:  # 4 past keyframes + the current one, 12 future; targets seen from now to the end
            assert w.scene.current_index == bench.HISTORY - 1 and w.scene.num_steps == bench.HISTORY + 12, part
            assert w.targets.size and w.scene.valid[w.targets, w.scene.current_index :].all(), part
    assert not split.skipped and not split.dropped
    # the six shared scenes give 73 / 24 / 48 windows (23 + 25 + 25, 24, 24 + 24), each part read in full
    assert (len(split.train), len(split.val), len(split.eval)) == (73, 24, 48)
    quick = bench.plan_split(shared_data, quick=True)
    assert [w.key() for w in quick.val] == [w.key() for w in split.val[:2]] and len(quick.train) == 2


# ----------------------------------------------------------------------------------------------------- recipe
def test_the_recipe_is_real_yaml_s_model_on_the_nuscenes_horizons() -> None:
    config = load_config(bench.CONFIG, PROBE)
    ours = _flat(model_config_to_dict(model_config(config)))
    real = _flat(model_config_to_dict(model_config(load_config(ROOT / "configs" / "real.yaml", PROBE))))
    differ = {k for k in ours.keys() | real.keys() if ours.get(k) != real.get(k)}
    # decoder.lane_lateral_rate came to real.yaml after this recipe's run (configs/real.yaml says when and why)
    assert differ == {"data_preset", "history_steps", "future_steps", "decoder.num_modes", "decoder.lane_lateral_rate"}
    assert ours["decoder.lane_lateral_rate"] is None
    assert (ours["data_preset"], ours["history_steps"], ours["future_steps"], ours["decoder.num_modes"]) == (
        "nuscenes",
        5,
        12,
        10,
    )
    assert ours["decoder.fixed_mode"] == "lane" and ours["decoder.fixed_mode_motion"] is True
    grid = yaml.safe_load((ROOT / "configs" / "bench_real_nuscenes.yaml").read_text())["model"]["grid"]
    assert {k: ours[f"grid.{k}"] for k in grid} == grid
    t, o = config["train"], config["optim"]
    assert (t["init_from"], t["best_metric"], t["metrics_k"], t["eval_every"]) == (
        "highway",
        bench.METRIC,
        [5, 10],
        None,
    )
    assert (t["patience"], t["epochs"], o["lr"], o["ema_decay"]) == (3, 20, 5e-4, 0.9)
    reported = {n for k in t["metrics_k"] for n in ArgoverseAccumulator(k=k).compute().as_dict()}
    assert t["best_metric"] in reported  # the trainer refuses a metric it does not report
    head = bench.CONFIG.read_text().split("\nout:")[0]  # the rule is written above the settings
    for words in ("Selection and ship rule", "scene-1100", "lane constant velocity with 10 modes", "choose_run"):
        assert words in head


def test_init_from_the_10_hz_highway_file_copies_the_matching_tensors() -> None:
    model = FiMModel(model_config(load_config(bench.CONFIG, PROBE)))
    report = init_from_checkpoint(model, SHIPPED["highway"])
    assert report.shape_mismatch  # the 2 Hz horizons' head and step embeddings differ ...
    for name, (source, target) in report.shape_mismatch.items():
        assert source != target and list(model.state_dict()[name].shape) == target
    assert report.as_dict()["loaded_elements"] / report.as_dict()["total_elements"] > 0.99  # ... the rest is copied


# -------------------------------------------------------------------------------------------------- ship rule
def _lane(value: float) -> dict:
    return {bench.LANE_CV: {"all": {bench.METRIC: value}}, "constant velocity": {"all": {bench.METRIC: 0.1}}}


def test_ship_decision_ships_the_chosen_run_only_below_lane_cv_10() -> None:
    runs = [
        {"variant": "scratch", "seed": 0, "val_best": 2.0},
        {"variant": "finetune", "seed": 2, "val_best": 2.0},
        {"variant": "finetune", "seed": 1, "val_best": 2.0},
        {"variant": "finetune", "seed": 0, "val_best": math.nan},
        {"variant": "scratch", "seed": 1, "val_best": 2.5},
    ]
    passing = bench.ship_decision(runs, _lane(2.1))
    assert passing["ship"] and passing["run"] is runs[2]  # the tie goes to fine-tuned, then the lower seed
    assert (passing["val_best"], passing["lane_cv_10"], passing["metric"]) == (2.0, 2.1, "brier-minFDE_10")
    assert "finetune seed 1" in passing["reason"] and "lower than lane-CV-10's 2.100" in passing["reason"]
    assert passing["rule"] == bench.ship_decision.__doc__.splitlines()[0]
    for lane in (2.0, 1.5):  # equal is not lower; the other baselines (constant velocity at 0.1) are not the bar
        failing = bench.ship_decision(runs, _lane(lane))
        assert not failing["ship"] and failing["run"] is runs[2] and "not lower than lane-CV-10" in failing["reason"]
    none = bench.ship_decision([{"variant": "finetune", "seed": 0, "val_best": None}], _lane(2.1))
    assert not none["ship"] and none["run"] is None and "no run has a finite validation figure" in none["reason"]
    with pytest.raises(KeyError, match="lane constant velocity, 10 modes"):
        bench.ship_decision(runs, {"constant velocity": {"all": {bench.METRIC: 1.0}}})


# ------------------------------------------------------------------------------------------------- quick run
@pytest.fixture(scope="module")
def quick(tmp_path_factory, shared_data) -> tuple[Path, dict, Path, tuple]:
    """One ``--quick --ship`` run (2 windows per split, 2 steps, seed 0), exporting into its own folder."""
    out = tmp_path_factory.mktemp("nuscenes")
    target = out / "exported.pt"
    before = bench.SHIP_TO.stat().st_mtime_ns if bench.SHIP_TO.exists() else None
    results = bench.main(["--quick", "--ship", "--ship-to", str(target), "--out", str(out), "--data", str(shared_data)])
    after = bench.SHIP_TO.stat().st_mtime_ns if bench.SHIP_TO.exists() else None
    return out, results, target, (before, after)


def test_quick_run_scores_every_row_on_both_splits(quick) -> None:
    out, results, _, _ = quick
    stored = json.loads((out / "results.json").read_text())
    assert stored["benchmark"] == "benchmarks/real_nuscenes.py" and stored["seeds"] == [0]
    assert [(r["variant"], r["seed"], r["steps"]) for r in stored["runs"]] == [("scratch", 0, 2), ("finetune", 0, 2)]
    scratch, finetune = stored["runs"]
    assert scratch["init_from"] is None and finetune["init_from"]["loaded"] > 0
    assert set(stored["scores"]) == {"val", "eval"} == set(stored["vs_lane_cv_10"])
    for part in ("val", "eval"):
        rows = stored["scores"][part]
        assert set(rows) >= {bench.ROWS["scratch"], bench.ROWS["finetune"], *BASELINES}
        counts = {_value(row["all"]["count"]) for row in rows.values()}
        assert counts == {stored["split"]["samples"][part]} and counts != {0}  # every row on the same samples
        for name, row in rows.items():
            for metric in nus.TABLE_COLUMNS:
                assert math.isfinite(_value(row["all"][metric])), (part, name, metric)
        lane = rows[bench.LANE_CV]["all"][bench.METRIC]
        for name, ratio in stored["vs_lane_cv_10"][part].items():
            assert ratio == pytest.approx(_value(rows[name]["all"][bench.METRIC]) / lane)
    # the trainer validated best.pt on the same split with the same metric (--quick: one batch, so the same GRT draws)
    for r in stored["runs"]:
        assert math.isfinite(r["val_best"]) and r["val_scored"] == pytest.approx(r["val_best"], rel=1e-4)
    assert stored["split"]["recordings"]["val"] == {"scene-1100": 2}
    md = (out / "results.md").read_text()
    assert "## Validation (scene-1100)" in md and "## Evaluation (scene-0796, scene-1094)" in md
    assert "Ship rule" in md and "`python benchmarks/real_nuscenes.py --quick --ship" in md
    assert f"torch {stored['machine']['torch']} with 1 thread(s)" in md  # the machine line


def test_quick_run_applies_the_rule_to_the_validation_figures(quick) -> None:
    out, results, target, (before, after) = quick
    stored = json.loads((out / "results.json").read_text())
    decision = stored["decision"]
    lane = stored["scores"]["val"][bench.LANE_CV]["all"][bench.METRIC]
    best = min(stored["runs"], key=lambda r: r["val_best"])
    assert decision["lane_cv_10"] == lane and decision["run"]["variant"] == best["variant"]
    assert decision["ship"] == (best["val_best"] < lane)
    ship = json.loads((out / "ship.json").read_text())
    assert ship == stored["ship"] and ship["ship"] == decision["ship"]
    assert before == after  # the package's asset was never written
    if decision["ship"]:
        assert ship["shipped"] == str(target) and target.stat().st_size == ship["bytes"] > 0
        assert load_checkpoint(target).config.decoder.score_temperature != 1.0  # calibrated before export
        assert bench.ROWS["shipped"] in stored["scores"]["val"]
    else:
        assert ship["shipped"] is None and not target.exists()


def test_a_failing_decision_exports_nothing_and_says_why(quick, tmp_path) -> None:
    out, results, _, _ = quick
    runs = results["runs"]
    lane = min(r["val_best"] for r in runs)  # a bar no run is below
    decision = bench.ship_decision(runs, {bench.LANE_CV: {"all": {bench.METRIC: lane}}})
    target = tmp_path / "never.pt"
    args = argparse.Namespace(ship_to=target, threads=1)
    record = bench.ship(decision, Path(results["split"]["val_dir"]), tmp_path, args)
    written = json.loads((tmp_path / "ship.json").read_text())
    assert written == record and not written["ship"] and written["shipped"] is None and not target.exists()
    assert "not lower than lane-CV-10" in written["reason"]
