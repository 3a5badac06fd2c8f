"""fim_env: driving scenes, grid geometry and grid-MDP environments for FiM."""

from fim_env.errors import FiMDataError

__all__ = ["FiMDataError"]
