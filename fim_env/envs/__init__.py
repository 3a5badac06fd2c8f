"""Gymnasium environments over driving scenes; :func:`register_envs` registers ``FiM-Grid-v0``.

This module stays light (it only imports ``gymnasium``): ``import fim_env`` calls :func:`register_envs`, and
``gym.make("fim_env:FiM-Grid-v0")`` imports ``fim_env`` by itself in a fresh interpreter. The environment class
lives in :mod:`fim_env.envs.grid_env` and is imported only when an env is made.
"""

from __future__ import annotations

GRID_ENV_ID = "FiM-Grid-v0"
"""Id of :class:`fim_env.envs.grid_env.FiMGridEnv` in gymnasium's registry."""

MULTI_AGENT_ENV_NAME = "fim_multi_agent_v0"
"""``metadata["name"]`` of the PettingZoo env :class:`fim_env.envs.multi_agent.FiMMultiAgentEnv`."""

_LAZY = {"FiMMultiAgentEnv": "FiMMultiAgentEnv", "parallel_env": "parallel_env", "aec_env": "env"}

__all__ = ["GRID_ENV_ID", "MULTI_AGENT_ENV_NAME", "aec_env", "parallel_env", "register_envs"]


def __getattr__(name: str):
    """Lazy access to the PettingZoo env (``fim_env.envs.parallel_env(...)``, ``aec_env(...)``).

    Importing :mod:`fim_env.envs.multi_agent` pulls in pettingzoo and torch, so it happens on first use only.
    """
    if name in _LAZY:
        from fim_env.envs import multi_agent

        return getattr(multi_agent, _LAZY[name])
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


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
