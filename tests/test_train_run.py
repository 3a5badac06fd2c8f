"""Training runs at tiny scale: files and logs, exact resume after kill -9, DDP on 2 CPU processes, faults."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from test_model_support import one_torch_thread  # noqa: F401 (autouse fixture)
from test_train_config import REPO, tiny_yaml

from fim_predictor.checkpoint import CheckpointError, load_checkpoint, load_model
from fim_predictor.data.dataset import ShardDataset
from fim_predictor.model.fim import FiMModel
from fim_predictor.training import ConfigError, EmptySplitError, NonFiniteLossError, load_config, train
from fim_predictor.training.logs import read_csv
from fim_predictor.training.trainer import LOSS_TERMS

ENV = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def build_tiny_cache(root: Path) -> Path:
    """The tiny config's highway-env cache (24 train / 8 val scenes) built under ``root`` by a one-step run."""
    cfg = load_config(tiny_yaml(root / "c.yaml", root / "run0", root / "cache"), ["train.max_steps=1"])
    train(cfg)
    return root / "cache"


@pytest.fixture(scope="module")
def cache(tmp_path_factory) -> Path:
    """A highway-env cache built once for every run of this module."""
    return build_tiny_cache(tmp_path_factory.mktemp("hw"))


def _config(tmp_path: Path, cache: Path, *sets: str, name: str = "run", **train_keys: object) -> dict:
    return load_config(tiny_yaml(tmp_path / f"{name}.yaml", tmp_path / name, cache, **train_keys), list(sets))


def _cli(args: list[str], **kw) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "fim_predictor.train", *args], capture_output=True, text=True, env=ENV, cwd=REPO, **kw
    )


def test_run_writes_checkpoints_and_logs(tmp_path, cache) -> None:
    cfg = _config(tmp_path, cache, "log.tensorboard=true")
    result = train(cfg)
    out = tmp_path / "run"
    assert result.step == 12 and result.epoch == 2 and result.train_samples == 24 and result.val_samples == 8
    assert {"last.pt", "best.pt", "config.yaml", "summary.json", "train_log.csv", "val_log.csv"} <= {
        p.name for p in out.iterdir()
    }
    assert any((out / "tensorboard").iterdir())
    rows = read_csv(out / "train_log.csv")
    assert [int(r["step"]) for r in rows] == list(range(1, 13))
    assert all(float(r[k]) == float(r[k]) for r in rows for k in LOSS_TERMS)
    val = read_csv(out / "val_log.csv")
    assert [int(r["step"]) for r in val] == [6, 12]  # each epoch
    assert {"minADE_3", "brier-minFDE_3", "MR_3", "cv/brier-minFDE_3"} <= set(val[0])
    assert float(val[0]["count"]) == 8
    last = load_checkpoint(out / "last.pt")
    assert last.step == 12 and last.data_state["epoch"] == 2 and last.data_state["batch"] == 0
    assert last.train_config == cfg and last.metrics["brier-minFDE_3"] == pytest.approx(
        result.metrics["brier-minFDE_3"]
    )
    best = load_checkpoint(out / "best.pt")
    assert best.metrics["brier-minFDE_3"] == pytest.approx(result.best)
    model = load_model(out / "best.pt")
    assert isinstance(model, FiMModel) and not model.training
    assert json.loads((out / "summary.json").read_text())["step"] == 12


def test_resume_after_kill_9_matches_uninterrupted_run(tmp_path, cache) -> None:
    steps = "train.epochs=3"  # 18 steps, a checkpoint every 2
    full = tmp_path / "full"
    cfg_full = tiny_yaml(tmp_path / "full.yaml", full, cache)
    assert _cli(["--config", str(cfg_full), "--set", steps], timeout=300).returncode == 0
    reference = read_csv(full / "train_log.csv")
    assert len(reference) == 18

    run = tmp_path / "killed"
    cfg_run = tiny_yaml(tmp_path / "killed.yaml", run, cache)
    args = [sys.executable, "-m", "fim_predictor.train", "--config", str(cfg_run), "--set", steps]
    proc = subprocess.Popen(args, env=ENV, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 240
        while not (run / "last.pt").exists() and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.01)
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait(timeout=60)
    assert proc.returncode == -signal.SIGKILL
    k = load_checkpoint(run / "last.pt").step
    assert 2 <= k < 18, k
    resumed = _cli(["--config", str(cfg_run), "--set", steps, "--resume", "auto"], timeout=300)
    assert resumed.returncode == 0, resumed.stderr
    rows = read_csv(run / "train_log.csv")
    assert [int(r["step"]) for r in rows] == list(range(1, 19))  # rows past the checkpoint were rewritten once
    for got, want in zip(rows, reference, strict=True):
        if int(got["step"]) > k:
            for term in (*LOSS_TERMS, "lr", "grad_norm"):
                assert float(got[term]) == pytest.approx(float(want[term]), rel=1e-6, abs=1e-6), (got["step"], term)
    a, b = load_checkpoint(run / "last.pt"), load_checkpoint(full / "last.pt")
    assert all(torch.allclose(a.model_state[n], b.model_state[n], atol=1e-6) for n in a.model_state)


def test_ddp_two_cpu_processes_keep_parameters_identical(tmp_path, cache) -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    cfg = tiny_yaml(tmp_path / "ddp.yaml", tmp_path / "ddp", cache, max_steps=4)
    script = tmp_path / "ddp_train.py"
    script.write_text(
        "import os, sys\n"
        "from fim_predictor.training import load_config, train\n"
        "result = train(load_config(sys.argv[1]))\n"
        "rank = os.environ['RANK']\n"
        f"open(os.path.join({str(tmp_path)!r}, f'hash{{rank}}.txt'), 'w').write(result.param_hash + ' ' + "
        "repr(result.metrics['count']))\n"
    )
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_port", str(port)]
    run = subprocess.run([*cmd, str(script), str(cfg)], capture_output=True, text=True, env=ENV, cwd=REPO, timeout=300)
    assert run.returncode == 0, run.stderr[-3000:]
    h0, h1 = ((tmp_path / f"hash{r}.txt").read_text().split() for r in (0, 1))
    assert h0[0] == h1[0]
    assert float(h0[1]) == float(h1[1]) == 8.0  # validation metrics reduced over both ranks' 4 + 4 samples
    assert load_checkpoint(tmp_path / "ddp" / "last.pt").step == 4
    start = FiMModel(load_checkpoint(tmp_path / "ddp" / "last.pt").config)
    assert start is not None


def test_resume_with_another_model_config_names_fields(tmp_path, cache) -> None:
    train(_config(tmp_path, cache, "train.max_steps=2"))
    cfg = _config(tmp_path, cache, "train.max_steps=4", "model.hidden_size=64")
    with pytest.raises(CheckpointError, match="hidden_size"):
        train(cfg, resume="auto")
    with pytest.raises(CheckpointError, match="does not exist"):
        train(cfg, resume=str(tmp_path / "missing.pt"))


def test_resume_from_corrupt_checkpoint_is_an_error(tmp_path, cache) -> None:
    train(_config(tmp_path, cache, "train.max_steps=2"))
    last = tmp_path / "run" / "last.pt"
    last.write_bytes(last.read_bytes()[:-10])
    result = _cli(["--config", str(tmp_path / "run.yaml"), "--resume", "auto"], timeout=300)
    assert result.returncode == 2 and "corrupt or truncated" in result.stderr


def test_empty_splits_are_named(tmp_path, cache) -> None:
    with pytest.raises(EmptySplitError, match="'val'"):
        train(_config(tmp_path, cache, "data.highway.val_scenes=0"))
    empty = tmp_path / "empty"
    empty.mkdir()
    index = json.loads((cache / "val" / "index.json").read_text()) | {"shards": [], "samples": 0}
    (empty / "index.json").write_text(json.dumps(index))
    cfg = _config(tmp_path, cache, "data.source=shards", f"data.train={empty}", f"data.val={cache / 'val'}")
    with pytest.raises(EmptySplitError, match=r"data split 'train' \(.*empty\) is empty"):
        train(cfg)


def test_train_reads_a_list_of_shard_folders(tmp_path, cache) -> None:
    folders = json.dumps([str(cache / "train"), str(cache / "val")])
    cfg = _config(tmp_path, cache, "data.source=shards", f"data.train={folders}", f"data.val={cache / 'val'}")
    cfg["train"]["max_steps"] = 2
    result = train(cfg)
    one = len(ShardDataset(cache / "train")) + len(ShardDataset(cache / "val"))
    assert result.train_samples == one, "the folders' samples, concatenated"
    with pytest.raises(ConfigError, match="needs data.train"):
        _config(tmp_path, cache, "data.source=shards", "data.train=[]", f"data.val={cache / 'val'}")
    with pytest.raises(ConfigError, match="a folder or a list of folders"):
        _config(tmp_path, cache, "data.source=shards", "data.train=[1]", f"data.val={cache / 'val'}")
    other = tmp_path / "other"
    (other / "shards").mkdir(parents=True)
    index = json.loads((cache / "val" / "index.json").read_text())
    index["sample_config"]["lane_radius"] = float(index["sample_config"]["lane_radius"]) + 1.0
    (other / "index.json").write_text(json.dumps(index))
    for shard in (cache / "val" / "shards").iterdir():
        (other / "shards" / shard.name).symlink_to(shard)
    folders = json.dumps([str(cache / "train"), str(other)])
    cfg = _config(tmp_path, cache, "data.source=shards", f"data.train={folders}", f"data.val={cache / 'val'}", name="b")
    with pytest.raises(ValueError, match=r"other\): built with other sample settings"):
        train(cfg)


def test_shards_for_another_model_are_rejected(tmp_path, cache) -> None:
    cfg = _config(
        tmp_path,
        cache,
        "data.source=shards",
        f"data.train={cache / 'train'}",
        f"data.val={cache / 'val'}",
        "model.future_steps=9",
    )
    with pytest.raises(ValueError, match=r"'train'.*does not match the model config: future_steps: expected 9, got 8"):
        train(cfg)


def _nan_at(monkeypatch, steps: set[int]) -> None:
    original = FiMModel.loss
    calls = {"n": 0}

    def loss(self, batch, out):
        result = original(self, batch, out)
        calls["n"] += 1
        if calls["n"] in steps:
            result.total = result.total * float("nan")
        return result

    monkeypatch.setattr(FiMModel, "loss", loss)


def test_nan_loss_stops_with_a_clear_error(tmp_path, cache, monkeypatch) -> None:
    _nan_at(monkeypatch, {3})
    with pytest.raises(NonFiniteLossError, match=r"step 2: loss is not finite.*nan_policy=skip"):
        train(_config(tmp_path, cache, "train.max_steps=5"))
    assert load_checkpoint(tmp_path / "run" / "last.pt").step == 2  # the checkpoint before the NaN is kept


def test_nan_loss_skip_policy_counts(tmp_path, cache, monkeypatch) -> None:
    _nan_at(monkeypatch, {2, 4})
    result = train(_config(tmp_path, cache, "train.max_steps=6", "train.nan_policy=skip"))
    assert result.skipped == 2 and result.step == 6
    rows = read_csv(tmp_path / "run" / "train_log.csv")
    assert [r["skipped"] for r in rows] == ["0", "1", "1", "2", "2", "2"] and rows[1]["grad_norm"] == ""
    _nan_at(monkeypatch, set(range(1, 100)))
    with pytest.raises(NonFiniteLossError, match="max_skipped"):
        train(_config(tmp_path, cache, "train.max_steps=6", "train.nan_policy=skip", "train.max_skipped=1", name="b"))


def test_existing_run_folder_needs_resume_or_overwrite(tmp_path, cache, capsys) -> None:
    from fim_predictor.train import main as train_main

    cfg = str(tiny_yaml(tmp_path / "r.yaml", tmp_path / "run", cache, max_steps=2))
    assert train_main(["--config", cfg]) == 0
    log = (tmp_path / "run" / "train_log.csv").read_text()
    capsys.readouterr()
    assert train_main(["--config", cfg]) == 2  # a rerun of the same command must not wipe the logs
    err = capsys.readouterr().err
    assert "already holds a run" in err and "--resume auto" in err and "--overwrite" in err
    assert (tmp_path / "run" / "train_log.csv").read_text() == log
    assert train_main(["--config", cfg, "--resume", "auto"]) == 0
    assert (tmp_path / "run" / "train_log.csv").read_text() == log  # the finished run, continued: nothing to add
    assert train_main(["--config", cfg, "--set", "train.max_steps=1", "--overwrite"]) == 0
    assert [r["step"] for r in read_csv(tmp_path / "run" / "train_log.csv")] == ["1"]
    assert load_checkpoint(tmp_path / "run" / "last.pt").step == 1
    with pytest.raises(SystemExit):
        train_main(["--config", cfg, "--resume", "auto", "--overwrite"])
    (tmp_path / "file").write_text("x")
    capsys.readouterr()
    assert train_main(["--config", cfg, "--out", str(tmp_path / "file")]) == 2
    assert "is a file" in capsys.readouterr().err


def test_optimizer_is_fused_where_torch_has_the_kernel_and_matches_foreach() -> None:
    from fim_predictor.training.trainer import _optimizer

    optim = {"lr": 1e-2, "betas": [0.9, 0.999], "weight_decay": 0.01}
    torch.manual_seed(0)
    a, b = torch.nn.Linear(4, 3), torch.nn.Linear(4, 3)
    b.load_state_dict(a.state_dict())
    fused = _optimizer(a, optim)
    assert fused.defaults["fused"] is True and [g["weight_decay"] for g in fused.param_groups] == [0.01, 0.0]
    reference = torch.optim.AdamW(
        [{"params": [b.weight], "weight_decay": 0.01}, {"params": [b.bias], "weight_decay": 0.0}],
        lr=1e-2,
        betas=(0.9, 0.999),
        foreach=True,
    )
    x = torch.randn(8, 4, generator=torch.Generator().manual_seed(1))
    for _ in range(5):
        for model, opt in ((a, fused), (b, reference)):
            opt.zero_grad()
            model(x).square().sum().backward()
            opt.step()
    torch.testing.assert_close(a.weight, b.weight, rtol=1e-5, atol=1e-6)  # the same update, other rounding
    torch.testing.assert_close(a.bias, b.bias, rtol=1e-5, atol=1e-6)
