"""Training throughput of the quickstart configuration against an earlier commit's (issue 13), side by side.

Two worker processes each build the FiM model of ``configs/highway.yaml`` *with their own code*: ``now`` from this
checkout, ``before`` from ``--before`` (a git revision, default :data:`BEFORE_COMMIT`, the main branch before the
forecasting fix), exported with ``git archive`` into a temporary folder and put first on the worker's
``PYTHONPATH``. Both generate the same highway-env scenes (fixed seeds), build their own samples (the grids
differ) and run full training steps as the trainer does (forward, loss, backward, gradient clipping, AdamW) at
their config's batch size. The parent alternates them round by round, so both see the same machine load, and
reports samples/s per configuration and the median of the per-round ratios, the figure to read.

    .venv/bin/python benchmarks/train_speed.py                                  # ~4 min on 2 cores
    .venv/bin/python benchmarks/train_speed.py --rounds 2 --steps 1 --scenes 16  # smoke run
    .venv/bin/python benchmarks/train_speed.py --set model.decoder.token_stride=1  # a variant of 'now'
    .venv/bin/python benchmarks/train_speed.py --cold-cache                     # first-epoch cost, see below

The steps cycle over the same few batches, so from the second step on every sample's lane anchor paths come from
``fim_predictor.model.anchors.LANE_CACHE``, as in every training epoch after the first. ``--cold-cache`` empties
that cache before each step of ``now``, which is what the first epoch costs.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import json
import os
import statistics
import subprocess
import sys
import tarfile
import tempfile
import time
from pathlib import Path

from benchmarks._common import HIGHWAY_ENVS, ROOT, machine_info

BEFORE_COMMIT = "eb55ba3"  # main on 2026-12-16, before issue 13


# ------------------------------------------------------------------------------------------------- the worker
def worker(root: Path, scenes: int, overrides: list[str], cold_cache: bool = False) -> None:
    """Build the model of ``root``'s quickstart config and answer ``run N`` lines with ``samples_per_s``."""
    import dataclasses

    import torch

    import fim_predictor
    from fim_env.sample import build_sample
    from fim_env.scenes import HighwayConfig, generate_scenes
    from fim_predictor.data.dataset import collate_samples
    from fim_predictor.data.presets import preset
    from fim_predictor.model.fim import FiMModel
    from fim_predictor.training import load_config
    from fim_predictor.training.config import model_config
    from fim_predictor.training.trainer import _optimizer

    config = load_config(root / "configs" / "highway.yaml", overrides)
    model_cfg = model_config(config)
    sample_cfg = model_cfg.sample_config(dataclasses.replace(preset(model_cfg.data_preset), **config["data"]["sample"]))
    samples = []
    for k in range(scenes):
        highway = HighwayConfig(env_id=HIGHWAY_ENVS[k % len(HIGHWAY_ENVS)])
        scene = next(iter(generate_scenes(highway, seed=5000 + k, num_episodes=1)), None)
        if scene is not None:
            samples.append(build_sample(scene, scene.focal_index, sample_cfg))
    size = int(config["train"]["batch_size"])
    batches = [collate_samples(samples[i : i + size]) for i in range(0, len(samples) - size + 1, size)]
    torch.manual_seed(0)
    model = FiMModel(model_cfg).train()
    opt = _optimizer(model, config["optim"])
    clip = float(config["optim"]["grad_clip"])
    count = 0

    try:
        from fim_predictor.model import anchors
    except ImportError:  # code before the lane anchors
        anchors = None
    lane_cache = getattr(anchors, "LANE_CACHE", None)

    precision = config["train"].get("precision", "fp32")  # configs of code before train.precision have none
    autocast_step = contextlib.nullcontext
    if precision != "fp32":
        from fim_predictor.training.precision import autocast, resolve_precision

        precision = resolve_precision(precision, torch.device("cpu"))
        autocast_step = functools.partial(autocast, precision, torch.device("cpu"))

    def step() -> None:
        nonlocal count
        if cold_cache and lane_cache is not None:
            lane_cache.clear()
        batch = batches[count % len(batches)]
        opt.zero_grad(set_to_none=True)
        with autocast_step():
            out = model(batch, generator=torch.Generator().manual_seed(count))
            loss = model.loss(batch, out).total
        loss.backward()
        torch.nn.utils.clip_grad_norm_([p for p in model.parameters() if p.grad is not None], clip)
        opt.step()
        count += 1

    step()  # warm-up
    grid = model_cfg.grid
    code = str(Path(fim_predictor.__file__).parents[1])
    grid_size = [grid.height, grid.width, grid.resolution]
    info = {
        "code": code,
        "batch_size": size,
        "threads": torch.get_num_threads(),
        "grid": grid_size,
        "precision": precision,
    }
    print(json.dumps(info), flush=True)
    for line in sys.stdin:
        n = int(line.split()[1])
        t0 = time.perf_counter()
        for _ in range(n):
            step()
        print(json.dumps({"samples_per_s": size * n / (time.perf_counter() - t0)}), flush=True)


# ------------------------------------------------------------------------------------------------- the parent
def export_revision(revision: str, folder: Path) -> Path:
    """``git archive`` of ``revision`` unpacked into ``folder``; returns it."""
    archive = folder / "tree.tar"
    try:
        with open(archive, "wb") as handle:
            subprocess.run(["git", "-C", str(ROOT), "archive", revision], stdout=handle, check=True)
    except (OSError, subprocess.CalledProcessError) as error:
        raise SystemExit(f"train_speed: cannot export git revision {revision!r} of {ROOT}: {error}") from error
    with tarfile.open(archive) as tar:
        tar.extractall(folder / "tree", filter="data")
    return folder / "tree"


def start(
    code: Path, scenes: int, overrides: list[str], threads: int | None, cold_cache: bool = False
) -> tuple[subprocess.Popen, dict]:
    """A worker process running ``code``'s packages; returns it and its info line."""
    env = dict(os.environ, PYTHONPATH=str(code))
    if threads:
        env["OMP_NUM_THREADS"] = str(threads)
    cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", str(code), "--scenes", str(scenes)]
    if overrides:
        cmd += ["--set", *overrides]
    if cold_cache:
        cmd.append("--cold-cache")
    proc = subprocess.Popen(cmd, cwd=code, env=env, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    line = proc.stdout.readline()
    if not line:
        raise SystemExit(f"train_speed: the worker for {code} failed to start (see its error above)")
    return proc, json.loads(line)


def ask(proc: subprocess.Popen, steps: int) -> float:
    """Samples/s of ``steps`` training steps of one worker."""
    proc.stdin.write(f"run {steps}\n")
    proc.stdin.flush()
    return float(json.loads(proc.stdout.readline())["samples_per_s"])


def main(argv: list[str] | None = None) -> int:
    """Run the comparison; prints a markdown table and JSON."""
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--before", default=BEFORE_COMMIT, help=f"git revision to compare with (default {BEFORE_COMMIT})")
    ap.add_argument("--rounds", type=int, default=8)
    ap.add_argument("--steps", type=int, default=4, help="training steps per configuration and round")
    ap.add_argument("--scenes", type=int, default=64, help="generated scenes (one sample each)")
    ap.add_argument("--threads", type=int, default=None, help="torch threads of each worker (default: torch's)")
    ap.add_argument(
        "--set", nargs="*", action="extend", default=[], metavar="KEY=VALUE", help="overrides of the 'now' config"
    )
    ap.add_argument("--out", type=Path, default=None, help="write the JSON figures here")
    ap.add_argument("--cold-cache", action="store_true", help="empty the lane anchor cache before each step of 'now'")
    ap.add_argument("--worker", type=Path, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker is not None:
        worker(args.worker, args.scenes, args.set, args.cold_cache)
        return 0
    with tempfile.TemporaryDirectory() as tmp:
        before_code = export_revision(args.before, Path(tmp))
        workers = {
            "before": start(before_code, args.scenes, [], args.threads),
            "now": start(ROOT, args.scenes, args.set, args.threads, args.cold_cache),
        }
        rates: dict[str, list[float]] = {name: [] for name in workers}
        ratios = []
        try:
            for _ in range(args.rounds):
                for name, (proc, _) in workers.items():
                    rates[name].append(ask(proc, args.steps))
                ratios.append(rates["now"][-1] / rates["before"][-1])
        finally:
            for proc, _ in workers.values():
                proc.stdin.close()
                proc.wait()
    result = {
        "machine": machine_info(git=True),
        "before": args.before,
        "now_overrides": args.set,
        "cold_cache": args.cold_cache,
        "rounds": args.rounds,
        "steps_per_round": args.steps,
        "workers": {name: info for name, (_, info) in workers.items()},
        "samples_per_s": {name: statistics.median(v) for name, v in rates.items()},
        "ratio_median": statistics.median(ratios),
        "ratio_range": [min(ratios), max(ratios)],
    }
    print("| configuration | code | grid | batch | samples/s (median) |\n| --- | --- | --- | ---: | ---: |")
    for name, (_, info) in workers.items():
        code = args.before if name == "before" else "this checkout"
        print(f"| {name} | {code} | {info['grid']} | {info['batch_size']} | {result['samples_per_s'][name]:.1f} |")
    print(f"\nnow / before: {result['ratio_median']:.2f}x (per-round range {min(ratios):.2f}-{max(ratios):.2f})")
    print(json.dumps(result))
    if args.out is not None:
        args.out.write_text(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
