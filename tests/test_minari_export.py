"""Demonstrations as Minari datasets: written by fim_env.offline, read back with minari's own API."""

import json
from collections import defaultdict
from pathlib import Path

import gymnasium as gym
import minari
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from minari.namespace import get_namespace_metadata

import fim_env  # noqa: F401  (registers FiM-Grid-v0)
from fim_env.envs.grid_env import FiMGridEnv
from fim_env.grid import GridSpec
from fim_env.grid_json import grid_from_json, grid_to_json
from fim_env.offline import (
    SPLITS,
    SceneUnit,
    assign_splits,
    demo_actions,
    export_minari,
    file_units,
    parse_fractions,
    split_sizes,
)
from fim_env.sample import SampleConfig, build_sample
from fim_env.scenes import load_scene
from fim_irl import MOVES_4, MOVES_8, step_cells
from fim_predictor.data.cli import main as data_cli
from fim_predictor.data.sources import SourceOptions, plan_units, unit_scenes

GRID = GridSpec(height=24, width=16, resolution=3.0, agent_cell=(4, 8))
ENV = {"grid": GRID, "horizon": 20, "demo_future_steps": 30}
FRACTIONS = (0.5, 0.25, 0.25)


def real_files(shared_data: Path) -> list[Path]:
    av2 = sorted((shared_data / "argoverse2" / "forecasting_scenarios").glob("*/scenario_*.parquet"))[0]
    waymo = sorted((shared_data / "waymo_scenarionet").glob("*.pkl"))[0]
    return [av2, waymo]


def highway_units(episodes: int = 2) -> list[SceneUnit]:
    options = SourceOptions(
        source="highway", env_ids=("highway-v0",), episodes=episodes, episode_seconds=6.0, targets="focal"
    )
    return [
        SceneUnit(f"highway-v0 episode {u['episode']}", lambda u=u: list(unit_scenes(options, u)))
        for u in plan_units(options)
    ]


def preloaded(unit: SceneUnit) -> SceneUnit:
    pairs = list(unit.load())
    return SceneUnit(unit.name, lambda: pairs)


def episode_meta(dataset, index: int) -> dict:
    return next(iter(dataset.storage.get_episode_metadata([index])))


@pytest.fixture(scope="module")
def written(shared_data, tmp_path_factory):
    """2 real files (AV2 parquet, Waymo ScenarioNet pkl) and 2 generated highway-env episodes, split 2 / 1 / 1."""
    root = tmp_path_factory.mktemp("minari")
    # read once: the tests compare the datasets with these very pairs (and highway-env runs once)
    units = [preloaded(u) for u in file_units(real_files(shared_data)) + highway_units()]
    summary = export_minari(units, name="fim/demo", root=root, fractions=FRACTIONS, seed=3, env_kwargs=ENV)
    return root, units, summary


@pytest.fixture
def minari_root(written, monkeypatch):
    root, units, summary = written
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    return root, units, summary


# ---------------------------------------------------------------------- pure parts
def test_split_sizes_and_draw():
    assert split_sizes(4, FRACTIONS) == (2, 1, 1)
    assert split_sizes(3, (0.8, 0.1, 0.1)) == (3, 0, 0)  # the largest remainder goes first
    assert split_sizes(10, (0.8, 0.1, 0.1)) == (8, 1, 1)
    assert split_sizes(7, (1 / 3, 1 / 3, 1 / 3)) == (3, 2, 2)
    assert sum(split_sizes(101, (0.7, 0.2, 0.1))) == 101
    a = assign_splits(50, fractions=(0.6, 0.2, 0.2), seed=7)
    assert np.array_equal(a, assign_splits(50, fractions=(0.6, 0.2, 0.2), seed=7))  # same seed, same split
    assert not np.array_equal(a, assign_splits(50, fractions=(0.6, 0.2, 0.2), seed=8))
    assert np.bincount(a, minlength=3).tolist() == [30, 10, 10]
    assert parse_fractions(" 0.8, 0.1,0.1") == (0.8, 0.1, 0.1)
    for bad in ("0.8,0.1", "0.5,0.5,0.5", "a,b,c", "-0.1,0.6,0.5", "nan,0.5,0.5"):
        with pytest.raises(ValueError, match="split fractions"):
            parse_fractions(bad)


def test_demo_actions_follow_the_cells_under_the_grid_dynamics():
    cells = np.array([[2, 2], [3, 3], [3, 3], [4, 3], [4, 2], [3, 1]])
    for moves in (MOVES_8,):
        actions = demo_actions(cells, moves=moves)
        cur = cells[0]
        for t, a in enumerate(actions):
            cur, bad = step_cells(cur, int(a), shape=(8, 8), moves=moves)
            assert not bad and cur.tolist() == cells[t + 1].tolist()
    assert demo_actions(cells[:1]).shape == (0,)
    with pytest.raises(ValueError, match="no move"):
        demo_actions(cells, moves=MOVES_4)  # a diagonal step
    with pytest.raises(ValueError, match="no move"):
        demo_actions(np.array([[0, 0], [2, 0]]))
    with pytest.raises(ValueError, match="integer array"):
        demo_actions(np.zeros((3, 2)))


def test_grid_json_round_trip_and_the_env_takes_it():
    assert grid_from_json(grid_to_json(GRID)) == GRID
    assert json.loads(json.dumps(grid_to_json(GRID))) == grid_to_json(GRID)
    env = gym.make("FiM-Grid-v0", grid=grid_to_json(GRID), horizon=4)
    assert env.unwrapped.grid == GRID
    assert grid_from_json({"height": 8, "width": 6, "resolution": 1}).agent_cell == (2, 3)
    with pytest.raises(ValueError, match="unknown keys"):
        FiMGridEnv(grid={"height": 8, "cells": 3})
    with pytest.raises(ValueError, match="whole numbers"):
        grid_from_json({"height": 8.5, "width": 6, "resolution": 1.0})
    with pytest.raises(ValueError, match="agent_cell"):
        grid_from_json({"height": 8, "width": 6, "resolution": 1.0, "agent_cell": [9, 0]})


# ---------------------------------------------------------------------- the written datasets
def test_episode_counts_and_splits_by_unit(minari_root):
    root, units, summary = minari_root
    ids = {s: f"fim/demo/{s}-v0" for s in SPLITS}
    assert summary.datasets == ids
    assert set(minari.list_local_datasets()) == set(ids.values())
    assert summary.skipped_units == {} and summary.skipped_targets == {}
    expected = assign_splits(len(units), fractions=FRACTIONS, seed=3)  # the split is this draw
    members = {}
    for k, split in enumerate(SPLITS):
        dataset = minari.load_dataset(ids[split])
        metas = [episode_meta(dataset, i) for i in dataset.episode_indices]
        members[split] = {m["unit"] for m in metas}
        assert members[split] == {u.name for u, s in zip(units, expected, strict=True) if s == k}
        # every target of every scene of the split's units, once
        targets = sorted((s.scenario_id, str(s.track_ids[t])) for u in units if u.name in members[split]
                         for s, ts in u.load() for t in ts)  # fmt: skip
        assert sorted((m["scenario_id"], m["track_id"]) for m in metas) == targets
        assert dataset.total_episodes == summary.episodes[split] == len(targets)
        assert dataset.spec.env_spec.id == "FiM-Grid-v0"
    assert [len(members[s]) for s in SPLITS] == [2, 1, 1]
    assert not set.intersection(*members.values())  # disjoint
    assert set.union(*members.values()) == {u.name for u in units}
    assert not [p for p in root.iterdir() if p.name.startswith(".")]  # no staging left behind
    meta = get_namespace_metadata("fim/demo")
    assert meta["episodes"] == summary.episodes and meta["seed"] == 3


def test_recovered_env_replays_every_episode_exactly(minari_root):
    for split in SPLITS:
        dataset = minari.load_dataset(f"fim/demo/{split}-v0")
        env = dataset.recover_environment()
        assert env.spec.id == "FiM-Grid-v0" and env.unwrapped.grid == GRID and env.unwrapped.horizon == 20
        for episode in dataset.iterate_episodes():
            meta = episode_meta(dataset, episode.id)
            obs, info = env.reset(seed=meta["seed"], options=meta["options"])
            assert info["track_id"] == meta["track_id"] and info["scene_id"] == meta["scenario_id"]
            demo = env.unwrapped.demo_cells
            cells = episode.infos["cell"]
            assert np.array_equal(cells, demo[: len(cells)])  # the episode walks the demonstration
            assert len(episode) == 20 and episode.truncations[-1] and not episode.terminations.any()
            for key in ("cell", "window", "step"):
                assert np.array_equal(obs[key], episode.observations[key][0])
            for t, action in enumerate(episode.actions):
                obs, reward, terminated, truncated, info = env.step(action)
                assert reward == episode.rewards[t]
                assert (terminated, truncated) == (episode.terminations[t], episode.truncations[t])
                assert info["cell"] == tuple(cells[t + 1]) and not info["invalid_move"]
                for key in ("cell", "window", "step"):
                    assert np.array_equal(obs[key], episode.observations[key][t + 1])
        env.close()


def test_real_episodes_are_the_training_demonstrations(minari_root, shared_data):
    """The cells of a real episode are the demo path the training sample builder gives the same target."""
    scenes = {str(path): load_scene(path) for path in real_files(shared_data)}
    config = SampleConfig(grid=GRID, plan_horizon=20, demo_future_steps=30, long_future_steps=60)
    lengths = []
    for split in SPLITS:
        dataset = minari.load_dataset(f"fim/demo/{split}-v0")
        for episode in dataset.iterate_episodes():
            meta = episode_meta(dataset, episode.id)
            scene = scenes.get(meta["unit"])
            if scene is None:
                continue
            target = scene.agent_index(meta["track_id"])
            cur = scene.current_index
            if scene.valid[target, cur + 1 : cur + 31].all():  # the builder bridges gaps, the env stops at one
                sample = build_sample(scene, target, config)
                assert np.array_equal(episode.infos["cell"], sample.demo_path)
                lengths.append(int(sample.demo_length))
    assert len(lengths) >= 5
    assert max(lengths) > 5  # targets that move: the paths are not all stays


def test_recovered_env_passes_gymnasium_check_env(minari_root):
    env = minari.load_dataset("fim/demo/test-v0").recover_environment()
    check_env(env.unwrapped, skip_render_check=True)


# ---------------------------------------------------------------------- the CLI, bad input, overwrite
def test_cli_highway(tmp_path, capsys):
    args = ["minari", "--source", "highway", "--env-ids", "highway-v0", "--episodes", "2", "--episode-seconds", "6",
            "--targets", "focal", "--split", "0.5,0.5,0", "--horizon", "12", "--observation", "window",
            "--out", "hw", "--root", str(tmp_path), "--no-progress"]  # fmt: skip
    assert data_cli(args) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed["datasets"] == {"train": "hw/train-v0", "val": "hw/val-v0"}  # the empty test split is not written
    assert printed["units"] == {"train": 1, "val": 1, "test": 0} and min(printed["episodes"].values()) >= 1
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("MINARI_DATASETS_PATH", str(tmp_path))
        dataset = minari.load_dataset("hw/val-v0")
        assert dataset.observation_space == FiMGridEnv(observation="window").observation_space
        env = dataset.recover_environment()
        episode = next(dataset.iterate_episodes())
        obs, _ = env.reset(**{k: episode_meta(dataset, 0)[k] for k in ("seed", "options")})
        assert np.array_equal(obs, episode.observations[0]) and env.unwrapped.horizon == 12
        assert episode_meta(dataset, 0)["unit"].startswith("highway-v0 episode ")


def test_cli_root_or_minari_path_and_same_seed_same_split(tmp_path, monkeypatch, capsys, shared_data):
    files = [str(p) for p in real_files(shared_data)]
    args = ["minari", "--source", "files", "--input", *files, "--targets", "focal", "--split", "0.5,0.5,0",
            "--out", "real", "--no-progress"]  # fmt: skip
    assert data_cli([*args, "--root", str(tmp_path / "a")]) == 0
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "b"))  # no --root: minari's own folder
    assert data_cli(args) == 0
    other = next(k for k in range(1, 20) if assign_splits(2, fractions=(0.5, 0.5, 0), seed=k)[0] == 1)
    assert data_cli([*args, "--seed", str(other), "--root", str(tmp_path / "c")]) == 0
    capsys.readouterr()
    units = {}
    for root in ("a", "b", "c"):
        monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / root))
        for split in ("train", "val"):
            dataset = minari.load_dataset(f"real/{split}-v0")
            units[root, split] = [episode_meta(dataset, i)["unit"] for i in dataset.episode_indices]
    assert units["a", "train"] == units["b", "train"] and units["a", "val"] == units["b", "val"]  # same seed
    assert sorted(units["a", "train"] + units["a", "val"]) == sorted(files)
    assert units["a", "train"] == [files[0]]  # seed 0 puts file 0 in train (assign_splits)
    assert units["c", "train"] == units["a", "val"] == [files[1]]  # the other seed draws the other way round


def test_bad_sources_give_clear_errors(tmp_path, capsys, shared_data):
    root = str(tmp_path / "root")
    assert data_cli(["minari", "--source", "av2", "--input", str(tmp_path / "none"), "--out", "x", "--root", root]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert data_cli(["minari", "--source", "files", "--out", "x", "--root", root]) == 2
    assert "needs --input" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    assert data_cli(["minari", "--source", "files", "--input", str(tmp_path / "empty"), "--out", "x"]) == 2
    assert "no scene files" in capsys.readouterr().err
    good = str(real_files(shared_data)[0])
    assert data_cli(["minari", "--source", "files", "--input", good, "--out", "a b", "--root", root]) == 2
    assert "no valid Minari namespace" in capsys.readouterr().err
    assert data_cli(["minari", "--source", "files", "--input", good, "--out", "xy", "--split", "1,1,1"]) == 2
    assert "sum to 1" in capsys.readouterr().err
    assert data_cli(["minari", "--source", "files", "--input", good, "--out", "xy", "--window-size", "4"]) == 2
    assert "window_size" in capsys.readouterr().err
    with pytest.raises(ValueError, match="cannot be exported"):
        export_minari(file_units([good]), name="xy", root=root, env_kwargs={"reward": np.zeros((32, 32))})
    with pytest.raises(ValueError, match="no units"):
        export_minari([], name="xy", root=root)


def test_bad_files_are_skipped_and_counted_and_datasets_are_not_overwritten(tmp_path, shared_data):
    bad = tmp_path / "in" / "scenario_broken.parquet"
    bad.parent.mkdir()
    bad.write_bytes(b"not a parquet file")
    good = real_files(shared_data)[0]
    units = file_units([good, bad], targets="focal")
    summary = export_minari(units, name="mixed", root=tmp_path / "root", fractions=(1, 0, 0))
    assert sum(summary.skipped_units.values()) == 1 and summary.episodes == {"train": 1}
    assert list(summary.datasets) == ["train"]  # empty splits are not written
    assert sorted(p.name for p in (tmp_path / "root" / "mixed").iterdir()) == ["namespace_metadata.json", "train-v0"]
    with pytest.raises(ValueError, match="exist"):
        export_minari(units, name="mixed", root=tmp_path / "root", fractions=(1, 0, 0))
    # all units unreadable: nothing written, the old dataset stays
    summary = export_minari(
        file_units([bad]), name="mixed", root=tmp_path / "root", fractions=(1, 0, 0), overwrite=True
    )
    assert summary.datasets == {} and sum(summary.skipped_units.values()) == 1
    assert (tmp_path / "root" / "mixed" / "train-v0" / "data" / "metadata.json").is_file()
    # overwrite replaces it, here with a split of two targets (target "all")
    summary = export_minari(
        file_units([good]), name="mixed", root=tmp_path / "root", fractions=(0, 1, 0), overwrite=True
    )
    counts = defaultdict(int, summary.episodes)
    assert counts["val"] == 2 and counts["train"] == 0
    assert sorted(p.name for p in (tmp_path / "root" / "mixed").iterdir()) == ["namespace_metadata.json", "val-v0"]
    assert not [p for p in (tmp_path / "root").iterdir() if p.name.startswith(".")]


def test_terminating_cell_observation_episodes_replay(tmp_path, shared_data, monkeypatch):
    """With terminate_at_goal an episode ends on the demonstration's last cell; cell observations replay too."""
    waymo = real_files(shared_data)[1]
    env_kwargs = {"terminate_at_goal": True, "observation": "cell", "horizon": 40}
    summary = export_minari(
        file_units([waymo], targets="focal"), name="goal", root=tmp_path, fractions=(0, 0, 1), env_kwargs=env_kwargs
    )
    assert summary.episodes == {"test": 1}
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path))
    dataset = minari.load_dataset("goal/test-v0")
    episode = next(dataset.iterate_episodes())
    env = dataset.recover_environment()
    obs, _ = env.reset(**{k: episode_meta(dataset, 0)[k] for k in ("seed", "options")})
    demo, length = env.unwrapped.demo_cells, env.unwrapped.demo_length
    assert 5 < length < 40 and len(episode) == length  # stops at the goal, before the horizon
    assert episode.terminations[-1] and not episode.truncations.any() and not episode.terminations[:-1].any()
    assert obs == episode.observations[0] == demo[0][0] * env.unwrapped.grid.width + demo[0][1]
    for t, action in enumerate(episode.actions):
        obs, reward, terminated, truncated, _ = env.step(action)
        assert (obs, reward, terminated, truncated) == (
            episode.observations[t + 1],
            episode.rewards[t],
            episode.terminations[t],
            episode.truncations[t],
        )
