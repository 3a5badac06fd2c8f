"""Everything ``FiM-Grid-v0`` derives from one (scene, target) pair: reward, maps, demonstration, goals."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from fim_env.grid import GridSpec, demo_path
from fim_env.rewards import FEATURE_NAMES, MAX_REWARD, FeatureReward, GridFrame, resolve_target, scene_grid_frame
from fim_env.scenes.scene import Scene

__all__ = ["Episode", "RewardSource", "build_episode", "check_reward_map"]

RewardSource = np.ndarray | Callable[[Scene, int], np.ndarray] | FeatureReward | Any
"""A ``[H, W]`` array, a callable ``(scene, target_index) -> [H, W]``, an object with
``reward_map(scene, target_index)``, or a :class:`FeatureReward`."""


@dataclass(frozen=True)
class Episode:
    """The per-(scene, target) data of an episode. Maps are ``[H, W]`` in the target-centric grid.

    Attributes:
        scene: The scene.
        target: The target's agent index.
        frame: Origin and heading of the grid frame in the scene frame.
        reward: ``[H, W]`` float32 reward map (finite).
        features: ``[F, H, W]`` float32 maps of :data:`fim_env.rewards.FEATURE_NAMES`.
        valid: ``[H, W]`` bool, enterable cells (the start cell always is).
        goal: ``[H, W]`` bool, cells whose entry terminates the episode.
        future: ``[Tf, 2]`` float64 ground-truth future in metres: the valid prefix after the current step, at
            most ``demo_future_steps`` steps (``Tf = 0`` when unknown).
        demo_cells: ``[T + 1, 2]`` int64 demonstration path (``fim_env.grid.demo_path``), or None without a future.
        demo_length: Real moves of the demonstration (0 without one).
        lanes: Lane centerlines ``[P, 2]`` in grid-frame metres (for rendering), those near the grid.
    """

    scene: Scene
    target: int
    frame: GridFrame
    reward: np.ndarray
    features: np.ndarray
    valid: np.ndarray
    goal: np.ndarray
    future: np.ndarray
    demo_cells: np.ndarray | None
    demo_length: int
    lanes: tuple[np.ndarray, ...]

    def feature(self, name: str) -> np.ndarray:
        """``[H, W]`` map of one feature of :data:`FEATURE_NAMES`."""
        return self.features[FEATURE_NAMES.index(name)]


def check_reward_map(value: Any, shape: tuple[int, int]) -> np.ndarray:
    """A reward map as ``[H, W]`` float32 (a leading batch dimension of 1 is dropped).

    Raises:
        ValueError: Naming ``reward``, for a wrong shape, non-finite values or values beyond float32
            (:data:`~fim_env.rewards.MAX_REWARD`, which the float32 map would hold as ``inf``).
    """
    if hasattr(value, "detach"):  # a torch tensor
        value = value.detach().cpu().numpy()
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"reward map must be a numeric [H, W] array, got {type(value).__name__}") from exc
    if arr.ndim == 3 and arr.shape[0] == 1:
        arr = arr[0]
    if arr.shape != tuple(shape):
        raise ValueError(f"reward map must have the grid's shape {list(shape)}, got {list(arr.shape)}")
    if not np.isfinite(arr).all():
        bad = np.argwhere(~np.isfinite(arr))[0]
        raise ValueError(
            f"reward map must be finite (block cells with `blocked` instead of -inf), found {arr[tuple(bad)]} "
            f"at cell {tuple(int(v) for v in bad)}"
        )
    too_big = np.abs(arr) > MAX_REWARD
    if too_big.any():
        bad = np.argwhere(too_big)[0]
        raise ValueError(
            f"reward map values must fit float32 (|r| <= {MAX_REWARD:.3g}), found {arr[tuple(bad)]:g} at cell "
            f"{tuple(int(v) for v in bad)}"
        )
    return arr.astype(np.float32)


def _future(scene: Scene, target: int, frame: GridFrame, steps: int | None) -> np.ndarray:
    cur = scene.current_index
    stop = None if steps is None else cur + 1 + steps
    valid = scene.valid[target, cur + 1 : stop]
    n = len(valid) if valid.all() else int(np.argmin(valid))
    return frame.to_local(scene.positions[target, cur + 1 : cur + 1 + n]).reshape(-1, 2)


def _lanes_near(scene: Scene, frame: GridFrame, grid: GridSpec) -> tuple[np.ndarray, ...]:
    x0, x1, y0, y1 = grid.extent
    out = []
    for lane in scene.map.lanes:
        pts = frame.to_local(lane.centerline)
        inside = (pts[:, 0] >= x0 - 5) & (pts[:, 0] <= x1 + 5) & (pts[:, 1] >= y0 - 5) & (pts[:, 1] <= y1 + 5)
        if inside.any():
            out.append(pts)
    return tuple(out)


def build_episode(
    scene: Scene,
    target: int | str | None,
    *,
    grid: GridSpec,
    horizon: int,
    reward: RewardSource | None,
    obs_features: FeatureReward,
    blocked: np.ndarray | None,
    block_offroad: bool,
    goal_cells: np.ndarray | None,
    terminate_at_goal: bool,
    demo_future_steps: int | None = None,
) -> Episode:
    """Resolve the target and compute the episode's reward, maps, demonstration and goals.

    Raises:
        FiMDataError: Unknown / unobserved target, or a feature reward that needs lanes the scene lacks.
        ValueError: A reward map of the wrong shape or with non-finite values, or an unusable ``reward``.
    """
    index = resolve_target(scene, target)
    frame = scene_grid_frame(scene, index)
    feat_src = reward if isinstance(reward, FeatureReward) else obs_features
    if isinstance(reward, FeatureReward):
        reward.check_map(scene)
    features = feat_src.features(scene, index, grid, require_lanes=False)
    if isinstance(reward, FeatureReward):
        rmap = reward.reward_from_features(features)
    elif isinstance(reward, np.ndarray) or hasattr(reward, "detach") or isinstance(reward, list | tuple):
        rmap = reward
    elif hasattr(reward, "reward_map"):
        rmap = reward.reward_map(scene, index)
    elif callable(reward):
        rmap = reward(scene, index)
    else:
        raise ValueError(
            "reward must be a [H, W] array, a callable (scene, target) -> [H, W], an object with "
            f"reward_map(scene, target) or a FeatureReward; got {type(reward).__name__}"
        )
    rmap = check_reward_map(rmap, grid.shape)

    valid = np.ones(grid.shape, bool)
    if blocked is not None:
        valid &= ~blocked
    if block_offroad:
        valid &= features[FEATURE_NAMES.index("offroad")] < 0.5
    valid[grid.agent_cell] = True  # the agent always stands on its start cell

    future = _future(scene, index, frame, demo_future_steps)
    demo, demo_len = None, 0
    if len(future):
        demo, demo_len = demo_path(grid, future, horizon=horizon)
    goal = np.zeros(grid.shape, bool)
    if goal_cells is not None and len(goal_cells):
        goal[goal_cells[:, 0], goal_cells[:, 1]] = True
    if terminate_at_goal and demo is not None:
        goal[tuple(demo[-1])] = True
    return Episode(
        scene=scene,
        target=index,
        frame=frame,
        reward=rmap,
        features=features,
        valid=valid,
        goal=goal,
        future=future,
        demo_cells=demo,
        demo_length=int(demo_len),
        lanes=_lanes_near(scene, frame, grid),
    )
