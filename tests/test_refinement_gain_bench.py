"""benchmarks/refinement_gain.py on a tiny checkpoint and a real nuScenes split."""

from __future__ import annotations

import math

import torch
from test_evaluate import nus_config, write_checkpoint
from test_model_support import one_torch_thread, tiny_decoder  # noqa: F401 - autouse fixture

from benchmarks.refinement_gain import average_errors, main, refinement_gain
from fim_predictor.data.builder import build_dataset
from fim_predictor.data.sources import SourceOptions


def test_average_errors_are_the_mean_over_valid_steps() -> None:
    target = torch.zeros(1, 4, 2)
    trajectories = torch.tensor([[[[1.0, 0.0], [2.0, 0.0], [3.0, 0.0], [100.0, 0.0]]]])  # [1, 1, 4, 2]
    mask = torch.tensor([[True, True, True, False]])
    assert float(average_errors(trajectories, target, mask)[0, 0]) == 2.0


def test_figures_of_a_checkpoint_on_a_split(tmp_path, shared_data, capsys) -> None:
    config = nus_config()
    options = SourceOptions(source="scenarionet", inputs=(str(shared_data / "nuscenes_scenarionet" / "nuscenes_1"),))
    build_dataset(options, config.sample_config(), tmp_path / "val", limit=1, progress=False)
    checkpoint = write_checkpoint(tmp_path / "tiny.pt", config)
    figures = refinement_gain(checkpoint, tmp_path / "val", batch_size=4)
    k = config.decoder.num_modes
    assert figures["samples"] > 0 and all(math.isfinite(v) for v in figures.values())
    assert 0.0 <= figures["share refined better"] <= 1.0 and figures["mean offset (m)"] > 0.0
    plain = write_checkpoint(tmp_path / "plain.pt", nus_config(decoder=tiny_decoder(refinement=False)))
    same = refinement_gain(plain, tmp_path / "val", batch_size=4)  # without refinement: refined = proposals
    assert same["mean offset (m)"] == 0.0 and same["share refined better"] == 0.0
    assert same[f"refined minFDE_{k}"] == same[f"proposals minFDE_{k}"]
    assert main([str(checkpoint), str(tmp_path / "val"), "--json", str(tmp_path / "gain.json")]) == 0
    assert "refined minFDE" in capsys.readouterr().out and (tmp_path / "gain.json").is_file()
