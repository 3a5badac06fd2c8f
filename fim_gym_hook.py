"""Registers ``FiM-Grid-v0`` whenever gymnasium is imported, so ``gym.make("FiM-Grid-v0")`` needs no other import.

Gymnasium 1.x no longer loads the ``gymnasium.envs`` entry-point group. ``scripts/install.sh`` therefore puts a
one-line ``fim_gym_hook.pth`` into the virtual environment's site-packages that calls :func:`install` at start-up.
The hook costs nothing until gymnasium is imported: it waits on ``sys.meta_path`` for the ``gymnasium`` import,
lets it finish, then calls :func:`fim_env.envs.register_envs` (which imports only gymnasium). This module must
not import ``fim_env`` at start-up, which would import gymnasium in every interpreter.
"""

from __future__ import annotations

import importlib.abc
import importlib.util
import sys
import warnings
from types import ModuleType


class _RegisterAfterGymnasium(importlib.abc.MetaPathFinder):
    """Wraps the loader of ``gymnasium`` so that registration runs once its import has finished."""

    def find_spec(self, fullname: str, path: object, target: ModuleType | None = None):  # noqa: ANN201
        if fullname != "gymnasium":
            return None
        sys.meta_path.remove(self)  # once only, and so that find_spec below finds the real module
        spec = importlib.util.find_spec(fullname)
        if spec is None or spec.loader is None:
            return spec
        exec_module = spec.loader.exec_module

        def exec_then_register(module: ModuleType) -> None:
            exec_module(module)
            try:
                from fim_env.envs import register_envs

                register_envs()
            except Exception as error:  # noqa: BLE001 - a broken plugin must never break `import gymnasium`
                warnings.warn(f"fim_env could not register FiM-Grid-v0: {error}", stacklevel=2)

        spec.loader.exec_module = exec_then_register  # type: ignore[method-assign]
        return spec


def install() -> None:
    """Arm the hook (idempotent); registers at once when gymnasium is already imported."""
    if "gymnasium" in sys.modules:
        from fim_env.envs import register_envs

        register_envs()
        return
    if not any(isinstance(f, _RegisterAfterGymnasium) for f in sys.meta_path):
        sys.meta_path.insert(0, _RegisterAfterGymnasium())
