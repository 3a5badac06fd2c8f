"""Gymnasium environments over driving scenes; :func:`register_envs` registers ``FiM-Grid-v0``.

This module stays light (it only imports ``gymnasium``): ``import fim_env`` calls :func:`register_envs`, and
``gym.make("fim_env:FiM-Grid-v0")`` imports ``fim_env`` by itself in a fresh interpreter. The environment class
lives in :mod:`fim_env.envs.grid_env` and is imported only when an env is made.
"""

from __future__ import annotations

GRID_ENV_ID = "FiM-Grid-v0"
"""Id of :class:`fim_env.envs.grid_env.FiMGridEnv` in gymnasium's registry."""

__all__ = ["GRID_ENV_ID", "register_envs"]


def register_envs() -> None:
    """Register ``FiM-Grid-v0`` with gymnasium (a no-op when it is already registered).

    ``max_episode_steps`` is None: the env truncates itself at its ``horizon`` (a constructor argument), so no
    ``TimeLimit`` wrapper with a second, possibly different limit is added.
    """
    import gymnasium

    if GRID_ENV_ID in gymnasium.registry:
        return
    gymnasium.register(
        id=GRID_ENV_ID,
        entry_point="fim_env.envs.grid_env:FiMGridEnv",
        max_episode_steps=None,
        nondeterministic=False,
    )
