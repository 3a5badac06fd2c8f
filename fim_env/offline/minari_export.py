"""Demonstrations as Minari datasets: every target's demonstration of every scene, as episodes of ``FiM-Grid-v0``.

Layout, for ``name`` ``NAME`` under the Minari root (``$MINARI_DATASETS_PATH``, default ``~/.minari/datasets``):

.. code-block:: text

    NAME/namespace_metadata.json     a Minari namespace: the export's settings and counts
    NAME/train-v0/data/              a Minari dataset (HDF5): metadata.json, main_data.hdf5
    NAME/train-v0/scenes/000000.npz  the split's scenes (fim_env.scenes.save_scene_npz), in episode scene order
    NAME/train-v0/scenes.json        where each scene came from (file or generated episode, scenario id)
    NAME/val-v0/...   NAME/test-v0/...

Each split's env spec is ``FiM-Grid-v0`` with JSON kwargs: ``dataset`` = the absolute path of its ``scenes``
folder, ``grid`` (:func:`fim_env.grid_json.grid_to_json`), ``horizon`` and the other settings given. An episode's
reset ``seed`` and ``options`` (``{"scene_index": k, "target": track id}``) are its Minari episode metadata
(``dataset.storage.get_episode_metadata([i])``), with ``scenario_id``, ``track_id`` and ``unit`` beside them.
So ``env = dataset.recover_environment()``, ``env.reset(seed=m["seed"], options=m["options"])`` and stepping the
episode's actions reproduce its observations, rewards, terminations, truncations and cells (``infos["cell"]``).
A moved dataset folder recovers with ``recover_environment(dataset=NEW/scenes)``.

Splits are by unit (one file, or one generated highway-env episode): all the scenes a unit gives (the windows of
one recording) land in one split, drawn by :func:`~fim_env.offline.splits.assign_splits` from the seed. Every
split is written into a hidden staging folder under the root and renamed into place when it is complete; units
and targets that cannot be used are skipped and counted, never fatal.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
import warnings
from collections import Counter
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from os import PathLike
from pathlib import Path
from typing import Any

import numpy as np

from fim_env.errors import FiMDataError
from fim_env.grid_json import grid_from_json, grid_to_json
from fim_env.offline.demos import NoDemonstrationError, record_demo
from fim_env.offline.splits import SPLITS, assign_splits, check_fractions
from fim_env.scenes.loader import is_scene_file, load_scenes
from fim_env.scenes.scene import Scene
from fim_env.scenes.scene_io import save_scene_npz

__all__ = [
    "ENV_KWARGS",
    "MinariExport",
    "SceneUnit",
    "check_env_kwargs",
    "dataset_ids",
    "export_minari",
    "file_units",
]

ENV_KWARGS = (
    "grid",
    "horizon",
    "observation",
    "window_size",
    "flatten_window",
    "block_offroad",
    "demo_future_steps",
    "terminate_at_goal",
)
"""The ``FiM-Grid-v0`` settings an export takes (JSON-able; the env's defaults for the others)."""

VERSION = 0
"""The Minari version suffix of the split datasets (``NAME/train-v0``)."""

_CHUNK = 64  # episodes buffered before they are written
_DIGITS = 8  # scene file names 00000000.npz ...: sorted names are the scene indices


@dataclass(frozen=True)
class SceneUnit:
    """One split group: a file or a generated episode, and how to read its ``(scene, target indices)`` pairs.

    Attributes:
        name: What it is, for messages and provenance (a path, ``"highway-v0 episode 3 seed 0"``).
        load: Returns the pairs; may raise (the unit is then skipped and counted).
    """

    name: str
    load: Callable[[], Iterable[tuple[Scene, Sequence[int]]]]


@dataclass
class MinariExport:
    """What :func:`export_minari` wrote.

    Attributes:
        root: The Minari root the datasets are in.
        name: The namespace.
        datasets: Split -> dataset id, for the splits written (a split without episodes is not).
        episodes: Split -> episodes.
        scenes: Split -> scenes.
        units: Split -> units drawn into it (before skips).
        skipped_units: Reason -> units (files, generated episodes) that could not be read.
        skipped_targets: Reason -> targets that gave no episode.
    """

    root: str
    name: str
    datasets: dict[str, str] = field(default_factory=dict)
    episodes: dict[str, int] = field(default_factory=dict)
    scenes: dict[str, int] = field(default_factory=dict)
    units: dict[str, int] = field(default_factory=dict)
    skipped_units: dict[str, int] = field(default_factory=dict)
    skipped_targets: dict[str, int] = field(default_factory=dict)


def dataset_ids(name: str) -> dict[str, str]:
    """``{"train": "NAME/train-v0", "val": ..., "test": ...}``.

    Raises:
        ValueError: If ``name`` is no valid Minari namespace (2 or more letters, digits, ``-``, ``_``; ``/``
            between parts).
    """
    from minari.dataset.minari_dataset import parse_dataset_id
    from minari.namespace import validate_namespace

    if not isinstance(name, str) or not name:
        raise ValueError(f"name must be a non-empty string, got {name!r}")
    try:
        validate_namespace(name)
        ids = {split: f"{name}/{split}-v{VERSION}" for split in SPLITS}
        for dataset_id in ids.values():
            parse_dataset_id(dataset_id)
    except ValueError as error:
        raise ValueError(
            f"name {name!r} is no valid Minari namespace (2 or more letters, digits, '-' or '_', parts joined by "
            f"'/'): {error}"
        ) from error
    return ids


def file_units(paths: Sequence[str | PathLike], *, targets: str = "all") -> list[SceneUnit]:
    """Units of scene files: each file given, and every scene file in each folder (searched recursively, sorted).

    A file's scenes are those :func:`fim_env.scenes.loader.load_scenes` reads (any supported format).

    Args:
        paths: Files and/or folders.
        targets: ``"all"`` (each scene's ``target_indices``) or ``"focal"`` (its first target only).

    Raises:
        ValueError: For no paths, a path that does not exist, a bad ``targets``, or no scene file at all.
    """
    if targets not in ("all", "focal"):
        raise ValueError(f"targets must be 'all' or 'focal', got {targets!r}")
    if isinstance(paths, str | PathLike):
        paths = [paths]
    if not paths:
        raise ValueError("no input files or folders given")
    files: list[Path] = []
    for item in paths:
        path = Path(item)
        if path.is_dir():
            files.extend(p for p in path.rglob("*") if p.is_file() and is_scene_file(p))
        elif path.is_file():
            files.append(path)
        else:
            raise ValueError(f"input {path} does not exist (expected a scene file or a folder of them)")
    if not files:
        raise ValueError(f"no scene files found in {[str(p) for p in paths]}")
    return [SceneUnit(str(p), _file_loader(p, targets)) for p in sorted(set(files))]


def _file_loader(path: Path, targets: str) -> Callable[[], list[tuple[Scene, np.ndarray]]]:
    def load() -> list[tuple[Scene, np.ndarray]]:
        scenes = load_scenes(path)
        return [(s, s.target_indices if targets == "all" else s.target_indices[:1]) for s in scenes]

    return load


def check_env_kwargs(env_kwargs: Mapping[str, Any] | None) -> dict[str, Any]:
    """The env settings as JSON-able kwargs, checked by making the env on its bundled scene.

    The grid becomes :func:`~fim_env.grid_json.grid_to_json`'s mapping; None values are left out (env defaults).

    Raises:
        ValueError: For keys outside :data:`ENV_KWARGS` or values the env rejects.
    """
    from fim_env.envs.grid_env import FiMGridEnv

    kwargs = dict(env_kwargs or {})
    unknown = sorted(set(kwargs) - set(ENV_KWARGS), key=str)
    if unknown:
        raise ValueError(f"env settings {unknown} cannot be exported; allowed: {list(ENV_KWARGS)}")
    if kwargs.get("grid") is not None:
        kwargs["grid"] = grid_to_json(grid_from_json(kwargs["grid"]))
    kwargs = {k: v for k, v in kwargs.items() if v is not None}
    try:
        json.dumps(kwargs, allow_nan=False)
    except (TypeError, ValueError) as error:
        raise ValueError(f"env settings must be JSON values, got {kwargs!r} ({error})") from error
    FiMGridEnv(**kwargs).close()  # raises ValueError for a bad setting
    return kwargs


def export_minari(
    units: Sequence[SceneUnit],
    *,
    name: str,
    root: str | PathLike | None = None,
    fractions: Sequence[float] = (0.8, 0.1, 0.1),
    seed: int = 0,
    env_kwargs: Mapping[str, Any] | None = None,
    overwrite: bool = False,
    source: str = "",
    progress: bool = False,
) -> MinariExport:
    """Write every target's demonstration of every scene of ``units`` as Minari datasets ``NAME/<split>-v0``.

    Args:
        units: The split groups (:func:`file_units`, or the ``fim data`` sources), in a fixed order.
        name: The Minari namespace of the datasets (see :func:`dataset_ids`).
        root: The Minari root; None: minari's own (``$MINARI_DATASETS_PATH`` or ``~/.minari/datasets``).
        fractions: ``(train, val, test)`` shares of the units (see :func:`~fim_env.offline.splits.split_sizes`).
        seed: Seed of the split draw (same seed, units and fractions: same split).
        env_kwargs: ``FiM-Grid-v0`` settings of :data:`ENV_KWARGS` (grid as a ``GridSpec`` or its JSON form).
        overwrite: Replace datasets of the namespace that exist (else they are an error).
        source: A description of the source, kept in the namespace's and the datasets' metadata.
        progress: Show a progress bar.

    Returns:
        The counts of what was written and skipped.

    minari reads its root from ``$MINARI_DATASETS_PATH`` on every call, so the export sets it while it writes (and
    restores it): do not run two exports in threads of one process. A killed export leaves its hidden staging folder
    (``ROOT/.fim-minari-*``), which minari does not list and which can be deleted.

    Raises:
        ValueError: Bad arguments, no units, or datasets of the namespace that exist without ``overwrite``.
        OSError: When the root cannot be written.
    """
    import minari  # noqa: F401 - fails early when minari is missing

    ids = dataset_ids(name)
    fractions = check_fractions(fractions)
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer):
        raise ValueError(f"seed must be an integer, got {seed!r}")
    kwargs = check_env_kwargs(env_kwargs)
    units = list(units)
    if not units:
        raise ValueError("no units to export (no input files, or zero highway episodes)")
    root_dir = _root(root)
    existing = [ids[s] for s in SPLITS if (root_dir / ids[s]).exists()]
    if existing and not overwrite:
        raise ValueError(f"datasets {existing} exist in {root_dir}; delete them or overwrite them (--overwrite)")
    if (root_dir / name / "data").exists():
        raise ValueError(f"{root_dir / name} is a Minari dataset, not a namespace: choose another name")

    split_of = assign_splits(len(units), fractions=fractions, seed=int(seed))
    summary = MinariExport(root=str(root_dir), name=name)
    summary.units = {s: int((split_of == k).sum()) for k, s in enumerate(SPLITS)}
    staging = Path(tempfile.mkdtemp(prefix=".fim-minari-", dir=root_dir))
    try:
        records = _stage_scenes(units, split_of, staging / "scenes", summary, progress)
        written = []
        for split in SPLITS:
            if records[split]:
                settings = {"source": source, "split": split, "fractions": list(fractions), "seed": int(seed)}
                if _write_split(ids[split], records[split], staging, root_dir, kwargs, settings, summary):
                    written.append(split)
        if not written:
            return summary  # nothing to show: the namespace's datasets, if any, stay as they were
        _publish(ids, written, staging, root_dir, name, overwrite, kwargs, fractions, int(seed), source, summary)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return summary


@dataclass(frozen=True)
class _SceneRecord:
    file: str  # file name inside the split's scenes folder
    unit: str
    scenario_id: str
    track_ids: tuple[str, ...]


def _root(root: str | PathLike | None) -> Path:
    if root is None:
        from minari.storage.datasets_root_dir import get_dataset_path

        return Path(get_dataset_path()).resolve()
    path = Path(root).expanduser().resolve()
    if path.exists() and not path.is_dir():
        raise ValueError(f"root {path} is not a folder")
    path.mkdir(parents=True, exist_ok=True)
    return path


@contextmanager
def _minari_root(path: Path) -> Iterator[None]:
    """Point minari at ``path`` (``$MINARI_DATASETS_PATH``, which it reads on every call) for the block."""
    old = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = str(path)
    try:
        yield
    finally:
        if old is None:
            os.environ.pop("MINARI_DATASETS_PATH", None)
        else:
            os.environ["MINARI_DATASETS_PATH"] = old


def _bar(total: int, progress: bool, desc: str) -> Any:
    from tqdm import tqdm

    return tqdm(total=total, disable=not progress, desc=desc, unit="unit", leave=False)


def _stage_scenes(
    units: Sequence[SceneUnit], split_of: np.ndarray, folder: Path, summary: MinariExport, progress: bool
) -> dict[str, list[_SceneRecord]]:
    """Save the scenes of every unit into ``folder/<split>/NNNNNN.npz``; returns their records per split."""
    skipped: Counter[str] = Counter()
    lost: Counter[str] = Counter()  # targets
    records: dict[str, list[_SceneRecord]] = {s: [] for s in SPLITS}
    for split in SPLITS:
        (folder / split).mkdir(parents=True)
    with _bar(len(units), progress, "scenes") as bar:
        for unit, k in zip(units, split_of.tolist(), strict=True):
            bar.update()
            split = SPLITS[k]
            try:
                pairs = [(scene, [int(t) for t in targets]) for scene, targets in unit.load()]
            except FiMDataError as error:
                skipped[f"scene: {error.field}"] += 1
                continue
            except Exception as error:  # noqa: BLE001 - a batch job counts what it cannot read, never aborts
                skipped[f"scene: {type(error).__name__}"] += 1
                continue
            for scene, targets in pairs:
                present = [t for t in targets if 0 <= t < scene.num_agents and scene.valid[t, scene.current_index]]
                if len(present) < len(targets):
                    lost["target: not observed at the current step"] += len(targets) - len(present)
                if not present:
                    skipped["scene without observed targets"] += 1
                    continue
                if not scene.valid[scene.focal_index, scene.current_index]:
                    scene = scene.with_focal(present[0])  # a reset without a target takes the focal agent
                file = f"{len(records[split]):0{_DIGITS}d}.npz"
                try:
                    save_scene_npz(scene, folder / split / file)
                except Exception as error:  # noqa: BLE001 - counted like an unreadable scene
                    skipped[f"scene not saved: {type(error).__name__}"] += 1
                    continue
                tracks = tuple(str(scene.track_ids[t]) for t in present)
                records[split].append(_SceneRecord(file, unit.name, str(scene.scenario_id), tracks))
    summary.skipped_units = dict(sorted(skipped.items()))
    summary.skipped_targets = dict(sorted(lost.items()))
    return records


def _write_split(
    dataset_id: str,
    records: list[_SceneRecord],
    staging: Path,
    root_dir: Path,
    kwargs: dict[str, Any],
    settings: dict[str, Any],
    summary: MinariExport,
) -> bool:
    """Record the episodes of one split and write its dataset into ``staging``; False when it has none."""
    import gymnasium as gym
    import minari
    from minari.data_collector import EpisodeBuffer

    import fim_env  # noqa: F401 - registers FiM-Grid-v0
    from fim_env.envs.grid_env import FiMGridEnv

    split = settings["split"]
    scenes = staging / "scenes" / split
    env = FiMGridEnv(dataset=str(scenes), **kwargs)
    names = [Path(env.dataset.describe(k)).name for k in range(len(env.dataset))]
    if names != [r.file for r in records]:
        raise RuntimeError(f"{scenes}: the env's scenes {names[:3]}... are not the files written")
    spec = replace(gym.spec("FiM-Grid-v0"), kwargs={**kwargs, "dataset": str(root_dir / dataset_id / "scenes")})
    env.spec = spec  # the spec the dataset records: the scenes' final place
    skipped: Counter[str] = Counter(summary.skipped_targets)
    dataset = None
    buffers: list[Any] = []
    metas: list[dict[str, Any]] = []
    count = 0

    def flush() -> None:
        nonlocal dataset
        if not buffers:
            return
        with _minari_root(staging):
            if dataset is None:
                with warnings.catch_warnings():
                    warnings.filterwarnings("ignore", message=r"`(code_permalink|author_email)` is set to None")
                    dataset = minari.create_dataset_from_buffers(
                        dataset_id,
                        buffers,
                        env=env,
                        eval_env=spec,
                        algorithm_name="ground-truth future rasterised to grid cells (fim_env.grid.demo_path)",
                        author="fim-toolkit",
                        description=(
                            f"FiM demonstrations ({split} split): each episode is one target's demonstration path "
                            "in its scene, stepped in FiM-Grid-v0; reset with the episode's seed and options."
                        ),
                        jpeg_encoding=False,
                    )
            else:
                dataset.update_dataset_from_buffer(buffers)
            first = count - len(buffers)
            dataset.storage.update_episode_metadata(metas, range(first, count))
        buffers.clear()
        metas.clear()

    for index, record in enumerate(records):
        for track in record.track_ids:
            options = {"scene_index": index, "target": track}
            try:
                episode = record_demo(env, seed=count, options=options)
            except NoDemonstrationError as error:
                skipped[error.reason] += 1
                continue
            except FiMDataError as error:
                skipped[f"target: {error.field}"] += 1
                continue
            buffers.append(
                EpisodeBuffer(
                    id=count,
                    seed=count,
                    options=options,
                    observations=episode.observations,
                    actions=episode.actions,
                    rewards=episode.rewards,
                    terminations=episode.terminations,
                    truncations=episode.truncations,
                    infos={"cell": episode.cells, "invalid_move": episode.invalid_moves},
                )
            )
            metas.append({"scenario_id": record.scenario_id, "track_id": track, "unit": record.unit})
            count += 1
            if len(buffers) >= _CHUNK:
                flush()
    flush()
    env.close()
    summary.skipped_targets = dict(sorted(skipped.items()))
    if dataset is None:
        return False
    with _minari_root(staging):
        dataset.storage.update_metadata({"fim": {**settings, "scenes": len(records), "env_kwargs": kwargs}})
    target = staging / dataset_id
    os.replace(scenes, target / "scenes")
    index = [
        {"file": r.file, "unit": r.unit, "scenario_id": r.scenario_id, "targets": list(r.track_ids)} for r in records
    ]
    (target / "scenes.json").write_text(json.dumps(index, indent=1), encoding="utf-8")
    summary.datasets[split] = dataset_id
    summary.episodes[split] = count
    summary.scenes[split] = len(records)
    return True


def _publish(
    ids: dict[str, str],
    written: list[str],
    staging: Path,
    root_dir: Path,
    name: str,
    overwrite: bool,
    kwargs: dict[str, Any],
    fractions: Sequence[float],
    seed: int,
    source: str,
    summary: MinariExport,
) -> None:
    """Rename the written splits into the root (each complete or absent) and record the namespace's metadata.

    With ``overwrite``, the namespace's old splits go, also those this export left empty (so no stale split stays).
    """
    from minari.namespace import create_namespace, list_local_namespaces, update_namespace_metadata

    trash = staging / "old"
    for split in SPLITS:
        final = root_dir / ids[split]
        if overwrite and final.exists():
            trash.mkdir(exist_ok=True)
            os.replace(final, trash / split)
        if split in written:
            final.parent.mkdir(parents=True, exist_ok=True)
            os.replace(staging / ids[split], final)
    meta = {
        "description": f"FiM demonstrations from {source or 'scenes'}: train / val / test splits by unit",
        "source": source,
        "fractions": list(fractions),
        "seed": seed,
        "env_kwargs": kwargs,
        "datasets": summary.datasets,
        "episodes": summary.episodes,
        "scenes": summary.scenes,
        "units": summary.units,
        "skipped_units": summary.skipped_units,
        "skipped_targets": summary.skipped_targets,
    }
    description = meta.pop("description")
    with _minari_root(root_dir):
        if name in list_local_namespaces():
            update_namespace_metadata(name, description=description, **meta)
        else:
            create_namespace(name, description=description, **meta)
