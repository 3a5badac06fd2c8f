"""What ``FiM-Grid-v0`` and the PettingZoo multi-agent env share: settings, scene picking, episodes, observations.

:class:`SceneGridEnv` is a mixin (the single-agent env is a ``gymnasium.Env``, the multi-agent one a PettingZoo
``ParallelEnv``): it validates and stores the settings both take (grid, horizon, move set, observation mode,
rewards, dataset), checks their masks and goal cells, picks the scene of a reset from its options, caches the
built :class:`~fim_env.envs.episode.Episode` of each (scene, agent) pair in an :class:`EpisodeCache`, checks
actions and forms the observations and the step infos of one agent. Each env keeps what differs: its agents,
its spaces, its dynamics and its rendering.

Cells are ``(i, j)`` of the env's grid (``i`` forward, ``j`` left); maps are ``[H, W]``.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Callable, Sequence
from functools import partial
from os import PathLike
from typing import Any

import numpy as np
from gymnasium import spaces

from fim_env.envs.episode import Episode, RewardSource, build_episode
from fim_env.envs.observations import WindowBuilder, make_observation_space, normalise_reward
from fim_env.envs.sources import SceneDataset, SceneLike, as_scene
from fim_env.envs.tabular import TabularMDP, build_tabular
from fim_env.grid import GridSpec
from fim_env.rewards import FeatureReward
from fim_env.scenes.scene import Scene
from fim_irl.moves import moves_tensor

__all__ = [
    "EPISODE_CACHE_SIZE",
    "PROBE_RESET_OPTIONS",
    "SCENE_RESET_OPTIONS",
    "EpisodeCache",
    "SceneGridEnv",
    "check_grid",
    "check_reset_options",
]

EPISODE_CACHE_SIZE = 64
"""Built episodes an env keeps (least recently used dropped first): a dataset's scenes times their agents."""

SCENE_RESET_OPTIONS = ("scene", "scene_index")
"""Reset options both envs take: a scene (``Scene`` or path) or an index into the env's dataset."""

PROBE_RESET_OPTIONS = ("options",)
"""Reset options both envs accept and ignore: PettingZoo's ``api_test`` / ``parallel_api_test`` call
``reset(seed=0, options={"options": 1})`` to check that ``reset`` takes options."""


def check_grid(grid: Any, name: str) -> GridSpec:
    """``grid`` itself; raises ``ValueError`` naming ``name`` unless it is a :class:`GridSpec`."""
    if not isinstance(grid, GridSpec):
        raise ValueError(f"{name} must be a GridSpec, got {type(grid).__name__}")
    return grid


def check_reset_options(options: dict[str, Any] | None, allowed: Sequence[str]) -> dict[str, Any]:
    """A copy of a reset's ``options`` without the :data:`PROBE_RESET_OPTIONS`.

    Args:
        options: The ``options`` given to ``reset`` (None: none).
        allowed: The option names the env takes.

    Raises:
        ValueError: Naming the unknown options and the ``allowed`` ones, or for both ``scene`` and ``scene_index``.
    """
    options = {k: v for k, v in (options or {}).items() if k not in PROBE_RESET_OPTIONS}
    unknown = sorted(set(options) - set(allowed), key=str)
    if unknown:
        raise ValueError(f"unknown reset options {unknown}; allowed: {list(allowed)}")
    if "scene" in options and "scene_index" in options:
        raise ValueError("give either options['scene'] or options['scene_index'], not both")
    return options


class EpisodeCache:
    """The episodes of (scene, agent index) pairs, built on first use; the least recently used go first.

    Scenes are keyed by identity (``id``, checked against the cached episode's own scene).

    Args:
        build: ``(scene, agent_index) -> Episode``.
        size: Episodes kept.
    """

    def __init__(self, build: Callable[[Scene, int], Episode], size: int = EPISODE_CACHE_SIZE) -> None:
        self._build = build
        self.size = int(size)
        self._episodes: OrderedDict[tuple[int, int], Episode] = OrderedDict()

    def __len__(self) -> int:
        return len(self._episodes)

    def __call__(self, scene: Scene, index: int) -> Episode:
        """The episode of agent ``index`` of ``scene``."""
        key = (id(scene), int(index))
        hit = self._episodes.get(key)
        if hit is not None and hit.scene is scene:
            self._episodes.move_to_end(key)
            return hit
        episode = self._build(scene, index)
        self._episodes[key] = episode
        if len(self._episodes) > self.size:
            self._episodes.popitem(last=False)
        return episode


class SceneGridEnv:
    """Mixin of the grid envs: the settings, scene picking, episodes and per-agent observations they share.

    A subclass's constructor calls the ``_setup_*`` methods (grid first, scenes last: loading them is the slow
    part) and the env keeps ``self._t``, the moves taken this episode.
    """

    metadata: dict[str, Any]
    grid: GridSpec
    horizon: int
    moves: tuple[tuple[int, int], ...]
    dataset: SceneDataset | None
    _t: int
    _scene_index: int | None

    def _setup_grid(self, grid: GridSpec, horizon: int, moves: Sequence[Sequence[int]]) -> None:
        """Check and store the grid agents move on, the horizon (moves per episode) and the move set ``[A, 2]``."""
        self.grid = check_grid(grid, "grid")
        if isinstance(horizon, bool) or not isinstance(horizon, int | np.integer) or horizon < 1:
            raise ValueError(f"horizon must be an integer >= 1, got {horizon!r}")
        self.horizon = int(horizon)
        self.moves = tuple(tuple(m) for m in moves_tensor(moves).tolist())

    def _setup_observations(
        self, observation: str, window_size: int, flatten_window: bool, render_mode: str | None, cell_pixels: int
    ) -> None:
        """Check and store the observation mode, window (odd side, flat or not) and rendering settings."""
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be one of {self.metadata['render_modes']} or None, got {render_mode!r}")
        self.render_mode = render_mode
        self.cell_pixels = int(cell_pixels)
        self.observation_mode = observation
        self.window_size = window_size
        self.flatten_window = bool(flatten_window)
        self._new_observation_space()  # validates the observation settings

    def _setup_rewards(
        self,
        reward: RewardSource | None,
        obs_features: FeatureReward | None,
        reward_grid: GridSpec,
        demo_future_steps: int | None,
    ) -> None:
        """Store the reward source and the feature parameters of the episodes, and the demonstration length.

        Args:
            reward: The reward source (None: a :class:`FeatureReward` on ``reward_grid``).
            obs_features: Parameters of the lane / off-road maps (None: ``reward`` if it is a
                :class:`FeatureReward`, else one on ``reward_grid``).
            reward_grid: The grid reward maps are computed on (each agent's own, target-centric one).
            demo_future_steps: Scene steps of the future used as ground truth (None: all).
        """
        self._reward = FeatureReward(grid=reward_grid) if reward is None else reward
        # build_episode takes a FeatureReward reward's own maps; obs_features serves the other rewards
        default_features = reward if isinstance(reward, FeatureReward) else FeatureReward(grid=reward_grid)
        self._obs_features = default_features if obs_features is None else obs_features
        if demo_future_steps is not None and (isinstance(demo_future_steps, bool) or int(demo_future_steps) < 1):
            raise ValueError(f"demo_future_steps must be None or an integer >= 1, got {demo_future_steps!r}")
        self._demo_future_steps = None if demo_future_steps is None else int(demo_future_steps)

    def _setup_scenes(
        self, scene: SceneLike | None, dataset: Sequence[SceneLike] | str | PathLike | SceneDataset | None
    ) -> Scene:
        """Store the dataset (or None); returns the first scene: ``scene``, the dataset's first or the bundled one."""
        self.dataset = None if dataset is None else SceneDataset(dataset)
        self._scene_index = 0 if (scene is None and self.dataset is not None) else None
        return as_scene(scene) if (scene is not None or self.dataset is None) else self.dataset[0]

    def _new_observation_space(self) -> spaces.Space:
        """A fresh observation space of one agent (:func:`~fim_env.envs.observations.make_observation_space`)."""
        return make_observation_space(self.observation_mode, self.grid, self.window_size, flatten=self.flatten_window)

    def _check_mask(self, mask: Any, name: str) -> np.ndarray | None:
        """A copy of an ``[H, W]`` bool mask of the env's grid (None stays None)."""
        if mask is None:
            return None
        arr = np.asarray(mask)
        if arr.shape != self.grid.shape or arr.dtype != np.bool_:
            raise ValueError(
                f"{name} must be a bool array of shape {list(self.grid.shape)}, got {arr.dtype} {arr.shape}"
            )
        return arr.copy()

    def _check_goal_cells(self, cells: Any) -> np.ndarray | None:
        """``[G, 2]`` int64 goal cells on the env's grid (None stays None)."""
        if cells is None:
            return None
        arr = np.asarray(cells, dtype=np.int64).reshape(-1, 2)
        if not self.grid.contains(arr).all():
            raise ValueError(
                f"goal_cells must lie on the {self.grid.height} x {self.grid.width} grid, got {arr.tolist()}"
            )
        return arr

    def _episode_cache(
        self,
        *,
        grid: GridSpec,
        blocked: np.ndarray | None = None,
        block_offroad: bool = False,
        goal_cells: np.ndarray | None = None,
        terminate_at_goal: bool = False,
    ) -> EpisodeCache:
        """An :class:`EpisodeCache` building episodes on ``grid`` with the env's rewards and horizon."""
        build = partial(
            build_episode,
            grid=grid,
            horizon=self.horizon,
            reward=self._reward,
            obs_features=self._obs_features,
            blocked=blocked,
            block_offroad=block_offroad,
            goal_cells=goal_cells,
            terminate_at_goal=terminate_at_goal,
            demo_future_steps=self._demo_future_steps,
        )
        return EpisodeCache(build)

    def _pick_scene(self, options: dict[str, Any], current: Scene, rng: np.random.Generator) -> Scene:
        """The scene of a reset (checked ``options``) and its :attr:`_scene_index`.

        ``scene`` / ``scene_index`` pick it; without them a dataset env draws one uniformly with ``rng`` and an
        env without a dataset keeps ``current``.
        """
        if "scene" in options:
            scene = as_scene(options["scene"])
            self._scene_index = None
            return scene
        if "scene_index" in options:
            if self.dataset is None:
                raise ValueError("options['scene_index'] needs a dataset")
            k = options["scene_index"]
            if isinstance(k, bool) or not isinstance(k, int | np.integer) or not 0 <= k < len(self.dataset):
                raise ValueError(f"options['scene_index'] must be an integer in [0, {len(self.dataset)}), got {k!r}")
            self._scene_index = int(k)
            return self.dataset[int(k)]
        if self.dataset is not None:
            self._scene_index = int(rng.integers(len(self.dataset)))
            return self.dataset[self._scene_index]
        return current

    def _check_action(self, action: Any, agent: str | None = None) -> int:
        """``action`` as an int in ``[0, A)`` (a 0-d array is unwrapped); ``agent`` names it in the error."""
        if isinstance(action, np.ndarray) and action.shape == ():
            action = action.item()
        n = len(self.moves)
        if isinstance(action, bool | np.bool_) or not isinstance(action, int | np.integer) or not 0 <= action < n:
            what = "action" if agent is None else f"action of {agent}"
            raise ValueError(f"{what} must be an integer in [0, {n}) (Discrete({n})), got {action!r}")
        return int(action)

    def _window_builder(
        self, reward: np.ndarray, lane: np.ndarray, offroad: np.ndarray, occupancy: np.ndarray, start: Any
    ) -> WindowBuilder:
        """The window channels of one agent (its normalised reward, lanes, off-road, occupancy), ``start`` visited."""
        window = WindowBuilder(np.stack([normalise_reward(reward), lane, offroad, occupancy]), self.window_size)
        window.visit(tuple(int(v) for v in start))
        return window

    def _observe(self, cell: Any, window: Callable[[], np.ndarray]) -> Any:
        """One agent's observation on ``cell`` ``(i, j)``; ``window()`` gives its ``[C, k, k]`` window."""
        flat = np.int64(cell[0] * self.grid.width + cell[1])
        if self.observation_mode == "cell":
            return int(flat)
        win = window()
        if self.flatten_window:
            win = win.reshape(-1)
        if self.observation_mode == "window":
            return win
        step = np.asarray([min(self._t, self.horizon) / self.horizon], np.float32)
        return {"cell": flat, "window": win, "step": step}

    def _agent_info(self, cell: tuple[int, int], demo: np.ndarray | None, *, invalid: bool) -> dict[str, Any]:
        """The step info of one agent on ``cell`` with demonstration ``demo`` ``[T + 1, 2]`` (or None)."""
        return {
            "cell": cell,
            "position": self.grid.cells_to_metres(np.asarray(cell)),
            "step": self._t,
            "invalid_move": invalid,
            "demo_cell": None if demo is None else tuple(int(v) for v in demo[min(self._t, self.horizon)]),
        }

    def _tabular(self, reward: np.ndarray, valid: np.ndarray, start: Any, goal: np.ndarray) -> TabularMDP:
        """The tabular MDP of one agent's ``[H, W]`` maps from ``start`` with the env's moves and horizon."""
        return build_tabular(
            reward=reward,
            valid=valid,
            moves=self.moves,
            start=tuple(start),
            horizon=self.horizon,
            terminal=goal,
        )

    def _solve(self, reward: np.ndarray, valid: np.ndarray, start: np.ndarray, dtype: Any) -> Any:
        """``fim_irl.soft_value_iteration`` of ``[B, H, W]`` maps from ``[B, 2]`` starts (torch is imported here)."""
        import torch

        from fim_irl import soft_value_iteration

        return soft_value_iteration(
            torch.as_tensor(reward, dtype=dtype or torch.float64),
            horizon=self.horizon,
            valid=torch.as_tensor(valid),
            moves=self.moves,
            start=torch.as_tensor(start, dtype=torch.long),
        )
