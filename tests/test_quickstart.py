import json

import pytest

from fim_predictor.quickstart import main as quickstart

TINY = [
    "data.highway.train_scenes=12",
    "data.highway.val_scenes=6",
    "data.highway.env_ids=[merge-v0]",
    "train.epochs=1",
    "train.batch_size=4",
    "model.hidden_size=16",
    "model.decoder.mamba_layers=1",
    "log.progress=false",
    "log.tensorboard=false",
]


@pytest.fixture(autouse=True)
def _mpl(tmp_path, monkeypatch):
    monkeypatch.setenv("MPLCONFIGDIR", str(tmp_path / "mpl"))


def test_quickstart_trains_evaluates_and_draws(tmp_path, capsys):
    out = tmp_path / "qs"
    assert quickstart(["--out", str(out), "--pictures", "1", "--set", *TINY]) == 0
    printed = capsys.readouterr().out
    assert (
        "| FiM |" in printed and "| constant velocity |" in printed and "constant velocity on brier-minFDE_6" in printed
    )
    report = json.loads((out / "eval.json").read_text())
    assert report["samples"] > 0 and set(report["rows"]) == {"FiM", "constant velocity"}
    pictures = list((out / "pictures").glob("*.png"))
    assert len(pictures) == 1 and pictures[0].read_bytes()[:4] == b"\x89PNG"
    # a second call resumes the finished run instead of training again
    assert quickstart(["--out", str(out), "--pictures", "0", "--set", *TINY]) == 0


def test_quickstart_bad_override(tmp_path, capsys):
    assert quickstart(["--out", str(tmp_path / "x"), "--set", "train.no_such_key=1"]) == 1
    assert "no_such_key" in capsys.readouterr().err


@pytest.mark.slow
def test_quickstart_default_beats_constant_velocity(tmp_path):
    """The README's main job as written (10 minutes and more on 2 cores): FiM within 0.8x constant velocity."""
    out = tmp_path / "qs"
    assert quickstart(["--out", str(out), "--pictures", "0", "--set", "log.progress=false"]) == 0
    rows = json.loads((out / "eval.json").read_text())["rows"]
    fim = rows["FiM"]["argoverse"]["brier-minFDE_6"]
    assert fim < 0.8 * rows["constant velocity"]["argoverse"]["brier-minFDE_6"]


@pytest.mark.parametrize("fault", ["eval_json_is_dir", "disk_full"])
def test_quickstart_unwritable_eval_json_is_a_clean_error(tmp_path, capsys, monkeypatch, fault):
    """Training, calibrating, loading and evaluating are stubbed: only the writing of ``eval.json`` is under test."""
    import errno
    import os
    from types import SimpleNamespace

    import fim_predictor.evaluate
    import fim_predictor.inference
    import fim_predictor.temperature
    import fim_predictor.training

    trained = []
    monkeypatch.setattr(fim_predictor.training, "train", lambda config, resume: trained.append(1))
    fit = fim_predictor.temperature.TemperatureFit(temperature=1.0, objective="brier", before=0.5, after=0.5, samples=1)
    monkeypatch.setattr(fim_predictor.temperature, "calibrate_checkpoint", lambda path, data: fit)
    monkeypatch.setattr(fim_predictor.inference, "load_predictor", lambda path: (SimpleNamespace(), path))
    monkeypatch.setattr(fim_predictor.evaluate, "open_split", lambda data, split: [])
    monkeypatch.setattr(fim_predictor.evaluate, "evaluate_model", lambda *a, **k: ({"samples": 1}, None))
    out = tmp_path / "qs"
    if fault == "eval_json_is_dir":
        (out / "eval.json").mkdir(parents=True)
        want = f"{out / 'eval.json'} is a directory"
    else:

        def full(fd):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

        monkeypatch.setattr(os, "fsync", full)
        want = f"could not write {out / 'eval.json'} ({os.strerror(errno.ENOSPC)})"
    assert quickstart(["--out", str(out), "--pictures", "0", "--set", *TINY]) == 1
    err = capsys.readouterr().err
    assert err.startswith("fim quickstart: error:") and want in err and "Traceback" not in err
    assert trained == ([] if fault == "eval_json_is_dir" else [1])  # a directory is found before training
    assert not list(out.glob(".*.tmp")) and not (out / "eval.json").is_file()
