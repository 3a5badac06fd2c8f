"""Build a dataset once into shards of target-centric samples.

Layout of ``out/``::

    index.json                 what was built: options, sample config, shards, totals, skip summary
    shards/shard_00000.npz     stacked :class:`TargetSample` arrays of the shard's samples
    shards/shard_00000.json    the shard's completion record (samples, units, skips)

Units (files or simulator episodes) are planned up front and cut into shards of ``units_per_shard``. A
worker builds a whole shard, writes the arrays to a temporary file and renames it, then writes the record
the same way: a shard counts as done only once its record exists, so a run killed at any point resumes by
rebuilding exactly the shards without a record. Bad scenes are skipped and counted by reason.
"""

from __future__ import annotations

import json
import os
import time
from collections import Counter
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass, field
from multiprocessing import get_context
from pathlib import Path

import numpy as np
from tqdm import tqdm

from fim_env.errors import FiMDataError
from fim_env.grid import GridSpec
from fim_env.sample import SampleConfig, TargetSample, build_sample
from fim_predictor.data.sources import SourceOptions, plan_units, unit_scenes

FORMAT_VERSION = 1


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


def config_to_dict(config: SampleConfig) -> dict:
    """A JSON-able dict of a sample config."""
    return asdict(config)


def config_from_dict(data: dict) -> SampleConfig:
    """Inverse of :func:`config_to_dict`."""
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
        ValueError: If ``out`` holds a build with other options or config, or there are no units.
    """
    start = time.perf_counter()
    out_dir = Path(out)
    shard_dir = out_dir / "shards"
    shard_dir.mkdir(parents=True, exist_ok=True)
    for stale in shard_dir.glob(".*.tmp"):  # left by a killed run
        stale.unlink()
    units = plan_units(options)[:limit]
    if not units:
        raise ValueError(f"no input units found for source {options.source!r} in {list(options.inputs)}")
    header = {
        "format_version": FORMAT_VERSION,
        "options": options.as_dict(),
        "sample_config": config_to_dict(config),
        "units_per_shard": units_per_shard,
        "units": len(units),
    }
    _check_resume(out_dir / "index.json", header)
    plans = [units[i : i + units_per_shard] for i in range(0, len(units), units_per_shard)]
    names = [f"shard_{k:05d}" for k in range(len(plans))]
    records: dict[str, ShardRecord] = {}
    for name in names:
        record = _read_record(shard_dir / f"{name}.json")
        if record is not None:
            records[name] = record
    todo = [(name, plan) for name, plan in zip(names, plans, strict=True) if name not in records]
    resumed = len(records)
    _write_index(out_dir, header, names, records, complete=False)

    bar = tqdm(total=len(plans), initial=resumed, desc=f"build {options.source}", unit="shard", disable=not progress)
    if workers <= 1:
        for name, plan in todo:
            records[name] = build_shard(options, config, shard_dir, name, plan)
            _write_index(out_dir, header, names, records, complete=False)
            bar.update()
    else:
        with ProcessPoolExecutor(max_workers=workers, mp_context=get_context("spawn")) as pool:
            futures = [pool.submit(build_shard, options, config, shard_dir, name, plan) for name, plan in todo]
            for future in as_completed(futures):
                record = future.result()
                records[record.name] = record
                _write_index(out_dir, header, names, records, complete=False)
                bar.update()
    bar.close()
    index = _write_index(out_dir, header, names, records, complete=True)
    return BuildSummary(
        out=str(out_dir),
        shards=len(names),
        samples=index["samples"],
        units=len(units),
        built_now=len(todo),
        resumed=resumed,
        skipped=index["skipped"],
        seconds=time.perf_counter() - start,
    )


def build_shard(
    options: SourceOptions, config: SampleConfig, shard_dir: Path, name: str, units: list[dict]
) -> ShardRecord:
    """Build one shard and write it atomically; bad units and samples are skipped and counted."""
    samples: list[TargetSample] = []
    skipped: Counter[str] = Counter()
    examples: list[str] = []

    def skip(reason: str, error: Exception) -> None:
        skipped[reason] += 1
        if len(examples) < 10:
            examples.append(str(error))

    for unit in units:
        try:
            for scene, targets in unit_scenes(options, unit):
                for target in targets:
                    try:
                        samples.append(build_sample(scene, int(target), config))
                    except FiMDataError as error:
                        skip(f"sample: {error.field}", error)
        except FiMDataError as error:
            skip(f"scene: {error.field}", error)
        except Exception as error:  # noqa: BLE001 - a batch job counts what it cannot read, never aborts
            skip(f"scene: {type(error).__name__}", error)
    if samples:
        _atomic_savez(shard_dir / f"{name}.npz", stack_samples(samples))
    record = ShardRecord(name=name, samples=len(samples), units=len(units), skipped=dict(skipped), examples=examples)
    _atomic_write_text(shard_dir / f"{name}.json", json.dumps(asdict(record), indent=1))
    return record


def stack_samples(samples: list[TargetSample]) -> dict[str, np.ndarray]:
    """Stack samples field by field: ``{field: [S, ...]}``."""
    return {name: np.stack([getattr(s, name) for s in samples]) for name in TargetSample.field_names()}


def _check_resume(index_path: Path, header: dict) -> None:
    if not index_path.exists():
        return
    try:
        stored = json.loads(index_path.read_text())
    except json.JSONDecodeError as error:
        raise ValueError(f"{index_path}: unreadable index ({error}); remove the folder to rebuild") from error
    for key, value in header.items():
        if json.loads(json.dumps(value)) != stored.get(key):
            raise ValueError(
                f"{index_path}: field {key!r} differs from this build's; use another --out or remove the folder"
            )


def _read_record(path: Path) -> ShardRecord | None:
    if not path.exists():
        return None
    try:
        return ShardRecord(**json.loads(path.read_text()))
    except (json.JSONDecodeError, TypeError):
        return None  # a damaged record means the shard is rebuilt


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
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def _atomic_savez(path: Path, arrays: dict[str, np.ndarray]) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with open(tmp, "wb") as handle:
        np.savez(handle, **arrays)
        handle.flush()
        os.fsync(handle.fileno())
    os.replace(tmp, path)
