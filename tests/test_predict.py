import errno
import json
import os

import numpy as np
import pytest
import torch
from scene_factory import straight_scene
from test_model_support import one_torch_thread, tiny_config  # noqa: F401 - autouse fixture

from fim_env.geometry import to_local, to_world
from fim_env.scenes import load_av2, load_scenarionet, nuscenes_windows, save_scene_npz
from fim_predictor import checkpoint as ckpt_module
from fim_predictor.checkpoint import Checkpoint, save_checkpoint
from fim_predictor.cli import main as fim_main
from fim_predictor.data.dataset import collate_samples
from fim_predictor.inference import run_model, scene_sample
from fim_predictor.model import FiMModel
from fim_predictor.plots import grid_corners_world, plot_prediction
from fim_predictor.predict import main, predict_scene

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(autouse=True)
def mpl_config(tmp_path, monkeypatch):
    monkeypatch.setenv("MPLCONFIGDIR", str(tmp_path / "mpl"))


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory):
    root = tmp_path_factory.mktemp("ckpt")
    torch.manual_seed(0)
    out = {}
    for name, config in {
        "10hz": tiny_config(),
        "2hz": tiny_config(data_preset="nuscenes", history_steps=5, future_steps=12),
    }.items():
        out[name] = save_checkpoint(
            root / f"{name}.pt", Checkpoint(config=config, model_state=FiMModel(config).state_dict())
        )
    return out


@pytest.fixture(scope="module")
def av2_file(shared_data):
    return sorted((shared_data / "argoverse2" / "forecasting_scenarios").glob("*/scenario_*.parquet"))[0]


@pytest.fixture(scope="module")
def nus_file(shared_data):
    return shared_data / "nuscenes_scenarionet" / "nuscenes_1" / "sd_nuscenes_v1.0-mini_scene-0553.pkl"


def run(capsys, tmp_path, *argv):
    code = main(
        [
            *map(str, argv),
            "--device",
            "cpu",
            "--out-json",
            str(tmp_path / "p.json"),
            "--out-png",
            str(tmp_path / "p.png"),
        ]
    )
    out = capsys.readouterr()
    return code, out.out, out.err


def read_outputs(tmp_path):
    png = (tmp_path / "p.png").read_bytes()
    assert png.startswith(PNG_MAGIC) and len(png) > 10_000
    return json.loads((tmp_path / "p.json").read_text())


def test_predict_av2(checkpoints, av2_file, capsys, tmp_path):
    code, out, err = run(capsys, tmp_path, "--checkpoint", checkpoints["10hz"], av2_file)
    assert code == 0, err
    data = read_outputs(tmp_path)
    scene = load_av2(av2_file)
    cur, focal = scene.current_index, scene.focal_index
    assert data["scenario_id"] == scene.scenario_id and data["track_id"] == scene.focal_track_id
    assert np.allclose(data["current_position"], scene.positions[focal, cur])
    probs = [p["probability"] for p in data["predictions"]]
    assert len(probs) == 3 and np.isclose(sum(probs), 1.0, atol=1e-5) and probs == sorted(probs, reverse=True)
    assert np.asarray(data["predictions"][0]["trajectory"]).shape == (8, 2)
    # the ground truth went scene -> target frame -> scene: it must be the scene's own future
    assert np.allclose(data["ground_truth"], scene.positions[focal, cur + 1 : cur + 9], atol=1e-3)
    assert scene.focal_track_id in out


def test_predict_nuscenes_at_10_and_2_hz(checkpoints, nus_file, capsys, tmp_path):
    scene = load_scenarionet(nus_file)
    windows = nuscenes_windows(scene)
    code, _, err = run(capsys, tmp_path, "--checkpoint", checkpoints["10hz"], nus_file)
    assert code == 0, err
    data = read_outputs(tmp_path)
    middle = len(windows) // 2
    assert data["frame_rate"] == 10.0 and data["window_index"] == middle and data["track_id"] == "ego"
    keyframe = windows[middle]
    assert np.allclose(data["current_position"], keyframe.positions[keyframe.focal_index, keyframe.current_index])
    target = "d2583621ada8434c9b7265403b95054f"
    code, _, err = run(
        capsys, tmp_path, "--checkpoint", checkpoints["2hz"], nus_file, "--target", target, "--window", middle
    )
    assert code == 0, err
    data = read_outputs(tmp_path)
    w = windows[middle]
    i = w.agent_index(target)
    assert data["frame_rate"] == 2.0 and data["window_index"] == middle and data["track_id"] == target
    assert np.allclose(data["ground_truth"], w.positions[i, w.current_index + 1 :], atol=1e-3)


def test_predict_subsamples_a_10_hz_scene_for_a_2_hz_model(checkpoints, av2_file, capsys, tmp_path):
    code, _, err = run(capsys, tmp_path, "--checkpoint", checkpoints["2hz"], av2_file)
    assert code == 0, err
    data = read_outputs(tmp_path)
    assert data["frame_rate"] == 2.0 and len(data["ground_truth"]) == 12


def test_predictions_are_the_model_output_in_the_global_frame(checkpoints):
    from fim_predictor.checkpoint import load_model

    model = load_model(checkpoints["10hz"])
    scene = straight_scene(num_agents=3, heading=2.2, speed=9.0)
    pred = predict_scene(model, scene, 1)
    origin, theta = scene.positions[1, scene.current_index], scene.headings[1, scene.current_index]
    sample, known = scene_sample(scene, 1, model.config.sample_config())
    out = run_model(model, collate_samples([sample]))
    order = torch.argsort(out.probabilities[0], descending=True, stable=True)
    assert known and np.allclose(to_local(pred.trajectories, origin, theta), out.trajectories[0, order], atol=1e-4)
    assert np.allclose(to_local(pred.grts, origin, theta), out.grt_positions[0], atol=1e-4)
    assert np.allclose(pred.grts[:, 0], origin)  # every GRT starts at the target's cell
    corners = grid_corners_world(pred.grid, origin, theta)
    centre = corners[:-1, :-1] + corners[1:, 1:] + corners[1:, :-1] + corners[:-1, 1:]
    assert np.allclose(centre / 4, to_world(pred.grid.cell_centres(), origin, theta))
    ax = plot_prediction(
        scene, 1, pred.trajectories, pred.probabilities, grid=pred.grid, reward=pred.reward, grts=pred.grts
    )
    x0, x1, y0, y1 = pred.grid.extent  # the heatmap image's corners land on the grid's corners
    placed = (ax.images[0].get_transform() - ax.transData).transform([[x0, y0], [x1, y0], [x0, y1], [x1, y1]])
    assert np.allclose(placed, corners[[0, -1, 0, -1], [0, 0, -1, -1]], atol=1e-6)
    forward = corners[-1, pred.grid.width // 2] - corners[0, pred.grid.width // 2]  # along +i = the heading
    assert np.isclose(np.arctan2(forward[1], forward[0]), theta)


def test_scene_without_future(checkpoints, capsys, tmp_path):
    path = save_scene_npz(straight_scene(steps=20, current_index=19), tmp_path / "scene.npz")
    code, _, err = run(capsys, tmp_path, "--checkpoint", checkpoints["10hz"], path, "--target", "a2")
    assert code == 0, err
    data = read_outputs(tmp_path)
    assert data["ground_truth"] is None and data["track_id"] == "a2" and len(data["predictions"]) == 3


def test_bad_inputs(checkpoints, av2_file, nus_file, capsys, tmp_path, monkeypatch):
    ckpt = checkpoints["10hz"]
    code, _, err = run(capsys, tmp_path, "--checkpoint", ckpt, av2_file, "--target", "no-such-track")
    assert code == 1 and "--target" in err and "no-such-track" in err
    (tmp_path / "scene.txt").write_text("x")
    code, _, err = run(capsys, tmp_path, "--checkpoint", tmp_path / "missing.pt", tmp_path / "scene.txt")
    assert code == 1 and "suffix" in err and ".parquet" in err
    code, _, err = run(capsys, tmp_path, "--checkpoint", tmp_path / "missing.pt", av2_file)
    assert code == 1 and "does not exist" in err
    code, _, err = run(capsys, tmp_path, "--checkpoint", ckpt, nus_file, "--window", 999)
    assert code == 1 and "out of range" in err
    code, _, err = run(capsys, tmp_path, "--checkpoint", ckpt, nus_file, "--map", av2_file)
    assert code == 1 and "--map" in err
    (tmp_path / "bad.pt").write_bytes(b"garbage")
    code, _, err = run(capsys, tmp_path, "--checkpoint", tmp_path / "bad.pt", av2_file)
    assert code == 1 and "not a FiM checkpoint" in err
    monkeypatch.setattr(ckpt_module, "DEFAULT_CHECKPOINT", None)
    code, _, err = run(capsys, tmp_path, av2_file)
    assert code == 1 and "fim train --config configs/highway.yaml" in err
    assert not (tmp_path / "p.json").exists() and not (tmp_path / "p.png").exists()


def test_fim_front(capsys):
    with pytest.raises(SystemExit) as info:
        fim_main(["predict", "--help"])
    assert info.value.code == 0 and "--out-png" in capsys.readouterr().out


@pytest.mark.parametrize("fault", ["json_is_dir", "png_is_dir", "parent_is_file", "disk_full"])
def test_unwritable_outputs_are_clean_errors(checkpoints, capsys, tmp_path, monkeypatch, fault):
    scene = save_scene_npz(straight_scene(), tmp_path / "scene.npz")
    out_json, out_png = tmp_path / "p.json", tmp_path / "p.png"
    want = {"json_is_dir": "--out-json", "png_is_dir": "--out-png", "parent_is_file": "is a file, not a folder",
            "disk_full": "could not write"}[fault]  # fmt: skip
    if fault == "json_is_dir":
        out_json.mkdir()
    elif fault == "png_is_dir":
        out_png.mkdir()
    elif fault == "parent_is_file":
        (tmp_path / "f").write_text("x")
        out_json = tmp_path / "f" / "p.json"
    else:

        def full(fd):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

        monkeypatch.setattr(os, "fsync", full)
    argv = ["--checkpoint", checkpoints["10hz"], scene, "--device", "cpu", "--out-json", out_json, "--out-png", out_png]
    code = main(list(map(str, argv)))
    err = capsys.readouterr().err
    assert code == 1 and want in err and "Traceback" not in err
    assert not list(tmp_path.glob(".*.tmp"))


# ---------------------------------------------------------------------------------------------------- new formats
@pytest.fixture(scope="module")
def new_format_files(shared_data):
    interaction = shared_data / "interaction"
    files = {
        "waymo": shared_data / "waymo_open_motion" / "motion_data_one_scenario.tfrecord",
        "interaction": interaction / "recorded_trackfiles" / "DR_USA_Intersection_EP0" / "vehicle_tracks_000.csv",
        "osm": interaction / "maps" / "DR_USA_Intersection_EP0.osm",
        "commonroad": shared_data / "commonroad_ngsim" / "USA_US101-4_1_T-1.xml",
    }
    missing = [str(p) for p in files.values() if not p.is_file()]
    if missing:
        pytest.skip(f"shared files not found: {missing}")
    return files


def assert_predicts(data, scene):
    """The JSON is a prediction of ``scene``'s focal agent, with its own future as the ground truth."""
    cur, focal = scene.current_index, scene.focal_index
    assert data["scenario_id"] == scene.scenario_id and data["track_id"] == str(scene.track_ids[focal])
    assert np.allclose(data["current_position"], scene.positions[focal, cur])
    assert np.allclose(data["ground_truth"], scene.positions[focal, cur + 1 : cur + 9], atol=1e-3)
    assert len(data["predictions"]) == 3


def read_outputs_named(stem):
    png = stem.with_name(stem.name + ".png").read_bytes()
    assert png.startswith(PNG_MAGIC) and len(png) > 10_000
    return json.loads(stem.with_name(stem.name + ".json").read_text())


def test_predict_picks_a_scenario_of_a_waymo_shard(checkpoints, new_format_files, capsys, tmp_path):
    from fim_env.scenes.loader import load_scenes

    shard = tmp_path / "validation.tfrecord-00000-of-00150"  # two records: the shared scenario twice
    shard.write_bytes(new_format_files["waymo"].read_bytes() * 2)
    code = main(["--checkpoint", str(checkpoints["10hz"]), str(shard), "--device", "cpu", "--scene-index", "1"])
    err = capsys.readouterr().err
    assert code == 0, err
    # default output names keep the whole shard name (its shards would share a stem) and carry the index
    data = read_outputs_named(tmp_path / "validation.tfrecord-00000-of-00150.scene1.prediction")
    assert data["scene_index"] == 1 and data["source"] == "womd"
    assert_predicts(data, load_scenes(shard)[1])
    code, _, err = run(capsys, tmp_path, "--checkpoint", checkpoints["10hz"], shard, "--scene-index", 2)
    assert code == 1 and str(shard) in err and "--scene-index" in err and "holds 2 scenarios" in err
    assert "Traceback" not in err and not (tmp_path / "p.json").exists()


def test_predict_picks_a_window_of_an_interaction_recording(checkpoints, new_format_files, capsys, tmp_path):
    from fim_env.scenes.interaction import load_interaction

    csv_file = new_format_files["interaction"]
    windows = load_interaction(csv_file)
    code, _, err = run(capsys, tmp_path, "--checkpoint", checkpoints["10hz"], csv_file, "--scene-index", 3)
    assert code == 0, err  # an INTERACTION .csv is not sent to the Argoverse 1 reader
    data = read_outputs(tmp_path)
    assert data["scene_index"] == 3 and data["source"] == "interaction"
    assert_predicts(data, windows[3])
    argv = ["--checkpoint", checkpoints["10hz"], csv_file, "--map", new_format_files["osm"]]
    code, _, err = run(capsys, tmp_path, *argv, "--scene-index", 3)
    assert code == 0, err
    assert_predicts(read_outputs(tmp_path), windows[3])
    code, _, err = run(capsys, tmp_path, *argv, "--scene-index", len(windows))
    assert code == 1 and str(csv_file) in err and f"holds {len(windows)} windows" in err


def test_predict_commonroad_and_single_scene_index(checkpoints, new_format_files, capsys, tmp_path):
    from fim_env.scenes.commonroad import load_commonroad

    xml = new_format_files["commonroad"]
    code, _, err = run(capsys, tmp_path, "--checkpoint", checkpoints["10hz"], xml)
    assert code == 0, err
    data = read_outputs(tmp_path)
    assert data["scene_index"] == 0 and data["source"] == "commonroad"
    assert_predicts(data, load_commonroad(xml))
    (tmp_path / "p.json").unlink()
    # checked before the checkpoint is read: a missing checkpoint is not the error reported
    code, _, err = run(capsys, tmp_path, "--checkpoint", tmp_path / "missing.pt", xml, "--scene-index", 1)
    assert code == 1 and str(xml) in err and "--scene-index" in err and "holds 1 scene" in err
    code, _, err = run(capsys, tmp_path, "--checkpoint", checkpoints["10hz"], xml, "--map", new_format_files["osm"])
    assert code == 1 and "--map" in err and not (tmp_path / "p.json").exists()
