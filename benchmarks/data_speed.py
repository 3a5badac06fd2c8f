"""Data speed: highway-env scenes per second, shard building, and shard reading through ShardDataset + DataLoader.

1. highway-env scene generation: runs ``benchmarks/highway_scenes_speed.py`` (scenes/s per env, process start
   included) and keeps its table.
2. Shard building: ``fim_predictor.data.builder.build_dataset`` on highway-env episodes (seed fixed) with the
   shipped model's sample settings; samples/s of the build.
3. Shard reading: ``ShardDataset`` indexed directly, and through a ``DataLoader`` (batch 32, ``collate_samples``)
   with 0 and 2 workers: samples/s of one cold shuffled pass (every shard read from disk, worker start-up
   included) and of a steady stream (samples drawn with replacement, fixed seed, from the cached shards).

Usage::

    .venv/bin/python benchmarks/data_speed.py --out /tmp/data_speed.md     # ~2 min on 2 cores
    .venv/bin/python benchmarks/data_speed.py --quick
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import torch
from torch.utils.data import DataLoader

from benchmarks._common import BENCHMARKS, ROOT, command_line, describe_machine, load_average, machine_info
from fim_predictor.data.builder import build_dataset
from fim_predictor.data.dataset import ShardDataset, collate_samples
from fim_predictor.data.presets import preset
from fim_predictor.data.sources import SourceOptions


def scene_generation(scenes: int, workers: int, seed: int = 0) -> dict[str, Any]:
    """Run ``highway_scenes_speed.py`` and return its command and output table."""
    cmd = [
        sys.executable,
        str(BENCHMARKS / "highway_scenes_speed.py"),
        "--scenes",
        str(scenes),
        "--workers",
        str(workers),
        "--seed",
        str(seed),
    ]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, check=False, timeout=1200)
    rows = []
    for line in proc.stdout.splitlines():
        parts = line.split()
        if parts and parts[0].endswith("-v0") and len(parts) >= 4:
            rows.append(
                {"env": parts[0], "scenes": int(parts[1]), "seconds": float(parts[2]), "scenes_s": float(parts[3])}
            )
    return {
        "command": " ".join(["python", *cmd[1:]]).replace(str(ROOT) + "/", ""),
        "output": proc.stdout.strip(),
        "rows": rows,
        "wall_s": time.perf_counter() - t0,
        "returncode": proc.returncode,
    }


def shard_build(out: Path, episodes: int, workers: int, seed: int = 0) -> dict[str, Any]:
    """Build highway-env shards with the shipped model's sample settings; samples/s of the build."""
    from fim_predictor.inference import load_predictor

    model, _ = load_predictor("default")
    base = dataclasses.replace(preset("highway"), max_agents=16, max_lanes=48)  # as configs/highway.yaml
    config = model.config.sample_config(base)
    options = SourceOptions(source="highway", episodes=episodes, seed=seed, episode_seconds=8.0)
    summary = build_dataset(options, config, out, units_per_shard=4, workers=workers, progress=False)
    return {
        "samples": summary.samples,
        "shards": summary.shards,
        "units": summary.units,
        "seconds": summary.seconds,
        "samples_s": summary.samples / summary.seconds,
        "bytes": sum(p.stat().st_size for p in (out / "shards").glob("*.npz")),
    }


def shard_reading(
    root: Path, *, workers: tuple[int, ...], batch_size: int = 32, draws: int = 2048
) -> list[dict[str, Any]]:
    """Samples/s of direct indexing and of DataLoaders: one cold epoch, then ``draws`` samples with shards cached.

    The cold epoch reads every shard from disk once (one shuffled pass); the steady-state figure draws ``draws``
    samples with replacement (fixed seed) from the cached shards, so a small dataset still gives a long stream.
    """
    from torch.utils.data import RandomSampler

    rows = []
    dataset = ShardDataset(root, cache_shards=64)
    n = len(dataset)
    t0 = time.perf_counter()
    for i in range(n):
        dataset[i]
    cold = n / (time.perf_counter() - t0)
    idx = torch.randint(n, (draws,), generator=torch.Generator().manual_seed(0)).tolist()
    t0 = time.perf_counter()
    for i in idx:
        dataset[i]
    rows.append(
        {"how": "ShardDataset[i]", "workers": 0, "first_s": cold, "later_s": draws / (time.perf_counter() - t0)}
    )
    for w in workers:
        kwargs: dict[str, Any] = dict(batch_size=batch_size, num_workers=w, collate_fn=collate_samples)
        cold_loader = DataLoader(
            ShardDataset(root, cache_shards=64), shuffle=True, generator=torch.Generator().manual_seed(0), **kwargs
        )
        t0 = time.perf_counter()
        count = sum(len(batch) for batch in cold_loader)
        first = count / (time.perf_counter() - t0)  # worker start-up included
        ds = ShardDataset(root, cache_shards=64)
        sampler = RandomSampler(ds, replacement=True, num_samples=draws, generator=torch.Generator().manual_seed(0))
        loader = DataLoader(ds, sampler=sampler, **kwargs)
        it = iter(loader)
        count = len(next(it))  # workers started and their first shards loaded before the clock starts
        t0 = time.perf_counter()
        count = sum(len(batch) for batch in it)
        later = count / (time.perf_counter() - t0)
        rows.append(
            {
                "how": f"DataLoader(batch {batch_size}, collate_samples)",
                "workers": w,
                "first_s": first,
                "later_s": later,
            }
        )
    return rows


def to_markdown(results: dict[str, Any]) -> str:
    """The figures as markdown."""
    m = results["machine"]
    gen, build, read = results["generation"], results["build"], results["reading"]
    lines = [
        "### Data speed (benchmarks/data_speed.py)",
        "",
        f"{m['date']}, {describe_machine(m)}. Command: `{results['command']}`.",
        "",
        f"highway-env scene generation (`{gen['command']}`; process start included):",
        "",
        "| env | scenes | s | scenes/s |",
        "| --- | ---: | ---: | ---: |",
    ]
    for r in gen["rows"]:
        lines.append(f"| {r['env']} | {r['scenes']} | {r['seconds']:.1f} | {r['scenes_s']:.1f} |")
    lines += [
        "",
        f"Shard build (highway-env, {build['units']} episodes of 8 s, the shipped model's sample settings, "
        f"{results['options']['build_workers']} worker(s)): {build['samples']} samples in {build['shards']} shards "
        f"({build['bytes'] / 2**20:.1f} MB) in {build['seconds']:.1f} s = {build['samples_s']:.1f} samples/s "
        "(scene generation included).",
        "",
        f"Shard reading ({build['samples']} samples; cold = one shuffled pass reading every shard from disk, worker "
        f"start-up included; steady = {results['options']['draws']} samples drawn with replacement from the cached "
        "shards, after the first batch):",
        "",
        "| how | workers | samples/s, cold pass | samples/s, steady |",
        "| --- | ---: | ---: | ---: |",
    ]
    for r in read:
        lines.append(f"| {r['how']} | {r['workers']} | {r['first_s']:.0f} | {r['later_s']:.0f} |")
    return "\n".join(lines) + "\n"


def main() -> None:
    """The command line (see the module docstring)."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer scenes and episodes")
    ap.add_argument("--scenes", type=int, default=None, help="scenes per env for the generation speed")
    ap.add_argument("--gen-workers", type=int, default=2)
    ap.add_argument("--episodes", type=int, default=None, help="highway-env episodes per env for the shard build")
    ap.add_argument("--build-workers", type=int, default=1)
    ap.add_argument("--draws", type=int, default=2048, help="samples drawn for the steady-state reading rate")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", type=Path, default=None, help="markdown file (raw figures in the .json next to it)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    scenes = args.scenes or (20 if args.quick else 100)
    episodes = args.episodes or (2 if args.quick else 6)
    results: dict[str, Any] = {
        "machine": machine_info(),
        "options": {"scenes": scenes, "episodes": episodes, "build_workers": args.build_workers, "draws": args.draws},
        "command": command_line(__file__),
    }
    results["generation"] = scene_generation(scenes, args.gen_workers)
    with tempfile.TemporaryDirectory(prefix="fim_data_speed_") as tmp:
        results["build"] = shard_build(Path(tmp) / "highway", episodes, args.build_workers)
        results["reading"] = shard_reading(Path(tmp) / "highway", workers=(0, 2), draws=args.draws)
    results["machine"]["load_average_end"] = load_average()
    text = to_markdown(results)
    print(text)
    if args.out is not None:
        args.out.write_text(text)
        args.out.with_suffix(".json").write_text(json.dumps(results, indent=1, default=str) + "\n")


if __name__ == "__main__":
    main()
