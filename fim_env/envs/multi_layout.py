"""Everything the multi-agent env derives from one (scene, agent set): the shared frame and per-agent maps."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from fim_env.envs.episode import Episode, _lanes_near
from fim_env.envs.shared_frame import frame_features, frame_occupancy, resample_map
from fim_env.geometry import resample_polyline
from fim_env.grid import GridSpec, rasterize_path
from fim_env.rewards import FEATURE_NAMES, MAX_REWARD, FeatureReward, GridFrame
from fim_env.scenes.scene import Scene

__all__ = ["Layout", "build_layout", "shared_path_errors"]


@dataclass(frozen=True)
class Layout:
    """The shared grid of one reset. Per-agent arrays are indexed like :attr:`indices`.

    Attributes:
        scene: The scene.
        indices: ``[n]`` agent indices that move.
        frame: The shared frame.
        episodes: Each agent's single-agent :class:`Episode` (its own target-centric frame and grid).
        reward: ``[n, H, W]`` float32 reward maps resampled into the shared frame.
        valid: ``[n, H, W]`` bool enterable cells (shared blocking; each agent's start cell is always valid).
        goal: ``[n, H, W]`` bool cells whose entry terminates the agent.
        start: ``[n, 2]`` int64 start cells (the cells of the agents' current positions).
        position: ``[n, 2]`` float64 current positions in shared-frame metres.
        future: Ground-truth futures ``[Tf, 2]`` in shared-frame metres.
        demo: ``[T + 1, 2]`` int64 demonstration cells on the shared grid, or None without a future.
        features: ``[F, H, W]`` float32 shared-frame features (:data:`FEATURE_NAMES`).
        occupancy: ``[H, W]`` bool footprints of the scene's agents that do not move, at the current step.
        lanes: Lane centerlines near the grid in shared-frame metres (rendering).
    """

    scene: Scene
    indices: np.ndarray
    frame: GridFrame
    episodes: tuple[Episode, ...]
    reward: np.ndarray
    valid: np.ndarray
    goal: np.ndarray
    start: np.ndarray
    position: np.ndarray
    future: tuple[np.ndarray, ...]
    demo: tuple[np.ndarray | None, ...]
    features: np.ndarray
    occupancy: np.ndarray
    lanes: tuple[np.ndarray, ...]

    def feature(self, name: str) -> np.ndarray:
        """``[H, W]`` shared-frame map of one feature of :data:`FEATURE_NAMES`."""
        return self.features[FEATURE_NAMES.index(name)]


def _demo_on_grid(grid: GridSpec, future: np.ndarray, start: np.ndarray, horizon: int) -> np.ndarray | None:
    if len(future) == 0:
        return None
    path = rasterize_path(grid, future, start=start)[: horizon + 1]
    return np.concatenate([path, np.repeat(path[-1:], horizon + 1 - len(path), axis=0)], axis=0)


def build_layout(
    scene: Scene,
    indices: np.ndarray,
    frame: GridFrame,
    *,
    grid: GridSpec,
    agent_grid: GridSpec,
    horizon: int,
    episode_of: Callable[[Scene, int], Episode],
    obs_features: FeatureReward,
    interpolation: str,
    outside_reward: float | str,
    blocked: np.ndarray | None,
    block_offroad: bool,
    goal_cells: np.ndarray | None,
    terminate_at_goal: bool,
    strict: bool,
) -> tuple[Layout, np.ndarray]:
    """Build the shared layout; agents whose current cell lies off the shared grid are dropped (or rejected).

    Args:
        scene: The scene.
        indices: Candidate agent indices.
        frame: The shared frame.
        grid: The shared grid.
        agent_grid: The grid of every agent's own target-centric frame.
        horizon: Moves per episode.
        episode_of: ``(scene, index) -> Episode`` in the agent's own frame (cached by the caller).
        obs_features: Feature parameters of the shared lane / off-road maps.
        interpolation: ``"bilinear"`` or ``"nearest"``.
        outside_reward: Reward of shared cells outside an agent's own grid: a number, or ``"min"`` (the
            minimum of that agent's map).
        blocked: Optional ``[H, W]`` bool cells no agent may enter.
        block_offroad: Also block the shared grid's off-road cells.
        goal_cells: Optional ``[G, 2]`` shared cells terminating every agent.
        terminate_at_goal: Also terminate each agent on its demonstration's last cell.
        strict: Raise (instead of dropping) for an agent off the shared grid.

    Returns:
        ``(layout, kept)``: the layout and the kept candidate indices.

    Raises:
        ValueError: An agent off the grid with ``strict``, no agent on the grid, or a bad ``outside_reward``.
    """
    cur = scene.current_index
    pos = frame.to_local(scene.positions[indices, cur])
    cells = grid.metres_to_cells(pos)
    on = grid.contains(cells)
    if strict and not on.all():
        k = int(np.argmin(on))
        raise ValueError(
            f"agent {scene.track_ids[indices[k]]!s} at {np.round(pos[k], 2).tolist()} m (shared frame) lies outside "
            f"the shared {grid.height} x {grid.width} grid; enlarge `grid` or choose another `frame`"
        )
    if not on.any():
        raise ValueError(f"no chosen agent of scene {scene.scenario_id} lies on the shared grid")
    indices, pos, cells = indices[on], pos[on], cells[on]
    episodes = tuple(episode_of(scene, int(i)) for i in indices)
    maps = np.stack([ep.reward for ep in episodes])
    if isinstance(outside_reward, str):
        if outside_reward != "min":
            raise ValueError(f"outside_reward must be a finite number or 'min', got {outside_reward!r}")
        fill = maps.reshape(len(maps), -1).min(axis=1)
    else:
        fill = float(outside_reward)
        if not (np.isfinite(fill) and abs(fill) <= MAX_REWARD):  # the maps are float32: 1e39 would become inf
            raise ValueError(f"outside_reward must be a finite float32 number or 'min', got {outside_reward!r}")
    reward = np.stack(
        [
            resample_map(
                ep.reward,
                src_grid=agent_grid,
                src_frame=ep.frame,
                dst_grid=grid,
                dst_frame=frame,
                method=interpolation,
                fill=fill if np.ndim(fill) == 0 else fill[k],
            )
            for k, ep in enumerate(episodes)
        ]
    ).astype(np.float32)
    features = frame_features(scene, frame, grid, obs_features)
    base = np.ones(grid.shape, bool)
    if blocked is not None:
        base &= ~blocked
    if block_offroad:
        base &= features[FEATURE_NAMES.index("offroad")] < 0.5
    n = len(indices)
    valid = np.repeat(base[None], n, axis=0)
    valid[np.arange(n), cells[:, 0], cells[:, 1]] = True
    futures = tuple(frame.to_local(ep.frame.to_world(ep.future)).reshape(-1, 2) for ep in episodes)
    demos = tuple(_demo_on_grid(grid, f, p, horizon) for f, p in zip(futures, pos, strict=True))
    goal = np.zeros((n, *grid.shape), bool)
    if goal_cells is not None and len(goal_cells):
        goal[:, goal_cells[:, 0], goal_cells[:, 1]] = True
    if terminate_at_goal:
        for k, demo in enumerate(demos):
            if demo is not None:
                goal[k, demo[-1, 0], demo[-1, 1]] = True
    still = np.setdiff1d(np.arange(scene.num_agents), indices)
    layout = Layout(
        scene=scene,
        indices=indices.astype(np.int64),
        frame=frame,
        episodes=episodes,
        reward=reward,
        valid=valid,
        goal=goal,
        start=cells.astype(np.int64),
        position=pos,
        future=futures,
        demo=demos,
        features=features,
        occupancy=frame_occupancy(scene, frame, grid, still),
        lanes=_lanes_near(scene, frame, grid),
    )
    return layout, indices


def shared_path_errors(cells: np.ndarray, future: np.ndarray, start: np.ndarray, grid: GridSpec) -> tuple[float, float]:
    """ADE / FDE [m] of a shared-grid cell path against a future, both from the agent's current position.

    As :func:`fim_env.wrappers.path_errors` (arc-length resampling to ``len(future) + 1`` points), with the
    ground truth ``start -> future`` and the path through its cell centres. ``(nan, nan)`` without a future.
    """
    fut = np.asarray(future, np.float64).reshape(-1, 2)
    if len(fut) == 0:
        return float("nan"), float("nan")
    path = grid.cells_to_metres(np.asarray(cells, np.int64).reshape(-1, 2))
    truth = np.concatenate([np.asarray(start, np.float64).reshape(1, 2), fut], axis=0)
    n = len(truth)
    a = resample_polyline(path, n) if len(path) > 1 else np.repeat(path, n, axis=0)
    dist = np.linalg.norm(a - resample_polyline(truth, n), axis=1)
    return float(dist.mean()), float(dist[-1])
