"""benchmarks/study.py, the run ledger of the paper's tables: plan, next-run choice, locks, resume, table assembly.

The last test runs the ledger for real on a tiny corpus and plan (two training steps per run, in a child process
as ``--next`` starts it).
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from benchmarks import study
from benchmarks.accuracy_highway import TABLES
from fim_predictor.data.dataset import ShardDataset

TINY_CORPUS = {
    "name": "tiny",
    "sample": {"preset": "highway", "future_steps": 30, "long_future_steps": 60, "max_agents": 8, "max_lanes": 32},
    "highway": {
        "env_ids": ["merge-v0"],
        "episode_seconds": 10.0,
        "overrides": {"*": {"future_seconds": 6.0, "window_stride_seconds": 2.0}},
    },
    "units_per_shard": 1,
    "splits": {
        "train": {"seed": 10, "episodes": [2]},
        "val": {"seed": 20, "episodes": [1]},
        "test": {"seed": 30, "episodes": [1]},
    },
}


def tiny_plan(tmp_path: Path, seeds=(0, 1), **changes) -> Path:
    corpus = dict(TINY_CORPUS, out=str(tmp_path / "corpus"))
    (tmp_path / "corpus.yaml").write_text(yaml.safe_dump(corpus))
    plan = {
        "tables": [
            {"key": "t4", "title": "Reasoning", "corpus": "tiny", "rows": [["Vanilla", "vanilla"], ["QIRL", "full"]]},
            {"key": "t7", "title": "Direction", "corpus": "tiny", "rows": [["uni", "unimamba"], ["bi", "full"]]},
        ],
        "corpora": {"tiny": str(tmp_path / "corpus.yaml")},
        "claims": [{"table": "t4", "text": "QIRL < Vanilla", "order": ["full", "vanilla"]}],
        "seeds": list(seeds),
        "config": "configs/highway.yaml",
        "budget": "8 samples",
        "overrides": [
            "train.batch_size=4",
            "train.eval_every=null",
            "model.qirl.num_rollouts_train=4",
            "model.qirl.num_rollouts_eval=4",
        ],
        "ledger": str(tmp_path / "ledger"),
        "runs": str(tmp_path / "runs"),
        **changes,
    }
    path = tmp_path / "plan.yaml"
    path.write_text(yaml.safe_dump(plan))
    return path


def record(job: study.Job, value: float, brier: float = 0.5) -> dict:
    metrics = {"brier-minFDE_6": value, "minFDE_6": value - 0.5, "MR_6": 0.1, "brier_6": brier, "count": 10}
    return {"corpus": job.corpus, "variant": job.variant, "seed": job.seed, "samples_seen": 8, "train_minutes": 1.0,
            "test": {"all": metrics}}  # fmt: skip


def land(plan: study.Plan, job: study.Job, value: float, brier: float = 0.5) -> None:
    path = study.result_path(plan, job)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(record(job, value, brier)))


def test_every_corpus_of_the_paper_plan_keeps_the_future_its_rows_need():
    """Each row's GRT demonstration (1x / 1.5x / 2x the future) fits the samples its corpus keeps, and every horizon
    the builder will make has the table's prediction horizon."""
    from benchmarks.accuracy_highway import grt_sample_config, load_recipe

    for table in study.PLAN.tables:
        recipe = load_recipe(study.PLAN.corpora[table.corpus])
        for _, variant in table.rows:
            config = grt_sample_config(recipe, study.variant_horizon(variant))  # raises if the corpus is too short
            assert config.future_steps == recipe.future_steps
    grt = load_recipe(study.PLAN.corpora["6s"])
    assert grt.future_steps == 60 and grt.sample.long_future_steps >= 2 * grt.future_steps


def test_the_papers_plan() -> None:
    jobs = study.jobs(study.PLAN)
    assert len(jobs) == len(set(jobs)) == 45  # 18 broad variants + 3 GRT-6s variants, 3 seeds, `full` shared
    assert [t.key for t in study.PLAN.tables][:2] == ["table4", "table5"]
    assert jobs[:3] == [study.Job("broad", v, 0) for _, v in TABLES["reasoning"][1]]
    assert jobs[3].seed == 1  # seed-major inside a table: a table fills at 1 seed, then 2, then 3
    assert sum(j.variant == "full" for j in jobs) == 6  # broad and 6s, 3 seeds each, shared by every table
    keys = {t.key for t in study.PLAN.tables}
    assert {c.table for c in study.CLAIMS} <= keys
    for claim in study.CLAIMS:
        table = next(t for t in study.PLAN.tables if t.key == claim.table)
        assert set(claim.order) <= {v for _, v in table.rows}
    config = study.train_config(study.PLAN, study.Job("broad", "vanilla", 2))
    assert config["model"]["reasoner"] == "none" and config["train"]["seed"] == 2
    assert config["train"]["time_budget"] == "85k samples" and config["train"]["max_steps"] is None
    assert config["model"]["decoder"]["fixed_mode"] == "lane"  # the converged recipe's model under the variant
    assert study.train_config(study.PLAN, study.Job("6s", "grt_l", 0))["data"]["train"].endswith("grtL/train")


def test_bad_plans_are_refused(tmp_path: Path) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump({"tables": [{"key": "t", "corpus": "x", "rows": [["a", "no_such"]]}],
                                   "corpora": {"x": "c.yaml"}}))  # fmt: skip
    with pytest.raises(ValueError, match="unknown variant 'no_such'"):
        study.load_plan(bad)
    bad.write_text(yaml.safe_dump({"tables": []}))
    claims = [{"table": "t", "order": ["vanilla"]}]
    bad.write_text(yaml.safe_dump({"tables": [{"key": "t", "corpus": "x", "rows": [["a", "full"]]}],
                                   "corpora": {"x": "c.yaml"}, "claims": claims}))  # fmt: skip
    with pytest.raises(ValueError, match="names rows its table 't' lacks"):
        study.load_plan(bad)
    bad.write_text(yaml.safe_dump({"tables": []}))
    with pytest.raises(ValueError, match="missing key 'corpora'"):
        study.load_plan(bad)
    assert study.main(["--plan", str(bad), "--status"]) == 2


def test_next_run_choice_locks_and_resume(tmp_path: Path) -> None:
    plan = study.load_plan(tiny_plan(tmp_path))
    order = study.jobs(plan)
    assert [j.name for j in order] == [
        "tiny/vanilla-seed0", "tiny/full-seed0", "tiny/vanilla-seed1", "tiny/full-seed1",
        "tiny/unimamba-seed0", "tiny/unimamba-seed1",
    ]  # fmt: skip
    assert study.next_jobs(plan, 2) == order[:2]
    land(plan, order[0], 2.0)
    assert study.next_jobs(plan, 1) == [order[1]]
    # a run that was started and stopped (its last.pt there) comes first, to be resumed
    started = study.run_dir(plan, order[4])
    started.mkdir(parents=True)
    (started / "last.pt").write_bytes(b"")
    assert study.next_jobs(plan, 2) == [order[4], order[1]]
    # a live holder keeps its run; a dead one's lock is taken over
    assert study.acquire(plan, order[1])
    assert not study.acquire(plan, order[1]) and study.held(plan, order[1])
    assert study.status(plan)["running"] == [order[1]]
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    study.release(plan, order[1])
    assert study.acquire(plan, order[1], pid=int(dead.stdout))
    assert not study.held(plan, order[1]) and study.acquire(plan, order[1])
    state = study.status(plan)
    assert state["landed"] == [order[0]] and state["started"] == [order[4]] and state["running"] == [order[1]]
    assert len(state["missing"]) == 3


def test_next_keeps_to_the_named_tables_and_to_built_corpora(tmp_path: Path, capsys) -> None:
    plan = study.load_plan(tiny_plan(tmp_path))
    job = study.Job
    t7 = [job("tiny", "full", 0), job("tiny", "full", 1), job("tiny", "unimamba", 0), job("tiny", "unimamba", 1)]
    assert sorted(study.table_jobs(plan, ["t7"])) == sorted(t7)  # the shared full runs belong to both tables
    assert study.table_jobs(plan) == study.jobs(plan)
    land(plan, job("tiny", "full", 0), 1.0)
    assert study.next_jobs(plan, 9, ["t7"]) == [job("tiny", "full", 1), job("tiny", "unimamba", 0),
                                                job("tiny", "unimamba", 1)]  # fmt: skip
    with pytest.raises(ValueError, match="no table 'table9'; its tables are \\['t4', 't7'\\]"):
        study.table_jobs(plan, ["table9"])
    assert study.main(["--plan", str(tmp_path / "plan.yaml"), "--status", "--table", "table9"]) == 2
    assert study.main(["--plan", str(tmp_path / "plan.yaml"), "--status", "--table", "t7"]) == 0
    out = capsys.readouterr().out
    assert "landed (1): tiny/full-seed0" in out and "tiny/vanilla" not in out
    # nothing built: every run waits; a split whose index says incomplete (a build cut off) waits too
    assert "corpus/train is not completely built" in study.unbuilt(plan, job("tiny", "full", 1))
    recipe = study._recipe(plan, "tiny")
    for split in study.SPLITS:
        folder = study.split_dir(recipe, split)
        folder.mkdir(parents=True)
        (folder / "index.json").write_text(json.dumps({"complete": split != "val"}))
    assert "corpus/val is not completely built" in study.unbuilt(plan, job("tiny", "full", 1))
    (study.split_dir(recipe, "val") / "index.json").write_text(json.dumps({"complete": True}))
    assert study.unbuilt(plan, job("tiny", "full", 1)) is None
    # run_next says why it leaves a run and starts none when none is ready
    (study.split_dir(recipe, "val") / "index.json").write_text("{")
    assert study.run_next(plan, count=1, parallel=1, commit=False, tables=["t7"]) == []
    out = capsys.readouterr().out
    assert out.count("leaving tiny/") == 3 and "val is not completely built" in out


def test_tables_and_claims_from_the_ledger(tmp_path: Path) -> None:
    plan = study.load_plan(tiny_plan(tmp_path, seeds=(0, 1, 2)))
    job = study.Job
    for seed, (vanilla, full) in enumerate([(2.0, 1.0), (2.2, 1.1), (2.1, 0.9)]):
        land(plan, job("tiny", "vanilla", seed), vanilla)
        land(plan, job("tiny", "full", seed), full)
    land(plan, job("tiny", "unimamba", 0), 1.0)
    text = study.tables_markdown(plan, study.landed(plan))
    assert "| Vanilla (`vanilla`) | 2.100 ± 0.100 |" in text
    assert "| QIRL (`full`) | 1.000 ± 0.100 |" in text
    assert "| uni (`unimamba`) | 1.000 (1 of 3 seeds) |" in text
    assert "Landed: 7 of 9" in text
    assert "| t4 | QIRL < Vanilla | held | brier-minFDE_6: full 1.000 ± 0.100 (3) < vanilla 2.100 ± 0.100 (3) |" in text
    claim = study.Claim("t4", "QIRL < Vanilla", ("full", "vanilla"))
    assert study.check_claim(plan, claim, study.landed(plan))[0] == "held"
    assert study.check_claim(plan, study.Claim("t4", "x", ("vanilla", "full")), study.landed(plan))[0] == "reversed"
    assert study.check_claim(plan, study.Claim("t7", "x", ("full", "unimamba")), study.landed(plan))[0] == (
        "not enough seeds"
    )
    land(plan, job("tiny", "unimamba", 1), 1.1)
    land(plan, job("tiny", "unimamba", 2), 0.95)
    assert study.check_claim(plan, study.Claim("t7", "x", ("full", "unimamba")), study.landed(plan))[0] == (
        "within the seed spread"
    )
    (plan.runs / "tiny" / "unimamba" / "seed1").mkdir(parents=True)  # a run folder alone is not a result
    results = tmp_path / "RESULTS.md"
    results.write_text("# Results\n\nbefore\n")
    study.write_tables(plan, results)
    once = results.read_text()
    study.write_tables(plan, results)
    assert results.read_text() == once  # regenerated in place, not appended again
    assert once.startswith("# Results\n\nbefore\n") and once.count(study.BEGIN) == 1
    results.write_text(once + "\nafter\n")
    (study.result_path(plan, job("tiny", "vanilla", 2))).unlink()
    study.write_tables(plan, results)
    again = results.read_text()
    assert "(2 of 3 seeds)" in again and again.endswith("\nafter\n")


def test_next_trains_scores_and_writes_the_ledger(tmp_path: Path) -> None:
    """For real: build the tiny corpus, run one job through ``--next`` (a child process), read its record."""
    path = tiny_plan(tmp_path, seeds=(0,))
    assert study.main(["--plan", str(path), "--build", "--workers", "1"]) == 0
    assert study.main(["--plan", str(path), "--next", "--no-commit", "--test-limit", "4"]) == 0
    plan = study.load_plan(path)
    first = study.jobs(plan)[0]
    data = json.loads(study.result_path(plan, first).read_text())
    assert data["variant"] == "vanilla" and data["seed"] == 0 and data["samples_seen"] == 8 and data["steps"] == 2
    assert data["test"]["all"]["count"] == 2 and data["machine"] and data["budget"] == "8 samples"
    assert isinstance(data["val_curve"], list)
    test_split = study.split_dir(study._recipe(plan, "tiny"), "test")
    assert data["test_digest"] == ShardDataset(test_split).content_digest()
    head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=study.ROOT, capture_output=True, text=True)
    assert data["commit"] == (head.stdout.strip() or None) and isinstance(data["dirty"], bool)
    assert (plan.ledger / "tiny" / "baselines.json").is_file()
    assert not (study.run_dir(plan, first) / "LOCK").exists()
    assert study.next_jobs(plan, 1) == [study.jobs(plan)[1]]
    text = study.write_tables(plan, tmp_path / "R.md")
    assert "| Vanilla (`vanilla`) | " in text and "| QIRL (`full`) | missing |" in text
    assert "| constant velocity | " in text  # the corpus's baselines beside the rows


def test_validation_curves_read_rendered_and_backfilled(tmp_path: Path) -> None:
    plan = study.load_plan(tiny_plan(tmp_path, seeds=(0, 1)))
    job = study.Job
    header = "step,epoch,brier-minFDE_6,minFDE_6\n"
    for seed, rows in enumerate([["1,0,2.0,1.5", "2,0,1.5,1.2", "2,0,1.4,1.1"], ["1,0,2.2,1.6", "2,0,1.6,1.3"]]):
        land(plan, job("tiny", "full", seed), 1.0 + seed)
        folder = study.run_dir(plan, job("tiny", "full", seed))
        folder.mkdir(parents=True)
        (folder / "val_log.csv").write_text(header + "\n".join(rows) + "\n")
    land(plan, job("tiny", "vanilla", 0), 2.0)  # no run folder: nothing to backfill
    # batch 4 in the tiny plan; a step validated twice (a resumed run) keeps its last line
    assert study.val_curve(study.run_dir(plan, job("tiny", "full", 0)), 4) == [[4, 2.0], [8, 1.4]]
    assert study.val_curve(tmp_path / "nowhere", 4) == []
    assert study.backfill_curves(plan) == [job("tiny", "full", 0), job("tiny", "full", 1)]
    assert study.backfill_curves(plan) == []  # done once
    records = study.landed(plan)
    assert records[job("tiny", "full", 1)]["val_curve"] == [[4, 2.2], [8, 1.6]]
    assert records[job("tiny", "full", 1)]["test"]["all"]["brier-minFDE_6"] == 2.0  # the rest of the record kept
    text = study.tables_markdown(plan, records)
    assert "### Validation during training" in text
    assert "| row | 4 | 8 |" in text  # samples seen (in thousands from 1k on)
    assert "| QIRL (`full`), 2 seed(s) | 2.100 | 1.500 |" in text
    assert "Vanilla (`vanilla`), " not in text  # a row without curves is left out


def test_a_table_read_on_two_builds_of_its_test_split_says_so(tmp_path: Path) -> None:
    plan = study.load_plan(tiny_plan(tmp_path, seeds=(0, 1)))
    job = study.Job
    for seed in (0, 1):
        land(plan, job("tiny", "vanilla", seed), 2.0)
        land(plan, job("tiny", "full", seed), 1.0)
    text = study.tables_markdown(plan, study.landed(plan))
    assert "builds of this test split" not in text  # records without a digest, of one sample count: one build
    path = study.result_path(plan, job("tiny", "full", 1))
    data = json.loads(path.read_text())
    path.write_text(json.dumps({**data, "test_samples": 9, "test_digest": "ab" * 32}))
    text = study.tables_markdown(plan, study.landed(plan))
    assert (
        "Runs scored on 2 builds of this test split: 10 samples (digest not recorded): vanilla s0, vanilla s1, "
        "full s0; 9 samples (digest abababababab): full s1." in text
    )
    assert text.count("builds of this test split") == 2  # t4 and t7, the tables with the full model's runs


def test_groups_show_every_row_in_every_scenario_group(tmp_path: Path, capsys) -> None:
    plan = study.load_plan(tiny_plan(tmp_path, seeds=(0, 1)))
    job = study.Job
    for seed, (vanilla, turn) in enumerate([(2.0, 3.0), (2.2, 3.4)]):
        rec = record(job("tiny", "vanilla", seed), vanilla)
        rec["test"]["turn"] = {"brier-minFDE_6": turn, "brier_6": 0.7, "count": 4}
        path = study.result_path(plan, job("tiny", "vanilla", seed))
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(rec))
    land(plan, job("tiny", "full", 0), 1.0)  # scored without the group, one seed
    table = plan.tables[0]
    text = study.groups_markdown(plan, study.landed(plan), table, "brier-minFDE_6")
    assert "| group | Vanilla (`vanilla`) | QIRL (`full`) | samples |" in text
    assert "| all | 2.100 ± 0.141 | 1.000 (1) | 10 |" in text
    assert "| turn | 3.200 ± 0.283 | - | 4 |" in text
    assert "| turn | 0.700 ± 0.000 | - | 4 |" in study.groups_markdown(plan, study.landed(plan), table, "brier_6")
    assert study.main(["--plan", str(plan.source), "--groups", "--table", "t7"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("Direction (corpus `tiny`)") and "Reasoning" not in out
    assert "| all | - | 1.000 (1) | 10 |" in out
