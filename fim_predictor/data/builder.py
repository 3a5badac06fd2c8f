"""Build a dataset once into shards of target-centric samples.

Layout of ``out/``::

    index.json                 what was built: options, sample config, shards, totals, skip summary
    shards/shard_00000.npz     stacked :class:`TargetSample` arrays of the shard's samples
    shards/shard_00000.json    the shard's completion record (samples, units, skips)

Units (files or simulator episodes) are planned up front and cut into shards of ``units_per_shard``. A
worker builds a whole shard, writes the arrays to a temporary file and renames it, then writes the record
the same way: a shard counts as done only once its record exists, so a run killed at any point resumes by
rebuilding exactly the shards without a record. Bad scenes are skipped and counted by reason, and so are
samples that are not finite or hold values no real scene has (:func:`sample_problem`): a finite but absurd
input (a position of 1e300) must not turn into a sample of ``inf``.

Worker processes end with the building process: each watches its parent and exits once it is gone (e.g. after
a ``kill -9``), so no orphan goes on writing shards into a folder that a later run resumes.
"""

from __future__ import annotations

import json
import os
import threading
import time
from collections import Counter
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from dataclasses import asdict, dataclass, field
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from fim_env.errors import FiMDataError
from fim_env.grid import GridSpec
from fim_env.sample import SampleConfig, TargetSample, build_sample
from fim_predictor.data.sources import SourceOptions, plan_units, unit_scenes
from fim_predictor.submissions._io import atomic_write, write_error

FORMAT_VERSION = 1

MAX_ABS_VALUE = 1e5
"""Largest magnitude a sample's float (metres from the target, m/s, radians) may have. No sensor or simulator
sees 100 km from its agent, so a larger value comes from a corrupt input and would swamp any model."""

_WATCH_SECONDS = 0.2  # how often a worker checks that the building process is still alive


@dataclass
class ShardRecord:
    """What one shard holds."""

    name: str
    samples: int
    units: int
    skipped: dict[str, int] = field(default_factory=dict)
    examples: list[str] = field(default_factory=list)


@dataclass
class BuildSummary:
    """The outcome of a build (also stored in ``index.json``)."""

    out: str
    shards: int
    samples: int
    units: int
    built_now: int
    resumed: int
    skipped: dict[str, int]
    seconds: float


def sample_config_to_dict(config: SampleConfig) -> dict[str, Any]:
    """A JSON-able dict of a sample config (stored as ``sample_config`` in ``index.json``)."""
    return asdict(config)


def sample_config_from_dict(data: dict[str, Any]) -> SampleConfig:
    """Inverse of :func:`sample_config_to_dict` (a model config is read by ``checkpoint.model_config_from_dict``)."""
    values = dict(data)
    grid = values.pop("grid")
    if grid is not None:
        grid = GridSpec(**{**grid, "agent_cell": tuple(grid["agent_cell"])})
    return SampleConfig(grid=grid, **values)


def build_dataset(
    options: SourceOptions,
    config: SampleConfig,
    out: str | os.PathLike[str],
    *,
    units_per_shard: int = 16,
    workers: int = 1,
    limit: int | None = None,
    progress: bool = True,
) -> BuildSummary:
    """Build (or resume building) a sharded dataset.

    Args:
        options: Which source and inputs.
        config: Sample sizes; must equal the stored one when resuming.
        out: Output folder.
        units_per_shard: Units per shard.
        workers: Worker processes (1 builds in this process).
        limit: Use only the first ``limit`` units.
        progress: Show a progress bar.

    Returns:
        The summary, also written to ``out/index.json``.

    Raises:
        ValueError: If ``out`` is a file or holds a build with other options or config, a count is not a positive
            integer, or there are no units.
        OSError: If ``out`` cannot be written (disk full, read-only); the message names the file.
        RuntimeError: If a worker process died (e.g. killed); rerunning resumes the build.
    """
    return build_datasets(
        options, [(config, out)], units_per_shard=units_per_shard, workers=workers, limit=limit, progress=progress
    )[0]


def build_datasets(
    options: SourceOptions,
    targets: Sequence[tuple[SampleConfig, str | os.PathLike[str]]],
    *,
    units_per_shard: int = 16,
    workers: int = 1,
    limit: int | None = None,
    progress: bool = True,
) -> list[BuildSummary]:
    """Build (or resume) several datasets of the same units in one pass, one per ``(config, out)``.

    Each scene is read or simulated once and cut into samples for every config, so datasets that differ only in
    their sample settings (GRT-S / M / L demonstrations of one corpus) cost one simulation instead of several.
    Each ``out`` ends up as :func:`build_dataset` with its config alone would leave it; a shard is built again
    (for every output) when any output lacks it.

    Raises:
        ValueError: As :func:`build_dataset`, for any output; also for no targets or one folder named twice.
        OSError: As :func:`build_dataset`.
        RuntimeError: As :func:`build_dataset`.
    """
    start = time.perf_counter()
    for name, value in (("units_per_shard", units_per_shard), ("workers", workers), ("limit", limit)):
        if value is not None and (isinstance(value, bool) or not isinstance(value, int) or value < 1):
            raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
    if not targets:
        raise ValueError("no (config, out) pairs to build")
    out_dirs = [Path(out) for _, out in targets]
    if len({d.resolve() for d in out_dirs}) < len(out_dirs):
        raise ValueError(f"an output folder is named twice: {[str(d) for d in out_dirs]}")
    for out_dir in out_dirs:
        if out_dir.exists() and not out_dir.is_dir():
            raise ValueError(f"output folder {out_dir} is a file; expected a folder (new or holding a build)")
    shard_dirs = [out_dir / "shards" for out_dir in out_dirs]
    for out_dir, shard_dir in zip(out_dirs, shard_dirs, strict=True):
        try:
            shard_dir.mkdir(parents=True, exist_ok=True)
            for stale in [*shard_dir.glob(".*.tmp"), *out_dir.glob(".*.tmp")]:  # left by a killed run
                stale.unlink()
        except OSError as error:
            raise write_error(shard_dir, error) from error
    units = plan_units(options)[:limit]
    if not units:
        raise ValueError(f"no input units found for source {options.source!r} in {list(options.inputs)}")
    headers = [
        {
            "format_version": FORMAT_VERSION,
            "options": options.as_dict(),
            "sample_config": sample_config_to_dict(config),
            "units_per_shard": units_per_shard,
            "units": len(units),
        }
        for config, _ in targets
    ]
    for out_dir, header in zip(out_dirs, headers, strict=True):
        _check_resume(out_dir / "index.json", header)
    plans = [units[i : i + units_per_shard] for i in range(0, len(units), units_per_shard)]
    names = [f"shard_{k:05d}" for k in range(len(plans))]
    records: list[dict[str, ShardRecord]] = [{} for _ in targets]
    for kept, shard_dir in zip(records, shard_dirs, strict=True):
        for name in names:
            record = _read_record(shard_dir / f"{name}.json")
            if record is not None:
                kept[name] = record
    todo = [(name, plan) for name, plan in zip(names, plans, strict=True) if any(name not in r for r in records)]
    resumed = len(names) - len(todo)
    configs = [config for config, _ in targets]

    def write_indexes(complete: bool) -> list[dict]:
        return [
            _write_index(out_dir, header, names, kept, complete=complete)
            for out_dir, header, kept in zip(out_dirs, headers, records, strict=True)
        ]

    def done(shard: list[ShardRecord]) -> None:
        for kept, record in zip(records, shard, strict=True):
            kept[record.name] = record
        write_indexes(False)
        bar.update()

    if todo:  # a finished build passed over again stays readable: training may be reading it meanwhile
        write_indexes(False)
    bar = tqdm(total=len(plans), initial=resumed, desc=f"build {options.source}", unit="shard", disable=not progress)
    if workers <= 1:
        for name, plan in todo:
            done(build_shard(options, configs, shard_dirs, name, plan))
    else:
        context = get_context("spawn")
        with ProcessPoolExecutor(workers, context, initializer=_end_with_parent, initargs=(os.getpid(),)) as pool:
            futures = [pool.submit(build_shard, options, configs, shard_dirs, name, plan) for name, plan in todo]
            try:
                for future in as_completed(futures):
                    done(future.result())
            except BrokenProcessPool as error:
                raise RuntimeError(
                    f"a builder worker process died ({error}); rerun the same command to resume the build"
                ) from error
            finally:  # after an error, the queued shards are not built (the pool would wait for all of them)
                for future in futures:
                    future.cancel()
    bar.close()
    seconds = time.perf_counter() - start
    return [
        BuildSummary(
            out=str(out_dir),
            shards=len(names),
            samples=index["samples"],
            units=len(units),
            built_now=len(todo),
            resumed=resumed,
            skipped=index["skipped"],
            seconds=seconds,
        )
        for out_dir, index in zip(out_dirs, write_indexes(True), strict=True)
    ]


def _end_with_parent(parent: int) -> None:
    """Worker initializer: end this process as soon as the building process ``parent`` is gone.

    A pool worker notices a dead parent only when it asks for its next task, so a killed builder's workers would
    go on building and writing shards for nobody. An orphan is re-parented, which changes ``os.getppid()`` (POSIX;
    where it does not, the worker behaves as without the watchdog).
    """

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(_WATCH_SECONDS)
        os._exit(1)  # a half-written temporary file is removed by the next run

    threading.Thread(target=watch, name="fim-builder-parent-watch", daemon=True).start()


def sample_problem(sample: TargetSample) -> str | None:
    """Why a sample must not be used, or None for a usable one.

    Every float array must be finite, and all but ``origin`` (global coordinates, which may be large) within
    :data:`MAX_ABS_VALUE`.

    Returns:
        ``"non-finite <field>"``, ``"<field> beyond <MAX_ABS_VALUE>"`` or None.
    """
    for name in TargetSample.field_names():
        value = np.asarray(getattr(sample, name))
        if value.dtype.kind != "f" or value.size == 0:
            continue
        if not np.isfinite(value).all():
            return f"non-finite {name}"
        if name != "origin" and float(np.abs(value).max()) > MAX_ABS_VALUE:
            return f"{name} beyond {MAX_ABS_VALUE:g}"
    return None


def build_shard(
    options: SourceOptions,
    configs: Sequence[SampleConfig],
    shard_dirs: Sequence[Path],
    name: str,
    units: list[dict],
) -> list[ShardRecord]:
    """Build one shard for every config (each scene read once) and write each atomically into its folder.

    Bad units and samples are skipped and counted, per config.

    Raises:
        OSError: If a shard cannot be written; the message names the file.
    """
    samples: list[list[TargetSample]] = [[] for _ in configs]
    skipped: list[Counter[str]] = [Counter() for _ in configs]
    examples: list[list[str]] = [[] for _ in configs]

    def skip(k: int, reason: str, error: Exception | str) -> None:
        skipped[k][reason] += 1
        if len(examples[k]) < 10:
            examples[k].append(str(error))

    for unit in units:
        try:
            for scene, targets in unit_scenes(options, unit):
                for target in targets:
                    for k, config in enumerate(configs):
                        try:
                            # absurd inputs overflow here; sample_problem names them, numpy's warning is only noise
                            with np.errstate(over="ignore", invalid="ignore"):
                                sample = build_sample(scene, int(target), config)
                        except FiMDataError as error:
                            skip(k, f"sample: {error.field}", error)
                            continue
                        problem = sample_problem(sample)
                        if problem is not None:
                            where = scene.source_file or f"scene {scene.scenario_id}"
                            skip(k, f"sample: {problem}", f"{where}: track {sample.track_id}: {problem}")
                            continue
                        samples[k].append(sample)
        except FiMDataError as error:
            for k in range(len(configs)):
                skip(k, f"scene: {error.field}", error)
        except Exception as error:  # noqa: BLE001 - a batch job counts what it cannot read, never aborts
            for k in range(len(configs)):
                skip(k, f"scene: {type(error).__name__}", error)
    records = []
    for k, shard_dir in enumerate(shard_dirs):
        if samples[k]:
            arrays = stack_samples(samples[k])
            atomic_write(shard_dir / f"{name}.npz", lambda tmp, arrays=arrays: _savez(tmp, arrays))
        record = ShardRecord(
            name=name, samples=len(samples[k]), units=len(units), skipped=dict(skipped[k]), examples=examples[k]
        )
        _atomic_write_text(shard_dir / f"{name}.json", json.dumps(asdict(record), indent=1))
        records.append(record)
    return records


def stack_samples(samples: list[TargetSample]) -> dict[str, np.ndarray]:
    """Stack samples field by field: ``{field: [S, ...]}``."""
    return {name: np.stack([getattr(s, name) for s in samples]) for name in TargetSample.field_names()}


def _check_resume(index_path: Path, header: dict) -> None:
    if not index_path.exists():
        return
    try:
        stored = json.loads(index_path.read_text(encoding="utf-8"))
    except (OSError, ValueError, RecursionError) as error:  # ValueError: bad JSON or UTF-8
        raise ValueError(f"{index_path}: unreadable index ({error}); remove the folder to rebuild") from error
    if not isinstance(stored, dict):
        raise ValueError(f"{index_path}: unreadable index (not a JSON object); remove the folder to rebuild")
    for key, value in header.items():
        if json.loads(json.dumps(value)) != stored.get(key):
            raise ValueError(
                f"{index_path}: field {key!r} differs from this build's; use another --out or remove the folder"
            )


def _read_record(path: Path) -> ShardRecord | None:
    if not path.exists():
        return None
    try:
        record = ShardRecord(**json.loads(path.read_text(encoding="utf-8")))
    except (OSError, ValueError, TypeError, RecursionError):
        return None  # a damaged record means the shard is rebuilt
    counts = (record.samples, record.units, *record.skipped.values()) if isinstance(record.skipped, dict) else (-1,)
    whole = all(isinstance(c, int) and not isinstance(c, bool) and c >= 0 for c in counts)
    return record if whole and record.name == path.stem else None


def _write_index(
    out_dir: Path, header: dict, names: list[str], records: dict[str, ShardRecord], *, complete: bool
) -> dict:
    skipped: Counter[str] = Counter()
    for record in records.values():
        skipped.update(record.skipped)
    done = [records[n] for n in names if n in records]
    index = {
        **header,
        "complete": complete and len(done) == len(names),
        "shards": [{"name": r.name, "samples": r.samples} for r in done if r.samples > 0],
        "shards_done": len(done),
        "shards_planned": len(names),
        "samples": sum(r.samples for r in done),
        "skipped": dict(sorted(skipped.items())),
    }
    _atomic_write_text(out_dir / "index.json", json.dumps(index, indent=1))
    return index


def _atomic_write_text(path: Path, text: str) -> None:
    atomic_write(path, lambda tmp: tmp.write_text(text))


def _savez(path: Path, arrays: dict[str, np.ndarray]) -> None:
    with open(path, "wb") as handle:  # a handle: given a path, np.savez would append ".npz" to the temporary name
        np.savez(handle, **arrays)
