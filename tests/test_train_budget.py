"""Training budgets (train.time_budget): parsing, planning, the schedule spread over the budget, exact resume."""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from test_model_support import one_torch_thread  # noqa: F401 (autouse fixture)
from test_train_config import REPO, tiny_yaml
from test_train_run import build_tiny_cache

from fim_predictor.checkpoint import load_checkpoint
from fim_predictor.training import ConfigError, load_config, train
from fim_predictor.training.budget import calibration_steps, format_duration, parse_budget, plan_steps
from fim_predictor.training.logs import read_csv
from fim_predictor.training.schedule import lr_factor
from fim_predictor.training.trainer import LOSS_TERMS

ENV = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


@pytest.mark.parametrize(
    ("text", "seconds", "samples"),
    [
        ("2h", 7200.0, None),
        ("90m", 5400.0, None),
        ("45min", 2700.0, None),
        ("1h30m", 5400.0, None),
        ("3600s", 3600.0, None),
        ("1.5 hours", 5400.0, None),
        (120, 120.0, None),
        ("850k samples", None, 850_000),
        ("1.2M samples", None, 1_200_000),
        ("200000 samples", None, 200_000),
        ("1 sample", None, 1),
    ],
)
def test_parse_budget(text, seconds, samples) -> None:
    budget = parse_budget(text)
    assert budget.seconds == seconds and budget.samples == samples


@pytest.mark.parametrize("text", ["", "soon", "2 parsecs", "-1h", "0s", "0 samples", "2h then stop", True, -5])
def test_parse_budget_rejects_what_it_cannot_read(text) -> None:
    with pytest.raises(ValueError, match="time_budget"):
        parse_budget(text)


def test_bad_budget_in_a_config_is_a_config_error(tmp_path) -> None:
    yaml = tiny_yaml(tmp_path / "c.yaml", tmp_path / "run", tmp_path / "cache")
    with pytest.raises(ConfigError, match="neither a duration"):
        load_config(yaml, ["train.time_budget=soon"])
    with pytest.raises(ConfigError, match="not both"):
        load_config(yaml, ["train.time_budget=1h", "train.max_steps=10"])


def test_sample_budget_steps_round_up() -> None:
    assert parse_budget("100 samples").steps_for_samples(16) == 7
    assert parse_budget("96 samples").steps_for_samples(16) == 6


def test_plan_steps_fills_the_budget_with_steps_and_validations() -> None:
    # 1000 s left, 1 s a step, 10 s a validation every 100 steps: n steps cost n * 1.1 s plus the final validation
    total = plan_steps(
        budget_seconds=1000.0,
        elapsed_seconds=0.0,
        steps_done=10,
        seconds_per_step=1.0,
        seconds_per_validation=10.0,
        steps_per_epoch=100,
        eval_every=None,
    )
    more = total - 10
    assert more == int((1000 - 10) // 1.1)
    assert more * 1.0 + (more / 100 + 1) * 10.0 <= 1000.0 + 1e-9
    spent = plan_steps(
        budget_seconds=10.0,
        elapsed_seconds=50.0,
        steps_done=10,
        seconds_per_step=1.0,
        seconds_per_validation=1.0,
        steps_per_epoch=5,
        eval_every=None,
    )
    assert spent == 11  # an overspent budget still ends with one more step (and its validation)
    assert calibration_steps(20) == 20 and calibration_steps(0) == 5 and calibration_steps(500) == 50


def test_format_duration() -> None:
    assert format_duration(3725) == "1h02m"
    assert format_duration(125) == "2m05s"
    assert format_duration(9.2) == "9s"
    assert format_duration(-3) == "0s"


@pytest.fixture(scope="module")
def cache(tmp_path_factory) -> Path:
    return build_tiny_cache(tmp_path_factory.mktemp("hw_budget"))


def _lrs(rows: list[dict[str, str]]) -> list[float]:
    return [float(r["lr"]) for r in rows]


def test_sample_budget_spreads_the_schedule_over_the_budget(tmp_path, cache) -> None:
    yaml = tiny_yaml(tmp_path / "c.yaml", tmp_path / "run", cache)
    config = load_config(yaml, ["train.time_budget=30 samples", "train.epochs=1", "optim.warmup_steps=2"])
    result = train(config)
    assert result.step == result.planned_steps == 8  # ceil(30 / 4), more than the one epoch of 6 steps
    assert result.time_budget == "30 samples"
    rows = read_csv(tmp_path / "run" / "train_log.csv")
    factor = lr_factor(config["optim"], total_steps=8, steps_per_epoch=6)
    want = [config["optim"]["lr"] * factor(s) for s in range(8)]
    assert _lrs(rows) == pytest.approx(want, rel=1e-9)
    assert want[-1] < 0.1 * config["optim"]["lr"]  # the cosine has reached its floor by the last planned step


def test_time_budget_plans_once_and_resumes_on_the_same_schedule(tmp_path, cache) -> None:
    """A time budget is planned into P steps after calibration; killed and resumed, the run keeps P and ends where
    a run given P steps from the start (a sample budget of P batches) ends, loss for loss."""
    sets = ["--set", "train.time_budget=12s", "optim.warmup_steps=6", "train.checkpoint_every=1"]
    run = tmp_path / "killed"
    cfg = tiny_yaml(tmp_path / "killed.yaml", run, cache)
    args = [sys.executable, "-m", "fim_predictor.train", "--config", str(cfg), *sets]
    proc = subprocess.Popen(args, env=ENV, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    planned = None
    try:
        deadline = time.monotonic() + 240
        while proc.poll() is None and time.monotonic() < deadline:
            if (run / "last.pt").exists():
                data = load_checkpoint(run / "last.pt").data_state or {}
                if data.get("planned_steps") and load_checkpoint(run / "last.pt").step >= 8:
                    planned = int(data["planned_steps"])
                    break
            time.sleep(0.05)
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait(timeout=60)
    assert planned is not None, f"the run never planned before it ended: {proc.stderr.read()[-2000:]}"
    k = load_checkpoint(run / "last.pt").step
    assert calibration_steps(6) <= k < planned
    resumed = subprocess.run([*args, "--resume", "auto"], env=ENV, cwd=REPO, capture_output=True, text=True)
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    assert "elapsed, about" in resumed.stderr and "left" in resumed.stderr
    rows = read_csv(run / "train_log.csv")
    assert [int(r["step"]) for r in rows] == list(range(1, planned + 1))

    full = tmp_path / "full"
    samples = f"train.time_budget={planned * 4} samples"  # batch 4: the same P steps, fixed from the start
    fixed = tiny_yaml(tmp_path / "full.yaml", full, cache)
    done = subprocess.run(
        [sys.executable, "-m", "fim_predictor.train", "--config", str(fixed), "--set", samples, "optim.warmup_steps=6"],
        env=ENV,
        cwd=REPO,
        capture_output=True,
        text=True,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    reference = read_csv(full / "train_log.csv")
    assert len(reference) == planned
    for got, want in zip(rows, reference, strict=True):
        for term in (*LOSS_TERMS, "lr"):
            assert float(got[term]) == pytest.approx(float(want[term]), rel=1e-6, abs=1e-6), (got["step"], term)
    assert math.isclose(float(rows[-1]["lr"]), float(reference[-1]["lr"]), rel_tol=1e-9)
