"""The Python steps of ``benchmarks/gpu.sh``: the learning-rate rule, the speed probe, and the results file.

``lr``: the learning rate of the converged recipe (``configs/highway_broad.yaml``) at another batch size, by the
square-root rule ``lr * sqrt(batch / recipe_batch)`` (the scaling rule for Adam-type optimisers: the update's size
grows with the gradient noise's standard deviation, which falls as ``1 / sqrt(batch)``; linear scaling, right for
SGD, would give 2.4e-2 at batch 128, too large for AdamW with this recipe's warm-up of 20 steps).

``speed``: a trained checkpoint on real samples of a built split: inference milliseconds per scene at each batch size
(eval mode, no gradients, the checkpoint's eval rollouts), training samples per second at the training batch size
(train mode, forward + loss + backward + AdamW step under ``train.precision``), and the peak CUDA memory of each
(``torch.cuda.max_memory_allocated``); medians of ``--rounds`` timed repetitions after a warm-up.

``variant``: a variant's trainer overrides from :data:`benchmarks.accuracy_highway.VARIANTS`, one ``key=value`` a line.

``environment``: the interpreter, torch, the GPU and where the packages came from, as JSON.

``corpus``: the train split as built so far (a view of its finished leading shards when the build was stopped at its
time limit, :func:`benchmarks.accuracy_highway.make_view`) and the sample counts of every split, as JSON.

``report``: gathers what the steps of gpu.sh left in its work folder into one JSON file (missing parts are null). It
imports no torch, so gpu.sh rewrites the file after every step at no cost.

    python benchmarks/gpu_steps.py lr --batch 128
    python benchmarks/gpu_steps.py variant vanilla
    python benchmarks/gpu_steps.py corpus --broad WORK/bench_highway_broad --unseen WORK/bench_highway_unseen \
        --view WORK/train_view --out WORK/corpus.json
    python benchmarks/gpu_steps.py speed --checkpoint RUN/best.pt --data CORPUS/test --device cuda --out speed.json
    python benchmarks/gpu_steps.py report --work WORK --out results.json
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import statistics
import sys
import time
from collections.abc import Callable
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import yaml

ROOT = Path(__file__).resolve().parents[1]
RECIPE = ROOT / "configs" / "highway_broad.yaml"


# ---------------------------------------------------------------------------------------------------------- lr
def scaled_lr(batch: int, recipe: Path = RECIPE) -> tuple[float, float, int]:
    """``(lr, recipe_lr, recipe_batch)``: the recipe's learning rate scaled to ``batch`` by the square-root rule.

    Raises:
        ValueError: If ``batch < 1``.
    """
    if batch < 1:
        raise ValueError(f"batch must be >= 1, got {batch}")
    config = yaml.safe_load(recipe.read_text())
    base_lr, base_batch = float(config["optim"]["lr"]), int(config["train"]["batch_size"])
    return base_lr * math.sqrt(batch / base_batch), base_lr, base_batch


def variant_sets(name: str) -> list[str]:
    """``key=value`` trainer overrides of an ablation variant of the accuracy benchmark (values as YAML).

    Raises:
        KeyError: For an unknown variant.
    """
    from benchmarks.accuracy_highway import VARIANTS

    return [f"{key}={json.dumps(value)}" for key, value in VARIANTS[name].items()]


# ------------------------------------------------------------------------------------------- environment, corpus
def environment(wheels: str) -> dict[str, Any]:
    """The interpreter, torch and its device, the CPU count, and ``wheels`` (where the packages came from)."""
    import os
    import platform

    import torch

    cuda = torch.cuda.is_available()
    return {
        "python": platform.python_version(),
        "executable": sys.executable,
        "torch": torch.__version__,
        "cuda": torch.version.cuda,
        "gpu": torch.cuda.get_device_name(0) if cuda else None,
        "gpu_memory_gib": torch.cuda.get_device_properties(0).total_memory / 2**30 if cuda else None,
        "bf16": bool(cuda and torch.cuda.is_bf16_supported()),
        "cpus": os.cpu_count(),
        "packages": wheels,
    }


def corpus(broad: Path, unseen: Path, view: Path) -> dict[str, Any]:
    """The view of the built train split (all of it, or its finished leading shards) and every split's counts.

    Raises:
        ValueError: If no leading train shard is finished (:func:`~benchmarks.accuracy_highway.make_view`).
    """
    from benchmarks.accuracy_highway import make_view

    out: dict[str, Any] = {"train_view": {**make_view(broad / "train", view, None), "path": str(view)}}
    for name, root in (("train", broad / "train"), ("val", broad / "val"), ("test", broad / "test")):
        out[name] = _split(root)
    out["unseen_test"] = _split(unseen / "test")
    return out


def _split(root: Path) -> dict[str, Any] | None:
    index = _json(root / "index.json")
    if index is None:
        return None
    keep = ("complete", "samples", "shards_done", "shards_planned", "units", "skipped")
    return {"path": str(root), **{k: index.get(k) for k in keep}}


# ------------------------------------------------------------------------------------------------------- speed
def _timed(fn: Callable[[], object], device: Any, rounds: int) -> list[float]:
    """Seconds of ``rounds`` calls of ``fn`` after one warm-up call, the device synchronised around each."""
    import torch

    def sync() -> None:
        if device.type == "cuda":
            torch.cuda.synchronize(device)

    fn()
    sync()
    seconds = []
    for _ in range(rounds):
        sync()
        start = time.perf_counter()
        fn()
        sync()
        seconds.append(time.perf_counter() - start)
    return seconds


def _peak_mib(device: Any, fn: Callable[[], object]) -> float | None:
    """Peak CUDA memory (MiB) allocated while ``fn`` runs once; None off CUDA."""
    import torch

    if device.type != "cuda":
        fn()
        return None
    torch.cuda.synchronize(device)
    torch.cuda.reset_peak_memory_stats(device)
    fn()
    torch.cuda.synchronize(device)
    return torch.cuda.max_memory_allocated(device) / 2**20


def speed(
    checkpoint: str,
    data: str,
    *,
    device: str = "cuda",
    batch_sizes: tuple[int, ...] = (1, 32),
    train_batch: int = 128,
    precision: str = "bf16",
    rounds: int = 10,
) -> dict[str, Any]:
    """The speed figures of a checkpoint (see the module docstring)."""
    import torch

    from fim_predictor.data.dataset import ShardDataset, collate_samples
    from fim_predictor.inference import load_predictor, rollout_generator
    from fim_predictor.training.precision import autocast, resolve_precision

    model, path = load_predictor(checkpoint, device)
    dev = next(model.parameters()).device
    dataset = ShardDataset(data)
    needed = max((*batch_sizes, train_batch))
    picks = [round(i * (len(dataset) - 1) / max(1, needed - 1)) for i in range(needed)]  # spread over the split
    samples = [dataset[i % len(dataset)] for i in picks]
    out: dict[str, Any] = {
        "checkpoint": str(path),
        "device": str(dev),
        "device_name": torch.cuda.get_device_name(dev) if dev.type == "cuda" else None,
        "torch": torch.__version__,
        "rounds": rounds,
        "inference": {},
    }
    generator = rollout_generator(model)
    model.eval()
    for size in batch_sizes:
        batch = collate_samples(samples[:size]).to(dev)

        def infer(batch: Any = batch) -> object:
            with torch.no_grad():
                return model(batch, generator=generator)

        seconds = _timed(infer, dev, rounds)
        median = statistics.median(seconds)
        out["inference"][str(size)] = {
            "ms_per_batch": 1000 * median,
            "ms_per_scene": 1000 * median / size,
            "peak_mib": _peak_mib(dev, infer),
        }
    resolved = resolve_precision(precision, dev)
    model.train()
    optimizer = torch.optim.AdamW(model.parameters(), lr=1e-4, fused=dev.type in ("cpu", "cuda"))
    batch = collate_samples(samples[:train_batch]).to(dev)
    step_generator = torch.Generator(device=dev).manual_seed(0)

    def train_step() -> None:
        optimizer.zero_grad(set_to_none=True)
        with autocast(resolved, dev):
            losses = model.loss(batch, model(batch, generator=step_generator))
        losses.total.backward()
        optimizer.step()

    seconds = _timed(train_step, dev, rounds)
    median = statistics.median(seconds)
    out["train_step"] = {
        "batch": train_batch,
        "precision": resolved,
        "ms_per_step": 1000 * median,
        "samples_per_s": train_batch / median,
        "peak_mib": _peak_mib(dev, train_step),
    }
    return out


# ------------------------------------------------------------------------------------------------------ report
def _json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def _csv(path: Path) -> list[dict[str, str]]:
    try:
        with path.open(newline="") as handle:
            return list(csv.DictReader(handle))
    except OSError:
        return []


def _numbers(row: dict[str, Any] | None, keys: tuple[str, ...]) -> dict[str, Any] | None:
    return None if row is None else {k: row.get(k) for k in keys if k in row}


_SCORE_KEYS = ("minADE_6", "minFDE_6", "MR_6", "brier-minFDE_6", "brier_6", "ECE_6", "MR_1", "count")
_VAL_KEYS = ("minADE_6", "minFDE_6", "MR_6", "brier-minFDE_6", "brier_6", "spread_6", "far-share_6", "count")


def _scores(path: Path) -> dict[str, Any] | None:
    """A ``--stage checkpoint`` file, its metrics cut to the reported ones (every group kept)."""
    data = _json(path)
    if data is None:
        return None
    metrics = {
        name: {group: _numbers(m, _SCORE_KEYS) for group, m in groups.items()}
        for name, groups in data.get("metrics", {}).items()
    }
    fim = metrics.get("FiM", {}).get("all")
    lane = metrics.get("lane constant velocity, 6 modes", {}).get("all")
    ratio = None
    if fim and lane and lane.get("brier-minFDE_6"):
        ratio = fim["brier-minFDE_6"] / lane["brier-minFDE_6"]
    keep = ("checkpoint", "eval_rollouts", "device", "samples", "seconds", "machine")
    return {**{k: data.get(k) for k in keep}, "fim_over_lane_cv_6": ratio, "metrics": metrics}


def _run(run: Path) -> dict[str, Any] | None:
    """A training run's summary, its last validation and its logged training speed."""
    summary = _json(run / "summary.json")
    rows = _csv(run / "train_log.csv")
    vals = _csv(run / "val_log.csv")
    if summary is None and not rows:
        return None
    rates = [float(r["samples_per_s"]) for r in rows[1:] if r.get("samples_per_s")]  # the first step: warm-up
    config = yaml.safe_load((run / "config.yaml").read_text()) if (run / "config.yaml").exists() else {}
    train = config.get("train", {})
    return {
        "steps": None if summary is None else summary.get("step"),
        "seconds": None if summary is None else summary.get("seconds"),
        "samples_seen": None if summary is None else summary.get("step", 0) * int(train.get("batch_size", 0)),
        "train_samples": None if summary is None else summary.get("train_samples"),
        "time_budget": train.get("time_budget"),
        "batch_size": train.get("batch_size"),
        "lr": config.get("optim", {}).get("lr"),
        "precision": train.get("precision"),
        "best_val": None if summary is None else summary.get("best"),
        "last_val": _numbers({k: float(v) for k, v in vals[-1].items() if v} if vals else None, _VAL_KEYS),
        "validations": len(vals),
        "logged_samples_per_s_median": statistics.median(rates) if rates else None,
        "finished": summary is not None,
    }


def report(work: Path, steps_log: Path | None = None) -> dict[str, Any]:
    """Everything the gpu.sh steps left in ``work`` (see :func:`_run`, :func:`_scores`), and the step log."""
    steps = []
    if steps_log is not None and steps_log.exists():
        steps = [json.loads(line) for line in steps_log.read_text().splitlines() if line.strip()]
    return {
        "date": datetime.now(UTC).isoformat(),
        "steps": steps,
        "environment": _json(work / "environment.json"),
        "corpus": _json(work / "corpus.json"),
        "fim": {
            "train": _run(work / "fim"),
            "test": _scores(work / "fim_test.json"),
            "unseen": _scores(work / "fim_unseen.json"),
        },
        "vanilla": {
            "train": _run(work / "vanilla"),
            "test": _scores(work / "vanilla_test.json"),
            "unseen": _scores(work / "vanilla_unseen.json"),
        },
        "speed": {"fim": _json(work / "speed_fim.json"), "vanilla": _json(work / "speed_vanilla.json")},
    }


# --------------------------------------------------------------------------------------------------------- CLI
def main(argv: list[str] | None = None) -> int:
    """Run one subcommand; returns the exit status."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    lr = sub.add_parser("lr", help="print the recipe's learning rate scaled to --batch (square-root rule)")
    lr.add_argument("--batch", type=int, required=True)
    va = sub.add_parser("variant", help="print a variant's trainer overrides, one key=value a line")
    va.add_argument("name")
    en = sub.add_parser("environment", help="write the interpreter, torch and GPU as JSON")
    en.add_argument("--packages", default="", help="where the packages came from (a sentence)")
    en.add_argument("--out", type=Path, required=True)
    co = sub.add_parser("corpus", help="view the built train split and write every split's counts as JSON")
    co.add_argument("--broad", type=Path, required=True, help="the broad corpus folder (train, val, test)")
    co.add_argument("--unseen", type=Path, required=True, help="the unseen-types corpus folder (test)")
    co.add_argument("--view", type=Path, required=True, help="where the train view goes")
    co.add_argument("--out", type=Path, required=True)
    sp = sub.add_parser("speed", help="inference and training speed of a checkpoint")
    sp.add_argument("--checkpoint", required=True)
    sp.add_argument("--data", required=True, help="a built split to take the samples from")
    sp.add_argument("--device", default="cuda")
    sp.add_argument("--batch-sizes", type=int, nargs="+", default=[1, 32])
    sp.add_argument("--train-batch", type=int, default=128)
    sp.add_argument("--precision", default="bf16", choices=("fp32", "bf16", "auto"))
    sp.add_argument("--rounds", type=int, default=10)
    sp.add_argument("--threads", type=int, help="torch CPU threads")
    sp.add_argument("--out", type=Path, required=True)
    rp = sub.add_parser("report", help="gather the steps' outputs into one JSON file")
    rp.add_argument("--work", type=Path, required=True)
    rp.add_argument("--steps", type=Path, help="the step log (one JSON object a line)")
    rp.add_argument("--out", type=Path, required=True)
    args = parser.parse_args(argv)
    if args.command == "lr":
        value, base_lr, base_batch = scaled_lr(args.batch)
        print(f"{value:.6g}")
        print(f"lr {base_lr:g} at batch {base_batch} -> {value:.6g} at batch {args.batch} (sqrt)", file=sys.stderr)
        return 0
    if args.command == "variant":
        print("\n".join(variant_sets(args.name)))
        return 0
    if args.command == "environment":
        figures = environment(args.packages)
        args.out.write_text(json.dumps(figures, indent=1))
        print(json.dumps(figures))
        return 0
    if args.command == "corpus":
        try:
            figures = corpus(args.broad, args.unseen, args.view)
        except (OSError, ValueError) as error:
            print(f"error: {error}", file=sys.stderr)
            return 1
        args.out.write_text(json.dumps(figures, indent=1))
        print(json.dumps(figures, indent=1))
        return 0
    if args.command == "speed":
        import torch

        if args.threads:
            torch.set_num_threads(args.threads)
        figures = speed(
            args.checkpoint,
            args.data,
            device=args.device,
            batch_sizes=tuple(args.batch_sizes),
            train_batch=args.train_batch,
            precision=args.precision,
            rounds=args.rounds,
        )
        args.out.write_text(json.dumps(figures, indent=1))
        print(json.dumps(figures, indent=1))
        return 0
    result = report(args.work, args.steps)
    args.out.write_text(json.dumps(result, indent=1, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
