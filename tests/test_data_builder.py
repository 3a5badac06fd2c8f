import errno
import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from fim_env.errors import FiMDataError
from fim_predictor.data.builder import build_dataset
from fim_predictor.data.cli import main as data_cli
from fim_predictor.data.dataset import ShardDataset, collate_samples
from fim_predictor.data.presets import preset
from fim_predictor.data.sources import SourceOptions

REPO = Path(__file__).resolve().parents[1]


def _arrays(root: Path) -> dict[str, np.ndarray]:
    ds = ShardDataset(root)
    out: dict[str, list] = {}
    for i in range(len(ds)):
        for k, v in vars(ds[i]).items():
            out.setdefault(k, []).append(v)
    return {k: np.stack(v) for k, v in out.items()}


@pytest.fixture(scope="module")
def av2_inputs(shared_data, tmp_path_factory):
    """The real AV2 scenario plus three bad ones: garbage bytes, a missing column, NaN positions."""
    import pyarrow.compute as pc
    import pyarrow.parquet as pq

    src = next((shared_data / "argoverse2" / "forecasting_scenarios").glob("*/scenario_*.parquet"))
    root = tmp_path_factory.mktemp("av2_inputs")
    (root / "garbage").mkdir()
    (root / "garbage" / "scenario_garbage.parquet").write_bytes(b"not a parquet file at all")
    table = pq.read_table(src)
    (root / "nocol").mkdir()
    pq.write_table(table.drop(["heading"]), root / "nocol" / "scenario_nocol.parquet")
    (root / "nan").mkdir()
    x = pc.if_else(pc.equal(table["track_id"], table["focal_track_id"]), float("nan"), table["position_x"])
    pq.write_table(
        table.set_column(table.schema.get_field_index("position_x"), "position_x", x),
        root / "nan" / "scenario_nan.parquet",
    )
    return [str(src.parent), str(root)]


def test_av2_build_skips_and_counts_bad_scenes(av2_inputs, tmp_path):
    options = SourceOptions(source="av2", inputs=tuple(av2_inputs) + (str(tmp_path / "missing.parquet"),))
    summary = build_dataset(options, preset("av2"), tmp_path / "out", units_per_shard=2, progress=False)
    assert summary.samples == 1 and summary.units == 5
    assert sum(summary.skipped.values()) == 4, summary.skipped
    index = json.loads((tmp_path / "out" / "index.json").read_text())
    assert index["complete"] and index["samples"] == 1
    ds = ShardDataset(tmp_path / "out")
    assert len(ds) == 1
    sample = ds[0]
    assert str(sample.track_id) == "138951" and sample.agent_features.shape == (48, 50, 6)
    assert sample.future_mask.all()
    batch = collate_samples([ds[0], ds[0]])
    n_agents = int(sample.agent_count)
    assert batch.agent_features.shape == (2, n_agents, 50, 6) and batch.agent_features.dtype == torch.float32
    assert batch.demo_path.dtype == torch.long and batch.occupancy.shape[1:] == (6, 48, 32)
    assert batch.to("cpu").scenario_id == batch.scenario_id


@pytest.fixture(scope="module")
def nuscenes_reference(shared_data, tmp_path_factory):
    out = tmp_path_factory.mktemp("ns_ref") / "ref"
    options = SourceOptions(source="scenarionet", inputs=(str(shared_data / "nuscenes_scenarionet"),), targets="all")
    summary = build_dataset(options, preset("nuscenes"), out, units_per_shard=1, progress=False)
    assert summary.samples > 1000 and summary.shards == 6
    return out


def test_parallel_build_equals_serial(nuscenes_reference, shared_data, tmp_path):
    options = SourceOptions(source="scenarionet", inputs=(str(shared_data / "nuscenes_scenarionet"),), targets="all")
    build_dataset(options, preset("nuscenes"), tmp_path / "par", units_per_shard=1, workers=2, progress=False)
    a, b = _arrays(nuscenes_reference), _arrays(tmp_path / "par")
    assert a.keys() == b.keys()
    for k in a:
        assert np.array_equal(a[k], b[k]), k
    # the same samples, whatever the zip members' times: the same content digest
    assert ShardDataset(tmp_path / "par").content_digest() == ShardDataset(nuscenes_reference).content_digest()


def test_content_digest_changes_with_one_value(nuscenes_reference, tmp_path):
    import shutil

    copy = tmp_path / "copy"
    shutil.copytree(nuscenes_reference, copy)
    shard = copy / "shards" / "shard_00002.npz"
    with np.load(shard) as data:
        arrays = {k: data[k].copy() for k in data.files}
    arrays["future"][0, -1, 0] += 1e-3  # one coordinate of one sample's last future step
    np.savez_compressed(shard, **arrays)
    digest = ShardDataset(copy).content_digest()
    assert len(digest) == 64 and digest != ShardDataset(nuscenes_reference).content_digest()


def test_builder_survives_kill_9_and_resumes(nuscenes_reference, shared_data, tmp_path):
    out = tmp_path / "killed"
    cmd = [sys.executable, "-m", "fim_predictor.data", "build", "--source", "scenarionet", "--targets", "all",
           "--input", str(shared_data / "nuscenes_scenarionet"), "--out", str(out), "--units-per-shard", "1",
           "--no-progress"]  # fmt: skip
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 120
    while not (out / "shards" / "shard_00001.json").exists():
        assert proc.poll() is None and time.monotonic() < deadline, "the build ended before it could be killed"
        time.sleep(0.005)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    index = json.loads((out / "index.json").read_text())
    assert not index["complete"] and index["shards_done"] < 6  # the index may lag the newest record
    with pytest.raises(FiMDataError, match="complete"):
        ShardDataset(out)
    for npz in (out / "shards").glob("shard_*.npz"):  # any finished array file is whole
        np.load(npz)["future"]
    assert subprocess.run(cmd, cwd=REPO, capture_output=True).returncode == 0
    summary = json.loads((out / "index.json").read_text())
    assert summary["complete"] and summary["shards_done"] == 6
    assert not list((out / "shards").glob(".*.tmp"))
    a, b = _arrays(nuscenes_reference), _arrays(out)
    for k in a:
        assert np.array_equal(a[k], b[k]), k


def test_resume_refuses_other_settings(nuscenes_reference, shared_data):
    options = SourceOptions(source="scenarionet", inputs=(str(shared_data / "nuscenes_scenarionet"),), targets="all")
    with pytest.raises(ValueError, match="sample_config"):
        build_dataset(options, replace(preset("nuscenes"), max_agents=7), nuscenes_reference, units_per_shard=1)


def test_cli_errors(tmp_path, capsys):
    assert data_cli(["build", "--source", "av2", "--input", str(tmp_path), "--out", str(tmp_path / "o")]) == 2
    assert "no input units" in capsys.readouterr().err
    assert data_cli(["info", str(tmp_path)]) == 2
    with pytest.raises(FiMDataError, match="index.json"):
        ShardDataset(tmp_path)


def _fake_units(monkeypatch, corrupt: dict[int, tuple[str, float]] | None = None) -> None:
    """Make every unit one synthetic scene of 4 targets, and spoil the samples numbered in ``corrupt``.

    ``corrupt`` maps the running number of a built sample to ``(field, value)``, written into its first element:
    the builder must check the samples themselves, whatever a reader lets through.
    """
    from scene_factory import straight_scene

    from fim_predictor.data import builder

    monkeypatch.setattr(
        builder, "unit_scenes", lambda options, unit: iter([(straight_scene(num_agents=4), np.arange(4))])
    )
    original, count = builder.build_sample, {"n": 0}

    def build_sample(scene, target, config):
        sample = original(scene, target, config)
        count["n"] += 1
        if count["n"] in (corrupt or {}):
            name, value = corrupt[count["n"]]
            getattr(sample, name).reshape(-1)[0] = value
        return sample

    monkeypatch.setattr(builder, "build_sample", build_sample)


def _build_cli(out: Path, *extra: str) -> int:
    units = ["--input", "u1.parquet", "u2.parquet"]  # never read: _fake_units replaces the reader
    return data_cli(["build", "--source", "av2", *units, "--preset", "highway", "--out", str(out), "--no-progress",
                     *extra])  # fmt: skip


def test_build_skips_and_counts_non_finite_or_absurd_samples(tmp_path, monkeypatch, capsys):
    corrupt = {2: ("agent_features", np.inf), 3: ("future", 1e20), 6: ("origin", np.nan), 7: ("lane_features", np.nan)}
    _fake_units(monkeypatch, corrupt)
    assert _build_cli(tmp_path / "out") == 0
    want = {"sample: non-finite agent_features": 1, "sample: future beyond 100000": 1,
            "sample: non-finite origin": 1, "sample: non-finite lane_features": 1}  # fmt: skip
    assert json.loads(capsys.readouterr().out)["skipped"] == want  # the printed report
    index = json.loads((tmp_path / "out" / "index.json").read_text())
    assert index["complete"] and index["samples"] == 4 and index["skipped"] == want
    record = json.loads((tmp_path / "out" / "shards" / "shard_00000.json").read_text())
    assert any("track a1: non-finite agent_features" in e for e in record["examples"])
    ds = ShardDataset(tmp_path / "out")
    assert len(ds) == 4
    for i in range(4):
        assert all(np.isfinite(v).all() for v in vars(ds[i]).values() if v.dtype.kind == "f")


def test_build_without_a_usable_sample_fails(tmp_path, monkeypatch, capsys):
    _fake_units(monkeypatch, {n: ("future", np.nan) for n in range(1, 9)})
    assert _build_cli(tmp_path / "out") == 1
    err = capsys.readouterr().err
    assert "holds no samples" in err and "'sample: non-finite future': 8" in err


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--grid", "0", "0", "0"], "--grid H must be a whole number"),
        (["--grid", "32.5", "16", "2"], "--grid H must be a whole number"),
        (["--grid", "32", "16", "nan"], "--grid RES must be a finite"),
        (["--units-per-shard", "-1"], "--units-per-shard: expected an integer >= 1"),
        (["--limit", "-1"], "--limit: expected an integer >= 1"),
        (["--workers", "0"], "--workers: expected an integer >= 1"),
        (["--source", "highway", "--episode-seconds", "0"], "episode_seconds must be a positive, finite"),
        (["--source", "highway", "--episode-seconds", "nan"], "episode_seconds must be a positive, finite"),
        (["--source", "highway", "--episode-seconds", "3"], "raise episode_seconds"),
    ],
)
def test_build_refuses_bad_settings(tmp_path, capsys, args, message):
    argv = ["build", "--source", "av2", "--input", str(tmp_path), "--out", str(tmp_path / "o"), *args]
    try:
        code = data_cli(argv)
    except SystemExit as exit_:  # argparse's own refusal
        code = exit_.code
    assert code == 2 and message in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_build_out_must_be_a_folder(tmp_path, monkeypatch, capsys):
    _fake_units(monkeypatch)
    (tmp_path / "file").write_text("x")
    assert _build_cli(tmp_path / "file") == 2
    assert "is a file; expected a folder" in capsys.readouterr().err


@pytest.mark.parametrize(
    "content",
    [b"{bad json", b"[1, 2]", b"\xff\xfe not utf-8", b'{"options": 3}', b"[" * 100_000],
    ids=["json", "list", "utf8", "shape", "deep"],
)
def test_corrupt_index_is_a_clean_error(tmp_path, capsys, monkeypatch, content):
    (tmp_path / "index.json").write_bytes(content)
    assert data_cli(["info", str(tmp_path)]) == 2
    assert "is not a readable build index" in capsys.readouterr().err
    with pytest.raises(FiMDataError, match="index.json"):
        ShardDataset(tmp_path)
    _fake_units(monkeypatch)
    assert _build_cli(tmp_path) == 2  # resuming into it: unreadable, or not the index of this build
    assert f"{tmp_path / 'index.json'}: " in capsys.readouterr().err


@pytest.mark.parametrize(("target", "code"), [("fsync", errno.ENOSPC), ("fsync", errno.EROFS), ("mkdir", errno.EACCES)])
def test_unwritable_output_is_a_clean_error(tmp_path, monkeypatch, capsys, target, code):
    _fake_units(monkeypatch)
    real_fsync, real_mkdir = os.fsync, Path.mkdir

    def fail(*args, **kwargs):
        raise OSError(code, os.strerror(code))

    if target == "fsync":  # the disk fills (or turns read-only) while a shard is written
        monkeypatch.setattr(os, "fsync", fail)
    else:
        monkeypatch.setattr(Path, "mkdir", fail)
    assert _build_cli(tmp_path / "out") == 1
    err = capsys.readouterr().err
    assert "could not write" in err and os.strerror(code) in err and "Traceback" not in err
    monkeypatch.setattr(os, "fsync", real_fsync)
    monkeypatch.setattr(Path, "mkdir", real_mkdir)
    assert not list(tmp_path.rglob(".*.tmp"))  # no temporary file is left behind


def _children(pid: int) -> list[int]:
    kids = []
    for proc in Path("/proc").iterdir():
        if proc.name.isdigit():
            try:
                stat = (proc / "stat").read_text()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
                kids.append(int(proc.name))
    return kids


def _running(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads the process table from /proc")
def test_workers_end_with_a_killed_builder(tmp_path):
    out = tmp_path / "killed"
    cmd = [sys.executable, "-m", "fim_predictor.data", "build", "--source", "highway", "--env-ids", "highway-v0",
           "--episodes", "12", "--episode-seconds", "6", "--units-per-shard", "1", "--workers", "2", "--out", str(out),
           "--no-progress"]  # fmt: skip
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 120
    while not list((out / "shards").glob("shard_*.json")):  # the workers are building
        assert proc.poll() is None and time.monotonic() < deadline, "the build ended before it could be killed"
        time.sleep(0.02)
    workers = _children(proc.pid)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert workers
    deadline = time.monotonic() + 10
    while any(_running(pid) for pid in workers):
        assert time.monotonic() < deadline, f"workers {[p for p in workers if _running(p)]} outlived the builder"
        time.sleep(0.05)
    done = sorted(p.name for p in (out / "shards").glob("shard_*.json"))
    time.sleep(1.0)
    assert sorted(p.name for p in (out / "shards").glob("shard_*.json")) == done  # nobody writes any more


def _same_build(a: Path, b: Path) -> None:
    """Two builds hold the same samples, shard records and index (timings aside)."""
    left, right = _arrays(a), _arrays(b)
    assert left.keys() == right.keys()
    for key in left:
        np.testing.assert_array_equal(left[key], right[key], err_msg=key)
    for record in sorted((a / "shards").glob("*.json")):
        assert record.read_text() == (b / "shards" / record.name).read_text()
    assert json.loads((a / "index.json").read_text()) == json.loads((b / "index.json").read_text())


@pytest.mark.parametrize("source", ["av2", "highway"])
def test_one_pass_over_several_configs_equals_separate_builds(source, av2_inputs, tmp_path):
    from fim_predictor.data.builder import build_datasets

    if source == "av2":  # the real scene and three bad ones: the skips are counted for every output
        options, workers = SourceOptions(source="av2", inputs=tuple(av2_inputs)), 1
        base = preset("av2")
    else:  # simulated episodes, built by two worker processes
        pytest.importorskip("highway_env")
        options = SourceOptions(
            source="highway", env_ids=("merge-v0",), episodes=2, episode_seconds=10.0, seed=5,
            highway={"*": {"future_seconds": 6.0}},
        )  # fmt: skip
        base, workers = replace(preset("highway"), long_future_steps=60, future_steps=30), 2
    configs = [replace(base, demo_future_steps=base.future_steps), replace(base, demo_future_steps=60)]
    outs = [tmp_path / "together_s", tmp_path / "together_l"]
    pairs = list(zip(configs, outs, strict=True))
    summaries = build_datasets(options, pairs, units_per_shard=2, workers=workers, progress=False)
    for config, out, summary in zip(configs, outs, summaries, strict=True):
        alone = tmp_path / f"alone_{out.name}"
        expected = build_dataset(options, config, alone, units_per_shard=2, workers=1, progress=False)
        _same_build(out, alone)
        assert (summary.samples, summary.skipped, summary.out) == (expected.samples, expected.skipped, str(out))
    assert summaries[0].samples > 0
    shorter, longer = _arrays(outs[0]), _arrays(outs[1])
    np.testing.assert_array_equal(shorter["future"], longer["future"])  # only the demonstration differs
    if source == "highway":
        assert (shorter["demo_length"] <= longer["demo_length"]).all()
        assert (shorter["demo_length"] < longer["demo_length"]).any()


def test_passing_over_a_finished_build_never_marks_it_unfinished(tmp_path, monkeypatch):
    """A training reading a corpus while ``study.py --build`` passes over it again must not see it incomplete."""
    pytest.importorskip("highway_env")
    from fim_predictor.data import builder

    options = SourceOptions(source="highway", env_ids=("merge-v0",), episodes=2, episode_seconds=8.0, seed=5)
    config = preset("highway")
    build_dataset(options, config, tmp_path / "s", units_per_shard=1, progress=False)
    before = (tmp_path / "s" / "index.json").read_text()
    written: list[bool] = []
    real = builder._write_index

    def recording(*args, **kwargs):
        index = real(*args, **kwargs)
        written.append(index["complete"])
        return index

    monkeypatch.setattr(builder, "_write_index", recording)
    again = build_dataset(options, config, tmp_path / "s", units_per_shard=1, progress=False)
    assert again.built_now == 0 and written == [True]
    assert (tmp_path / "s" / "index.json").read_text() == before
    ShardDataset(tmp_path / "s")  # still reads as a finished build
    (tmp_path / "s" / "shards" / "shard_00001.json").unlink()  # one shard lost: the pass rebuilds it
    written.clear()
    assert build_dataset(options, config, tmp_path / "s", units_per_shard=1, progress=False).built_now == 1
    assert written == [False, False, True]


def test_one_pass_build_resumes_an_output_that_lacks_shards_and_refuses_bad_targets(tmp_path):
    pytest.importorskip("highway_env")
    from fim_predictor.data.builder import build_datasets

    options = SourceOptions(source="highway", env_ids=("merge-v0",), episodes=2, episode_seconds=8.0, seed=5)
    base = replace(preset("highway"), long_future_steps=60, future_steps=30)
    short, long = replace(base, demo_future_steps=30), replace(base, demo_future_steps=60)
    first = build_dataset(options, short, tmp_path / "s", units_per_shard=1, progress=False)
    assert first.built_now == 2
    summaries = build_datasets(options, [(short, tmp_path / "s"), (long, tmp_path / "l")], units_per_shard=1,
                               progress=False)  # fmt: skip
    assert [s.built_now for s in summaries] == [2, 2]  # "l" lacked both shards
    build_dataset(options, long, tmp_path / "l_alone", units_per_shard=1, progress=False)
    _same_build(tmp_path / "l", tmp_path / "l_alone")
    again = build_datasets(options, [(short, tmp_path / "s"), (long, tmp_path / "l")], units_per_shard=1,
                           progress=False)  # fmt: skip
    assert [s.built_now for s in again] == [0, 0] and [s.resumed for s in again] == [2, 2]
    with pytest.raises(ValueError, match="named twice"):
        build_datasets(options, [(short, tmp_path / "s"), (long, tmp_path / "s")], progress=False)
    with pytest.raises(ValueError, match="no \\(config, out\\) pairs"):
        build_datasets(options, [], progress=False)
    with pytest.raises(ValueError, match="differs from this build"):
        build_datasets(options, [(long, tmp_path / "s")], units_per_shard=1, progress=False)
