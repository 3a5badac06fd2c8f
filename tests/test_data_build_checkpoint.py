"""``fim data build --checkpoint``: a dataset made with the sample settings a checkpoint expects."""

from __future__ import annotations

from fim_predictor.checkpoint import SHIPPED, load_checkpoint
from fim_predictor.data.cli import main as data_cli
from fim_predictor.data.dataset import ShardDataset
from fim_predictor.data.presets import preset
from fim_predictor.model.contract import check_compatible


def test_build_takes_the_checkpoint_s_settings(shared_data, tmp_path, capsys):
    scene = shared_data / "nuscenes_scenarionet" / "nuscenes_0"
    out = tmp_path / "nus"
    args = ["build", "--source", "scenarionet", "--input", str(scene), "--targets", "all", "--out", str(out)]
    assert data_cli([*args, "--checkpoint", "nuscenes", "--limit", "1", "--no-progress"]) == 0
    capsys.readouterr()
    model = load_checkpoint(SHIPPED["nuscenes"]).config
    data = ShardDataset(out)
    assert data.config == model.sample_config()
    assert data.config.grid != preset("nuscenes").grid  # the file's 4 m grid, not the nuScenes preset's 2 m one
    check_compatible(model, data.config)  # the shipped file accepts it


def test_checkpoint_and_preset_conflict_and_bad_names_are_named(tmp_path, capsys):
    base = ["build", "--source", "scenarionet", "--input", str(tmp_path), "--out", str(tmp_path / "o")]
    assert data_cli([*base, "--checkpoint", "real", "--preset", "av2"]) == 2
    assert "--checkpoint and --preset" in capsys.readouterr().err
    assert data_cli([*base, "--checkpoint", "no_such_file.pt"]) == 2
    err = capsys.readouterr().err
    assert "--checkpoint no_such_file.pt" in err and "shipped name" in err
