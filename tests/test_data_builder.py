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
