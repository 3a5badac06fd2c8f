"""Wrappers for ``FiM-Grid-v0``: scoring a path against the ground truth, and scene randomisation.

Comparing a spatial cell path with a timed future: a grid path is a plan without timing (one step is one cell
transition), so both are compared as *shapes*. The ground truth is the polyline ``origin -> future[0] -> ... ->
future[-1]`` (the target's valid future in grid-frame metres), the agent's path the polyline through its cell
centres (repeated cells merged). Both are resampled to ``N`` points equally spaced in arc length, ``N`` = the
future's length + 1 (the start included): ADE is the mean distance between corresponding points, FDE the
distance between the end points. A path that never moves is ``N`` copies of its start.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.utils import seeding

from fim_env.geometry import resample_polyline
from fim_env.grid import GridSpec

__all__ = ["PathScoreWrapper", "RandomSceneWrapper", "make_env_fns", "path_errors"]


def path_errors(cells: np.ndarray, future: np.ndarray, grid: GridSpec) -> tuple[float, float]:
    """ADE and FDE [m] between a cell path and a ground-truth future, by arc-length resampling.

    Args:
        cells: ``[P, 2]`` integer cells ``(i, j)``, the start first.
        future: ``[Tf, 2]`` metres in the grid frame (the valid future after the current step).
        grid: The grid (cell centres via :meth:`GridSpec.cells_to_metres`).

    Returns:
        ``(ade, fde)``; ``(nan, nan)`` when the future is empty.
    """
    fut = np.asarray(future, np.float64).reshape(-1, 2)
    if len(fut) == 0:
        return float("nan"), float("nan")
    path = grid.cells_to_metres(np.asarray(cells, np.int64).reshape(-1, 2))
    truth = np.concatenate([np.zeros((1, 2)), fut], axis=0)
    n = len(truth)
    a = resample_polyline(path, n) if len(path) > 1 else np.repeat(path, n, axis=0)
    b = resample_polyline(truth, n)
    dist = np.linalg.norm(a - b, axis=1)
    return float(dist.mean()), float(dist[-1])


class PathScoreWrapper(gym.Wrapper):
    """At the end of an episode adds ``info["ade"]`` and ``info["fde"]`` [m] (see the module docstring).

    Also adds ``info["path_return"]`` (the episode return) and ``info["optimal_return"]`` (hard value iteration
    on the same MDP) when ``with_optimal`` is set.

    Args:
        env: A ``FiM-Grid-v0`` env (possibly wrapped).
        with_optimal: Also report the optimal return at episode end.
    """

    def __init__(self, env: gym.Env, *, with_optimal: bool = False) -> None:
        super().__init__(env)
        self.with_optimal = bool(with_optimal)
        self._return = 0.0

    def reset(self, **kwargs: Any) -> tuple[Any, dict[str, Any]]:
        """Reset the episode return and the wrapped env."""
        self._return = 0.0
        return self.env.reset(**kwargs)

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        """Step; at episode end add the path scores to ``info``."""
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._return += float(reward)
        if terminated or truncated:
            base = self.env.unwrapped
            info = dict(info)
            info["ade"], info["fde"] = path_errors(base.path, base.future, base.grid)
            info["path_return"] = self._return
            if self.with_optimal:
                info["optimal_return"] = base.optimal_return()
        return obs, reward, terminated, truncated, info


class RandomSceneWrapper(gym.Wrapper):
    """Draws the scene (and optionally the target) of every reset from the env's dataset.

    The base env already draws a scene per reset when it has a dataset; this wrapper adds a random *target* among
    each scene's ``target_indices`` (those observed at the current step with at least one future step) and lets
    a subset of the dataset be used. Draws come from the wrapped env's ``np_random``, seeded by
    ``reset(seed=...)``, so per-env seeds (SB3 ``VecEnv.seed``, gymnasium vector envs) give distinct,
    reproducible streams.

    Args:
        env: A ``FiM-Grid-v0`` env with a ``dataset``.
        indices: Dataset indices to draw from (default all).
        random_target: Draw the target too (else each scene's default target).

    Raises:
        ValueError: If the env has no dataset or ``indices`` is empty / out of range.
    """

    def __init__(self, env: gym.Env, *, indices: Sequence[int] | None = None, random_target: bool = True) -> None:
        super().__init__(env)
        dataset = getattr(env.unwrapped, "dataset", None)
        if dataset is None:
            raise ValueError("RandomSceneWrapper needs an env made with a dataset")
        self.indices = np.arange(len(dataset)) if indices is None else np.asarray(indices, np.int64)
        if self.indices.size == 0 or self.indices.min() < 0 or self.indices.max() >= len(dataset):
            raise ValueError(f"indices must be a non-empty subset of [0, {len(dataset)})")
        self.random_target = bool(random_target)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        """Reset with a drawn ``scene_index`` (and ``target``) unless ``options`` name them."""
        base = self.env.unwrapped
        if seed is not None:  # seed the base env's generator as Env.reset(seed) would, before drawing
            base._np_random, base._np_random_seed = seeding.np_random(seed)
        rng = base.np_random
        options = dict(options or {})
        if "scene" not in options and "scene_index" not in options:
            options["scene_index"] = int(self.indices[rng.integers(len(self.indices))])
        if self.random_target and "target" not in options and "scene_index" in options:
            scene = base.dataset[options["scene_index"]]
            candidates = _targets_with_future(scene)
            if len(candidates):
                options["target"] = int(candidates[rng.integers(len(candidates))])
        return self.env.reset(options=options)


def _targets_with_future(scene: Any) -> np.ndarray:
    cur = scene.current_index
    t = np.asarray(scene.target_indices, np.int64)
    ok = scene.valid[t, cur]
    if cur + 1 < scene.num_steps:
        ok &= scene.valid[t, cur + 1]
    else:
        ok &= False
    return t[ok]


def make_env_fns(
    num_envs: int,
    *,
    random_target: bool = True,
    score: bool = True,
    **env_kwargs: Any,
) -> list[Callable[[], gym.Env]]:
    """Env factories for vectorised training across a dataset.

    For SB3 ``SubprocVecEnv`` / ``DummyVecEnv`` and ``gymnasium.vector.AsyncVectorEnv`` / ``SyncVectorEnv``.
    Each factory makes ``FiMGridEnv(**env_kwargs)`` wrapped in :class:`RandomSceneWrapper` (when a ``dataset``
    is given) and :class:`PathScoreWrapper` (``score``). Seed the vector env (``vec_env.seed(s)`` in SB3 gives env
    ``k`` the seed ``s + k``; ``envs.reset(seed=s)`` in gymnasium does the same) for distinct, reproducible
    scene streams per env.

    Args:
        num_envs: Number of factories.
        random_target: Passed to :class:`RandomSceneWrapper`.
        score: Add :class:`PathScoreWrapper`.
        **env_kwargs: ``FiMGridEnv`` arguments (``dataset=...``, ``observation=...``, ...); they must pickle for
            subprocess vector envs (paths rather than in-memory scenes are cheapest).
    """

    def make() -> gym.Env:
        from fim_env.envs.grid_env import FiMGridEnv

        env: gym.Env = FiMGridEnv(**env_kwargs)
        if env_kwargs.get("dataset") is not None:
            env = RandomSceneWrapper(env, random_target=random_target)
        if score:
            env = PathScoreWrapper(env)
        return env

    return [make for _ in range(int(num_envs))]
