"""fim_env: driving scenes, grid geometry and grid-MDP environments for FiM."""

from fim_env.envs import register_envs
from fim_env.errors import FiMDataError

register_envs()  # gym.make("FiM-Grid-v0") after `import fim_env`; gym.make("fim_env:FiM-Grid-v0") without it

__all__ = ["FiMDataError", "register_envs"]
