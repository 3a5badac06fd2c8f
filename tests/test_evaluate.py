import errno
import json
import os

import numpy as np
import pytest
import torch
from test_model_support import one_torch_thread, tiny_config  # noqa: F401 - autouse fixture

from fim_predictor import checkpoint as ckpt_module
from fim_predictor.checkpoint import Checkpoint, save_checkpoint
from fim_predictor.cli import main as fim_main
from fim_predictor.data.builder import build_dataset
from fim_predictor.data.sources import SourceOptions
from fim_predictor.evaluate import BASELINE_ROW, MODEL_ROW, evaluate_model, main, open_split
from fim_predictor.model import FiMModel
from fim_predictor.submissions import read_av2_submission, read_nuscenes_submission


def nus_config(**changes):
    return tiny_config(data_preset="nuscenes", history_steps=5, future_steps=12, **changes)


def write_checkpoint(path, config):
    torch.manual_seed(0)
    return save_checkpoint(path, Checkpoint(config=config, model_state=FiMModel(config).state_dict()))


@pytest.fixture(scope="module")
def setup(tmp_path_factory, shared_data):
    root = tmp_path_factory.mktemp("eval")
    config = nus_config()
    options = SourceOptions(source="scenarionet", inputs=(str(shared_data / "nuscenes_scenarionet" / "nuscenes_1"),))
    build_dataset(options, config.sample_config(), root / "data" / "val", limit=1, progress=False)
    return root, write_checkpoint(root / "tiny.pt", config)


def run(capsys, *argv):
    code = main([*map(str, argv), "--device", "cpu", "--no-progress"])
    out = capsys.readouterr()
    return code, out.out, out.err


def test_evaluate_prints_table_and_writes_json(setup, capsys, tmp_path):
    root, ckpt = setup
    out = tmp_path / "metrics.json"
    code, stdout, stderr = run(
        capsys, "--checkpoint", ckpt, "--data", root / "data", "--split", "val", "--k", 3, "--out", out
    )
    assert code == 0, stderr
    assert f"| {MODEL_ROW} |" in stdout and f"| {BASELINE_ROW} |" in stdout and "minFDE_3" in stdout
    assert "nuScenes convention" in stdout and "minADE_10" in stdout  # nuScenes data -> nuScenes metrics
    report = json.loads(out.read_text())
    assert report["samples"] > 0 and report["k"] == 3 and report["offroad"] is None
    for row in (MODEL_ROW, BASELINE_ROW):
        arg = report["rows"][row]["argoverse"]
        assert arg["count"] == report["samples"] and np.isfinite(arg["minFDE_3"])
        assert "ECE_3" in report["rows"][row]["calibration"] and "MR_5" in report["rows"][row]["nuscenes"]
    assert report["rows"][BASELINE_ROW]["argoverse"]["brier_3"] == 0.0  # one mode, probability 1


def test_evaluate_is_reproducible_and_matches_the_cli(setup):
    from fim_predictor.checkpoint import load_model

    root, ckpt = setup
    model = load_model(ckpt)
    dataset = open_split(root / "data", "val")
    a, pa = evaluate_model(model, dataset, k=3, batch_size=8, limit=10)
    b, pb = evaluate_model(model, dataset, k=3, batch_size=8, limit=10)
    assert a["rows"] == b["rows"] and np.array_equal(pa.trajectories, pb.trajectories)
    assert len(pa.track_id) == 10 and pa.trajectories.shape[1:] == (3, 12, 2)


def test_nuscenes_submission(setup, capsys, tmp_path):
    root, ckpt = setup
    sub = tmp_path / "nus.json"
    code, _, err = run(
        capsys,
        "--checkpoint",
        ckpt,
        "--data",
        root / "data" / "val",
        "--submission",
        "nuscenes",
        "--submission-out",
        sub,
    )
    assert code == 0, err
    records = read_nuscenes_submission(sub)
    assert records and np.asarray(records[0]["prediction"]).shape == (3, 12, 2)
    assert len({(r["instance"], r["sample"]) for r in records}) == len(records)
    assert all(r["sample"].startswith("scene-0553_") for r in records)


def test_av2_submission_of_12_step_data_is_refused(setup, capsys, tmp_path):
    root, ckpt = setup
    code, _, err = run(
        capsys,
        "--checkpoint",
        ckpt,
        "--data",
        root / "data" / "val",
        "--submission",
        "av2",
        "--submission-out",
        tmp_path / "s.parquet",
    )
    assert code == 1 and "60 future steps" in err and not (tmp_path / "s.parquet").exists()


def test_av2_submission_writer_from_evaluate(setup, tmp_path):
    from fim_predictor.checkpoint import load_model
    from fim_predictor.evaluate import write_submission
    from fim_predictor.submissions.av2 import write_av2_submission

    root, ckpt = setup
    _, pred = evaluate_model(load_model(ckpt), open_split(root / "data", "val"), k=3, limit=6)
    keys = list(zip(pred.scenario_id, pred.track_id, strict=True))
    first = [keys.index(key) for key in dict.fromkeys(keys)]  # windows repeat tracks: one prediction per key
    path = write_av2_submission(
        tmp_path / "s.parquet",
        [pred.scenario_id[i] for i in first],
        [pred.track_id[i] for i in first],
        pred.world_trajectories()[first],
        pred.probabilities[first],
        future_steps=12,
    )
    assert len(read_av2_submission(path)) == len(first)
    with pytest.raises(ValueError, match="60 future steps"):
        write_submission("av2", tmp_path / "d.parquet", pred)
    with pytest.raises(ValueError, match="one agent per sequence"):
        write_submission("av1", tmp_path / "s.h5", pred)


def test_threads_option(setup, capsys, tmp_path):
    root, ckpt = setup
    data = ["--checkpoint", ckpt, "--data", root / "data", "--split", "val", "--limit", 4]
    before = torch.get_num_threads()
    try:
        code, _, err = run(capsys, *data, "--threads", 1, "--out", tmp_path / "one.json")
        assert code == 0, err
        assert torch.get_num_threads() == 1
        code, _, err = run(capsys, *data, "--threads", 0)
        assert code == 1 and "--threads must be >= 1, got 0" in err
    finally:
        torch.set_num_threads(before)
    code, _, err = run(capsys, *data, "--out", tmp_path / "default.json")
    assert code == 0, err
    one, default = (json.loads((tmp_path / f"{n}.json").read_text())["rows"] for n in ("one", "default"))
    for row in (MODEL_ROW, BASELINE_ROW):  # the thread count changes no figure beyond float reduction order
        assert one[row]["argoverse"] == pytest.approx(default[row]["argoverse"], rel=1e-5)


def test_bad_inputs(setup, capsys, tmp_path):
    root, ckpt = setup
    data = root / "data"
    code, _, err = run(capsys, "--checkpoint", tmp_path / "nope.pt", "--data", data, "--split", "val")
    assert code == 1 and "does not exist" in err and "fim train" in err
    corrupt = tmp_path / "corrupt.pt"
    raw = bytearray(ckpt.read_bytes())
    raw[-10] ^= 0xFF
    corrupt.write_bytes(bytes(raw))
    code, _, err = run(capsys, "--checkpoint", corrupt, "--data", data, "--split", "val")
    assert code == 1 and "corrupt" in err
    other = write_checkpoint(
        tmp_path / "grid.pt",
        nus_config(grid=tiny_config().grid.__class__(height=16, width=16, resolution=2.0, plan_horizon=8)),
    )
    code, _, err = run(capsys, "--checkpoint", other, "--data", data, "--split", "val")
    assert code == 1 and "does not match" in err and "grid" in err
    code, _, err = run(capsys, "--checkpoint", ckpt, "--data", data, "--split", "test")
    assert code == 1 and "split 'test'" in err and "val" in err  # lists the splits found


def test_empty_split_and_default_checkpoint(setup, capsys, tmp_path, monkeypatch):
    root, ckpt = setup
    (tmp_path / "broken.pkl").write_bytes(b"not a pickle")
    empty = tmp_path / "empty"
    build_dataset(
        SourceOptions(source="scenarionet", inputs=(str(tmp_path / "broken.pkl"),)),
        nus_config().sample_config(),
        empty,
        progress=False,
    )
    code, _, err = run(capsys, "--checkpoint", ckpt, "--data", empty)
    assert code == 1 and "empty" in err and "0 samples" in err
    monkeypatch.setattr(ckpt_module, "DEFAULT_CHECKPOINT", None)
    code, _, err = run(capsys, "--data", root / "data", "--split", "val")
    assert code == 1 and "ships no pretrained checkpoint" in err and "fim train --config configs/highway.yaml" in err


def test_fim_front(capsys):
    with pytest.raises(SystemExit) as info:
        fim_main(["evaluate", "--help"])
    assert info.value.code == 0 and "--submission" in capsys.readouterr().out


def _copy_split(root, tmp_path):
    import shutil

    return shutil.copytree(root / "data" / "val", tmp_path / "val")


def _edit_shard(split, edit):
    path = split / "shards" / "shard_00000.npz"
    with np.load(path) as data:
        arrays = {k: data[k].copy() for k in data.files}
    edit(arrays)
    with open(path, "wb") as handle:
        np.savez(handle, **arrays)
    return path


def test_unusable_samples_are_skipped_counted_and_named(setup, capsys, tmp_path):
    root, ckpt = setup
    split = _copy_split(root, tmp_path)

    def spoil(arrays):
        arrays["agent_features"][1, 0, -1, 0] = np.inf  # a dataset built before the builder checked samples
        arrays["future"][3, 0, 0] = 1e20

    shard = _edit_shard(split, spoil)
    out = tmp_path / "m.json"
    code, _, err = run(capsys, "--checkpoint", ckpt, "--data", split, "--limit", 5, "--out", out)
    assert code == 0, err
    assert f"{shard} sample 1" in err and "non-finite agent_features" in err and f"{shard} sample 3" in err
    report = json.loads(out.read_text())
    assert report["samples"] == 3 and report["skipped"] == {"future beyond 100000": 1, "non-finite agent_features": 1}
    assert report["rows"][MODEL_ROW]["argoverse"]["count"] == 3 and len(report["skipped_examples"]) == 2
    _edit_shard(split, lambda arrays: arrays["lane_features"].fill(np.nan))
    code, _, err = run(capsys, "--checkpoint", ckpt, "--data", split, "--limit", 5)
    assert code == 1 and "none of the 5 samples is usable" in err


@pytest.mark.parametrize("damage", ["truncate", "header", "rows", "shape"])
def test_damaged_shard_is_a_clean_error(setup, capsys, tmp_path, damage):
    root, ckpt = setup
    split = _copy_split(root, tmp_path)
    shard = split / "shards" / "shard_00000.npz"
    raw = bytearray(shard.read_bytes())
    if damage == "truncate":
        shard.write_bytes(raw[: len(raw) // 2])
    elif damage == "header":  # the first array's npy header, inside the zip
        start = raw.index(b"\x93NUMPY")
        raw[start + 10 : start + 40] = b"\xff" * 30
        shard.write_bytes(bytes(raw))
    elif damage == "shape":  # a header declaring an array of 16e18 elements: refused before numpy allocates it
        start = raw.index(b"'shape': (", raw.index(b"agent_features.npy"))  # a large member: no CRC check yet
        end = raw.index(b"\n", start)
        huge = b"'shape': (4000000000, 4000000000), }".ljust(end - start, b" ")
        assert len(huge) == end - start
        raw[start:end] = huge
        shard.write_bytes(bytes(raw))
    else:  # a whole file, but with fewer samples than index.json says
        _edit_shard(split, lambda arrays: arrays.update({k: v[:2] for k, v in arrays.items()}))
    code, _, err = run(capsys, "--checkpoint", ckpt, "--data", split)
    assert code == 1 and str(shard) in err and "rebuild" in err and "Traceback" not in err
    if damage == "shape":
        assert "within its" in err  # the .npy header check, not an allocation that happened to fail


def test_output_file_errors(setup, capsys, tmp_path, monkeypatch):
    root, ckpt = setup
    data = ["--checkpoint", ckpt, "--data", root / "data", "--split", "val", "--limit", 2]
    (tmp_path / "dir.json").mkdir()
    code, _, err = run(capsys, *data, "--out", tmp_path / "dir.json")
    assert code == 1 and "--out" in err and "is a directory" in err
    code, _, err = run(capsys, *data, "--submission", "nuscenes", "--submission-out", tmp_path / "dir.json")
    assert code == 1 and "--submission-out" in err and "is a directory" in err

    def full(fd):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(os, "fsync", full)
    code, _, err = run(capsys, *data, "--out", tmp_path / "m.json")
    assert code == 1 and f"could not write {tmp_path / 'm.json'}" in err and "No space left" in err
    assert not (tmp_path / "m.json").exists() and not list(tmp_path.glob(".*.tmp"))


@pytest.mark.parametrize(
    ("source", "folder", "name"),
    [("waymo", "waymo_open_motion", "womd"), ("interaction", "interaction", "interaction"),
     ("commonroad", "commonroad_ngsim", "commonroad")],
)  # fmt: skip
def test_evaluate_samples_of_the_new_readers(shared_data, capsys, tmp_path, source, folder, name):
    config = tiny_config()
    options = SourceOptions(source=source, inputs=(str(shared_data / folder),))
    summary = build_dataset(options, config.sample_config(), tmp_path / "data", progress=False)
    assert summary.samples > 0 and not summary.skipped
    out = tmp_path / "metrics.json"
    ckpt = write_checkpoint(tmp_path / "tiny.pt", config)
    code, stdout, stderr = run(capsys, "--checkpoint", ckpt, "--data", tmp_path / "data", "--k", 3, "--out", out)
    assert code == 0, stderr
    report = json.loads(out.read_text())
    assert report["samples"] == summary.samples and report["sources"] == {name: summary.samples}
    assert np.isfinite(report["rows"][MODEL_ROW]["argoverse"]["minFDE_3"]) and "nuScenes convention" not in stdout
