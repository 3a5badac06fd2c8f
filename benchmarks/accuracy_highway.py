"""highway-env accuracy benchmark (issue 7): corpus, baselines, the paper's ablation tables over seeds.

One command runs every stage (each resumable; finished work is reused):

1. ``build``: the corpus of a recipe (``configs/bench_highway_3s.yaml`` / ``_6s.yaml``) into ``<out>/{train,val,test}``
   with the dataset builder (:func:`fim_predictor.data.builder.build_datasets`, resumable shards). GRT-M / GRT-L
   need their demonstration paths rasterised from a longer future, so their variants build the same scenes again
   into ``<out>/grt{M,L}/{train,val}`` (the test split of ``S`` serves all three: the metrics use only the future).
2. ``baselines``: constant velocity, constant velocity along the nearest lane (each 1 mode, and 6 modes) on the test
   split, per scenario type and on the manoeuvre subset (:mod:`fim_predictor.data.labels`).
3. ``train``: every ablation variant (:data:`VARIANTS`) x seed with the trainer (:func:`fim_predictor.training.
   trainer.train`) on ``--max-train-samples`` of the train split for ``--epochs``, then its best checkpoint on the
   test split (same groups). Runs go to ``<out>/runs/<variant>/seed<k>``; ``--parallel`` runs at once, each in its
   own process with ``--threads`` torch threads.
4. ``tables``: ``<out>/results.json`` and ``<out>/results.md``: the paper's tables, each row mean ± std over the
   seeds (sample std, n - 1), with the baselines and the target checks.

Apart, ``--stage checkpoint --checkpoint CKPT`` scores one trained checkpoint on the recipe's test split beside the
baselines, per group (``<out>/checkpoint.json``); with ``configs/bench_highway_unseen.yaml`` (a test split of
highway-env types the corpus does not contain) it checks how a model generalises.

    .venv/bin/python benchmarks/accuracy_highway.py --future 3s                       # everything, full budget
    .venv/bin/python benchmarks/accuracy_highway.py --future 3s --stage build --splits test val
    .venv/bin/python benchmarks/accuracy_highway.py --future 3s --stage train --tables reasoning \\
        --seeds 0 1 2 --epochs 4 --max-train-samples 4000 --parallel 2 --threads 1
    .venv/bin/python benchmarks/accuracy_highway.py --recipe configs/bench_highway_unseen.yaml --stage build \
        --splits test && .venv/bin/python benchmarks/accuracy_highway.py --recipe configs/bench_highway_unseen.yaml \
        --stage checkpoint --checkpoint fim_predictor/assets/fim_highway.pt

Training subsets are the split's leading shards, whole (a "view" folder whose index lists them and whose ``shards``
links to the split's), so the trainer reads them like any built split; the builder interleaves the scenario mix,
so the leading shards hold all of it. A split that is still being built can be viewed as soon as its leading
shards are finished. Test subsets (``--max-test-samples``) are samples spread evenly over the test split.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import subprocess
import sys
import time
from collections.abc import Iterable, Sequence
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import torch
import yaml

from benchmarks._common import (
    ROOT,
    Predictor,
    baseline_predictors,
    command_line,
    machine_line,
    model_predictor,
)
from fim_env.sample import SampleConfig
from fim_predictor.data.builder import build_datasets
from fim_predictor.data.dataset import Batch, ShardDataset
from fim_predictor.data.labels import maneuver_labels
from fim_predictor.data.presets import preset
from fim_predictor.data.sources import SourceOptions
from fim_predictor.metrics import ArgoverseAccumulator, CalibrationAccumulator

SPLITS = ("train", "val", "test")
RECIPES = {"3s": ROOT / "configs" / "bench_highway_3s.yaml", "6s": ROOT / "configs" / "bench_highway_6s.yaml"}
BASE_CONFIG = ROOT / "configs" / "highway.yaml"
METRICS = ("minADE_6", "minFDE_6", "MR_6", "brier-minFDE_6", "brier_6", "ECE_6")
"""Reported per row; ``brier_6`` is the Brier score ``(1 - p_best)^2``, ``ECE_6`` the calibration error."""
SINGLE_MODE_MR = "MR_1"
"""Constant velocity's miss rate (FDE > 2 m, one mode): the corpus hardness check of the issue (>= 30%)."""

# ---------------------------------------------------------------------- variants (the paper's ablation tables)
# Overrides on the benchmark's base model (configs/highway.yaml: hidden 64, QIRL, OGM, refinement, Bi-Mamba x2 with
# token_stride 3, mode self-attention, the blend anchor of each GRT and the lane branch nearest it). The reasoners
# without GRTs (Vanilla, C.A.) take the "cv" anchor, which with the base model's lane_anchor is constant speed along
# the straightest branch of the current lane; the rest of their model is unchanged. The full model is the
# same in every table, so its runs are shared. Corpora built before the 32 x 20 grid of 4 m (issue 13) must be
# rebuilt for it.
FULL: dict[str, Any] = {}
VARIANTS: dict[str, dict[str, Any]] = {
    "full": FULL,
    "vanilla": {"model.reasoner": "none", "model.decoder.anchor": "cv"},
    "cross_attention": {"model.reasoner": "cross_attention", "model.decoder.anchor": "cv"},
    "no_ogm_no_refine": {"model.use_ogm": False, "model.decoder.refinement": False},
    "ogm_only": {"model.decoder.refinement": False},
    "refine_only": {"model.use_ogm": False},
    "mlp": {"model.decoder.head": "mlp", "model.decoder.mode_self_attention": False},
    "mlp_mode_sa": {"model.decoder.head": "mlp"},
    "bimamba_no_sa": {"model.decoder.mode_self_attention": False},
    "unimamba": {"model.decoder.head": "mamba"},
    "depth4": {"model.decoder.mamba_layers": 4},
    "depth8": {"model.decoder.mamba_layers": 8},
    "grt_m": {"model.grt_horizon": "M"},
    "grt_l": {"model.grt_horizon": "L"},
    "member_weights": {"model.decoder.member_weights": True},
}
"""Variant name -> trainer ``--set`` overrides (dotted keys)."""

TABLES: dict[str, tuple[str, list[tuple[str, str]]]] = {
    "reasoning": ("Reasoning strategy", [("Vanilla", "vanilla"), ("C.A.", "cross_attention"), ("QIRL", "full")]),
    "ogm_refine": (
        "Occupancy head and refinement",
        [("neither", "no_ogm_no_refine"), ("OGM", "ogm_only"), ("refinement", "refine_only"), ("both", "full")],
    ),
    "decoder": (
        "Decoder components",
        [("MLP", "mlp"), ("+ Bi-Mamba", "bimamba_no_sa"), ("+ mode self-attention", "mlp_mode_sa"), ("all", "full")],
    ),
    "direction": ("Mamba direction", [("uni-directional", "unimamba"), ("bi-directional", "full")]),
    "depth": ("Mamba depth", [("2", "full"), ("4", "depth4"), ("8", "depth8")]),
    "grt": ("GRT supervision horizon", [("S", "full"), ("M", "grt_m"), ("L", "grt_l")]),
    "members": ("Where the refinement starts", [("cluster mean", "full"), ("member weights", "member_weights")]),
}
"""Table name -> (title, [(row label, variant)]). The base model has 2 Mamba layers (the CPU budget of
configs/highway.yaml; the paper's best is 4), so the depth table's "2" row is the full model's runs."""


# ---------------------------------------------------------------------- recipe
@dataclasses.dataclass(frozen=True)
class Recipe:
    """A benchmark corpus recipe (see ``configs/bench_highway_3s.yaml``)."""

    name: str
    out: Path
    sample: SampleConfig
    options: dict[str, SourceOptions]
    units_per_shard: int
    path: Path

    @property
    def future_steps(self) -> int:
        """Prediction horizon in steps."""
        return self.sample.future_steps


def load_recipe(path: str | os.PathLike[str], out: str | os.PathLike[str] | None = None) -> Recipe:
    """Read a recipe YAML.

    Raises:
        ValueError: Naming the missing or bad key.
    """
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"recipe {path} does not exist")
    data = yaml.safe_load(path.read_text()) or {}
    for key in ("name", "sample", "highway", "splits"):
        if key not in data:
            raise ValueError(f"recipe {path}: missing key {key!r}")
    sample = dict(data["sample"])
    base = preset(sample.pop("preset", "highway"))
    try:
        config = dataclasses.replace(base, **sample)
    except (TypeError, ValueError) as error:
        raise ValueError(f"recipe {path}: sample: {error}") from error
    hw = data["highway"]
    env_ids = tuple(hw["env_ids"])
    options = {}
    for split in SPLITS:
        spec = data["splits"].get(split)
        if spec is None:
            raise ValueError(f"recipe {path}: splits.{split} is missing")
        try:
            options[split] = SourceOptions(
                source="highway",
                env_ids=env_ids,
                episodes=0,
                env_episodes=tuple(spec["episodes"]),
                seed=int(spec["seed"]),
                episode_seconds=float(hw.get("episode_seconds", 30.0)),
                highway=hw.get("overrides") or None,
            )
        except (KeyError, ValueError) as error:
            raise ValueError(f"recipe {path}: splits.{split}: {error}") from error
    seeds = [options[s].seed for s in SPLITS]
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"recipe {path}: the splits need distinct seeds, got {seeds}")
    return Recipe(
        name=str(data["name"]),
        out=Path(out or data.get("out") or f"runs/{data['name']}"),
        sample=config,
        options=options,
        units_per_shard=int(data.get("units_per_shard", 8)),
        path=path,
    )


def grt_sample_config(recipe: Recipe, horizon: str) -> SampleConfig:
    """The sample settings of a GRT horizon (``S``/``M``/``L``: demo from 1x / 1.5x / 2x the future).

    Raises:
        ValueError: If the recipe's long future is too short for the horizon.
    """
    factor = {"S": 1.0, "M": 1.5, "L": 2.0}[horizon]
    demo = round(factor * recipe.sample.future_steps)
    if demo > recipe.sample.long_future_steps:
        raise ValueError(
            f"GRT-{horizon} needs {demo} future steps; recipe {recipe.path} keeps {recipe.sample.long_future_steps}"
        )
    return dataclasses.replace(recipe.sample, demo_future_steps=demo)


def split_dir(recipe: Recipe, split: str, horizon: str = "S") -> Path:
    """Folder of a built split (GRT-M/L train and val are separate builds of the same scenes)."""
    return recipe.out / split if horizon == "S" or split == "test" else recipe.out / f"grt{horizon}" / split


# ---------------------------------------------------------------------- stage 1: build
def build_split(
    recipe: Recipe, split: str, *, horizon: str = "S", workers: int = 1, limit: int | None = None, progress: bool = True
) -> dict[str, Any]:
    """Build (or resume) one split; returns the builder's summary plus wall time."""
    return build_split_horizons(recipe, split, [horizon], workers=workers, limit=limit, progress=progress)[horizon]


def build_split_horizons(
    recipe: Recipe,
    split: str,
    horizons: Sequence[str],
    *,
    workers: int = 1,
    limit: int | None = None,
    progress: bool = True,
) -> dict[str, dict[str, Any]]:
    """Build (or resume) one split at several GRT horizons in one pass, each scene simulated once.

    Returns:
        Per horizon, the builder's summary plus the pass's wall time.
    """
    start = time.perf_counter()
    targets = [(grt_sample_config(recipe, h), split_dir(recipe, split, h)) for h in horizons]
    summaries = build_datasets(
        recipe.options[split],
        targets,
        units_per_shard=recipe.units_per_shard,
        workers=workers,
        limit=limit,
        progress=progress,
    )
    wall = time.perf_counter() - start
    return {h: {**dataclasses.asdict(s), "wall_seconds": wall} for h, s in zip(horizons, summaries, strict=True)}


def make_view(src: str | os.PathLike[str], dst: str | os.PathLike[str], max_samples: int | None) -> dict[str, Any]:
    """A folder that reads as a built split holding the first shards of ``src``, about ``max_samples`` samples.

    The shards are taken whole, in plan order from the first, up to the first one not finished yet, until
    ``max_samples`` is reached (``None``: all leading finished shards). A weighted build interleaves its scenario
    mix (:func:`fim_predictor.data.sources.plan_units`), so the leading shards hold the whole mix, and a view made
    while ``src`` is still being built is the same as one made later: every run of a benchmark trains on the same
    samples.

    Returns:
        ``{"samples", "shards", "source_complete", "source_samples"}``.

    Raises:
        ValueError: If ``src`` has no finished first shard or ``max_samples < 1``.
    """
    src, dst = Path(src).resolve(), Path(dst)
    if max_samples is not None and max_samples < 1:
        raise ValueError(f"max_samples must be >= 1 or None, got {max_samples}")
    index = json.loads((src / "index.json").read_text())
    finished = {s["name"] for s in index["shards"]}
    records = {p.stem for p in (src / "shards").glob("shard_*.json")}
    chosen: list[dict[str, Any]] = []
    by_name = {s["name"]: s for s in index["shards"]}
    for k in range(int(index["shards_planned"])):
        name = f"shard_{k:05d}"
        if name not in records:
            break  # not built yet: stop, so the view is a prefix of the plan
        if name in finished:  # an empty shard (every unit skipped) has a record but no entry
            chosen.append(by_name[name])
        if max_samples is not None and sum(s["samples"] for s in chosen) >= max_samples:
            break
    if not chosen:
        raise ValueError(f"{src} has no finished leading shard yet")
    dst.mkdir(parents=True, exist_ok=True)
    link = dst / "shards"
    if link.is_symlink() or link.exists():
        link.unlink()
    link.symlink_to(src / "shards", target_is_directory=True)
    view = {**index, "complete": True, "shards": chosen, "view_of": str(src), "source_complete": index["complete"]}
    view["samples"] = sum(s["samples"] for s in chosen)
    (dst / "index.json").write_text(json.dumps(view, indent=1))
    return {
        "samples": view["samples"],
        "shards": len(chosen),
        "source_complete": bool(index["complete"]),
        "source_samples": sum(s["samples"] for s in index["shards"]),
    }


# ---------------------------------------------------------------------- grouped metrics
class Row:
    """Argoverse metrics (k = 6 and k = 1) and the calibration error of one predictor on one group of samples."""

    def __init__(self) -> None:
        self.k6 = ArgoverseAccumulator(k=6)
        self.k1 = ArgoverseAccumulator(k=1)
        self.calibration = CalibrationAccumulator(k=6)

    def update(self, traj: torch.Tensor, prob: torch.Tensor, future: torch.Tensor, mask: torch.Tensor) -> None:
        """Add samples (tensors already restricted to the group)."""
        traj, prob = traj.double().cpu(), prob.double().cpu()
        self.k6.update(traj, prob, future, mask)
        self.k1.update(traj, prob, future, mask)
        self.calibration.update(traj, prob, future, mask)

    def compute(self) -> dict[str, float]:
        """``minADE_6`` ... ``ECE_6`` plus ``MR_1`` / ``minFDE_1`` and ``count``."""
        six = self.k6.compute().as_dict()
        one = self.k1.compute().as_dict()
        out = {name: float(six[name]) for name in METRICS if name in six}
        out["ECE_6"] = float(self.calibration.compute().ece)
        out["minFDE_1"], out["MR_1"] = float(one["minFDE_1"]), float(one["MR_1"])
        out["count"] = int(six["count"])
        return out


def sample_groups(batch: Batch) -> dict[str, np.ndarray]:
    """``{group: [B] bool}``: ``all``, each scenario type, ``maneuver`` / ``lane_change`` / ``turn`` / ``none``.

    Where the samples hold both traffic sides (mirrored scenes, id suffix ``-mirrored``, are left-hand traffic):
    ``right-hand``, ``left-hand`` and every scenario type on each side (``"roundabout-v0 left-hand"``).
    """
    labels = maneuver_labels(batch)
    groups = {"all": np.ones(len(batch), bool)}
    for name in sorted(set(labels.scenario)):
        groups[name] = labels.scenario == name
    groups["maneuver"] = labels.maneuver
    groups["lane_change"] = labels.lane_change
    groups["turn"] = labels.turn
    groups["no_maneuver"] = ~labels.maneuver
    left = np.asarray([sid.endswith("-mirrored") for sid in batch.scenario_id])
    if left.any():  # a corpus with both traffic sides (HighwayConfig.both_sides): each side, and each type per side
        for side, on in (("right-hand", ~left), ("left-hand", left)):
            groups[side] = on
            for name in sorted(set(labels.scenario)):
                groups[f"{name} {side}"] = on & (labels.scenario == name)
    return groups


def spread(available: int, wanted: int) -> list[int]:
    """``min(available, wanted)`` indices spread evenly over ``range(available)`` (keeps the interleaved mix)."""
    if wanted >= available:
        return list(range(available))
    return np.unique(np.linspace(0, available - 1, wanted).round().astype(np.int64)).tolist()


def evaluate_grouped(
    predictors: dict[str, Predictor], dataset: Any, *, batch_size: int = 32, limit: int | None = None
) -> dict[str, dict[str, dict[str, float]]]:
    """``{predictor: {group: metrics}}`` over the dataset in order (see :func:`sample_groups`).

    ``limit`` takes that many samples spread evenly over the dataset (:func:`spread`), the same ones for every
    predictor and run.
    """
    from fim_predictor.inference import iterate_batches

    subset = (
        dataset
        if limit is None or limit >= len(dataset)
        else torch.utils.data.Subset(dataset, spread(len(dataset), limit))
    )
    rows: dict[str, dict[str, Row]] = {name: {} for name in predictors}
    for batch in iterate_batches(subset, batch_size):
        groups = sample_groups(batch)
        future, mask = batch.future.double(), batch.future_mask
        for name, predict in predictors.items():
            traj, prob = predict(batch)
            traj, prob = traj.cpu(), prob.cpu()  # the metrics run on the CPU: one copy, not one per group
            for group, member in groups.items():
                if not member.any():
                    continue
                pick = torch.from_numpy(member)
                rows[name].setdefault(group, Row()).update(traj[pick], prob[pick], future[pick], mask[pick])
    return {name: {g: r.compute() for g, r in groups.items()} for name, groups in rows.items()}


BASELINES: dict[str, Predictor] = baseline_predictors(6)


# ---------------------------------------------------------------------- stage 3: training
@dataclasses.dataclass(frozen=True)
class Budget:
    """What every training run gets (stated in the results)."""

    epochs: int = 4
    max_train_samples: int | None = 4000
    max_val_samples: int | None = 400
    max_test_samples: int | None = None
    batch_size: int = 16
    threads: int = 1


def variant_horizon(variant: str) -> str:
    """The GRT horizon a variant trains with."""
    return str(VARIANTS[variant].get("model.grt_horizon", "S"))


def run_dir(recipe: Recipe, variant: str, seed: int) -> Path:
    """Folder of one run."""
    return recipe.out / "runs" / variant / f"seed{seed}"


def train_config(recipe: Recipe, variant: str, seed: int, budget: Budget, train: Path, val: Path) -> dict[str, Any]:
    """The trainer config of one run: ``configs/highway.yaml`` with the variant's and the budget's overrides."""
    from fim_predictor.training.config import load_config

    sets = {
        "data.source": "shards",
        "data.train": str(train),
        "data.val": str(val),
        "model.future_steps": recipe.future_steps,
        "train.epochs": budget.epochs,
        "train.batch_size": budget.batch_size,
        "train.seed": seed,
        "train.threads": budget.threads,
        "train.device": "cpu",
        "train.checkpoint_every": 100000,
        "log.tensorboard": False,
        "log.progress": False,
        "out": str(run_dir(recipe, variant, seed)),
        **VARIANTS[variant],
    }
    return load_config(BASE_CONFIG, [f"{k}={json.dumps(v)}" for k, v in sets.items()])


def run_one(recipe: Recipe, variant: str, seed: int, budget: Budget) -> dict[str, Any]:
    """Train one variant with one seed, then evaluate its best checkpoint on the test split (resumable).

    Returns:
        The run's record (also ``<run>/test_metrics.json``).
    """
    from fim_predictor.inference import load_predictor
    from fim_predictor.training.trainer import train

    out = run_dir(recipe, variant, seed)
    done = out / "test_metrics.json"
    if done.exists():
        return json.loads(done.read_text())
    torch.set_num_threads(budget.threads)
    horizon = variant_horizon(variant)
    views = out / "data"
    train_view = make_view(split_dir(recipe, "train", horizon), views / "train", budget.max_train_samples)
    val_view = make_view(split_dir(recipe, "val", horizon), views / "val", budget.max_val_samples)
    config = train_config(recipe, variant, seed, budget, views / "train", views / "val")
    start = time.perf_counter()
    result = train(config, resume="auto")
    train_seconds = time.perf_counter() - start
    test = ShardDataset(split_dir(recipe, "test"))
    start = time.perf_counter()
    model, _ = load_predictor(out / "best.pt", "cpu")
    metrics = evaluate_grouped({"model": model_predictor(model)}, test, limit=budget.max_test_samples)
    record = {
        "variant": variant,
        "seed": seed,
        "overrides": VARIANTS[variant],
        "budget": dataclasses.asdict(budget),
        "train_view": train_view,
        "val_view": val_view,
        "train_seconds": train_seconds,
        "test_seconds": time.perf_counter() - start,
        "val_best": result.best,
        "steps": result.step,
        "test": metrics["model"],
    }
    tmp = done.with_suffix(".tmp")
    tmp.write_text(json.dumps(record, indent=1))
    os.replace(tmp, done)
    return record


def run_many(recipe: Recipe, jobs: Sequence[tuple[str, int]], budget: Budget, parallel: int, args: list[str]) -> None:
    """Run ``(variant, seed)`` jobs, ``parallel`` child processes at a time (each ``--stage one``)."""
    pending = [j for j in jobs if not (run_dir(recipe, *j) / "test_metrics.json").exists()]
    running: list[tuple[subprocess.Popen, tuple[str, int]]] = []
    env = {**os.environ, "OMP_NUM_THREADS": str(budget.threads), "MKL_NUM_THREADS": str(budget.threads)}
    while pending or running:
        while pending and len(running) < max(1, parallel):
            variant, seed = pending.pop(0)
            log = run_dir(recipe, variant, seed)
            log.mkdir(parents=True, exist_ok=True)
            cmd = [sys.executable, __file__, *args, "--stage", "one", "--variant", variant, "--seed", str(seed)]
            with open(log / "stdout.log", "a") as handle:
                proc = subprocess.Popen(cmd, stdout=handle, stderr=subprocess.STDOUT, env=env)
            print(f"started {variant} seed {seed} (pid {proc.pid}) -> {log}", flush=True)
            running.append((proc, (variant, seed)))
        time.sleep(2.0)
        for item in list(running):
            proc, (variant, seed) = item
            if proc.poll() is not None:
                running.remove(item)
                state = "done" if proc.returncode == 0 else f"FAILED (exit {proc.returncode}, see stdout.log)"
                print(f"{variant} seed {seed}: {state}", flush=True)


# ---------------------------------------------------------------------- stage 4: tables
def mean_std(values: Iterable[float]) -> tuple[float, float, int]:
    """Mean, sample standard deviation (0 for one value) and count of the finite values."""
    v = np.asarray([x for x in values if x is not None and math.isfinite(x)], float)
    if v.size == 0:
        return math.nan, math.nan, 0
    return float(v.mean()), float(v.std(ddof=1)) if v.size > 1 else 0.0, int(v.size)


def collect(recipe: Recipe, variants: Iterable[str], seeds: Sequence[int]) -> dict[str, list[dict[str, Any]]]:
    """The finished runs' records, per variant."""
    out: dict[str, list[dict[str, Any]]] = {}
    for variant in variants:
        records = []
        for seed in seeds:
            path = run_dir(recipe, variant, seed) / "test_metrics.json"
            if path.exists():
                records.append(json.loads(path.read_text()))
        out[variant] = records
    return out


def summarise(records: list[dict[str, Any]], group: str = "all") -> dict[str, Any]:
    """``{metric: (mean, std, n)}`` of a variant's runs on one group."""
    return {m: mean_std(r["test"].get(group, {}).get(m, math.nan) for r in records) for m in (*METRICS, "count")}


def _fmt(cell: tuple[float, float, int], precision: int = 3) -> str:
    mean, std, n = cell
    if n == 0:
        return "-"
    return f"{mean:.{precision}f} ± {std:.{precision}f}" if n > 1 else f"{mean:.{precision}f}"


def _baseline_lines(metrics: dict[str, dict[str, dict[str, float]]], label: str) -> list[str]:
    lines = [f"### Baselines on {label}", ""]
    lines += ["| predictor | group | samples | " + " | ".join(METRICS) + " | MR_1 |"]
    lines += ["|---|---|---:|" + "---:|" * (len(METRICS) + 1)]
    groups = list(metrics["constant velocity"].keys())
    for name, per_group in metrics.items():
        for group in groups:
            m = per_group.get(group)
            if m is not None:
                cells = " | ".join(f"{m[k]:.3f}" for k in METRICS)
                lines.append(f"| {name} | {group} | {m['count']} | {cells} | {m['MR_1']:.3f} |")
    return [*lines, ""]


def markdown_tables(
    recipe: Recipe, runs: dict[str, list[dict[str, Any]]], baselines: dict[str, Any] | None, tables: Iterable[str]
) -> str:
    """The results as markdown: baselines per group, then each ablation table (overall and manoeuvre subset)."""
    lines: list[str] = []
    header = "| row | seeds | " + " | ".join(METRICS) + " |"
    rule = "|---|---:|" + "---:|" * len(METRICS)
    if baselines:
        sections = [("metrics", f"the {baselines['samples']} test samples the runs are scored on")]
        if baselines.get("metrics_full") is not None and baselines.get("samples_full") != baselines["samples"]:
            sections.append(("metrics_full", f"the whole test split ({baselines['samples_full']} samples)"))
        for key, label in sections:
            lines += _baseline_lines(baselines[key], label)
    for table in tables:
        title, rows = TABLES[table]
        for group, label in (("all", "all test samples"), ("maneuver", "manoeuvre subset")):
            lines += [f"### {title} ({label})", "", header, rule]
            for row, variant in rows:
                records = runs.get(variant, [])
                stats = summarise(records, group)
                cells = " | ".join(_fmt(stats[m]) for m in METRICS)
                lines.append(f"| {row} (`{variant}`) | {len(records)} | {cells} |")
            lines.append("")
        lines += _group_lines(title, rows, runs)
    return "\n".join(lines)


def _group_lines(title: str, rows: list[tuple[str, str]], runs: dict[str, list[dict[str, Any]]]) -> list[str]:
    """brier-minFDE_6 and MR_6 (mean ± std over seeds) of a table's rows in every group (scenario, manoeuvre)."""
    groups: list[str] = []
    for _, variant in rows:
        for record in runs.get(variant, []):
            groups += [g for g in record["test"] if g not in groups]
    if not groups:
        return []
    lines = [f"### {title}: brier-minFDE_6 / MR_6 per group", ""]
    lines += ["| row | " + " | ".join(groups) + " |", "|---|" + "---:|" * len(groups)]
    for row, variant in rows:
        cells = []
        for group in groups:
            stats = summarise(runs.get(variant, []), group)
            cells.append(f"{_fmt(stats['brier-minFDE_6'], 2)} / {_fmt(stats['MR_6'], 2)}")
        lines.append(f"| {row} | " + " | ".join(cells) + " |")
    return [*lines, ""]


def target_checks(runs: dict[str, list[dict[str, Any]]], baselines: dict[str, Any] | None) -> dict[str, Any]:
    """The issue's targets on brier-minFDE_6 (all test samples): FiM <= 0.5 x CV, <= 0.85 x Vanilla, QIRL < C.A. <
    Vanilla. Missing runs give None."""
    key = "brier-minFDE_6"
    fim = summarise(runs.get("full", []))[key][0]
    vanilla = summarise(runs.get("vanilla", []))[key][0]
    ca = summarise(runs.get("cross_attention", []))[key][0]
    cv = baselines["metrics"]["constant velocity"]["all"][key] if baselines else math.nan

    def check(ok: bool, *values: float) -> bool | None:
        return None if any(not math.isfinite(v) for v in values) else bool(ok)

    return {
        "fim": fim,
        "vanilla": vanilla,
        "cross_attention": ca,
        "constant_velocity": cv,
        "fim_over_cv": fim / cv if math.isfinite(fim) and math.isfinite(cv) else None,
        "fim_over_vanilla": fim / vanilla if math.isfinite(fim) and math.isfinite(vanilla) else None,
        "fim <= 0.5 x CV": check(fim <= 0.5 * cv, fim, cv),
        "fim <= 0.85 x Vanilla": check(fim <= 0.85 * vanilla, fim, vanilla),
        "QIRL < C.A. < Vanilla": check(fim < ca < vanilla, fim, ca, vanilla),
    }


# ---------------------------------------------------------------------- CLI
def make_parser() -> argparse.ArgumentParser:
    """The argument parser."""
    p = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--future", choices=sorted(RECIPES), default="3s", help="which recipe (3 s or 6 s future)")
    p.add_argument("--recipe", help="a recipe YAML instead of --future's")
    p.add_argument("--out", help="output folder (default: the recipe's)")
    p.add_argument(
        "--stage", choices=("all", "build", "baselines", "train", "tables", "one", "checkpoint"), default="all"
    )
    p.add_argument("--checkpoint", help="--stage checkpoint: a trained checkpoint to score beside the baselines")
    p.add_argument(
        "--eval-rollouts", type=int, help="--stage checkpoint: GRT rollouts per scene (default: the checkpoint's)"
    )
    p.add_argument("--device", default="cpu", help="--stage checkpoint: where the model runs (cpu, cuda, auto)")
    p.add_argument("--splits", nargs="*", choices=SPLITS, default=list(SPLITS), help="splits to build")
    p.add_argument("--workers", type=int, default=2, help="builder processes")
    p.add_argument("--build-limit", type=int, help="build only the first N episodes of each split (smoke runs)")
    p.add_argument("--tables", nargs="*", choices=sorted(TABLES), default=list(TABLES), help="ablation tables")
    p.add_argument("--variants", nargs="*", choices=sorted(VARIANTS), help="variants (default: the tables')")
    p.add_argument("--seeds", nargs="*", type=int, default=[0, 1, 2])
    p.add_argument("--epochs", type=int, default=Budget.epochs)
    p.add_argument("--max-train-samples", type=int, default=Budget.max_train_samples, help="0 = all")
    p.add_argument("--max-val-samples", type=int, default=Budget.max_val_samples, help="0 = all")
    p.add_argument("--max-test-samples", type=int, default=0, help="0 = all")
    p.add_argument("--batch-size", type=int, default=Budget.batch_size)
    p.add_argument(
        "--threads",
        type=int,
        help=f"torch threads per training run (default {Budget.threads}); with --stage checkpoint, of the scoring "
        "(default: torch's, one per core)",
    )
    p.add_argument("--parallel", type=int, default=2, help="training runs at once")
    p.add_argument("--variant", help=argparse.SUPPRESS)
    p.add_argument("--seed", type=int, help=argparse.SUPPRESS)
    p.add_argument("--no-progress", action="store_true")
    return p


def _variants(args: argparse.Namespace) -> list[str]:
    if args.variants:
        return list(args.variants)
    seen: list[str] = []
    for table in args.tables:
        for _, variant in TABLES[table][1]:
            if variant not in seen:
                seen.append(variant)
    return seen


def _training_threads(args: argparse.Namespace) -> int:
    """``--threads`` for training runs: its value, or :class:`Budget`'s default when not given."""
    return Budget.threads if args.threads is None else args.threads


def _budget(args: argparse.Namespace) -> Budget:
    for name in ("epochs", "batch_size", "threads", "parallel", "workers"):
        if getattr(args, name) is not None and getattr(args, name) < 1:
            raise ValueError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    return Budget(
        epochs=args.epochs,
        max_train_samples=args.max_train_samples or None,
        max_val_samples=args.max_val_samples or None,
        max_test_samples=args.max_test_samples or None,
        batch_size=args.batch_size,
        threads=_training_threads(args),
    )


def score_checkpoint(
    recipe: Recipe,
    checkpoint: str,
    limit: int | None,
    argv: list[str] | None,
    *,
    rollouts: int | None = None,
    device: str = "cpu",
) -> str:
    """Score a trained checkpoint on the recipe's test split beside the baselines, group by group.

    ``rollouts`` replaces the checkpoint's ``qirl.num_rollouts_eval`` (the GRTs sampled per scene and clustered into
    the K modes; the paper evaluates with 256), for a QIRL model. ``device`` is where the model runs (``cuda``
    on a GPU machine, ``auto`` for CUDA where there is one); the baselines and the metrics run on the CPU.

    Writes ``<out>/checkpoint.json`` (the metrics of the model and of every baseline per group) and returns a
    markdown table of brier-minFDE_6 / minFDE_6 / MR_6 per group for the model, constant velocity and the 6-mode
    lane heuristic. How the shipped checkpoint is checked on the scenario types of the benchmark corpus and on
    types it never saw (``configs/bench_highway_unseen.yaml``).
    """
    from fim_predictor.inference import load_predictor

    model, path = load_predictor(checkpoint, device)
    if rollouts is not None:
        qirl = dataclasses.replace(model.config.qirl, num_rollouts_eval=rollouts)
        model.config = dataclasses.replace(model.config, qirl=qirl)
    test = ShardDataset(split_dir(recipe, "test"))
    start = time.perf_counter()
    metrics = evaluate_grouped({"FiM": model_predictor(model), **BASELINES}, test, limit=limit)
    _write_json(
        recipe.out / "checkpoint.json",
        {
            "checkpoint": str(path),
            "eval_rollouts": model.config.qirl.num_rollouts_eval,
            "device": str(next(model.parameters()).device),
            "recipe": str(recipe.path),
            "samples": len(test) if limit is None else min(len(test), limit),
            "seconds": time.perf_counter() - start,
            "date": datetime.now(UTC).isoformat(),
            "machine": machine_line(),
            "command": command_line(__file__, argv),
            "metrics": metrics,
        },
    )
    names = ("FiM", "constant velocity", "lane constant velocity, 6 modes")
    lines = [
        f"Checkpoint {path} ({model.config.qirl.num_rollouts_eval} eval rollouts) on {recipe.name} test samples"
        " (brier-minFDE_6 / minFDE_6 / MR_6):",
        "",
        "| group | samples | " + " | ".join(names) + " | FiM / lane-CV-6 |",
        "|---|---:|" + "---:|" * (len(names) + 1),
    ]
    for group, m in metrics["FiM"].items():
        cells = []
        for name in names:
            g = metrics[name][group]
            cells.append(f"{g['brier-minFDE_6']:.3f} / {g['minFDE_6']:.3f} / {g['MR_6']:.3f}")
        ratio = m["brier-minFDE_6"] / metrics[names[2]][group]["brier-minFDE_6"]
        lines.append(f"| {group} | {m['count']} | " + " | ".join(cells) + f" | {ratio:.2f} |")
    return "\n".join(lines)


def _passthrough(args: argparse.Namespace) -> list[str]:
    """The arguments a child run needs to see the same recipe and budget."""
    out = ["--future", args.future, "--epochs", str(args.epochs), "--batch-size", str(args.batch_size)]
    out += ["--max-train-samples", str(args.max_train_samples), "--max-val-samples", str(args.max_val_samples)]
    out += ["--max-test-samples", str(args.max_test_samples), "--threads", str(_training_threads(args))]
    if args.recipe:
        out += ["--recipe", args.recipe]
    if args.out:
        out += ["--out", args.out]
    return out


def _write_json(path: Path, data: Any) -> None:
    """Write ``data`` as JSON, then rename: a reader never sees half a file, and writers in parallel never share a
    temporary file (its name holds the process id)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(data, indent=1, default=str) + "\n")
    os.replace(tmp, path)


def main(argv: list[str] | None = None) -> int:
    """Run the stages; returns the exit status (2 for bad arguments)."""
    args = make_parser().parse_args(argv)
    try:
        recipe = load_recipe(args.recipe or RECIPES[args.future], args.out)
        budget = _budget(args)
    except ValueError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    variants = _variants(args)
    stages = ("build", "baselines", "train", "tables") if args.stage == "all" else (args.stage,)
    if "one" in stages:
        if args.variant not in VARIANTS or args.seed is None:
            print("error: --stage one needs --variant and --seed", file=sys.stderr)
            return 2
        record = run_one(recipe, args.variant, args.seed, budget)
        print(json.dumps({k: v for k, v in record.items() if k != "test"} | {"all": record["test"]["all"]}, indent=1))
        return 0
    if "checkpoint" in stages:
        if not args.checkpoint:
            print("error: --stage checkpoint needs --checkpoint", file=sys.stderr)
            return 2
        if args.threads is not None:  # two scorings side by side at torch's default oversubscribe the cores
            torch.set_num_threads(args.threads)
        text = score_checkpoint(
            recipe, args.checkpoint, budget.max_test_samples, argv, rollouts=args.eval_rollouts, device=args.device
        )
        print(text)
        return 0
    log_path = recipe.out / "timings.json"
    timings = json.loads(log_path.read_text()) if log_path.exists() else {}
    if "build" in stages:
        horizons = sorted({variant_horizon(v) for v in variants} | {"S"}) if "train" in stages else ["S"]
        for horizon in horizons:
            for split in args.splits:
                if horizon != "S" and split == "test":
                    continue
                summary = build_split(
                    recipe, split, horizon=horizon, workers=args.workers, limit=args.build_limit,
                    progress=not args.no_progress,
                )  # fmt: skip
                timings[f"build/{horizon}/{split}"] = {
                    **summary,
                    "date": datetime.now(UTC).isoformat(),
                    "machine": machine_line(),
                }
                print(f"built {split} (GRT-{horizon}): {summary['samples']} samples in {summary['wall_seconds']:.0f} s")
                _write_json(log_path, timings)
    if "baselines" in stages:
        test = ShardDataset(split_dir(recipe, "test"))
        start = time.perf_counter()
        full = evaluate_grouped(BASELINES, test)
        # The runs are scored on --max-test-samples spread over the test split; the baselines on the same ones
        # (``metrics``, the rows beside the tables) and on all of it (``metrics_full``).
        limit = budget.max_test_samples
        metrics = full if limit is None or limit >= len(test) else evaluate_grouped(BASELINES, test, limit=limit)
        result = {
            "samples": len(test) if limit is None else min(len(test), limit),
            "samples_full": len(test),
            "seconds": time.perf_counter() - start,
            "date": datetime.now(UTC).isoformat(),
            "machine": machine_line(),
            "metrics": metrics,
            "metrics_full": full,
        }
        _write_json(recipe.out / "baselines.json", result)
        cv = metrics["constant velocity"]["all"]
        print(
            f"constant velocity on {cv['count']} test samples: MR_1 {cv['MR_1']:.3f}, minFDE_1 {cv['minFDE_1']:.2f} m"
        )
    if "train" in stages:
        jobs = [(v, s) for s in args.seeds for v in variants]  # seed-major: a cut-short run has whole seeds
        start = time.perf_counter()
        run_many(recipe, jobs, budget, args.parallel, _passthrough(args))
        timings["train"] = {"seconds": time.perf_counter() - start, "jobs": jobs, "budget": dataclasses.asdict(budget)}
        _write_json(log_path, timings)
    if "tables" in stages:
        runs = collect(recipe, VARIANTS, args.seeds)
        path = recipe.out / "baselines.json"
        baselines = json.loads(path.read_text()) if path.exists() else None
        tables = [t for t in args.tables if any(runs.get(v) for _, v in TABLES[t][1])]
        text = markdown_tables(recipe, runs, baselines, tables)
        checks = target_checks(runs, baselines)
        text += "\n### Targets (brier-minFDE_6, all test samples)\n\n" + "\n".join(
            f"- {k}: {v}" for k, v in checks.items()
        )
        summary = {
            "recipe": str(recipe.path),
            "date": datetime.now(UTC).isoformat(),
            "machine": machine_line(),
            "budget": dataclasses.asdict(budget),
            "seeds": args.seeds,
            "tables": {t: TABLES[t] for t in tables},
            "runs": {v: [{k: r[k] for k in r if k != "overrides"} for r in rs] for v, rs in runs.items() if rs},
            "summary": {v: summarise(rs) for v, rs in runs.items() if rs},
            "summary_maneuver": {v: summarise(rs, "maneuver") for v, rs in runs.items() if rs},
            "targets": checks,
            "command": command_line(__file__, argv),
        }
        _write_json(recipe.out / "results.json", summary)
        (recipe.out / "results.md").write_text(text + "\n")
        print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
