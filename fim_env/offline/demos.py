"""A target's demonstration as an episode of ``FiM-Grid-v0``: the moves along its cells, stepped in the env.

The demonstration is the env's own (:attr:`FiMGridEnv.demo_cells`: the target's future rasterised by
:func:`fim_env.grid.demo_path`, padded with stays to the horizon); its actions are the moves between consecutive
cells (:func:`demo_actions`), and the episode is whatever ``env.step`` makes of them, so observations, rewards,
terminations and truncations are the env's.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from gymnasium import spaces

from fim_irl.moves import MOVES_8

__all__ = ["DemoEpisode", "NoDemonstrationError", "demo_actions", "record_demo", "stack_observations"]


class NoDemonstrationError(ValueError):
    """A target gives no demonstration episode; ``reason`` says why in a few words (for skip counts)."""

    def __init__(self, reason: str, detail: str = "") -> None:
        self.reason = reason
        super().__init__(f"{reason}: {detail}" if detail else reason)


@dataclass(frozen=True)
class DemoEpisode:
    """One recorded episode of ``T`` steps.

    Attributes:
        observations: ``T + 1`` observations (reset first), stacked by :func:`stack_observations`.
        actions: ``[T]`` int64 move indices.
        rewards: ``[T]`` float64 env rewards.
        terminations: ``[T]`` bool.
        truncations: ``[T]`` bool.
        cells: ``[T + 1, 2]`` int64 cells ``(i, j)`` the agent stood on, the start first.
        invalid_moves: ``[T + 1]`` bool ``info["invalid_move"]`` (False at reset).
    """

    observations: Any
    actions: np.ndarray
    rewards: np.ndarray
    terminations: np.ndarray
    truncations: np.ndarray
    cells: np.ndarray
    invalid_moves: np.ndarray

    def __len__(self) -> int:
        return len(self.actions)


def demo_actions(
    cells: np.ndarray | Sequence[Sequence[int]], *, moves: Sequence[Sequence[int]] = MOVES_8
) -> np.ndarray:
    """The action indices that move along a cell path.

    Args:
        cells: ``[P + 1, 2]`` integer cells ``(i, j)``, consecutive ones a move of ``moves`` apart (a repeated
            cell is the stay move).
        moves: The move set ``[A, 2]`` of ``(di, dj)`` (default :data:`fim_irl.MOVES_8`).

    Returns:
        ``[P]`` int64 indices into ``moves``.

    Raises:
        ValueError: If ``cells`` is not ``[P + 1, 2]`` with ``P + 1 >= 1`` or a step is no move of ``moves``.
    """
    c = np.asarray(cells)
    if c.ndim != 2 or c.shape[1] != 2 or len(c) < 1 or not np.issubdtype(c.dtype, np.integer):
        raise ValueError(f"cells must be an [P + 1, 2] integer array of (i, j), got {c.dtype} {list(c.shape)}")
    index = {(int(m[0]), int(m[1])): a for a, m in enumerate(moves)}
    out = np.empty(len(c) - 1, np.int64)
    for t, (di, dj) in enumerate(np.diff(c.astype(np.int64), axis=0).tolist()):
        if (di, dj) not in index:
            raise ValueError(f"cells {c[t].tolist()} -> {c[t + 1].tolist()} (step {t}) is no move of {list(index)}")
        out[t] = index[(di, dj)]
    return out


def stack_observations(observations: Sequence[Any], space: spaces.Space) -> Any:
    """Observations of one episode as arrays with a leading time axis (a dict of them for a ``Dict`` space).

    Raises:
        ValueError: For a space other than ``Dict``, ``Box`` and ``Discrete``.
    """
    if isinstance(space, spaces.Dict):
        return {key: stack_observations([o[key] for o in observations], sub) for key, sub in space.spaces.items()}
    if isinstance(space, spaces.Discrete):
        return np.asarray(observations, np.int64)
    if isinstance(space, spaces.Box):
        return np.stack([np.asarray(o, space.dtype) for o in observations])
    raise ValueError(f"observations of a {type(space).__name__} space cannot be stacked (Dict, Box or Discrete)")


def record_demo(env: Any, *, seed: int | None = None, options: dict[str, Any] | None = None) -> DemoEpisode:
    """Reset ``env`` with ``seed`` / ``options`` and step it along the episode's demonstration until it ends.

    Args:
        env: A ``FiM-Grid-v0`` env (wrapped or not).
        seed: The reset seed.
        options: Reset options (``scene_index`` / ``scene``, ``target``).

    Returns:
        The episode the env gave.

    Raises:
        NoDemonstrationError: The target has no observed future (so no demonstration), or the env left the
            demonstration's cells (a demonstration entering a blocked cell).
        FiMDataError: From ``reset``, for an unknown or unobserved target or an unreadable scene.
    """
    base = env.unwrapped
    obs, info = env.reset(seed=seed, options=options)
    demo = base.demo_cells
    if demo is None:
        raise NoDemonstrationError("no demonstration (target has no observed future)", f"track {info.get('track_id')}")
    actions = demo_actions(demo, moves=base.moves)
    observations, cells, invalid = [obs], [info["cell"]], [False]
    rewards, terminations, truncations = [], [], []
    for a in actions:
        obs, reward, terminated, truncated, info = env.step(int(a))
        observations.append(obs)
        rewards.append(reward)
        terminations.append(terminated)
        truncations.append(truncated)
        cells.append(info["cell"])
        invalid.append(info["invalid_move"])
        if terminated or truncated:
            break
    path = np.asarray(cells, np.int64)
    if not np.array_equal(path, demo[: len(path)]):
        t = int(np.flatnonzero((path != demo[: len(path)]).any(axis=1))[0])
        raise NoDemonstrationError(
            "demonstration enters a blocked cell", f"track {base.scene.track_ids[base.target_index]} step {t}"
        )
    return DemoEpisode(
        observations=stack_observations(observations, env.observation_space),
        actions=actions[: len(rewards)].copy(),
        rewards=np.asarray(rewards, np.float64),
        terminations=np.asarray(terminations, bool),
        truncations=np.asarray(truncations, bool),
        cells=path,
        invalid_moves=np.asarray(invalid, bool),
    )
