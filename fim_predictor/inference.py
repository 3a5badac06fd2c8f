"""Running a FiM model for evaluation and prediction: checkpoints, devices, batches, and the global frame.

The model predicts in each sample's target-centric frame (the target at the origin facing +x); a sample's
``origin`` and ``theta`` are the target's pose in the scene (city) frame, so :func:`to_world_batch` maps every
prediction back with :func:`fim_env.geometry.to_world`.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from fim_env.geometry import to_world
from fim_env.sample import SampleConfig, TargetSample, build_sample
from fim_env.scenes.scene import Scene
from fim_predictor.data.dataset import Batch, collate_samples
from fim_predictor.model.fim import FiMModel
from fim_predictor.model.output import FiMOutput

__all__ = [
    "TRAIN_HINT",
    "Predictions",
    "iterate_batches",
    "load_predictor",
    "resolve_checkpoint",
    "set_threads",
    "resolve_device",
    "rollout_generator",
    "run_model",
    "scene_sample",
    "to_world_batch",
]

TRAIN_HINT = "train one with `fim train --config configs/highway.yaml` and pass --checkpoint PATH"


def set_threads(count: int | None) -> None:
    """Limit torch's CPU threads to ``count`` (``None`` keeps torch's default, one per core).

    Two jobs side by side at the default oversubscribe the cores: on this project's 2-core machine two
    `fim calibrate` runs at 2 threads each had not finished after 7 min, against about 75 s each at one thread.

    Raises:
        ValueError: For a count below 1.
    """
    if count is None:
        return
    if count < 1:
        raise ValueError(f"--threads must be >= 1, got {count}")
    torch.set_num_threads(int(count))


def resolve_device(name: str | torch.device = "auto") -> torch.device:
    """``"auto"`` -> CUDA when available, else CPU; anything else as ``torch.device``.

    Raises:
        ValueError: For an unknown device name, or CUDA requested on a machine without it.
    """
    if isinstance(name, torch.device):
        return name
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        device = torch.device(name)
    except RuntimeError as error:
        raise ValueError(f"unknown device {name!r} (use auto, cpu, cuda or cuda:N)") from error
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device {name!r} requested but CUDA is not available here; use --device cpu")
    return device


def resolve_checkpoint(value: str | os.PathLike[str] | None) -> Path:
    """The checkpoint file: a path, the shipped default for ``None`` / ``"default"``, or a shipped one by name.

    Names are the keys of :data:`fim_predictor.checkpoint.SHIPPED` (``"highway"``, ``"real"``); a file of that
    name in the working directory is taken as a path (it wins over the name).

    Raises:
        FileNotFoundError: If the default or a named checkpoint is asked for and the package ships none, or the path
            does not exist.
    """
    from fim_predictor import checkpoint

    if value is None or str(value) == "default":
        if checkpoint.DEFAULT_CHECKPOINT is None:
            raise FileNotFoundError(f"this installation ships no pretrained checkpoint; {TRAIN_HINT}")
        return Path(checkpoint.DEFAULT_CHECKPOINT)
    path = Path(value)
    if not path.is_file() and str(value) in checkpoint.SHIPPED:
        shipped = checkpoint.SHIPPED[str(value)]
        if not shipped.is_file():
            raise FileNotFoundError(f"this installation ships no {value!r} checkpoint ({shipped}); {TRAIN_HINT}")
        return shipped
    if not path.is_file():
        names = ", ".join(sorted(checkpoint.SHIPPED))
        raise FileNotFoundError(f"checkpoint {path} does not exist (nor is it a shipped name: {names}); {TRAIN_HINT}")
    return path


def load_predictor(value: str | os.PathLike[str] | None, device: str | torch.device = "cpu") -> tuple[FiMModel, Path]:
    """Load a model in eval mode from a checkpoint path (or the default); returns ``(model, path)``.

    Raises:
        FileNotFoundError: As :func:`resolve_checkpoint`.
        fim_predictor.checkpoint.CheckpointError: For a corrupt or unusable checkpoint.
    """
    from fim_predictor.checkpoint import load_model

    path = resolve_checkpoint(value)
    return load_model(path, device=resolve_device(device)), path


def rollout_generator(model: FiMModel, seed: int | None = None) -> torch.Generator:
    """A generator for the GRT rollouts on the model's device (seed: ``qirl.eval_seed`` by default)."""
    device = next(model.parameters()).device
    return torch.Generator(device=device).manual_seed(model.config.qirl.eval_seed if seed is None else int(seed))


@torch.no_grad()
def run_model(model: FiMModel, batch: Batch, *, generator: torch.Generator | None = None) -> FiMOutput:
    """The model's output on a batch, in eval mode without gradients (the batch is moved to the model's device)."""
    device = next(model.parameters()).device
    if model.training:
        model.eval()
    return model(batch.to(device), generator=generator)


def iterate_batches(dataset: torch.utils.data.Dataset, batch_size: int) -> Iterator[Batch]:
    """Batches of consecutive samples, in dataset order (deterministic; no workers)."""
    if batch_size < 1:
        raise ValueError(f"batch size must be >= 1, got {batch_size}")
    n = len(dataset)  # type: ignore[arg-type]
    for start in range(0, n, batch_size):
        yield collate_samples([dataset[i] for i in range(start, min(n, start + batch_size))])


def to_world_batch(points: np.ndarray | torch.Tensor, origin: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """Map ``[B, ..., 2]`` target-frame points to the scene frame, each sample with its own pose.

    Args:
        points: ``[B, ..., 2]`` metres in each sample's target frame.
        origin: ``[B, 2]`` target positions in the scene frame.
        theta: ``[B]`` target headings in the scene frame.

    Returns:
        ``[B, ..., 2]`` float64 scene-frame points.
    """
    pts = points.detach().cpu().double().numpy() if isinstance(points, torch.Tensor) else np.asarray(points, float)
    org = np.asarray(origin.cpu() if isinstance(origin, torch.Tensor) else origin, np.float64)
    th = np.asarray(theta.cpu() if isinstance(theta, torch.Tensor) else theta, np.float64)
    return np.stack([to_world(pts[b], org[b], float(th[b])) for b in range(len(pts))]) if len(pts) else pts


@dataclass
class Predictions:
    """Predictions of many samples, in the target frame, with what is needed to place them in the scene frame.

    Attributes:
        scenario_id: ``[N]`` scenario ids.
        track_id: ``[N]`` target track ids.
        source: ``[N]`` sample sources.
        origin: ``[N, 2]`` target positions (scene frame).
        theta: ``[N]`` target headings (scene frame).
        trajectories: ``[N, K, Tf, 2]`` target-frame trajectories.
        probabilities: ``[N, K]``.
    """

    scenario_id: list[str]
    track_id: list[str]
    source: list[str]
    origin: np.ndarray
    theta: np.ndarray
    trajectories: np.ndarray
    probabilities: np.ndarray

    @classmethod
    def from_batch(cls, batch: Batch, trajectories: torch.Tensor, probabilities: torch.Tensor) -> Predictions:
        """Wrap one batch's predictions (tensors are copied to numpy)."""
        return cls(
            list(batch.scenario_id),
            list(batch.track_id),
            list(batch.source),
            batch.origin.cpu().numpy().astype(np.float64),
            batch.theta.cpu().numpy().astype(np.float64),
            trajectories.detach().float().cpu().numpy(),
            probabilities.detach().float().cpu().numpy(),
        )

    @classmethod
    def concat(cls, parts: list[Predictions]) -> Predictions:
        """All parts in order.

        Raises:
            ValueError: If there are no parts.
        """
        if not parts:
            raise ValueError("no predictions to concatenate")
        return cls(
            [s for p in parts for s in p.scenario_id],
            [t for p in parts for t in p.track_id],
            [s for p in parts for s in p.source],
            np.concatenate([p.origin for p in parts]),
            np.concatenate([p.theta for p in parts]),
            np.concatenate([p.trajectories for p in parts]),
            np.concatenate([p.probabilities for p in parts]),
        )

    def world_trajectories(self) -> np.ndarray:
        """``[N, K, Tf, 2]`` trajectories in the scene (global/city) frame."""
        return to_world_batch(self.trajectories, self.origin, self.theta)


def scene_sample(scene: Scene, target: int, config: SampleConfig) -> tuple[TargetSample, bool]:
    """The sample of one target of a scene, also when the target's future is unknown.

    :func:`fim_env.sample.build_sample` needs at least one observed future step (for the supervision targets).
    For a scene without one (a test split), the target is given a placeholder constant-velocity future so the
    sample can be built; the model's prediction does not depend on it, and ``future_known`` is False.

    Returns:
        ``(sample, future_known)``.

    Raises:
        fim_env.errors.FiMDataError: If the target is not observed at the current step, or the map has no lanes.
    """
    scene.require_target_present(target)
    cur = scene.current_index
    known = bool(scene.valid[target, cur + 1 : cur + 1 + config.future_steps].any())
    if not known:
        scene = _placeholder_future(scene, target, config.long_future_steps)
    return build_sample(scene, target, config), known


def _placeholder_future(scene: Scene, target: int, steps: int) -> Scene:
    """``scene`` cut at its current step and extended by ``steps`` steps in which only ``target`` is observed."""
    cur = scene.current_index
    keep = slice(0, cur + 1)
    dt = 1.0 / scene.frame_rate
    n = scene.num_agents
    pos = np.zeros((n, steps, 2))
    pos[target] = scene.positions[target, cur] + scene.velocities[target, cur] * dt * np.arange(1, steps + 1)[:, None]
    valid = np.zeros((n, steps), bool)
    valid[target] = True

    def hold(a: np.ndarray) -> np.ndarray:  # the current value repeated over the added steps
        return np.concatenate([a[:, keep], np.repeat(a[:, cur : cur + 1], steps, axis=1)], axis=1)

    return dataclasses.replace(
        scene,
        timestamps=np.concatenate([scene.timestamps[keep], scene.timestamps[cur] + dt * np.arange(1, steps + 1)]),
        positions=np.concatenate([scene.positions[:, keep], pos], axis=1),
        headings=hold(scene.headings),
        velocities=hold(scene.velocities),
        valid=np.concatenate([scene.valid[:, keep], valid], axis=1),
    )
