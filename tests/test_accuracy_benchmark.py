"""The pieces of benchmarks/accuracy_highway.py on a tiny corpus (merge-v0 only, a few episodes)."""

from __future__ import annotations

import importlib.util
import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml
from test_model_support import one_torch_thread  # noqa: F401 - autouse fixture

from fim_predictor.data.dataset import ShardDataset
from fim_predictor.data.sources import SourceOptions, highway_config, plan_units

REPO = Path(__file__).resolve().parent.parent
spec = importlib.util.spec_from_file_location("accuracy_highway", REPO / "benchmarks" / "accuracy_highway.py")
bench = importlib.util.module_from_spec(spec)
sys.modules["accuracy_highway"] = bench  # dataclasses look their module up there
spec.loader.exec_module(bench)

TINY = {
    "name": "tiny",
    "sample": {"preset": "highway", "future_steps": 30, "long_future_steps": 60, "max_agents": 8, "max_lanes": 32},
    "highway": {
        "env_ids": ["merge-v0", "highway-v0"],
        "episode_seconds": 12.0,
        "overrides": {
            "*": {"future_seconds": 6.0, "window_stride_seconds": 1.0, "maneuver_focal_prob": 0.5},
            "highway-v0": {"env_ranges": {"vehicles_count": [6, 8], "lanes_count": [2, 3]}},
        },
    },
    "units_per_shard": 1,
    "splits": {
        "train": {"seed": 10, "episodes": [2, 0]},
        "val": {"seed": 20, "episodes": [1, 0]},
        "test": {"seed": 30, "episodes": [1, 1]},
    },
}


def write_recipe(tmp_path: Path, **changes) -> Path:
    data = json.loads(json.dumps(TINY))
    data.update(changes)
    path = tmp_path / "recipe.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


@pytest.fixture(scope="module")
def corpus(tmp_path_factory):
    root = tmp_path_factory.mktemp("bench")
    recipe = bench.load_recipe(write_recipe(root), root / "out")
    summaries = {s: bench.build_split(recipe, s, workers=1, progress=False) for s in bench.SPLITS}
    return recipe, summaries


def test_recipe_and_source_options(tmp_path):
    recipe = bench.load_recipe(write_recipe(tmp_path), tmp_path / "o")
    assert recipe.sample.future_steps == 30 and recipe.sample.long_future_steps == 60
    assert bench.grt_sample_config(recipe, "L").demo_future_steps == 60
    opts = recipe.options["test"]
    config = highway_config(opts, "highway-v0", opts.episode_seconds)
    assert config.future_seconds == 6.0 and config.env_ranges == {"vehicles_count": (6, 8), "lanes_count": (2, 3)}
    assert highway_config(opts, "merge-v0", 12.0).env_ranges is None  # "*" only
    # A weighted mix is interleaved; an unweighted build keeps the env-major order (old builds resume unchanged).
    weighted = SourceOptions(source="highway", env_ids=("a-v0", "b-v0"), env_episodes=(4, 2))
    assert [u["env_id"][0] for u in plan_units(weighted)] == ["a", "b", "a", "a", "b", "a"]
    plain = SourceOptions(source="highway", env_ids=("a-v0", "b-v0"), episodes=2)
    assert [u["env_id"][0] for u in plan_units(plain)] == ["a", "a", "b", "b"]
    assert "env_episodes" not in plain.as_dict() and "highway" not in plain.as_dict()
    with pytest.raises(ValueError, match="env_episodes"):
        SourceOptions(source="highway", env_ids=("a-v0",), env_episodes=(1, 2))
    with pytest.raises(ValueError, match="unknown fields"):
        SourceOptions(source="highway", env_ids=("merge-v0",), highway={"*": {"lane_width": 3.0}})
    with pytest.raises(ValueError, match="not in env_ids"):
        SourceOptions(source="highway", env_ids=("merge-v0",), highway={"roundabout-v0": {}})
    with pytest.raises(ValueError, match="distinct seeds"):
        bench.load_recipe(write_recipe(tmp_path, splits={s: {"seed": 1, "episodes": [1, 1]} for s in bench.SPLITS}))
    with pytest.raises(ValueError, match="GRT-L"):
        bad = write_recipe(tmp_path, sample={"preset": "highway", "future_steps": 30, "long_future_steps": 40})
        bench.grt_sample_config(bench.load_recipe(bad), "L")


def test_speed_randomised_recipe_slows_every_type():
    recipe = bench.load_recipe(bench.ROOT / "configs" / "bench_highway_speeds.yaml")
    opts = recipe.options["train"]
    for env_id in opts.env_ids:
        assert tuple(highway_config(opts, env_id, opts.episode_seconds).traffic_speed_factor) == (0.3, 1.0)
    benchmark = bench.load_recipe(bench.ROOT / "configs" / "bench_highway_3s.yaml").options["train"]
    assert benchmark.env_ids == opts.env_ids and benchmark.seed != opts.seed
    assert highway_config(benchmark, "highway-v0", 30.0).traffic_speed_factor == (1.0, 1.0)


def test_lane_speed_recipe_gives_lanes_their_own_limits():
    recipe = bench.load_recipe(bench.ROOT / "configs" / "bench_highway_lanes.yaml")
    opts = recipe.options["train"]
    assert opts.env_ids == ("highway-v0", "merge-v0")
    for env_id in opts.env_ids:
        assert highway_config(opts, env_id, opts.episode_seconds).lane_speed_limit == (8.0, 30.0)
    others = [bench.load_recipe(bench.ROOT / "configs" / f"bench_highway_{n}.yaml") for n in ("3s", "speeds")]
    assert all(o.options["train"].seed != opts.seed for o in others)
    assert highway_config(others[0].options["train"], "highway-v0", 30.0).lane_speed_limit is None


def test_broad_recipe_covers_every_type_with_traffic_on_both_sides():
    recipe = bench.load_recipe(bench.ROOT / "configs" / "bench_highway_broad.yaml")
    types = {"highway", "merge", "roundabout", "intersection", "exit", "two", "u"}
    for split in bench.SPLITS:
        opts = recipe.options[split]
        assert {e.split("-")[0] for e in opts.env_ids} == types
        assert all(n > 0 for n in opts.env_episodes), split
        for env_id in opts.env_ids:
            config = highway_config(opts, env_id, opts.episode_seconds)
            assert config.both_sides and config.maneuver_focal_prob == 0.5 and config.lane_speed_limit_prob == 0.3
    others = [p for p in bench.ROOT.glob("configs/bench_highway_*.yaml") if p.name != "bench_highway_broad.yaml"]
    used = {bench.load_recipe(p).options[s].seed for p in others for s in bench.SPLITS}
    assert not used & {recipe.options[s].seed for s in bench.SPLITS}  # its scenes are its own


def test_groups_split_the_traffic_sides(tmp_path):
    recipe = bench.load_recipe(
        write_recipe(
            tmp_path,
            highway={**TINY["highway"], "overrides": {"*": {**TINY["highway"]["overrides"]["*"], "both_sides": True}}},
        ),
        tmp_path / "out",
    )
    bench.build_split(recipe, "test", workers=1, progress=False)
    test = ShardDataset(bench.split_dir(recipe, "test"))
    from fim_predictor.data.dataset import collate_samples

    batch = collate_samples([test[i] for i in range(len(test))])
    groups = bench.sample_groups(batch)
    assert groups["left-hand"].sum() == groups["right-hand"].sum() == len(batch) // 2
    assert not (groups["left-hand"] & groups["right-hand"]).any()
    both = groups["merge-v0 left-hand"] | groups["merge-v0 right-hand"]
    np.testing.assert_array_equal(both, groups["merge-v0"])


def test_build_view_baselines_and_tables(corpus, tmp_path):
    recipe, summaries = corpus
    test = ShardDataset(bench.split_dir(recipe, "test"))
    assert summaries["test"]["samples"] == len(test) > 0 and summaries["train"]["samples"] > 0
    sources = {str(test[i].source) for i in range(len(test))}
    assert sources == {"highway-env/merge-v0", "highway-env/highway-v0"}
    assert test[0].long_future.shape == (60, 2) and test[0].future.shape == (30, 2)
    # Rebuilding resumes: nothing is built again.
    assert bench.build_split(recipe, "test", workers=1, progress=False)["built_now"] == 0

    view = bench.make_view(bench.split_dir(recipe, "test"), tmp_path / "view", 1)
    assert view["shards"] == 1 and 0 < view["samples"] < len(test)
    assert len(ShardDataset(tmp_path / "view")) == view["samples"]
    with pytest.raises(ValueError, match="max_samples"):
        bench.make_view(bench.split_dir(recipe, "test"), tmp_path / "view", 0)

    metrics = bench.evaluate_grouped(bench.BASELINES, test, batch_size=8)
    cv = metrics["constant velocity"]
    assert cv["all"]["count"] == len(test)
    assert cv["merge-v0"]["count"] + cv["highway-v0"]["count"] == len(test)
    assert cv["maneuver"]["count"] + cv.get("no_maneuver", {"count": 0})["count"] == len(test)
    assert cv["all"]["MR_1"] == cv["all"]["MR_6"]  # one mode
    six = metrics["constant velocity, 6 headings"]["all"]
    assert six["minFDE_6"] <= cv["all"]["minFDE_6"] + 1e-9  # its mode 0 is plain CV

    fake = {
        "vanilla": [{"test": {"all": {m: 3.0 + s for m in bench.METRICS} | {"count": 5}}} for s in range(3)],
        "full": [{"test": {"all": {m: 1.0 for m in bench.METRICS} | {"count": 5}}}],
    }
    stats = bench.summarise(fake["vanilla"])
    assert stats["minADE_6"] == (4.0, 1.0, 3)
    text = bench.markdown_tables(recipe, fake, {"metrics": metrics, "samples": len(test)}, ["reasoning"])
    assert "4.000 ± 1.000" in text and "| C.A. (`cross_attention`) | 0 |" in text and "lane constant velocity" in text
    checks = bench.target_checks(fake, {"metrics": metrics})
    assert checks["fim <= 0.85 x Vanilla"] is True and checks["QIRL < C.A. < Vanilla"] is None
    assert math.isnan(bench.mean_std([])[0]) and bench.mean_std([2.0]) == (2.0, 0.0, 1)


def test_one_training_run_and_its_test_record(corpus):
    recipe, _ = corpus
    budget = bench.Budget(epochs=1, max_train_samples=8, max_val_samples=4, max_test_samples=6, batch_size=4)
    record = bench.run_one(recipe, "vanilla", 0, budget)
    run = bench.run_dir(recipe, "vanilla", 0)
    assert (run / "best.pt").exists() and (run / "test_metrics.json").exists()
    assert record["test"]["all"]["count"] == 6 and record["overrides"] == {
        "model.reasoner": "none",
        "model.decoder.anchor": "cv",
    }
    assert record["train_view"]["samples"] >= 8
    config = yaml.safe_load((run / "config.yaml").read_text())
    assert config["model"]["reasoner"] == "none" and config["train"]["seed"] == 0
    assert all(np.isfinite(record["test"]["all"][m]) for m in ("minADE_6", "brier-minFDE_6"))
    assert bench.run_one(recipe, "vanilla", 0, budget) == record  # finished runs are reused
    runs = bench.collect(recipe, ["vanilla", "full"], [0, 1])
    assert len(runs["vanilla"]) == 1 and runs["full"] == []
    assert torch.get_num_threads() == 1


def test_score_checkpoint_puts_a_trained_model_beside_the_baselines(corpus):
    recipe, _ = corpus
    budget = bench.Budget(epochs=1, max_train_samples=8, max_val_samples=4, max_test_samples=6, batch_size=4)
    bench.run_one(recipe, "vanilla", 0, budget)  # reused when the test above made it
    checkpoint = bench.run_dir(recipe, "vanilla", 0) / "best.pt"
    text = bench.score_checkpoint(recipe, str(checkpoint), 6, ["--stage", "checkpoint"])
    stored = json.loads((recipe.out / "checkpoint.json").read_text())
    assert stored["samples"] == 6 and set(stored["metrics"]) == {"FiM", *bench.BASELINES}
    fim = stored["metrics"]["FiM"]["all"]
    assert fim["count"] == 6 and np.isfinite(fim["brier-minFDE_6"])
    lane = stored["metrics"]["lane constant velocity, 6 modes"]["all"]["brier-minFDE_6"]
    assert "| all | 6 |" in text and f"{fim['brier-minFDE_6'] / lane:.2f} |" in text
    assert bench.main(["--recipe", str(recipe.path), "--out", str(recipe.out), "--stage", "checkpoint"]) == 2
    assert "eval rollouts) on" in text
    bench.score_checkpoint(recipe, str(checkpoint), 6, None, rollouts=8)
    assert json.loads((recipe.out / "checkpoint.json").read_text())["eval_rollouts"] == 8


def test_score_checkpoint_takes_threads(corpus):
    recipe, _ = corpus
    budget = bench.Budget(epochs=1, max_train_samples=8, max_val_samples=4, max_test_samples=6, batch_size=4)
    bench.run_one(recipe, "vanilla", 0, budget)  # reused when a test above made it
    checkpoint = str(bench.run_dir(recipe, "vanilla", 0) / "best.pt")
    args = ["--recipe", str(recipe.path), "--out", str(recipe.out), "--stage", "checkpoint", "--checkpoint", checkpoint]
    args += ["--max-test-samples", "6"]
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        assert bench.main(args) == 0  # without --threads, torch's count stays
        assert torch.get_num_threads() == 2
        assert "with 2 thread(s)" in json.loads((recipe.out / "checkpoint.json").read_text())["machine"]
        assert bench.main([*args, "--threads", "1"]) == 0
        assert torch.get_num_threads() == 1
        assert "with 1 thread(s)" in json.loads((recipe.out / "checkpoint.json").read_text())["machine"]
        assert bench.main([*args, "--threads", "0"]) == 2
    finally:
        torch.set_num_threads(before)
    assert bench._passthrough(bench.make_parser().parse_args([]))[-2:] == ["--threads", str(bench.Budget.threads)]
