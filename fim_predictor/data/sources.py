"""Work units of the dataset builder: what to read, and how one unit turns into (scene, target) pairs.

A unit is a small JSON-able dict (a file path, or a highway-env episode) so that shards can be planned up
front, handed to worker processes and recomputed identically on resume.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Mapping
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np

from fim_env.scenes.scene import Scene

SOURCES = ("av2", "scenarionet", "highway", "waymo", "interaction", "commonroad")
_PATTERNS = {
    "av2": "scenario_*.parquet",
    "scenarionet": "*.pkl",
    "waymo": "*.tfrecord*",
    "interaction": "*.csv",
    "commonroad": "*.xml",
}


@dataclass(frozen=True)
class SourceOptions:
    """How units are found and expanded.

    Attributes:
        source: One of :data:`SOURCES`.
        inputs: Files or folders to search (every source but highway).
        targets: ``"focal"`` (the focal agent only) or ``"all"`` (every agent the source marks for prediction).
        env_ids: highway-env ids to generate from (highway).
        episodes: Episodes per env id (highway).
        seed: Base seed (highway).
        episode_seconds: Length of each generated episode in seconds (highway).
        env_episodes: Episodes of each env id, in the order of ``env_ids`` (highway); None gives ``episodes``
            to every env id. This is the scenario-mix weight of a corpus recipe.
        highway: :class:`~fim_env.scenes.highway_config.HighwayConfig` field overrides (highway), as
            ``{"*": {...}, "<env id>": {...}}``: ``"*"`` applies to every env id, an env id's own entry on top.
            JSON-able values: ranges as ``[low, high]`` lists, driver kinds by name in ``driver_mix``.
    """

    source: str
    inputs: tuple[str, ...] = ()
    targets: str = "focal"
    env_ids: tuple[str, ...] = ("highway-v0", "merge-v0", "roundabout-v0", "intersection-v0")
    episodes: int = 10
    seed: int = 0
    episode_seconds: float = 30.0
    env_episodes: tuple[int, ...] | None = None
    highway: Mapping[str, Mapping[str, Any]] | None = None

    def __post_init__(self) -> None:
        if self.source not in SOURCES:
            raise ValueError(f"source must be one of {SOURCES}, got {self.source!r}")
        if self.targets not in ("focal", "all"):
            raise ValueError(f"targets must be 'focal' or 'all', got {self.targets!r}")
        if self.env_episodes is not None:
            counts = tuple(self.env_episodes)
            if len(counts) != len(self.env_ids) or any(int(c) != c or c < 0 for c in counts):
                raise ValueError(
                    f"env_episodes must hold one integer >= 0 per env id ({len(self.env_ids)}: {list(self.env_ids)}), "
                    f"got {list(counts)}"
                )
            object.__setattr__(self, "env_episodes", tuple(int(c) for c in counts))
        if self.source == "highway":
            seconds = self.episode_seconds
            if isinstance(seconds, bool) or not isinstance(seconds, int | float) or not 0 < seconds < math.inf:
                raise ValueError(f"episode_seconds must be a positive, finite number of seconds, got {seconds!r}")
            if isinstance(self.episodes, bool) or not isinstance(self.episodes, int) or self.episodes < 0:
                raise ValueError(f"episodes must be an integer >= 0, got {self.episodes!r}")
        if self.highway is not None:
            unknown = sorted(set(self.highway) - {"*", *self.env_ids})
            if unknown:
                raise ValueError(f"highway overrides name env ids {unknown} that are not in env_ids or '*'")
        if self.source == "highway" or self.highway is not None:
            # fail now, naming the field, rather than skip every unit in a worker and build 0 samples
            for env_id in self.env_ids:
                highway_config(self, env_id, self.episode_seconds)

    def as_dict(self) -> dict[str, Any]:
        """A JSON-able dict of the options.

        The fields added after format 1 are left out at their defaults, so the index header of a build made
        before they existed still matches on resume.
        """
        data = asdict(self)
        for name in ("env_episodes", "highway"):
            if data[name] is None:
                del data[name]
        return data

    def episodes_of(self, index: int) -> int:
        """Episodes of ``env_ids[index]``."""
        return self.episodes if self.env_episodes is None else self.env_episodes[index]


_RANGE_FIELDS = ("initial_speed_factor", "traffic_speed_factor", "lane_speed_limit")


def highway_config(options: SourceOptions, env_id: str, episode_seconds: float) -> Any:
    """The :class:`~fim_env.scenes.highway_config.HighwayConfig` of one env id under ``options.highway``.

    Raises:
        ValueError: For an unknown field (listing the valid ones) or a value the config rejects.
    """
    from fim_env.scenes.highway_config import HighwayConfig

    overrides: dict[str, Any] = {}
    for key in ("*", env_id):
        overrides.update((options.highway or {}).get(key, {}))
    valid = {f.name for f in fields(HighwayConfig)} - {"env_id", "drivers"}
    unknown = sorted(set(overrides) - valid)
    if unknown:
        raise ValueError(f"highway overrides for {env_id}: unknown fields {unknown}; valid: {sorted(valid)}")
    values: dict[str, Any] = {"episode_seconds": episode_seconds, **overrides}
    for name in _RANGE_FIELDS:
        if values.get(name) is not None:
            values[name] = tuple(values[name])
    if values.get("env_ranges") is not None:
        values["env_ranges"] = {k: tuple(v) for k, v in values["env_ranges"].items()}
    try:
        return HighwayConfig(env_id=env_id, **values)
    except (TypeError, ValueError) as error:
        what = "highway overrides for" if overrides else "highway settings of"
        raise ValueError(f"{what} {env_id}: {error}") from error


def plan_units(options: SourceOptions) -> list[dict]:
    """All work units, in a fixed order (sorted paths; env id, then episode; a weighted mix interleaved)."""
    if options.source == "highway":
        units = [
            {"env_id": env_id, "episode": e, "seed": options.seed, "episode_seconds": options.episode_seconds}
            for k, env_id in enumerate(options.env_ids)
            for e in range(options.episodes_of(k))
        ]
        if options.env_episodes is not None:
            # A weighted mix is interleaved in proportion to its weights, so every prefix of the shards (a
            # partial or a --limit build) holds the whole mix; unweighted builds keep their env-major order.
            position = {env_id: k for k, env_id in enumerate(options.env_ids)}
            units.sort(
                key=lambda u: (
                    (u["episode"] + 0.5) / options.episodes_of(position[u["env_id"]]),
                    position[u["env_id"]],
                )
            )
        return units
    files: list[Path] = []
    for item in options.inputs:
        path = Path(item)
        if path.is_dir():
            files.extend(p for p in path.rglob(_PATTERNS[options.source]) if _is_unit(options.source, p))
        else:
            files.append(path)  # a missing file becomes a counted skip, not a crash
    return [{"path": str(p)} for p in sorted(set(files))]


def _is_unit(source: str, path: Path) -> bool:
    """Whether a file found in an input folder is a unit of ``source`` (the folder-scan rules of the loader)."""
    from fim_env.scenes.loader import is_interaction_csv, is_scene_file

    if not path.is_file() or not is_scene_file(path):
        return False
    return is_interaction_csv(path) if source == "interaction" else True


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
    elif options.source == "waymo":
        from fim_env.scenes.womd import iter_womd

        for scene in iter_womd(unit["path"]):
            yield scene, _targets(scene, options)
    elif options.source == "interaction":
        from fim_env.scenes.interaction import load_interaction

        for window in load_interaction(unit["path"]):
            yield window, _targets(window, options)
    elif options.source == "commonroad":
        from fim_env.scenes.commonroad import load_commonroad

        scene = load_commonroad(unit["path"])
        yield scene, _targets(scene, options)
    else:
        from fim_env.scenes.highway import generate_scenes

        config = highway_config(options, unit["env_id"], unit["episode_seconds"])
        # One generator call per episode keeps units independent: episode e of seed s is the same scene
        # whichever shard or worker builds it.
        seed = int(np.random.SeedSequence([unit["seed"], unit["episode"]]).generate_state(1)[0])
        for scene in generate_scenes(config, seed=seed, num_episodes=1):
            yield scene, _targets(scene, options)


def _targets(scene: Scene, options: SourceOptions) -> np.ndarray:
    return scene.target_indices if options.targets == "all" else scene.target_indices[:1]
