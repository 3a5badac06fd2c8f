"""The pretrained highway-env checkpoint that ships in the package (made by configs/highway_pretrained.yaml)."""

import json

import numpy as np
import pytest

from fim_predictor import checkpoint as ckpt
from fim_predictor.predict import main as predict_main

pytestmark = pytest.mark.usefixtures("single_torch_thread")


def test_shipped_checkpoint_is_present_small_and_loads():
    assert ckpt.DEFAULT_CHECKPOINT is not None and ckpt.DEFAULT_CHECKPOINT.is_file()
    assert ckpt.DEFAULT_CHECKPOINT.stat().st_size < 20e6
    loaded = ckpt.load_checkpoint(ckpt.DEFAULT_CHECKPOINT)
    assert loaded.optimizer_state is None and loaded.metrics["brier-minFDE_6"] < loaded.metrics["cv/brier-minFDE_6"]
    model = ckpt.load_model(ckpt.DEFAULT_CHECKPOINT)
    assert not model.training and model.config.data_preset == "highway"


def test_predict_uses_the_shipped_model_by_default(tmp_path, capsys):
    from fim_env.envs.sources import load_default_scene
    from fim_env.scenes import save_scene_npz

    scene_file = tmp_path / "scene.npz"
    scene = load_default_scene()
    save_scene_npz(scene, scene_file)
    out_json, out_png = tmp_path / "p.json", tmp_path / "p.png"
    assert predict_main([str(scene_file), "--out-json", str(out_json), "--out-png", str(out_png)]) == 0
    pred = json.loads(out_json.read_text())
    assert out_png.read_bytes()[:4] == b"\x89PNG"
    assert "fim_highway.pt" in json.dumps(pred)
    traj = np.asarray([m["trajectory"] for m in pred["predictions"]])  # [K, Tf, 2], global frame
    probs = np.asarray([m["probability"] for m in pred["predictions"]])
    assert traj.shape[0] == 6 and np.isclose(probs.sum(), 1.0, atol=1e-5)
    start = scene.positions[scene.focal_index, scene.current_index]
    # the first predicted step lies within the distance a car covers in 0.1 s at highway speed (plus slack)
    assert np.linalg.norm(traj[:, 0] - start, axis=1).max() < 6.0
    # a trained model ends near the ground truth on this scene, far better than an untrained one would
    truth = scene.positions[scene.focal_index, scene.current_index + 30]
    assert np.linalg.norm(traj[:, -1] - truth, axis=1).min() < 5.0
