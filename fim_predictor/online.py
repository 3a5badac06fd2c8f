"""FiM checkpoints as closed-loop predictors and reward sources (the adapters of :mod:`fim_env.closed_loop`).

- :class:`FiMPredictor` implements :class:`fim_env.closed_loop.TrajectoryPredictor` (K trajectories with
  probabilities, most probable first, in the live scene's frame) and :class:`fim_env.closed_loop.RewardMapSource`
  (the QIRL head's reward map, encoders + grid queries + QIRL head only, no rollouts).
- :class:`ConstantVelocityPredictor` is :func:`fim_predictor.baselines.constant_velocity` on the same samples.
- :func:`summarise_online` scores resolved online predictions with the Argoverse metrics per scenario type.

Frame rate of a checkpoint. Checkpoints store the model config (history / future steps, grid, ...) but no frame
rate. It is known from ``model.data_preset``: every preset is a data source at a fixed rate
(:data:`fim_predictor.predict.PRESET_RATES`: highway and av2 10 Hz, nuscenes 2 Hz; highway-env training data is
recorded at ``HighwayConfig.record_hz = 10``). A checkpoint trained on other data can be given its rate
explicitly (``frame_rate=``); :func:`fim_env.closed_loop.check_timing` then refuses a simulator running at another
rate or horizon, naming the checkpoint file, the field, the expected and the found value.
"""

from __future__ import annotations

import dataclasses
import math
import os
from collections import defaultdict
from collections.abc import Iterable, Sequence
from pathlib import Path

import numpy as np
import torch

from fim_env.closed_loop.online import PredictionRecord
from fim_env.closed_loop.protocol import Forecast
from fim_env.grid import GridSpec
from fim_env.sample import SampleConfig
from fim_env.scenes.scene import Scene
from fim_predictor.baselines import constant_velocity
from fim_predictor.data.dataset import Batch, collate_samples
from fim_predictor.inference import resolve_checkpoint, rollout_generator, run_model, scene_sample, to_world_batch
from fim_predictor.metrics import ArgoverseAccumulator, ArgoverseResult
from fim_predictor.model.config import FiMConfig
from fim_predictor.model.fim import FiMModel
from fim_predictor.predict import PRESET_RATES

__all__ = ["ConstantVelocityPredictor", "FiMPredictor", "model_frame_rate", "summarise_online"]


def model_frame_rate(config: FiMConfig, frame_rate: float | None = None) -> tuple[float, str]:
    """``(steps per second, how it is known)`` of a model: ``frame_rate`` if given, else its ``data_preset``'s.

    Raises:
        ValueError: For a non-positive ``frame_rate``, or a preset of unknown rate without one.
    """
    if frame_rate is not None:
        if not (isinstance(frame_rate, int | float) and math.isfinite(frame_rate) and frame_rate > 0):
            raise ValueError(f"frame_rate must be a positive number of steps per second, got {frame_rate!r}")
        return float(frame_rate), "the frame_rate argument"
    rate = PRESET_RATES.get(config.data_preset)
    if rate is None:
        raise ValueError(
            f"model.data_preset {config.data_preset!r} has no known frame rate (known: {PRESET_RATES}); "
            "pass frame_rate= explicitly"
        )
    return float(rate), f"model.data_preset {config.data_preset!r}"


def _rows(batch: Batch) -> tuple[np.ndarray, np.ndarray]:
    return batch.origin.numpy(), batch.theta.numpy()


class _SampleBuilder:
    """Samples of live scenes for one model's sample settings."""

    def __init__(self, sample_config: SampleConfig) -> None:
        self.sample_config = sample_config

    def batch(self, scene: Scene, targets: Sequence[int]) -> Batch:
        if len(targets) == 0:
            raise ValueError("targets: give at least one agent index")
        return collate_samples([scene_sample(scene, int(t), self.sample_config)[0] for t in targets])


class FiMPredictor:
    """A FiM model as a live trajectory predictor and reward-map source.

    Args:
        model: The model (put in eval mode).
        source: What it was loaded from (the checkpoint file), named in errors.
        frame_rate: Its steps per second; None: from ``model.config.data_preset`` (see the module docstring).
        sample_config: Sample settings; None: ``model.config.sample_config()``.
        seed: Seed of the GRT rollouts of every call (None: the model's ``qirl.eval_seed``), so the same scene
            gives the same prediction.

    Raises:
        ValueError: For an unknown frame rate.
    """

    name = "fim"

    def __init__(
        self,
        model: FiMModel,
        *,
        source: str = "an in-memory FiM model",
        frame_rate: float | None = None,
        sample_config: SampleConfig | None = None,
        seed: int | None = None,
    ) -> None:
        self.model = model.eval()
        config = model.config
        self.source = str(source)
        self.frame_rate, self.frame_rate_from = model_frame_rate(config, frame_rate)
        self.history_steps = int(config.history_steps)
        self.future_steps = int(config.future_steps)
        self.num_modes = int(config.decoder.num_modes)
        self._samples = _SampleBuilder(config.sample_config() if sample_config is None else sample_config)
        self.seed = seed

    @classmethod
    def from_checkpoint(
        cls,
        path: str | os.PathLike[str] | None = "default",
        *,
        device: str | torch.device = "cpu",
        frame_rate: float | None = None,
        seed: int | None = None,
    ) -> FiMPredictor:
        """Load a checkpoint (``"default"``: the shipped one) with the sample settings it was trained with.

        Raises:
            FileNotFoundError: If there is no such checkpoint.
            fim_predictor.checkpoint.CheckpointError: For a corrupt or unusable checkpoint.
            ValueError: For an unknown frame rate.
        """
        from fim_predictor.checkpoint import load_checkpoint, load_model
        from fim_predictor.training.data import sample_config_for

        file = resolve_checkpoint(path)
        checkpoint = load_checkpoint(file)
        data = (checkpoint.train_config or {}).get("data") or {}
        sample_config = sample_config_for(checkpoint.config, data)
        model = load_model(file, device=device)
        source = f"checkpoint {Path(file)}"
        return cls(model, source=source, frame_rate=frame_rate, sample_config=sample_config, seed=seed)

    @property
    def sample_config(self) -> SampleConfig:
        """The sample settings used for live scenes."""
        return self._samples.sample_config

    @property
    def grid(self) -> GridSpec:
        """The grid of the reward maps."""
        return self.model.config.grid.spec

    @torch.no_grad()
    def predict(self, scene: Scene, targets: Sequence[int]) -> Forecast:
        """``K`` trajectories per target (scene frame), most probable first (see ``TrajectoryPredictor``)."""
        batch = self._samples.batch(scene, targets)
        out = run_model(self.model, batch, generator=rollout_generator(self.model, self.seed))
        prob = out.probabilities.float().cpu()  # [N, K]
        order = torch.argsort(prob, dim=1, descending=True, stable=True)  # [N, K]
        traj = out.trajectories.float().cpu()  # [N, K, Tf, 2]
        traj = traj.gather(1, order[:, :, None, None].expand_as(traj))  # [N, K, Tf, 2], most probable first
        origin, theta = _rows(batch)
        return Forecast(to_world_batch(traj, origin, theta), prob.gather(1, order).double().numpy())

    @torch.no_grad()
    def reward_map(self, scene: Scene, target: int) -> np.ndarray:
        """``[H, W]`` the QIRL reward map of agent ``target`` in its frame (see ``RewardMapSource``).

        Raises:
            ValueError: If the model has no QIRL head.
        """
        batch = self._samples.batch(scene, [target]).to(next(self.model.parameters()).device)
        return self.model.reward_maps(batch)[0].float().cpu().numpy()  # [H, W]


class ConstantVelocityPredictor:
    """:func:`fim_predictor.baselines.constant_velocity` (one mode) on the samples a FiM model would see.

    Args:
        history_steps: ``Th`` (as the FiM model's).
        future_steps: ``Tf`` (as the FiM model's).
        frame_rate: Steps per second.
        sample_config: Sample settings (history/future replaced by the two above).
    """

    name = "cv"
    source = "constant velocity"
    frame_rate_from = "the constructor"

    def __init__(
        self, history_steps: int, future_steps: int, frame_rate: float, sample_config: SampleConfig | None = None
    ) -> None:
        if history_steps < 1 or future_steps < 1 or not frame_rate > 0:
            raise ValueError(
                "history_steps and future_steps must be >= 1 and frame_rate positive, got "
                f"{history_steps}, {future_steps}, {frame_rate}"
            )
        self.history_steps = int(history_steps)
        self.future_steps = int(future_steps)
        self.frame_rate = float(frame_rate)
        base = SampleConfig() if sample_config is None else sample_config
        base = dataclasses.replace(
            base,
            history_steps=self.history_steps,
            future_steps=self.future_steps,
            long_future_steps=max(base.long_future_steps, self.future_steps),
            demo_future_steps=self.future_steps,
        )
        self._samples = _SampleBuilder(base)

    @classmethod
    def like(cls, predictor: FiMPredictor) -> ConstantVelocityPredictor:
        """The baseline on the samples of ``predictor``."""
        return cls(predictor.history_steps, predictor.future_steps, predictor.frame_rate, predictor.sample_config)

    def predict(self, scene: Scene, targets: Sequence[int]) -> Forecast:
        """One constant-velocity trajectory per target (scene frame), probability 1."""
        batch = self._samples.batch(scene, targets)
        traj, prob = constant_velocity(batch, dt=1.0 / self.frame_rate)  # [N, 1, Tf, 2], [N, 1]
        origin, theta = _rows(batch)
        return Forecast(to_world_batch(traj, origin, theta), prob.double().numpy())


def summarise_online(records: Iterable[PredictionRecord], *, k: int = 6) -> dict[str, dict[str, ArgoverseResult]]:
    """Argoverse metrics (top-``k``) of resolved online predictions, ``{env_id: {predictor: result}}``.

    Every group is scored on its own records; the closed loop gives every predictor the same moments and vehicles.
    """
    groups: dict[tuple[str, str], list[PredictionRecord]] = defaultdict(list)
    for r in records:
        groups[(r.env_id, r.predictor)].append(r)
    out: dict[str, dict[str, ArgoverseResult]] = defaultdict(dict)
    for (env_id, name), rows in sorted(groups.items()):
        acc = ArgoverseAccumulator(k=k)
        pred = torch.as_tensor(np.stack([r.trajectories for r in rows]), dtype=torch.float64)  # [N, K, Tf, 2]
        prob = torch.as_tensor(np.stack([r.probabilities for r in rows]), dtype=torch.float64)  # [N, K]
        truth = torch.as_tensor(np.stack([r.truth for r in rows]), dtype=torch.float64)  # [N, Tf, 2]
        acc.update(pred, prob, truth)
        out[env_id][name] = acc.compute()
    return dict(out)
