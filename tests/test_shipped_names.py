"""Shipped checkpoints by name: ``--checkpoint highway|real``, ``load_predictor("real")``, ``train.init_from``."""

from __future__ import annotations

import pytest

from fim_predictor import checkpoint as ckpt
from fim_predictor.inference import load_predictor, resolve_checkpoint


def test_names_resolve_to_the_package_files() -> None:
    assert set(ckpt.SHIPPED) == {"highway", "real", "nuscenes"}
    assert resolve_checkpoint("highway") == ckpt.SHIPPED["highway"] == resolve_checkpoint(None)
    for name, path in ckpt.SHIPPED.items():
        if path.is_file():
            assert resolve_checkpoint(name) == path
            model, where = load_predictor(name)
            assert where == path and not model.training
        else:
            with pytest.raises(FileNotFoundError, match=f"ships no '{name}' checkpoint"):
                resolve_checkpoint(name)


def test_a_file_of_that_name_wins_and_unknown_names_list_the_shipped_ones(tmp_path, monkeypatch) -> None:
    monkeypatch.chdir(tmp_path)
    (tmp_path / "real").write_bytes(b"x")
    assert resolve_checkpoint("real") == tmp_path.joinpath("real").relative_to(tmp_path)
    with pytest.raises(FileNotFoundError, match="nor is it a shipped name: highway, nuscenes, real"):
        resolve_checkpoint("nope")


def test_the_real_file_is_small_and_loads() -> None:
    path = ckpt.SHIPPED["real"]
    if not path.is_file():
        pytest.skip("this installation ships no real-data checkpoint")
    assert path.stat().st_size < 20e6
    loaded = ckpt.load_checkpoint(path)
    assert loaded.config.history_steps == ckpt.load_checkpoint(ckpt.SHIPPED["highway"]).config.history_steps


def test_the_nuscenes_file_is_small_and_2_hz() -> None:
    path = ckpt.SHIPPED["nuscenes"]
    if not path.is_file():
        pytest.skip("this installation ships no nuScenes checkpoint")
    assert path.stat().st_size < 20e6
    config = ckpt.load_checkpoint(path).config
    assert (config.data_preset, config.history_steps, config.future_steps) == ("nuscenes", 5, 12)
    assert config.decoder.num_modes == 10
