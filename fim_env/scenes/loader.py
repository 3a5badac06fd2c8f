"""Read any supported scene file by its extension."""

from __future__ import annotations

from os import PathLike
from pathlib import Path

from fim_env.errors import FiMDataError
from fim_env.scenes.scene import Scene

SUFFIXES = {
    ".parquet": "Argoverse 2 scenario",
    ".pkl": "ScenarioNet scenario",
    ".csv": "Argoverse 1 sequence",
    ".npz": "scene saved by save_scene_npz",
}


def load_scene(path: str | PathLike[str]) -> Scene:
    """Load a scene file with the reader its suffix names (see :data:`SUFFIXES`).

    Raises:
        FiMDataError: For an unsupported suffix or bad content.
    """
    suffix = Path(path).suffix.lower()
    if suffix == ".parquet":
        from fim_env.scenes.av2 import load_av2

        return load_av2(path)
    if suffix == ".pkl":
        from fim_env.scenes.scenarionet import load_scenarionet

        return load_scenarionet(path)
    if suffix == ".csv":
        from fim_env.scenes.av1 import load_av1

        return load_av1(path)
    if suffix == ".npz":
        from fim_env.scenes.scene_io import load_scene_npz

        return load_scene_npz(path)
    raise FiMDataError(
        path, "suffix", f"one of {', '.join(f'{k} ({v})' for k, v in SUFFIXES.items())}", suffix or "none"
    )
