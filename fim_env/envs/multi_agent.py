"""PettingZoo multi-agent scene env: several agents of one scene on one shared grid, each with its own reward.

Agents: the scene's agents chosen by ``agents`` (:func:`fim_env.envs.shared_frame.select_agents`), named
``agent_0 .. agent_{n-1}`` in that order (``infos[name]["track_id"]`` and :meth:`FiMMultiAgentEnv.track_id` give
the track ids). ``possible_agents`` is fixed: the agents of the env's scene, or ``max_agents`` slots when a
``dataset`` makes the scene change between resets (a scene with fewer agents uses the first slots).

Shared grid: ``grid`` in the shared ``frame`` (``"centroid"``, ``"focal"``, a :class:`GridFrame` or ``(x, y,
theta)``; :func:`~fim_env.envs.shared_frame.resolve_shared_frame`). Each agent starts on the shared cell of its
current position. Its reward map is computed exactly as ``FiM-Grid-v0`` does it, in the agent's own
target-centric frame on ``agent_grid``, then resampled into the shared frame (``interpolation``; cells outside the
agent's own grid get ``outside_reward``, by default that agent's minimum); see
:func:`~fim_env.envs.shared_frame.resample_map`. With ``frame="focal"`` and ``grid == agent_grid`` the first
agent's shared map *is* its single-agent map.

Dynamics: all agents move at once by :func:`fim_irl.moves.step_cells` (9 actions, an off-grid or blocked move
stays and sets ``info["invalid_move"]``). Agents do not block each other. A step into cell ``s'`` earns the agent
``R_k(s')``, minus ``collision_penalty`` once if it collided: it ends the step in the same cell as another agent
and at least one of them moved there this step, or (``swap_collisions``) it swapped cells with another agent.
Agents are truncated after ``horizon`` moves and terminate on entering one of their goal cells (``goal_cells``,
or the end of their own demonstration with ``terminate_at_goal``); a terminated agent leaves the grid.

Observations (per agent, the spaces of ``FiM-Grid-v0``, :mod:`fim_env.envs.observations`, on the shared grid):
window channels are the agent's own normalised reward, the shared lane and off-road maps, occupancy and the
agent's visited cells. Occupancy holds the footprints of the scene's agents that do not move in this env (at
the scene's current step) and the current cells of the other moving agents.
"""

from __future__ import annotations

from collections.abc import Sequence
from os import PathLike
from typing import Any

import numpy as np
from gymnasium import spaces
from gymnasium.utils import seeding
from pettingzoo import ParallelEnv

from fim_env.envs.base import SCENE_RESET_OPTIONS, SceneGridEnv, check_grid, check_reset_options
from fim_env.envs.episode import RewardSource
from fim_env.envs.multi_layout import Layout, build_layout, shared_path_errors
from fim_env.envs.observations import WindowBuilder
from fim_env.envs.shared_frame import INTERPOLATIONS, resolve_shared_frame, select_agents
from fim_env.envs.sources import SceneDataset, SceneLike
from fim_env.envs.tabular import TabularMDP
from fim_env.grid import GridSpec
from fim_env.rewards import FeatureReward
from fim_env.scenes.scene import Scene
from fim_irl.moves import MOVES_8, step_cells

__all__ = ["FiMMultiAgentEnv", "env", "parallel_env", "raw_env"]

_RESET_OPTIONS = (*SCENE_RESET_OPTIONS, "agents")


class FiMMultiAgentEnv(SceneGridEnv, ParallelEnv):
    """Several agents of a scene on one shared grid MDP, each with its own reward map (module docstring).

    Args:
        scene: A :class:`Scene`, a scene file path, or None (the first scene of ``dataset``, else the bundled one).
        dataset: Scenes for :meth:`reset` to draw from uniformly with the env's seeded generator.
        agents: ``"targets"`` (default), ``"all_valid"`` or a list of track ids / agent indices.
        max_agents: At most this many agents (named selections are cut to it).
        pick: ``"nearest"`` (the agents nearest the focal one) or ``"random"`` (the focal one and a seeded random
            draw) when a named selection has more than ``max_agents`` candidates.
        grid: The shared grid; default ``agent_grid`` for ``frame="focal"``, else 48 x 48 cells of 2 m with the
            frame origin in the middle.
        frame: The shared frame (module docstring).
        agent_grid: Each agent's own grid (default ``GridSpec()``, as ``FiM-Grid-v0``).
        horizon: Moves per episode.
        reward: As ``FiM-Grid-v0``'s ``reward`` (array, callable, object with ``reward_map``, ``FeatureReward``),
            evaluated per agent in its own frame on ``agent_grid``.
        interpolation: ``"bilinear"`` (default) or ``"nearest"`` resampling into the shared frame.
        outside_reward: Reward of shared cells outside an agent's own grid: ``"min"`` or a finite number.
        collision_penalty: Subtracted from the step reward of an agent in a collision (>= 0).
        swap_collisions: Also count two agents swapping cells as a collision.
        observation: ``"dict"``, ``"window"`` or ``"cell"``.
        window_size: Odd side of the window.
        flatten_window: Give the window as a flat vector.
        blocked: Optional ``[H, W]`` bool shared cells no agent may enter.
        block_offroad: Also block the shared grid's off-road cells (never an agent's start cell).
        moves: Move set (default :data:`fim_irl.MOVES_8`).
        demo_future_steps: Scene steps of each agent's future used as its ground truth (None: all).
        goal_cells: Optional ``[G, 2]`` shared cells whose entry terminates any agent.
        terminate_at_goal: Also terminate each agent on the last cell of its own demonstration.
        obs_features: Parameters of the shared lane / off-road maps (default: ``reward`` if it is a
            :class:`FeatureReward`, else ``FeatureReward()``).
        render_mode: ``"rgb_array"`` or None.
        cell_pixels: Pixels per cell side in frames.

    Raises:
        ValueError / FiMDataError: Bad arguments, unknown track ids, a reward map of the wrong shape.
    """

    metadata = {"name": "fim_multi_agent_v0", "render_modes": ["rgb_array"], "render_fps": 4, "is_parallelizable": True}

    def __init__(
        self,
        scene: SceneLike | None = None,
        *,
        dataset: Sequence[SceneLike] | str | PathLike | SceneDataset | None = None,
        agents: str | Sequence[int | str] = "targets",
        max_agents: int = 8,
        pick: str = "nearest",
        grid: GridSpec | None = None,
        frame: Any = "centroid",
        agent_grid: GridSpec | None = None,
        horizon: int = 30,
        reward: RewardSource | None = None,
        interpolation: str = "bilinear",
        outside_reward: float | str = "min",
        collision_penalty: float = 1.0,
        swap_collisions: bool = True,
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
        self.agent_grid = check_grid(GridSpec() if agent_grid is None else agent_grid, "agent_grid")
        if grid is None:
            grid = self.agent_grid if isinstance(frame, str) and frame == "focal" else GridSpec(48, 48, 2.0, (24, 24))
        if isinstance(max_agents, bool) or not isinstance(max_agents, int | np.integer) or max_agents < 1:
            raise ValueError(f"max_agents must be an integer >= 1, got {max_agents!r}")
        self.max_agents = int(max_agents)
        if interpolation not in INTERPOLATIONS:
            raise ValueError(f"interpolation must be one of {INTERPOLATIONS}, got {interpolation!r}")
        if not (np.isfinite(collision_penalty) and collision_penalty >= 0):
            raise ValueError(f"collision_penalty must be a finite number >= 0, got {collision_penalty!r}")
        self.collision_penalty = float(collision_penalty)
        self.swap_collisions = bool(swap_collisions)
        self._setup_grid(grid, horizon, moves)
        self._setup_observations(observation, window_size, flatten_window, render_mode, cell_pixels)
        self._setup_rewards(reward, obs_features, self.agent_grid, demo_future_steps)
        self._settings = {
            "interpolation": interpolation,
            "outside_reward": outside_reward,
            "blocked": self._check_mask(blocked, "blocked"),
            "block_offroad": bool(block_offroad),
            "goal_cells": self._check_goal_cells(goal_cells),
            "terminate_at_goal": bool(terminate_at_goal),
        }
        self._agents_spec, self._pick, self._frame_spec = agents, pick, frame
        self._base_scene = self._setup_scenes(scene, dataset)
        # each agent's own episode: blocking and goals apply on the shared grid (self._settings), not here
        self._episode_of = self._episode_cache(grid=self.agent_grid)
        self._np_random, self._np_random_seed = seeding.np_random()
        layout = self._make_layout(self._base_scene, agents, strict=not isinstance(agents, str))
        n_slots = self.max_agents if self.dataset is not None else len(layout.indices)
        self.possible_agents: list[str] = [f"agent_{k}" for k in range(n_slots)]
        self._obs_spaces = {a: self._new_observation_space() for a in self.possible_agents}
        self._act_spaces = {a: spaces.Discrete(len(self.moves)) for a in self.possible_agents}
        self.state_space = spaces.Box(-1, max(self.grid.shape), shape=(n_slots, 3), dtype=np.int64)
        self._begin(layout)

    # ------------------------------------------------------------------ spaces
    def observation_space(self, agent: str) -> spaces.Space:
        """The (cached) observation space of ``agent``."""
        return self._obs_spaces[self._known(agent)]

    def action_space(self, agent: str) -> spaces.Space:
        """The (cached) action space of ``agent``: ``Discrete(A)``."""
        return self._act_spaces[self._known(agent)]

    def _known(self, agent: str) -> str:
        if agent not in self._act_spaces:
            raise ValueError(f"unknown agent {agent!r}; possible agents: {self.possible_agents}")
        return agent

    # ------------------------------------------------------------------ construction helpers
    def _make_layout(self, scene: Scene, agents: Any, *, strict: bool) -> Layout:
        indices = select_agents(scene, agents, max_agents=self.max_agents, pick=self._pick, rng=self._np_random)
        frame = resolve_shared_frame(self._frame_spec, scene, indices)
        layout, _ = build_layout(
            scene,
            indices,
            frame,
            grid=self.grid,
            agent_grid=self.agent_grid,
            horizon=self.horizon,
            episode_of=self._episode_of,
            obs_features=self._obs_features,
            strict=strict,
            **self._settings,
        )
        return layout

    def _begin(self, layout: Layout) -> None:
        n = len(layout.indices)
        if n > len(self.possible_agents):
            raise ValueError(f"{n} agents chosen but the env has {len(self.possible_agents)} possible agents")
        self._layout = layout
        self.agents = list(self.possible_agents[:n])
        self._slot = {a: k for k, a in enumerate(self.agents)}
        self._cells = layout.start.copy()
        self._alive = np.ones(n, bool)
        self._t = 0
        self._paths: list[list[tuple[int, int]]] = [[tuple(int(v) for v in c)] for c in layout.start]
        self._returns = np.zeros(n)
        self._windows: list[WindowBuilder] = []
        if self.observation_mode != "cell":
            lane, off = layout.feature("lane"), layout.feature("offroad")
            occ = layout.occupancy.astype(np.float32)
            for k in range(n):
                self._windows.append(self._window_builder(layout.reward[k], lane, off, occ, self._paths[k][0]))

    # ------------------------------------------------------------------ PettingZoo API
    def reset(
        self, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, Any], dict[str, dict[str, Any]]]:
        """Start an episode: every chosen agent on the shared cell of its current position.

        Args:
            seed: Seeds the env's generator (dataset draws, ``pick="random"``) and the action spaces.
            options: ``{"scene": Scene | path}`` or ``{"scene_index": k}`` picks the scene, ``{"agents": ...}``
                the agents (as the constructor's ``agents``).

        Returns:
            ``(observations, infos)`` keyed by agent; infos as in :meth:`step` plus ``start_reward``,
            ``scene_id`` and ``scene_index``.

        Raises:
            ValueError: Unknown options (the message names them and the allowed ones; the key ``"options"``
                of PettingZoo's API tests is ignored) or a bad scene index.
        """
        if seed is not None:
            self._np_random, self._np_random_seed = seeding.np_random(seed)
            for k, a in enumerate(self.possible_agents):
                self._act_spaces[a].seed(int(seed) + k)
        options = check_reset_options(options, _RESET_OPTIONS)
        scene = self._pick_scene(options, self._layout.scene, self._np_random)
        spec = options.get("agents", self._agents_spec)
        self._begin(self._make_layout(scene, spec, strict=not isinstance(spec, str)))
        infos = {a: self._info(k, invalid=False, hit=()) for k, a in enumerate(self.agents)}
        for k, a in enumerate(self.agents):
            start = tuple(self._layout.start[k])
            infos[a].update(
                start_reward=float(self._layout.reward[k][start]),
                scene_id=str(scene.scenario_id),
                scene_index=self._scene_index,
            )
        return {a: self._observation(k) for k, a in enumerate(self.agents)}, infos

    def step(self, actions: dict[str, Any]) -> tuple[dict, dict, dict, dict, dict]:
        """Move every live agent at once.

        Args:
            actions: ``{agent: action}`` for exactly the live agents (:attr:`agents`).

        Returns:
            ``(observations, rewards, terminations, truncations, infos)`` keyed by the agents live before the
            step. ``infos[agent]``: ``cell``, ``position`` (shared-frame metres), ``step``, ``invalid_move``,
            ``collision``, ``collided_with`` (agent names), ``track_id``, ``demo_cell``; at the agent's last step
            also ``ade`` / ``fde`` [m] of its path against its ground truth and ``path_return``.

        Raises:
            ValueError: Unknown or finished agents, missing actions, or actions outside the action space.
        """
        if not isinstance(actions, dict):
            raise ValueError(f"actions must be a dict {{agent: action}}, got {type(actions).__name__}")
        live = list(self.agents)
        extra = [a for a in actions if a not in self._slot]
        if extra:
            raise ValueError(f"actions for unknown agents {extra}; live agents: {live}")
        done = [a for a in actions if a not in live]
        if done:
            raise ValueError(f"actions for finished agents {done}; live agents: {live}")
        missing = [a for a in live if a not in actions]
        if missing:
            raise ValueError(f"no action for live agents {missing}")
        idx = np.asarray([self._slot[a] for a in live], np.int64)
        acts = np.asarray([self._check_action(actions[a], a) for a in live], np.int64)
        lay = self._layout
        cur = self._cells[idx]
        nxt, bad = step_cells(cur, acts, shape=self.grid.shape, valid=lay.valid[idx], moves=self.moves)
        hit = self._collisions(cur, nxt)
        self._cells[idx] = nxt
        self._t += 1
        obs, rewards, terms, truncs, infos = {}, {}, {}, {}, {}
        for m, (a, k) in enumerate(zip(live, idx, strict=True)):
            cell = (int(nxt[m, 0]), int(nxt[m, 1]))
            self._paths[k].append(cell)
            if self._windows:
                self._windows[k].visit(cell)
            r = float(lay.reward[k][cell]) - (self.collision_penalty if hit[m].any() else 0.0)
            self._returns[k] += r
            rewards[a] = r
            terms[a] = bool(lay.goal[k][cell])
            truncs[a] = bool(self._t >= self.horizon and not terms[a])
            infos[a] = self._info(k, invalid=bool(bad[m]), hit=[live[o] for o in np.flatnonzero(hit[m])])
        for a, k in zip(live, idx, strict=True):
            if terms[a] or truncs[a]:
                self._alive[k] = False
                ade, fde = shared_path_errors(self._paths[k], lay.future[k], lay.position[k], self.grid)
                infos[a].update(ade=ade, fde=fde, path_return=float(self._returns[k]))
        for a, k in zip(live, idx, strict=True):
            obs[a] = self._observation(k)
        self.agents = [a for a in live if self._alive[self._slot[a]]]
        return obs, rewards, terms, truncs, infos

    def render(self) -> np.ndarray | None:
        """``rgb_array``: ``uint8 [H * p, W * p, 3]`` of the shared grid with every agent's path; else None."""
        if self.render_mode == "rgb_array":
            return self.render_frame()
        return None

    def close(self) -> None:
        """Nothing to release (safe to call more than once)."""

    def state(self) -> np.ndarray:
        """``[len(possible_agents), 3]`` int64 global state: each slot's cell ``(i, j)`` and alive flag (-1: absent)."""
        out = np.full((len(self.possible_agents), 3), -1, np.int64)
        n = len(self._cells)
        out[:n, :2] = self._cells
        out[:n, 2] = self._alive
        return out

    # ------------------------------------------------------------------ internals
    def _collisions(self, cur: np.ndarray, nxt: np.ndarray) -> np.ndarray:
        """``[m, m]`` bool: agent ``p`` collided with agent ``q`` this step (see the module docstring)."""
        m = len(cur)
        other = ~np.eye(m, dtype=bool)
        moved = np.any(nxt != cur, axis=1)
        same = np.all(nxt[:, None] == nxt[None], axis=-1) & (moved[:, None] | moved[None]) & other
        if self.swap_collisions:
            swap = np.all(nxt[:, None] == cur[None], axis=-1) & np.all(cur[:, None] == nxt[None], axis=-1)
            same |= swap & moved[:, None] & moved[None] & other
        return same

    def _observation(self, k: int) -> Any:
        return self._observe(self._cells[k], lambda: self._window(k))

    def _window(self, k: int) -> np.ndarray:
        window = self._windows[k].window(tuple(self._cells[k]))
        r = self.window_size // 2
        others = np.flatnonzero(self._alive)
        others = others[others != k]
        if others.size:
            d = self._cells[others] - self._cells[k] + r
            ok = (d >= 0).all(axis=1) & (d < self.window_size).all(axis=1)
            window[3, d[ok, 0], d[ok, 1]] = 1.0
        return window

    def _info(self, k: int, *, invalid: bool, hit: Sequence[str]) -> dict[str, Any]:
        cell = (int(self._cells[k, 0]), int(self._cells[k, 1]))
        info = self._agent_info(cell, self._layout.demo[k], invalid=invalid)
        info.update(
            collision=bool(len(hit)),
            collided_with=list(hit),
            track_id=str(self._layout.scene.track_ids[self._layout.indices[k]]),
        )
        return info

    # ------------------------------------------------------------------ access
    @property
    def layout(self) -> Layout:
        """The current shared layout (scene, frame, per-agent maps)."""
        return self._layout

    @property
    def scene(self) -> Scene:
        """The current scene."""
        return self._layout.scene

    @property
    def reward_maps(self) -> dict[str, np.ndarray]:
        """``{agent: [H, W] float32}`` reward maps in the shared frame (copies), for the current agents."""
        return {a: self._layout.reward[k].copy() for k, a in enumerate(self.possible_agents[: len(self._cells)])}

    def slot(self, agent: str) -> int:
        """Index of ``agent`` into the layout's per-agent arrays."""
        self._known(agent)
        if agent not in self._slot:
            raise ValueError(f"agent {agent!r} is not part of the current episode")
        return self._slot[agent]

    def track_id(self, agent: str) -> str:
        """Track id of ``agent`` in the current scene."""
        return str(self._layout.scene.track_ids[self._layout.indices[self.slot(agent)]])

    def path(self, agent: str) -> np.ndarray:
        """``[t + 1, 2]`` int64 shared cells ``agent`` visited, the start first."""
        return np.asarray(self._paths[self.slot(agent)], np.int64)

    def tabular(self, agent: str) -> TabularMDP:
        """``agent``'s own MDP on the shared grid (its reward, blocking and goals; other agents ignored)."""
        k, lay = self.slot(agent), self._layout
        return self._tabular(lay.reward[k], lay.valid[k], lay.start[k], lay.goal[k])

    def soft_policy(self, *, dtype: Any = None) -> Any:
        """``fim_irl.soft_value_iteration`` of every agent of the episode at once (batch in agent order)."""
        lay = self._layout
        return self._solve(lay.reward, lay.valid, lay.start, dtype)

    def render_frame(self, *, show_demo: bool = True) -> np.ndarray:
        """The current frame, whatever the render mode (see :mod:`fim_env.envs.multi_render`)."""
        from fim_env.envs.multi_render import render_agents

        lay = self._layout
        paths = [np.asarray(p, np.int64) for p in self._paths]
        return render_agents(
            grid=self.grid,
            layout=lay,
            paths=paths,
            alive=self._alive,
            demos=lay.demo if show_demo else None,
            cell_pixels=self.cell_pixels,
        )


raw_env = FiMMultiAgentEnv


def parallel_env(*args: Any, **kwargs: Any) -> FiMMultiAgentEnv:
    """The :class:`FiMMultiAgentEnv` (PettingZoo's ``parallel_env`` convention); arguments as its constructor."""
    return FiMMultiAgentEnv(*args, **kwargs)


def env(*args: Any, **kwargs: Any) -> Any:
    """The AEC version: ``parallel_to_aec(parallel_env(...))`` with PettingZoo's standard wrappers.

    The wrappers are ``AssertOutOfBoundsWrapper`` (actions inside the Discrete space) and
    ``OrderEnforcingWrapper`` (``reset`` before ``step``; no attribute access before reset).
    """
    from pettingzoo.utils import wrappers
    from pettingzoo.utils.conversions import parallel_to_aec

    aec = parallel_to_aec(parallel_env(*args, **kwargs))
    aec = wrappers.AssertOutOfBoundsWrapper(aec)
    return wrappers.OrderEnforcingWrapper(aec)
