"""``python -m fim_predictor.predict`` / ``fim predict``: a checkpoint and one scene file -> predictions JSON + PNG.

Scene files are read by :func:`fim_env.scenes.loader.load_scene`, which picks the reader by suffix (and, for
``.csv``, by header): Argoverse 2 ``scenario_*.parquet`` (``--map`` the ``log_map_archive_*.json``; default: the
one next to it), ScenarioNet ``*.pkl``, a scene saved with ``fim_env.scenes.save_scene_npz`` (``.npz``),
Argoverse 1 ``*.csv`` (``--map`` the folder of AV1 vector maps), INTERACTION track ``*.csv`` (``--map`` the
Lanelet2 ``.osm``; default: found by the dataset layout), Waymo Open Motion TFRecords (``*.tfrecord``,
``*.tfrecord-NNNNN-of-NNNNN``) and CommonRoad ``*.xml``. A scene without lanes cannot be predicted.

Files of several scenes. A Waymo TFRecord holds several scenarios and an INTERACTION recording is cut into
windows (:func:`fim_env.scenes.loader.load_scenes`); ``--scene-index N`` picks one (default 0; the JSON's
``scene_index``), and the default output names then carry ``.sceneN`` (a Waymo shard keeps its whole name:
``x.tfrecord-00000-of-00010.scene3.prediction.json``). Other files hold one scene, index 0.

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
from fim_env.scenes.loader import SUFFIXES, is_interaction_csv, load_scene, scene_suffix, select_scene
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
from fim_predictor.submissions._io import atomic_write_json, check_output_file

__all__ = [
    "PRESET_RATES",
    "ScenePrediction",
    "load_prediction_scene",
    "main",
    "make_parser",
    "predict_scene",
    "prepare_scene",
    "read_scene_file",
]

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
    p.add_argument(
        "--checkpoint",
        default="default",
        help="checkpoint file, or a shipped one: 'default' (= 'highway'), 'highway', 'real', 'nuscenes'",
    )
    p.add_argument(
        "--map",
        help="AV2: the log_map_archive JSON (default: next to the parquet); AV1: the map folder; "
        "INTERACTION: the Lanelet2 .osm (default: found by the dataset layout)",
    )
    p.add_argument(
        "--scene-index",
        type=int,
        help="Waymo TFRecord / INTERACTION recording: which of the file's scenarios / windows (default 0)",
    )
    p.add_argument("--target", help="track id of the agent to predict (default: the scene's focal agent)")
    p.add_argument("--window", type=int, help="nuScenes: the keyframe window to predict at (default: the middle)")
    p.add_argument("--out-json", help="write the predictions here (default: <scene stem>.prediction.json)")
    p.add_argument("--out-png", help="write the figure here (default: <scene stem>.prediction.png)")
    p.add_argument("--num-grts", type=int, default=32, help="GRTs drawn (default 32)")
    p.add_argument("--device", default="auto", help="auto (CUDA if available), cpu, cuda, cuda:N")
    p.add_argument("--seed", type=int, help="rollout generator seed (default: the model's qirl.eval_seed)")
    return p


def read_scene_file(path: str | Path, *, map_file: str | None = None, scene_index: int = 0) -> Scene:
    """Read scene ``scene_index`` of a scene file as it is stored (no windowing or subsampling).

    Args:
        path: The scene file (any suffix of :data:`fim_env.scenes.loader.SUFFIXES`, Waymo shard names included).
        scene_index: Which scene of a multi-scene file (Waymo TFRecord, INTERACTION recording).
        map_file: AV2 map JSON, AV1 map folder or INTERACTION Lanelet2 ``.osm`` (None: the reader's default).

    Raises:
        FiMDataError: For an unsupported suffix, an unreadable file, or a ``scene_index`` the file does not
            have (field ``--scene-index``, saying how many scenes the file holds).
        FileNotFoundError: If the file does not exist.
        ValueError: For ``--map`` with a format that takes none.
    """
    p = Path(path)
    suffix = scene_suffix(p)
    if suffix not in SUFFIXES:
        choices = ", ".join(f"{k} ({v})" for k, v in SUFFIXES.items())
        raise FiMDataError(p, "suffix", f"one of {choices}", suffix or "none")
    if not p.is_file():
        raise FileNotFoundError(f"scene file {p} does not exist")
    if map_file is not None and suffix not in (".parquet", ".csv"):
        raise ValueError(f"--map applies to AV2 (.parquet), AV1 and INTERACTION (.csv) scenes, not {suffix}")
    try:
        if map_file is None:
            return load_scene(p, index=scene_index)
        if suffix == ".parquet":
            from fim_env.scenes import load_av2

            return select_scene(p, [load_av2(p, map_json=map_file)], scene_index)
        if is_interaction_csv(p):
            from fim_env.scenes.interaction import load_interaction

            return select_scene(p, load_interaction(p, map_osm=map_file), scene_index, what="window")
        from fim_env.scenes import load_av1

        return select_scene(p, [load_av1(p, map_dir=map_file)], scene_index)
    except FiMDataError as error:
        if error.field != "index" or error.file != str(p):
            raise
        raise FiMDataError(p, "--scene-index", error.expected, error.found) from None


def load_prediction_scene(
    path: str | Path,
    rate: float | None,
    *,
    map_file: str | None = None,
    window: int | None = None,
    scene_index: int = 0,
) -> Scene:
    """Read a scene file and bring it to the model's rate (see the module docstring).

    Args:
        path: The scene file.
        rate: Steps per second the model expects (None: keep the scene's).
        map_file: AV2 map JSON, AV1 map folder or INTERACTION Lanelet2 ``.osm``.
        window: nuScenes keyframe window.
        scene_index: Which scene of a multi-scene file (see :func:`read_scene_file`).

    Raises:
        FiMDataError: For an unsupported suffix, an unreadable file or a ``scene_index`` out of range.
        ValueError: For a window out of range, ``--window`` on a non-nuScenes scene, or a rate mismatch.
    """
    scene = read_scene_file(path, map_file=map_file, scene_index=scene_index)
    return prepare_scene(scene, rate, window=window)


def prepare_scene(scene: Scene, rate: float | None, *, window: int | None = None) -> Scene:
    """Bring a scene read by :func:`read_scene_file` to the model's rate (nuScenes: its keyframe window).

    Raises:
        ValueError: For a window out of range, ``window`` on a non-nuScenes scene, or a rate mismatch.
    """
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


def _output_stem(scene_path: Path) -> Path:
    """``scene_path`` without its suffix; a Waymo shard name (``x.tfrecord-00000-of-00010``) is kept whole."""
    return scene_path.with_suffix("") if scene_path.suffix.lower() == scene_suffix(scene_path) else scene_path


def main(argv: list[str] | None = None) -> int:
    """Run the CLI; returns the exit status (0 ok, 2 bad arguments, 1 any other error)."""
    from fim_predictor.checkpoint import CheckpointError
    from fim_predictor.plots import plot_prediction, save_figure

    args = make_parser().parse_args(argv)
    scene_path = Path(args.scene)
    index = 0 if args.scene_index is None else args.scene_index
    stem = f"{_output_stem(scene_path)}{'' if args.scene_index is None else f'.scene{index}'}"
    try:
        out_json = check_output_file(args.out_json or f"{stem}.prediction.json", "--out-json")
        out_png = check_output_file(args.out_png or f"{stem}.prediction.png", "--out-png")
        stored = read_scene_file(scene_path, map_file=args.map, scene_index=index)  # before the (slow) model load
        model, ckpt = load_predictor(args.checkpoint, resolve_device(args.device))
        scene = prepare_scene(stored, PRESET_RATES.get(model.config.data_preset), window=args.window)
        target = _target_index(scene, args.target)
        pred = predict_scene(model, scene, target, seed=args.seed)
        info = pred.to_json(scene_file=str(scene_path), scene_index=index, checkpoint=str(ckpt))
        atomic_write_json(out_json, info)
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
    except (OSError, CheckpointError, FiMDataError, ValueError, RuntimeError) as error:
        print(f"fim predict: error: {error}", file=sys.stderr)
        return 1
    probs = ", ".join(f"{p:.2f}" for p in pred.probabilities)
    print(f"{pred.scene.scenario_id} target {pred.track_id}: {len(pred.probabilities)} modes (p = {probs})")
    print(f"predictions written to {out_json}\nfigure written to {out_png}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
