"""``FiM-Grid-v0``: one target agent of a driving scene moving on FiM's grid MDP.

The MDP (``docs/design.md``, "The grid MDP"): states are cells ``(i, j)`` of a :class:`~fim_env.grid.GridSpec` in
the target-centric frame of the scene's current step (origin at the target, +x along its heading; ``i`` forward,
``j`` left); actions index a move set (default :data:`fim_irl.MOVES_8`: 9 actions, 0 = stay); dynamics are
:func:`fim_irl.moves.step_cells` (an off-grid or blocked move leaves the agent in place and
``info["invalid_move"]`` is True). One step is one cell transition, not one time step: a path is a plan.

Reward and return: a step into cell ``s'`` earns ``R(s')``; reset earns nothing. An episode of ``T`` moves along
cells ``s_0 .. s_T`` therefore returns ``sum_{t=1..T} R(s_t) = path_sum - R(s_0)``, where ``path_sum`` is the
score ``fim_irl`` gives the path (``sum_{t=0..T} R(s_t)``, the MaxEnt log-weight). ``R(s_0)`` is the same for
every path of an episode, so the return ranks paths exactly as ``fim_irl`` does; ``info["start_reward"]`` at
reset holds it. Episodes are truncated after ``horizon`` moves and terminate on entering a goal cell.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from os import PathLike
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from fim_env.envs.base import SCENE_RESET_OPTIONS, SceneGridEnv, check_reset_options
from fim_env.envs.episode import Episode, RewardSource
from fim_env.envs.sources import SceneDataset, SceneLike
from fim_env.envs.tabular import TabularMDP
from fim_env.grid import GridSpec
from fim_env.grid_json import grid_from_json
from fim_env.rewards import FEATURE_NAMES, FeatureReward, resolve_target
from fim_env.scenes.scene import Scene
from fim_irl.moves import MOVES_8, step_cells

__all__ = ["FiMGridEnv"]

_RESET_OPTIONS = (*SCENE_RESET_OPTIONS, "target")


class FiMGridEnv(SceneGridEnv, gym.Env):
    """A scene's target agent on the grid MDP, with a reward map from a learned model or map features.

    Args:
        scene: The scene: a :class:`Scene`, a path to any file :func:`fim_env.scenes.loader.load_scene` reads
            (``.parquet`` AV2, ``.pkl`` ScenarioNet, ``.csv`` AV1, ``.npz`` saved scene), or ``None``: the first
            scene of ``dataset``, or else the bundled highway-env scene.
        dataset: Scenes for :meth:`reset` to pick from: a list of scenes / paths, a folder (searched recursively
            for scene files), or a :class:`SceneDataset`. Each reset without options draws one uniformly with
            ``self.np_random`` (so it is deterministic per seed); ``options={"scene_index": k}`` picks one.
        target: The target agent, for every scene: an agent index, a track id (``str``) or ``None`` (each
            scene's focal agent). ``options={"target": ...}`` overrides it for one reset.
        grid: The grid (default 32 x 32 cells of 2 m, the agent a quarter of the way along +x), or its JSON form
            (:func:`fim_env.grid_json.grid_to_json`), as an env spec stored with a Minari dataset holds it.
        horizon: Moves per episode ``T`` (truncation), default 30.
        reward: The reward map: a ``[H, W]`` array (the same for every scene), a callable
            ``(scene, target_index) -> [H, W]``, an object with ``reward_map(scene, target_index)`` (e.g. a
            trained FiM predictor), or a :class:`FeatureReward`; ``None``: ``FeatureReward()``. Maps must match
            the grid's shape and be finite.
        observation: ``"dict"`` (default), ``"window"`` or ``"cell"``; see :mod:`fim_env.envs.observations`.
        window_size: ``k``, the odd side of the egocentric window (default 11).
        flatten_window: Give the window as a flat ``[C * k * k]`` vector instead of ``[C, k, k]``.
        blocked: Optional ``[H, W]`` bool of cells that cannot be entered (for every scene).
        block_offroad: Also block the off-road cells of each scene (the start cell is never blocked).
        moves: Move set ``[A, 2]`` of ``(di, dj)`` (default :data:`fim_irl.MOVES_8`; :data:`fim_irl.MOVES_4`).
        demo_future_steps: Scene steps of the target's future the demonstration (:attr:`demo_cells`) and the
            ground truth of :attr:`future` are taken from; None: all observed ones. ``fim_env.sample`` uses 30
            (3 s at 10 Hz) for GRT-S, 45 / 60 for GRT-M / L.
        goal_cells: Optional ``[G, 2]`` cells ``(i, j)`` whose entry terminates an episode.
        terminate_at_goal: Also terminate on entering the demonstration's last cell (when the target's future
            is known). A stay on a goal cell counts as entering it.
        obs_features: Parameters (``sigma``, ``lane_half_width``) of the lane / off-road / occupancy maps of the
            window when ``reward`` is not a :class:`FeatureReward` (which is used itself otherwise).
        render_mode: ``"rgb_array"`` or ``"human"`` (see :mod:`fim_env.envs.render`), or None.
        cell_pixels: Pixels per cell side in rendered frames.
    """

    metadata = {"render_modes": ["rgb_array", "human"], "render_fps": 4}

    def __init__(
        self,
        scene: SceneLike | None = None,
        *,
        dataset: Sequence[SceneLike] | str | PathLike | SceneDataset | None = None,
        target: int | str | None = None,
        grid: GridSpec | Mapping[str, Any] | None = None,
        horizon: int = 30,
        reward: RewardSource | None = None,
        observation: str = "dict",
        window_size: int = 11,
        flatten_window: bool = False,
        blocked: np.ndarray | None = None,
        block_offroad: bool = False,
        moves: Sequence[Sequence[int]] = MOVES_8,
        demo_future_steps: int | None = None,
        goal_cells: np.ndarray | Sequence[Sequence[int]] | None = None,
        terminate_at_goal: bool = False,
        obs_features: FeatureReward | None = None,
        render_mode: str | None = None,
        cell_pixels: int = 8,
    ) -> None:
        grid = GridSpec() if grid is None else grid_from_json(grid)
        self._setup_grid(grid, horizon, moves)
        self._setup_observations(observation, window_size, flatten_window, render_mode, cell_pixels)
        self._setup_rewards(reward, obs_features, grid, demo_future_steps)
        self.observation_space = self._new_observation_space()
        self.action_space = spaces.Discrete(len(self.moves))
        self._episodes = self._episode_cache(
            grid=self.grid,
            blocked=self._check_mask(blocked, "blocked"),
            block_offroad=bool(block_offroad),
            goal_cells=self._check_goal_cells(goal_cells),
            terminate_at_goal=bool(terminate_at_goal),
        )
        self._base_scene = self._setup_scenes(scene, dataset)
        self._target = target
        self._overlay: dict[str, Any] = {}
        self._figure = None
        # Validate the first episode now, so bad targets and reward maps fail at construction.
        self._episode = self._make_episode(self._base_scene, target)
        self._begin()

    def _make_episode(self, scene: Scene, target: int | str | None) -> Episode:
        return self._episodes(scene, resolve_target(scene, target))

    def _begin(self) -> None:
        ep = self._episode
        self._cell: tuple[int, int] = tuple(self.grid.agent_cell)
        self._t = 0
        self._path: list[tuple[int, int]] = [self._cell]
        self._done = False
        self._overlay = {}
        if self.observation_mode != "cell":
            lane, offroad, occupancy = (ep.feature(name) for name in ("lane", "offroad", "occupancy"))
            self._window = self._window_builder(ep.reward, lane, offroad, occupancy, self._cell)

    # ------------------------------------------------------------------ gymnasium API
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        """Start an episode at the target's cell.

        Args:
            seed: Seeds ``self.np_random`` (the dataset draw).
            options: ``{"scene": Scene | path}`` or ``{"scene_index": k}`` (into ``dataset``) picks the scene,
                ``{"target": index | track id}`` the target. Without a scene option a dataset env draws a
                scene at random; one without a dataset keeps its scene.

        Returns:
            ``(observation, info)``; ``info`` as in :meth:`step` plus ``start_reward``, ``scene_id``,
            ``track_id`` and ``scene_index`` (None when the scene did not come from the dataset).

        Raises:
            ValueError: Unknown options (the message names them and the allowed ones; the key ``"options"``
                of PettingZoo's API tests is ignored, as by the multi-agent env) or a bad scene index.
            FiMDataError: An unknown / unobserved target or an unreadable scene file.
        """
        super().reset(seed=seed)
        options = check_reset_options(options, _RESET_OPTIONS)
        scene = self._pick_scene(options, self._episode.scene, self.np_random)
        self._episode = self._make_episode(scene, options.get("target", self._target))
        self._begin()
        info = self._info(invalid=False)
        info.update(
            start_reward=float(self._episode.reward[self._cell]),
            scene_id=str(scene.scenario_id),
            track_id=str(scene.track_ids[self._episode.target]),
            scene_index=self._scene_index,
        )
        if self.render_mode == "human":
            self._render_human()
        return self._observation(), info

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        """Take one move.

        Args:
            action: An integer in ``[0, A)`` (index into :attr:`moves`).

        Returns:
            ``(observation, reward, terminated, truncated, info)``: ``reward = R(next cell)``; ``terminated`` on
            entering a goal cell; ``truncated`` after ``horizon`` moves. ``info``: ``cell`` ``(i, j)``,
            ``position`` ``[2]`` metres of the cell centre in the grid frame, ``step`` (moves taken),
            ``invalid_move``, ``demo_cell`` (the demonstration's cell after as many moves, or None).

        Raises:
            ValueError: If the action is not in the action space.
        """
        a = self._check_action(action)
        nxt, bad = step_cells(
            np.asarray(self._cell, np.int64),
            np.int64(a),
            shape=self.grid.shape,
            valid=self._episode.valid,
            moves=self.moves,
        )
        self._cell = (int(nxt[0]), int(nxt[1]))
        self._t += 1
        self._path.append(self._cell)
        if self.observation_mode != "cell":
            self._window.visit(self._cell)
        reward = float(self._episode.reward[self._cell])
        terminated = bool(self._episode.goal[self._cell])
        truncated = bool(self._t >= self.horizon and not terminated)
        self._done = terminated or truncated
        info = self._info(invalid=bool(bad))
        if self.render_mode == "human":
            self._render_human()
        return self._observation(), reward, terminated, truncated, info

    def render(self) -> np.ndarray | None:
        """``rgb_array``: ``uint8 [H * p, W * p, 3]`` frame (forward up, left to the left); ``human``: None."""
        if self.render_mode == "rgb_array":
            return self.render_frame()
        if self.render_mode == "human":
            self._render_human()
        return None

    def close(self) -> None:
        """Close the human-mode window, if any (safe to call more than once)."""
        if self._figure is not None:
            from fim_env.envs.render import close_figure

            close_figure(self._figure)
            self._figure = None

    # ------------------------------------------------------------------ internals
    def _observation(self) -> Any:
        return self._observe(self._cell, lambda: self._window.window(self._cell))

    def _info(self, *, invalid: bool) -> dict[str, Any]:
        return self._agent_info(self._cell, self._episode.demo_cells, invalid=invalid)

    def _render_human(self) -> None:
        from fim_env.envs.render import display_available, show_human

        frame = self.render_frame() if (self._figure is not None or display_available()) else None
        self._figure = show_human(frame, self._figure, fps=self.metadata["render_fps"])

    # ------------------------------------------------------------------ MDP access
    @property
    def episode(self) -> Episode:
        """The current episode's scene, target and maps."""
        return self._episode

    @property
    def scene(self) -> Scene:
        """The current scene."""
        return self._episode.scene

    @property
    def target_index(self) -> int:
        """The current target's agent index."""
        return self._episode.target

    @property
    def reward_map(self) -> np.ndarray:
        """``[H, W]`` float32 reward map of the current episode (a copy)."""
        return self._episode.reward.copy()

    @property
    def features(self) -> np.ndarray:
        """``[F, H, W]`` float32 feature maps (:data:`fim_env.rewards.FEATURE_NAMES`) of the current episode."""
        return self._episode.features.copy()

    @property
    def feature_names(self) -> tuple[str, ...]:
        """Names of the :attr:`features` channels."""
        return FEATURE_NAMES

    @property
    def valid(self) -> np.ndarray:
        """``[H, W]`` bool enterable cells (``~blocked``)."""
        return self._episode.valid.copy()

    @property
    def start_cell(self) -> tuple[int, int]:
        """The agent's cell at reset (``grid.agent_cell``)."""
        return tuple(self.grid.agent_cell)

    @property
    def cell(self) -> tuple[int, int]:
        """The agent's current cell."""
        return self._cell

    @property
    def path(self) -> np.ndarray:
        """``[t + 1, 2]`` int64 cells visited this episode, the start first."""
        return np.asarray(self._path, np.int64)

    @property
    def demo_cells(self) -> np.ndarray | None:
        """``[T + 1, 2]`` int64 ground-truth future rasterised by :func:`fim_env.grid.demo_path`, or None."""
        ep = self._episode
        return None if ep.demo_cells is None else ep.demo_cells.copy()

    @property
    def demo_length(self) -> int:
        """Real moves of :attr:`demo_cells` (the rest is stay padding)."""
        return self._episode.demo_length

    @property
    def future(self) -> np.ndarray:
        """``[Tf, 2]`` float64 ground-truth future in grid-frame metres (empty when unknown)."""
        return self._episode.future.copy()

    def path_return(self, cells: np.ndarray) -> float:
        """The env return of a cell path ``[P + 1, 2]`` (start first): ``sum_{t>=1} R(cells[t])``."""
        c = np.asarray(cells, np.int64).reshape(-1, 2)
        return float(self._episode.reward[c[1:, 0], c[1:, 1]].astype(np.float64).sum())

    def tabular(self) -> TabularMDP:
        """The current episode's MDP as arrays (sparse next-state form, reward, start, horizon, goals)."""
        ep = self._episode
        return self._tabular(ep.reward, ep.valid, self.start_cell, ep.goal)

    def optimal_return(self) -> float:
        """The best return of an episode (finite-horizon hard value iteration on :meth:`tabular`)."""
        return self.tabular().optimal_return()

    def soft_policy(self, *, dtype: Any = None) -> Any:
        """``fim_irl.soft_value_iteration`` on this episode (batch of 1; goal cells are not absorbing there).

        Args:
            dtype: torch dtype of the reward (default ``torch.float64``).

        Returns:
            A ``fim_irl.SoftVIResult`` with ``start`` set; ``fim_irl.sample_rollouts(result, num_samples=L)``
            samples GRTs, ``result.policy`` is ``[1, T, A, H, W]``.
        """
        ep = self._episode
        return self._solve(ep.reward[None], ep.valid[None], np.asarray([self.start_cell]), dtype)

    # ------------------------------------------------------------------ rendering
    def set_overlay(self, *, grts: np.ndarray | None = None, show_demo: bool = True) -> None:
        """What :meth:`render` draws on top of the episode until the next reset.

        Args:
            grts: ``[L, P, 2]`` cell paths (e.g. ``fim_irl.sample_rollouts(...).cells[0]``), or None.
            show_demo: Draw the demonstration path.
        """
        if grts is not None:
            if hasattr(grts, "detach"):
                grts = grts.detach().cpu().numpy()
            grts = np.asarray(grts, np.int64)
            if grts.ndim == 2:
                grts = grts[None]
            if grts.ndim != 3 or grts.shape[-1] != 2:
                raise ValueError(f"grts must be [L, P, 2] cells, got shape {list(grts.shape)}")
        self._overlay = {"grts": grts, "show_demo": bool(show_demo)}

    def render_frame(self) -> np.ndarray:
        """The current frame as ``uint8 [H * p, W * p, 3]``, whatever the render mode."""
        from fim_env.envs.render import render_episode

        ep = self._episode
        return render_episode(
            grid=self.grid,
            reward=ep.reward,
            lanes=ep.lanes,
            offroad=ep.feature("offroad") > 0.5,
            blocked=~ep.valid,
            occupancy=ep.feature("occupancy") > 0.5,
            path=self.path,
            demo=ep.demo_cells if self._overlay.get("show_demo", True) else None,
            grts=self._overlay.get("grts"),
            goal=ep.goal,
            cell_pixels=self.cell_pixels,
        )
