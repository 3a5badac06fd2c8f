"""Where an environment's scenes come from: one scene, a file, the bundled default, or a dataset."""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass
from importlib import resources
from os import PathLike
from pathlib import Path

from fim_env.scenes.loader import (
    count_scenes,
    is_scene_file,
    load_scene,
    load_scenes,
    reads_whole_file,
    select_scene,
)
from fim_env.scenes.scene import Scene

__all__ = ["DEFAULT_SCENE", "SceneDataset", "SceneLike", "as_scene", "load_default_scene"]

SceneLike = Scene | str | PathLike
"""A :class:`Scene` or the path of a file any reader of :func:`fim_env.scenes.loader.load_scene` accepts."""

DEFAULT_SCENE = "assets/default_scene.npz"
"""The bundled scene (inside the ``fim_env`` package), made by ``scripts/make_default_scene.py``."""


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


@dataclass(frozen=True)
class _FileScene:
    """Scene ``index`` of the ``count`` scenes of a multi-scene file (``whole``: one is read by reading all)."""

    path: str | PathLike
    index: int
    count: int
    whole: bool


class SceneDataset(Sequence):
    """An indexable collection of scenes, loaded lazily from files with a small LRU cache.

    A file of several scenes (a Waymo Open Motion TFRecord, an INTERACTION recording; see
    :func:`fim_env.scenes.loader.load_scenes`) gives every one of its scenes, in file order, where the file
    stands in ``items``: building the dataset counts them (:func:`fim_env.scenes.loader.count_scenes`: a
    TFRecord's records are counted without decoding them, an INTERACTION recording is read). A TFRecord
    scenario is loaded on first use with ``load_scene(path, index=i)``; an INTERACTION window from the windows
    of its recording, of which the dataset keeps those of the last recording read (one read per recording
    when the scenes are visited in order).

    Args:
        items: Scenes and/or scene file paths, or a folder searched recursively (sorted) for scene files
            (:func:`fim_env.scenes.loader.is_scene_file`: a supported suffix, Waymo shard names
            ``*.tfrecord-NNNNN-of-NNNNN`` included; ScenarioNet ``dataset_summary``/``dataset_mapping`` pickles
            and INTERACTION pedestrian files read with their vehicle file are skipped).
        cache_size: Scenes loaded from files kept in memory.

    Raises:
        ValueError: If the dataset is empty or an item is neither a scene nor a path.
        FiMDataError: If a multi-scene file cannot be read to count its scenes.
    """

    def __init__(self, items: Sequence[SceneLike] | str | PathLike, *, cache_size: int = 16) -> None:
        self._whole: tuple[str, list[Scene]] | None = None  # the scenes of the last file read whole
        if isinstance(items, SceneDataset):
            self._items: list[Scene | str | PathLike | _FileScene] = list(items._items)
            self._whole = items._whole
        else:
            if isinstance(items, str | PathLike):
                folder = Path(items)
                if not folder.is_dir():
                    raise ValueError(f"dataset must be a list of scenes/paths or an existing folder, got {folder}")
                items = sorted(p for p in folder.rglob("*") if p.is_file() and is_scene_file(p))
            self._items = []
            for item in items:
                if not isinstance(item, Scene | str | PathLike):
                    raise ValueError(f"dataset items must be Scenes or paths, got {type(item).__name__}")
                self._items.extend(self._parts(item))
        if not self._items:
            raise ValueError("dataset holds no scenes")
        self._cache: OrderedDict[int, Scene] = OrderedDict()
        self._cache_size = max(1, int(cache_size))

    def _parts(self, item: SceneLike) -> list[Scene | str | PathLike | _FileScene]:
        """The dataset items of one given item: a scene or a single-scene file itself, else each scene of the file.

        A multi-scene file without scenes (an INTERACTION recording without a complete vehicle track) gives none.
        """
        if isinstance(item, Scene):
            return [item]
        if reads_whole_file(item):
            scenes = load_scenes(item)
            self._whole = (str(item), scenes)
            return [_FileScene(item, i, len(scenes), whole=True) for i in range(len(scenes))]
        count = count_scenes(item)
        return [item] if count == 1 else [_FileScene(item, i, count, whole=False) for i in range(count)]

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
        scene = self._load_part(item) if isinstance(item, _FileScene) else load_scene(item)
        self._cache[k] = scene
        if len(self._cache) > self._cache_size:
            self._cache.popitem(last=False)
        return scene

    def _load_part(self, item: _FileScene) -> Scene:
        if not item.whole:
            return load_scene(item.path, index=item.index)
        if self._whole is None or self._whole[0] != str(item.path):
            self._whole = (str(item.path), load_scenes(item.path))
        return select_scene(item.path, self._whole[1], item.index, what="window")  # the file may have changed

    def describe(self, index: int) -> str:
        """A short name of item ``index`` (its path, ``<path> scene i of n``, or ``scene <id>``) for messages."""
        item = self._items[int(index)]
        if isinstance(item, Scene):
            return f"scene {item.scenario_id}"
        if isinstance(item, _FileScene):
            return f"{item.path} scene {item.index} of {item.count}"
        return str(item)
