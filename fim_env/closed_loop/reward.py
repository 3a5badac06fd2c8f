"""Part 3 of the closed-loop study: a highway-env task whose reward adds the FiM reward map of the ego's scene.

:class:`SceneRewardWrapper` wraps a highway-env env (any id, the agent drives the ego vehicle through the env's
own action space) and records the road at ``record_hz`` during the env's simulation steps, with the generator's
conversion (:class:`~fim_env.closed_loop.recorder.LiveRecorder`). At every decision step it asks a
:class:`~fim_env.closed_loop.protocol.RewardMapSource` for the reward map ``R_t`` of the ego vehicle in its
current scene (target-centric grid, ego at the agent cell). After the action, the ego has moved to ``p_{t+1}``;
the step's reward is

    r_t = r_env + weight * clip(z_t(cell of p_{t+1} in the frame of t), -clip, +clip)

with ``z_t = (R_t - mean(R_t)) / std(R_t)`` the map standardised over its cells (a MaxEnt IRL reward is only
defined up to a constant, and its scale varies from scene to scene), and ``-clip`` for a cell off the grid.
This is a *bonus*, not potential-based shaping: it rewards driving to where the learned reward map of the
previous scene is high (where FiM thinks drivers go), so it can change the optimal policy; it is zero when
``weight = 0`` or ``source is None`` (the default-reward arm, which runs the identical wrapper and warm-up).
The default scaling (``weight = 0.1``, ``clip = 3``) bounds the bonus to +-0.3 per step against highway-env's
normalised default reward in ``[0, 1]``.

Warm-up. A scene needs ``history_steps`` of recorded history, so ``reset`` simulates that long (the ego follows
its lane at its initial target speed, as highway-env's controlled vehicle does without an action) before the
first decision; both arms get the same warm-up. ``info`` carries ``default_reward`` and ``fim_bonus``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np

from fim_env.closed_loop.protocol import RewardMapSource, check_timing
from fim_env.closed_loop.recorder import LiveRecorder
from fim_env.geometry import to_local

__all__ = ["SceneRewardConfig", "SceneRewardWrapper", "reached_cell_bonus"]


@dataclass(frozen=True)
class SceneRewardConfig:
    """How the reward map enters the reward.

    Attributes:
        weight: Bonus per unit of standardised reward (0: the default reward alone).
        clip: The standardised reward is clipped to ``[-clip, clip]``; a cell off the grid counts ``-clip``.
        record_hz: Recording rate; the env's ``simulation_frequency`` must be a whole multiple of it.
        history_seconds: History in a scene (checked against the source's ``history_steps``).
        future_seconds: The source's future horizon (checked against its ``future_steps``).
        max_seconds: Longest episode recorded (the recorder's capacity), warm-up included.
        mirror_y: As :class:`~fim_env.scenes.HighwayConfig` (the FiM checkpoints are trained mirrored).
    """

    weight: float = 0.1
    clip: float = 3.0
    record_hz: float = 10.0
    history_seconds: float = 2.0
    future_seconds: float = 3.0
    max_seconds: float = 120.0
    mirror_y: bool = True

    def __post_init__(self) -> None:
        if not (math.isfinite(self.weight) and self.weight >= 0):
            raise ValueError(f"SceneRewardConfig.weight must be >= 0, got {self.weight!r}")
        for name in ("clip", "record_hz", "history_seconds", "future_seconds", "max_seconds"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"SceneRewardConfig.{name} must be positive, got {value!r}")

    @property
    def history_steps(self) -> int:
        """Recorded steps in a scene, the current one included."""
        return int(round(self.history_seconds * self.record_hz))

    @property
    def future_steps(self) -> int:
        """The source's future steps."""
        return int(round(self.future_seconds * self.record_hz))


def reached_cell_bonus(
    reward_map: np.ndarray, grid: Any, origin: np.ndarray, theta: float, reached: np.ndarray, clip: float
) -> float:
    """The standardised reward of the cell ``reached`` (stored frame) in a map made at pose ``(origin, theta)``.

    Args:
        reward_map: ``[H, W]`` the map.
        grid: Its :class:`~fim_env.grid.GridSpec`.
        origin: ``[2]`` the agent's position when the map was made.
        theta: Its heading then.
        reached: ``[2]`` where it is now.
        clip: Clip bound; an off-grid cell gives ``-clip``.

    Returns:
        ``clip(z, -clip, clip)`` with ``z`` the map standardised over its cells (0 for a constant map).
    """
    r = np.asarray(reward_map, dtype=np.float64)
    std = float(r.std())
    cell = grid.metres_to_cells(to_local(np.asarray(reached, dtype=np.float64)[None], origin, theta))[0]
    if not grid.contains(cell[None])[0]:
        return -float(clip)
    if std <= 1e-12:
        return 0.0
    z = (float(r[cell[0], cell[1]]) - float(r.mean())) / std
    return float(np.clip(z, -clip, clip))


class SceneRewardWrapper(gym.Wrapper):
    """Records a highway-env env live and adds the reward-map bonus of the ego's scene (module docstring).

    Args:
        env: A highway-env env (``gym.make("highway-fast-v0", config=...)``).
        source: The reward-map source, or None for the default reward only.
        config: Weight, clip, recording rate and timing.

    Raises:
        ValueError: If the env's simulation frequency is not a multiple of ``record_hz``, or the source was made
            for another frame rate or horizon (naming its checkpoint, the field, the expected and found values).
    """

    def __init__(self, env: gym.Env, source: RewardMapSource | None, config: SceneRewardConfig | None = None) -> None:
        super().__init__(env)
        self.config = SceneRewardConfig() if config is None else config
        self.source = source
        sim_hz = float(env.unwrapped.config["simulation_frequency"])
        ratio = sim_hz / self.config.record_hz
        if ratio < 1 or abs(ratio - round(ratio)) > 1e-9:
            raise ValueError(
                f"env config simulation_frequency ({sim_hz:g} Hz) must be a whole multiple of record_hz "
                f"({self.config.record_hz:g} Hz)"
            )
        self._frames_per_record = int(round(ratio))
        if source is not None:
            if not isinstance(source, RewardMapSource):
                raise ValueError(f"source: {type(source).__name__} does not implement RewardMapSource")
            check_timing(
                source,
                frame_rate=self.config.record_hz,
                history_steps=self.config.history_steps,
                future_steps=self.config.future_steps,
                where="SceneRewardConfig",
            )
        self.recorder: LiveRecorder | None = None
        self._map: tuple[np.ndarray, np.ndarray, float] | None = None  # (R_t, origin, theta)
        self._frames = 0

    # ------------------------------------------------------------------ recording
    def _hook_road(self) -> None:
        """Record every ``frames_per_record``-th simulation frame of the (new) road."""
        u = self.env.unwrapped
        road = u.road
        capacity = int(math.ceil(self.config.max_seconds * self.config.record_hz)) + 1
        self.recorder = LiveRecorder(road, capacity, record_hz=self.config.record_hz, mirror_y=self.config.mirror_y)
        self._frames = 0
        self.recorder.record(road)
        plain_step = road.step

        def step_and_record(dt: float) -> None:
            plain_step(dt)
            self._frames += 1
            if self._frames % self._frames_per_record == 0 and self.recorder is not None:
                if self.recorder.step + 1 < self.recorder.capacity:
                    self.recorder.record(road)

        road.step = step_and_record  # an instance attribute: this road only, replaced at the next reset

    def _ego_pose(self) -> tuple[int, np.ndarray, float] | None:
        """``(track, position, heading)`` of the ego now (stored frame), or None."""
        u = self.env.unwrapped
        rec = self.recorder
        if rec is None or not u.controlled_vehicles:
            return None
        track = rec.track_of(u.controlled_vehicles[0])
        if track is None or not rec.valid([track], slice(rec.step, rec.step + 1))[0, 0]:
            return None
        now = slice(rec.step, rec.step + 1)
        pos = rec.positions([track], now)[0, 0]
        heading = float(rec.headings([track], now)[0, 0])
        return track, pos, heading

    def _make_map(self) -> None:
        """``R_t`` of the ego in the scene now (None without a source or without a full history)."""
        self._map = None
        if self.source is None or self.config.weight == 0 or self.recorder is None:
            return
        pose = self._ego_pose()
        if pose is None or self.recorder.step + 1 < self.config.history_steps:
            return
        track, pos, heading = pose
        scene, tracks = self.recorder.scene(self.config.history_steps, [track])
        rmap = np.asarray(self.source.reward_map(scene, int(scene.focal_index)), dtype=np.float64)
        self._map = (rmap, pos, heading)

    # ------------------------------------------------------------------ gym API
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        """Reset, hook the recorder on the new road, warm up ``history_steps`` and make the first map."""
        obs, info = self.env.reset(seed=seed, options=options)
        self._hook_road()
        u = self.env.unwrapped
        dt = 1.0 / float(u.config["simulation_frequency"])
        for _ in range((self.config.history_steps - 1) * self._frames_per_record):
            u.road.act()
            u.road.step(dt)
        obs = u.observation_type.observe()
        self._make_map()
        return obs, info

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        """Step the env; the reward is the env's plus the bonus of the cell the ego reached."""
        obs, reward, terminated, truncated, info = self.env.step(action)
        bonus = 0.0
        if self._map is not None:
            pose = self._ego_pose()
            if pose is not None:
                rmap, origin, theta = self._map
                value = reached_cell_bonus(rmap, self.source.grid, origin, theta, pose[1], self.config.clip)
                bonus = self.config.weight * value
        if not (terminated or truncated):
            self._make_map()
        info = {**info, "default_reward": float(reward), "fim_bonus": float(bonus)}
        return obs, float(reward) + bonus, terminated, truncated, info
