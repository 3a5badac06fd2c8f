"""``python -m fim_predictor.predict`` / ``fim predict``: a checkpoint and one scene file -> predictions JSON + PNG.

Scene files (by suffix): Argoverse 2 ``scenario_*.parquet`` (``--map`` the ``log_map_archive_*.json``; default:
the one next to it), ScenarioNet ``*.pkl``, a scene saved with ``fim_env.scenes.save_scene_npz`` (``.npz``) and
Argoverse 1 ``*.csv`` (``--map`` the folder of AV1 vector maps; a scene without lanes cannot be predicted).

Time. The model predicts at the rate of its ``data_preset`` (highway / av2: 10 Hz, nuscenes: 2 Hz). A scene at a
whole multiple of that rate is subsampled around its current step; any other mismatch is an error. A nuScenes
ScenarioNet scene is cut into its 2 Hz keyframe windows (:func:`fim_env.scenes.nuscenes_windows`) and
predicted at window ``--window`` (default: the middle one): a 2 Hz model sees that window, a 10 Hz model the
10 Hz scene with the window's keyframe as current step.

Target: ``--target TRACK_ID``, default the scene's focal agent. A target without a known future is predicted
with a placeholder future (see :func:`fim_predictor.inference.scene_sample`); the JSON's ``ground_truth`` is
then null. Everything in the JSON is in the scene file's global (city/map) frame, metres.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from fim_env.errors import FiMDataError
from fim_env.grid import GridSpec
from fim_env.scenes.loader import SUFFIXES
from fim_env.scenes.scene import Scene
from fim_predictor.data.dataset import collate_samples
from fim_predictor.inference import (
    load_predictor,
    resolve_device,
    rollout_generator,
    run_model,
    scene_sample,
    to_world_batch,
)
from fim_predictor.model.fim import FiMModel
from fim_predictor.submissions._io import atomic_write_json

__all__ = ["PRESET_RATES", "ScenePrediction", "load_prediction_scene", "main", "make_parser", "predict_scene"]

PRESET_RATES: dict[str, float] = {"highway": 10.0, "av2": 10.0, "nuscenes": 2.0}
"""Steps per second of the data each model preset is trained on."""


@dataclass
class ScenePrediction:
    """One target's prediction in the scene's global frame.

    Attributes:
        scene: The scene as the model saw it (after windowing / subsampling).
        target: Agent index of the target in ``scene``.
        trajectories: ``[K, Tf, 2]`` predicted trajectories, most probable first.
        probabilities: ``[K]`` descending.
        ground_truth: ``[Tf, 2]`` the target's future where known (NaN at unobserved steps), else None.
        reward: ``[H, W]`` reward map in the target frame (``qirl`` models), else None.
        grts: ``[L, H_plan + 1, 2]`` GRT cell centres (``qirl`` models), else None.
        grid: The target's grid.
    """

    scene: Scene
    target: int
    trajectories: np.ndarray
    probabilities: np.ndarray
    ground_truth: np.ndarray | None
    reward: np.ndarray | None
    grts: np.ndarray | None
    grid: GridSpec

    @property
    def track_id(self) -> str:
        """The target's track id."""
        return str(self.scene.track_ids[self.target])

    def to_json(self, **extra: Any) -> dict[str, Any]:
        """A JSON-able dict (``extra`` keys are added at the top)."""
        s, cur = self.scene, self.scene.current_index
        gt = (
            None
            if self.ground_truth is None
            else [None if np.isnan(p).any() else p.tolist() for p in self.ground_truth]
        )
        return {
            **extra,
            "scenario_id": s.scenario_id,
            "source": s.source,
            "track_id": self.track_id,
            "frame": "global (the scene file's city/map frame), metres",
            "frame_rate": s.frame_rate,
            "current_position": s.positions[self.target, cur].tolist(),
            "current_heading": float(s.headings[self.target, cur]),
            "window": s.metadata.get("window"),
            "window_index": s.metadata.get("window_index"),
            "num_modes": len(self.probabilities),
            "predictions": [
                {"rank": r, "probability": float(p), "trajectory": t.tolist()}
                for r, (p, t) in enumerate(zip(self.probabilities, self.trajectories, strict=True))
            ],
            "ground_truth": gt,
        }


def make_parser() -> argparse.ArgumentParser:
    """The argument parser."""
    p = argparse.ArgumentParser(
        prog="fim predict",
        description="Predict one agent of a scene file with a FiM checkpoint; write a JSON and a PNG.",
        epilog="example: fim predict --checkpoint best.pt scenario_X.parquet --out-json p.json --out-png p.png",
    )
    p.add_argument("scene", help=f"scene file: {', '.join(f'{k} ({v})' for k, v in SUFFIXES.items())}")
    p.add_argument("--checkpoint", default="default", help="checkpoint file, or 'default' for the shipped model")
    p.add_argument("--map", help="AV2: the log_map_archive JSON (default: next to the parquet); AV1: the map folder")
    p.add_argument("--target", help="track id of the agent to predict (default: the scene's focal agent)")
    p.add_argument("--window", type=int, help="nuScenes: the keyframe window to predict at (default: the middle)")
    p.add_argument("--out-json", help="write the predictions here (default: <scene stem>.prediction.json)")
    p.add_argument("--out-png", help="write the figure here (default: <scene stem>.prediction.png)")
    p.add_argument("--num-grts", type=int, default=32, help="GRTs drawn (default 32)")
    p.add_argument("--device", default="auto", help="auto (CUDA if available), cpu, cuda, cuda:N")
    p.add_argument("--seed", type=int, help="rollout generator seed (default: the model's qirl.eval_seed)")
    return p


def load_prediction_scene(
    path: str | Path, rate: float | None, *, map_file: str | None = None, window: int | None = None
) -> Scene:
    """Read a scene file and bring it to the model's rate (see the module docstring).

    Args:
        path: The scene file.
        rate: Steps per second the model expects (None: keep the scene's).
        map_file: AV2 map JSON or AV1 map folder.
        window: nuScenes keyframe window.

    Raises:
        FiMDataError: For an unsupported suffix or an unreadable file.
        ValueError: For a window out of range, ``--window`` on a non-nuScenes scene, or a rate mismatch.
    """
    p = Path(path)
    suffix = p.suffix.lower()
    if suffix not in SUFFIXES:
        choices = ", ".join(f"{k} ({v})" for k, v in SUFFIXES.items())
        raise FiMDataError(p, "suffix", f"one of {choices}", suffix or "none")
    if not p.is_file():
        raise FileNotFoundError(f"scene file {p} does not exist")
    if map_file is not None and suffix not in (".parquet", ".csv"):
        raise ValueError(f"--map applies to AV2 (.parquet) and AV1 (.csv) scenes, not {suffix}")
    if suffix == ".parquet":
        from fim_env.scenes import load_av2

        scene = load_av2(p, map_json=map_file)
    elif suffix == ".csv":
        from fim_env.scenes import load_av1

        scene = load_av1(p, map_dir=map_file)
    else:
        from fim_env.scenes import load_scene

        scene = load_scene(p)
    if scene.source == "scenarionet/nuscenes" and scene.metadata.get("window") is None:
        return _nuscenes_window(scene, rate, window)
    if window is not None:
        raise ValueError(f"--window applies to nuScenes ScenarioNet scenes, not {scene.source}")
    return _match_rate(scene, rate)


def _nuscenes_window(scene: Scene, rate: float | None, window: int | None) -> Scene:
    from fim_env.scenes.scenarionet import NUSCENES_KEYFRAME_OFFSET, nuscenes_windows

    windows = nuscenes_windows(scene)
    if not windows:
        raise ValueError(f"{scene.source_file}: too short for a nuScenes prediction window (2 s + 6 s)")
    w = len(windows) // 2 if window is None else window
    if not 0 <= w < len(windows):
        raise ValueError(f"--window {w} out of range: the scene has {len(windows)} windows (0..{len(windows) - 1})")
    chosen = windows[w]
    chosen = dataclasses.replace(chosen, metadata={**chosen.metadata, "window_index": w})
    if rate is None or abs(rate - chosen.frame_rate) < 1e-6:
        return chosen
    if abs(scene.frame_rate - rate) > 1e-6:
        raise ValueError(
            f"the checkpoint predicts at {rate:g} Hz; nuScenes scenes are read at 10 Hz or in 2 Hz windows"
        )
    keyframe = chosen.metadata["window"][0] + chosen.current_index  # keyframe index of the current step
    current = NUSCENES_KEYFRAME_OFFSET + round(scene.frame_rate / 2.0) * keyframe
    return dataclasses.replace(scene, current_index=current, metadata=chosen.metadata)


def _match_rate(scene: Scene, rate: float | None) -> Scene:
    if rate is None or abs(scene.frame_rate - rate) < 1e-6:
        return scene
    ratio = scene.frame_rate / rate
    stride = round(ratio)
    if stride < 2 or abs(ratio - stride) > 1e-6:
        raise ValueError(
            f"the scene is at {scene.frame_rate:g} Hz but the checkpoint predicts at {rate:g} Hz; "
            "use a checkpoint trained on data at this rate"
        )
    return scene.subsample(stride, offset=scene.current_index % stride)


def _target_index(scene: Scene, track_id: str | None) -> int:
    if track_id is None:
        return scene.focal_index
    try:
        return scene.agent_index(track_id)
    except FiMDataError:
        some = ", ".join(map(str, scene.track_ids[scene.target_indices][:8]))
        raise FiMDataError(
            scene.source_file or scene.scenario_id,
            "--target",
            f"a track id of the scene (e.g. the targets {some})",
            repr(track_id),
        ) from None


@torch.no_grad()
def predict_scene(model: FiMModel, scene: Scene, target: int, *, seed: int | None = None) -> ScenePrediction:
    """Predict one agent of a scene (already at the model's rate).

    Raises:
        FiMDataError: If the target is not observed at the current step or the map has no lanes.
        ValueError: If the sample does not fit the model.
    """
    config = model.config
    sample, known = scene_sample(scene, target, config.sample_config())
    batch = collate_samples([sample])
    out = run_model(model, batch, generator=rollout_generator(model, seed))
    origin, theta = batch.origin.numpy(), batch.theta.numpy()
    order = torch.argsort(out.probabilities[0].cpu(), descending=True, stable=True)
    traj = to_world_batch(out.trajectories[:, order], origin, theta)[0]
    truth = None
    if known:
        fut = to_world_batch(batch.future, origin, theta)[0]
        truth = np.where(batch.future_mask[0].numpy()[:, None], fut, np.nan)
    grts = None if out.grt_positions is None else to_world_batch(out.grt_positions, origin, theta)[0]
    reward = None if out.reward is None else out.reward[0].float().cpu().numpy()
    return ScenePrediction(
        scene=scene,
        target=target,
        trajectories=traj,
        probabilities=out.probabilities[0, order].float().cpu().numpy(),
        ground_truth=truth,
        reward=reward,
        grts=grts,
        grid=config.grid.spec,
    )


def main(argv: list[str] | None = None) -> int:
    """Run the CLI; returns the exit status (0 ok, 2 bad arguments, 1 any other error)."""
    from fim_predictor.checkpoint import CheckpointError
    from fim_predictor.plots import plot_prediction, save_figure

    args = make_parser().parse_args(argv)
    scene_path = Path(args.scene)
    try:
        if scene_path.suffix.lower() not in SUFFIXES:  # before the (slow) model load
            load_prediction_scene(scene_path, None)
        model, ckpt = load_predictor(args.checkpoint, resolve_device(args.device))
        rate = PRESET_RATES.get(model.config.data_preset)
        scene = load_prediction_scene(scene_path, rate, map_file=args.map, window=args.window)
        target = _target_index(scene, args.target)
        pred = predict_scene(model, scene, target, seed=args.seed)
        stem = scene_path.with_suffix("")
        out_json = Path(args.out_json or f"{stem}.prediction.json")
        out_png = Path(args.out_png or f"{stem}.prediction.png")
        atomic_write_json(out_json, pred.to_json(scene_file=str(scene_path), checkpoint=str(ckpt)))
        ax = plot_prediction(
            pred.scene,
            pred.target,
            pred.trajectories,
            pred.probabilities,
            grid=pred.grid,
            reward=pred.reward,
            grts=pred.grts,
            num_grts=args.num_grts,
        )
        save_figure(ax.figure, out_png)
    except (FileNotFoundError, CheckpointError, FiMDataError, ValueError, RuntimeError) as error:
        print(f"fim predict: error: {error}", file=sys.stderr)
        return 1
    probs = ", ".join(f"{p:.2f}" for p in pred.probabilities)
    print(f"{pred.scene.scenario_id} target {pred.track_id}: {len(pred.probabilities)} modes (p = {probs})")
    print(f"predictions written to {out_json}\nfigure written to {out_png}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
