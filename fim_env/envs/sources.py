"""Where an environment's scenes come from: one scene, a file, the bundled default, or a dataset."""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Sequence
from importlib import resources
from os import PathLike
from pathlib import Path

from fim_env.errors import FiMDataError
from fim_env.scenes.loader import SUFFIXES, load_scene
from fim_env.scenes.scene import Scene

__all__ = ["DEFAULT_SCENE", "SceneDataset", "SceneLike", "as_scene", "load_default_scene"]

SceneLike = Scene | str | PathLike
"""A :class:`Scene` or the path of a file any reader of :func:`fim_env.scenes.loader.load_scene` accepts."""

DEFAULT_SCENE = "assets/default_scene.npz"
"""The bundled scene (inside the ``fim_env`` package), made by ``scripts/make_default_scene.py``."""

# ScenarioNet dataset folders hold these index pickles next to the scenario pickles.
_NOT_SCENES = ("dataset_summary", "dataset_mapping")


def load_default_scene() -> Scene:
    """The bundled highway-env scene ``fim_env/assets/default_scene.npz``.

    Raises:
        FiMDataError: If the package was installed without its assets.
    """
    ref = resources.files("fim_env").joinpath(DEFAULT_SCENE)
    with resources.as_file(ref) as path:
        return load_scene(path)


def as_scene(item: SceneLike | None) -> Scene:
    """A :class:`Scene` from a scene, a path, or ``None`` (the bundled default).

    Raises:
        FiMDataError: For a file that cannot be read as a scene.
        ValueError: For anything else.
    """
    if item is None:
        return load_default_scene()
    if isinstance(item, Scene):
        return item
    if isinstance(item, str | PathLike):
        return load_scene(item)
    raise ValueError(f"scene must be a Scene, a path to a scene file or None, got {type(item).__name__}")


class SceneDataset(Sequence):
    """An indexable collection of scenes, loaded lazily from files with a small LRU cache.

    Args:
        items: Scenes and/or scene file paths, or a folder searched recursively (sorted) for files with a
            suffix of :data:`fim_env.scenes.loader.SUFFIXES` (ScenarioNet ``dataset_summary``/``dataset_mapping``
            pickles are skipped).
        cache_size: Scenes loaded from files kept in memory.

    Raises:
        ValueError: If the dataset is empty or an item is neither a scene nor a path.
    """

    def __init__(self, items: Sequence[SceneLike] | str | PathLike, *, cache_size: int = 16) -> None:
        if isinstance(items, str | PathLike):
            folder = Path(items)
            if not folder.is_dir():
                raise ValueError(f"dataset must be a list of scenes/paths or an existing folder, got {folder}")
            items = sorted(
                p for p in folder.rglob("*") if p.suffix.lower() in SUFFIXES and not p.stem.startswith(_NOT_SCENES)
            )
        elif isinstance(items, SceneDataset):
            items = list(items._items)
        self._items: list[SceneLike] = list(items)
        if not self._items:
            raise ValueError("dataset holds no scenes")
        for item in self._items:
            if not isinstance(item, Scene | str | PathLike):
                raise ValueError(f"dataset items must be Scenes or paths, got {type(item).__name__}")
        self._cache: OrderedDict[int, Scene] = OrderedDict()
        self._cache_size = max(1, int(cache_size))

    def __len__(self) -> int:
        return len(self._items)

    def __getitem__(self, index: int) -> Scene:  # type: ignore[override]
        """The scene at ``index`` (loaded on first use).

        Raises:
            IndexError: Out of range.
            FiMDataError: If its file cannot be read.
        """
        if isinstance(index, bool) or not isinstance(index, int) and not hasattr(index, "__index__"):
            raise TypeError(f"scene index must be an integer, got {type(index).__name__}")
        k = int(index)
        if not -len(self) <= k < len(self):
            raise IndexError(f"scene index {k} outside [0, {len(self)})")
        k %= len(self)
        item = self._items[k]
        if isinstance(item, Scene):
            return item
        if k in self._cache:
            self._cache.move_to_end(k)
            return self._cache[k]
        try:
            scene = load_scene(item)
        except FiMDataError:
            raise
        self._cache[k] = scene
        if len(self._cache) > self._cache_size:
            self._cache.popitem(last=False)
        return scene

    def describe(self, index: int) -> str:
        """A short name of item ``index`` (its path, or ``scene <id>``) for messages."""
        item = self._items[int(index)]
        return f"scene {item.scenario_id}" if isinstance(item, Scene) else str(item)
