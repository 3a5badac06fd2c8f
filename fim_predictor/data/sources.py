"""Work units of the dataset builder: what to read, and how one unit turns into (scene, target) pairs.

A unit is a small JSON-able dict (a file path, or a highway-env episode) so that shards can be planned up
front, handed to worker processes and recomputed identically on resume.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fim_env.scenes.scene import Scene

SOURCES = ("av2", "scenarionet", "highway")
_SCENARIONET_INDEX_FILES = {"dataset_summary.pkl", "dataset_mapping.pkl"}


@dataclass(frozen=True)
class SourceOptions:
    """How units are found and expanded.

    Attributes:
        source: One of :data:`SOURCES`.
        inputs: Files or folders to search (av2, scenarionet).
        targets: ``"focal"`` (the focal agent only) or ``"all"`` (every agent the source marks for prediction).
        env_ids: highway-env ids to generate from (highway).
        episodes: Episodes per env id (highway).
        seed: Base seed (highway).
        episode_seconds: Length of each generated episode in seconds (highway).
    """

    source: str
    inputs: tuple[str, ...] = ()
    targets: str = "focal"
    env_ids: tuple[str, ...] = ("highway-v0", "merge-v0", "roundabout-v0", "intersection-v0")
    episodes: int = 10
    seed: int = 0
    episode_seconds: float = 30.0

    def __post_init__(self) -> None:
        if self.source not in SOURCES:
            raise ValueError(f"source must be one of {SOURCES}, got {self.source!r}")
        if self.targets not in ("focal", "all"):
            raise ValueError(f"targets must be 'focal' or 'all', got {self.targets!r}")


def plan_units(options: SourceOptions) -> list[dict]:
    """All work units, in a fixed order (sorted paths; env id, then episode)."""
    if options.source == "highway":
        return [
            {"env_id": env_id, "episode": e, "seed": options.seed, "episode_seconds": options.episode_seconds}
            for env_id in options.env_ids
            for e in range(options.episodes)
        ]
    pattern = "scenario_*.parquet" if options.source == "av2" else "*.pkl"
    files: list[Path] = []
    for item in options.inputs:
        path = Path(item)
        if path.is_dir():
            files.extend(p for p in path.rglob(pattern) if p.name not in _SCENARIONET_INDEX_FILES)
        else:
            files.append(path)  # a missing file becomes a counted skip, not a crash
    return [{"path": str(p)} for p in sorted(set(files))]


def unit_scenes(options: SourceOptions, unit: dict) -> Iterator[tuple[Scene, np.ndarray]]:
    """``(scene, target indices)`` pairs of one unit. Reader errors propagate (the builder counts them)."""
    if options.source == "av2":
        from fim_env.scenes.av2 import load_av2

        scene = load_av2(unit["path"])
        yield scene, _targets(scene, options)
    elif options.source == "scenarionet":
        from fim_env.scenes.scenarionet import load_scenarionet, nuscenes_prediction_targets, nuscenes_windows

        scene = load_scenarionet(unit["path"])
        if scene.source == "scenarionet/nuscenes":
            for window in nuscenes_windows(scene):
                targets = nuscenes_prediction_targets(window)
                yield window, targets if options.targets == "all" else targets[:1]
        else:
            yield scene, _targets(scene, options)
    else:
        from fim_env.scenes.highway import HighwayConfig, generate_scenes

        config = HighwayConfig(env_id=unit["env_id"], episode_seconds=unit["episode_seconds"])
        # One generator call per episode keeps units independent: episode e of seed s is the same scene
        # whichever shard or worker builds it.
        seed = int(np.random.SeedSequence([unit["seed"], unit["episode"]]).generate_state(1)[0])
        for scene in generate_scenes(config, seed=seed, num_episodes=1):
            yield scene, _targets(scene, options)


def _targets(scene: Scene, options: SourceOptions) -> np.ndarray:
    return scene.target_indices if options.targets == "all" else scene.target_indices[:1]
