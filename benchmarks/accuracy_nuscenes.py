"""Accuracy of FiM on real nuScenes windows: trained from scratch vs fine-tuned from the highway-env model.

Data: the nuScenes v1.0-mini scenes in ScenarioNet format under ``../shared/data/nuscenes_scenarionet`` (or
``$FIM_SHARED_DATA/nuscenes_scenarionet``), cut into the standard 2 Hz windows (4 past keyframes + the current one,
12 future = 6 s) with every vehicle observed over the whole window as a target (the builder's ``--targets all``:
parked cars and the ego vehicle included). The split is by scene, so no window of an evaluation scene is seen in
training; the default is 4 training scenes / 2 evaluation scenes (:data:`DEFAULT_TRAIN`, :data:`DEFAULT_EVAL`).

Models: ``configs/bench_nuscenes.yaml`` (the shipped highway-env model's architecture on the nuScenes grid and
horizon, K = 10), trained for a fixed number of epochs with seeds 0, 1, 2, (a) from scratch and (b) initialised
from ``fim_predictor/assets/fim_highway.pt`` (``train.init_from``: every tensor whose name and shape match; the
grid queries and the horizon-dependent step embeddings / regression head do not, see ``init_from.json`` of each
run). No checkpoint is selected on the evaluation scenes: ``last.pt`` is scored.

Rows, all on the same evaluation samples and batches: the FiM variants (mean +- sample std over the seeds), and
the deterministic baselines :func:`fim_predictor.baselines.constant_velocity` (1 mode, and 10 heading-spread
modes) and :func:`fim_predictor.baselines.lane_constant_velocity` (1 mode, and 10 modes: lane branches, then
heading-spread fill). Metrics: nuScenes convention minADE_k / minFDE_k / MR_k (k = 1, 5, 10; top-k by
probability, miss = max pointwise error >= 2 m), Argoverse-convention brier-minFDE_k (top-k renormalised), and the
expected calibration error ECE_k of the most probable mode (event: it is the best-by-FDE of the top k; 10 equal
bins). A 1-mode baseline is trivially calibrated under that event (ECE 0) and its K = 5 / 10 rows equal K = 1.
``ECE_10@2m`` uses the event "the most probable mode ends within 2 m" instead. The same table is also given for
the targets moving at the current step (speed >= 1 m/s, read from the history only).

Usage::

    .venv/bin/python benchmarks/accuracy_nuscenes.py                 # the benchmark (48 min measured on 2 busy cores)
    .venv/bin/python benchmarks/accuracy_nuscenes.py --quick         # smoke run: 1 tiny split, 2 steps, 1 seed

It writes ``<out>/results.json`` and ``<out>/results.md`` (default ``runs/bench_nuscenes``). Finished runs whose
config is unchanged are reused (``--fresh`` retrains). Not part of CI.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from benchmarks._common import (
    ROOT,
    Predictor,
    command_line,
    load_average,
    model_predictor,
    shared_data_root,
    write_report,
)
from benchmarks._common import baseline_predictors as shared_baselines
from benchmarks._common import machine_info as shared_machine_info
from fim_predictor.checkpoint import load_model
from fim_predictor.data.builder import build_dataset
from fim_predictor.data.dataset import Batch, ShardDataset
from fim_predictor.data.sources import SourceOptions
from fim_predictor.inference import iterate_batches
from fim_predictor.metrics import (
    ArgoverseAccumulator,
    CalibrationAccumulator,
    NuScenesAccumulator,
)
from fim_predictor.training.config import dump, load_config, model_config
from fim_predictor.training.data import sample_config_for

__all__ = [
    "DEFAULT_EVAL",
    "DEFAULT_TRAIN",
    "Predictor",
    "RowScores",
    "baseline_predictors",
    "check_split",
    "find_scenes",
    "machine_info",
    "main",
    "score",
]

DEFAULT_TRAIN = ("scene-0061", "scene-0553", "scene-1077", "scene-1100")
"""Training scenes: singapore-onenorth, boston-seaport, singapore-hollandvillage (x2): both traffic sides."""
DEFAULT_EVAL = ("scene-0796", "scene-1094")
"""Evaluation scenes: singapore-queenstown (a map no training scene uses) and singapore-hollandvillage."""
QUICK_TRAIN = ("scene-1077",)
QUICK_EVAL = ("scene-0796",)
NUSCENES_KS = (1, 5, 10)
ARGOVERSE_KS = (5, 10)
MOVING_SPEED = 1.0  # m/s at the current step: the "moving" subset
CONFIG = ROOT / "configs" / "bench_nuscenes.yaml"
PRETRAINED = ROOT / "fim_predictor" / "assets" / "fim_highway.pt"
VARIANTS = ("scratch", "finetune")
ROW_NAMES = {"scratch": "FiM, from scratch", "finetune": "FiM, fine-tuned from highway-env"}


# ------------------------------------------------------------------------------------------------------ scenes
def find_scenes(root: str | os.PathLike[str]) -> dict[str, Path]:
    """``{scene id: file}`` of every ScenarioNet nuScenes pickle under ``root`` (the id read from the file).

    Raises:
        FileNotFoundError: If ``root`` is not a folder or holds no scenario pickle.
        ValueError: If two files hold the same scene.
    """
    from fim_env.scenes import load_scenarionet

    folder = Path(root)
    if not folder.is_dir():
        raise FileNotFoundError(f"nuScenes data folder {folder} does not exist (set --data or FIM_SHARED_DATA)")
    files = sorted(p for p in folder.rglob("*.pkl") if p.name not in ("dataset_summary.pkl", "dataset_mapping.pkl"))
    if not files:
        raise FileNotFoundError(f"{folder} holds no ScenarioNet scenario pickle (*.pkl)")
    scenes: dict[str, Path] = {}
    for path in files:
        scene_id = str(load_scenarionet(path).scenario_id)
        if scene_id in scenes:
            raise ValueError(f"scene {scene_id} is in both {scenes[scene_id]} and {path}")
        scenes[scene_id] = path
    return scenes


def check_split(train: Sequence[str], evaluate: Sequence[str], available: Sequence[str]) -> None:
    """Check that a split by scene is usable: both sides non-empty, known scenes, no scene on both sides.

    Raises:
        ValueError: Naming the offending scenes and the available ones.
    """
    if not train or not evaluate:
        raise ValueError(
            f"the split needs training and evaluation scenes, got train={list(train)} eval={list(evaluate)}"
        )
    unknown = sorted((set(train) | set(evaluate)) - set(available))
    if unknown:
        raise ValueError(f"unknown scene(s) {unknown}; the data folder holds {sorted(available)}")
    both = sorted(set(train) & set(evaluate))
    if both:
        raise ValueError(f"scene(s) {both} are in both the training and the evaluation split (split by scene)")
    for name, ids in (("train", train), ("eval", evaluate)):
        if len(set(ids)) != len(ids):
            raise ValueError(f"the {name} split lists a scene twice: {list(ids)}")


def build_split(name: str, files: Sequence[Path], config: Any, out: Path) -> ShardDataset:
    """Build (or reuse) the windows of ``files`` into ``out`` and open them.

    Raises:
        ValueError: If the folder holds a build for other files or sample settings, or the split is empty.
    """
    options = SourceOptions(source="scenarionet", inputs=tuple(str(f) for f in files), targets="all")
    build_dataset(options, config, out, units_per_shard=1, workers=1, progress=False)
    dataset = ShardDataset(out)
    if len(dataset) == 0:
        raise ValueError(f"the {name} split ({out}) holds no samples")
    return dataset


def scene_counts(dataset: ShardDataset) -> dict[str, int]:
    """Samples per scene id."""
    counts: dict[str, int] = {}
    for i in range(len(dataset)):
        sid = str(dataset[i].scenario_id)
        counts[sid] = counts.get(sid, 0) + 1
    return dict(sorted(counts.items()))


# ----------------------------------------------------------------------------------------------------- scoring
@dataclass
class RowScores:
    """The accumulators of one table row (nuScenes minADE/minFDE/MR, brier-minFDE, ECE).

    Attributes:
        nuscenes_ks: The k of minADE_k / minFDE_k / MR_k.
        argoverse_ks: The k of brier-minFDE_k and ECE_k (the largest also of ``ECE_k@2m``).
    """

    nuscenes_ks: tuple[int, ...] = NUSCENES_KS
    argoverse_ks: tuple[int, ...] = ARGOVERSE_KS
    nuscenes: NuScenesAccumulator = field(init=False)
    argoverse: dict[int, ArgoverseAccumulator] = field(init=False)
    calibration: dict[int, CalibrationAccumulator] = field(init=False)
    within: CalibrationAccumulator = field(init=False)

    def __post_init__(self) -> None:
        self.nuscenes = NuScenesAccumulator(ks=self.nuscenes_ks)
        self.argoverse = {k: ArgoverseAccumulator(k=k) for k in self.argoverse_ks}
        self.calibration = {k: CalibrationAccumulator(k=k) for k in self.argoverse_ks}
        self.within = CalibrationAccumulator(k=max(self.argoverse_ks), event="within_threshold")

    def update(self, traj: torch.Tensor, prob: torch.Tensor, future: torch.Tensor, mask: torch.Tensor) -> None:
        """Add a batch (float64 on the CPU)."""
        if len(traj) == 0:
            return
        traj, prob = traj.detach().double().cpu(), prob.detach().double().cpu()
        future, mask = future.double().cpu(), mask.cpu()
        self.nuscenes.update(traj, prob, future, mask)
        for k in self.argoverse_ks:
            self.argoverse[k].update(traj, prob, future, mask)
            self.calibration[k].update(traj, prob, future, mask)
        self.within.update(traj, prob, future, mask)

    def result(self) -> dict[str, float]:
        """``{"minADE_5": ..., "MR_10": ..., "brier-minFDE_10": ..., "ECE_10": ..., "ECE_10@2m": ..., "count": n}``."""
        nus = self.nuscenes.compute()
        out: dict[str, float] = {}
        for k in self.nuscenes_ks:
            ade, fde, mr = nus.at(k)
            out |= {f"minADE_{k}": ade, f"minFDE_{k}": fde, f"MR_{k}": mr}
        for k in self.argoverse_ks:
            arg = self.argoverse[k].compute().as_dict()
            out[f"brier-minFDE_{k}"] = float(arg[f"brier-minFDE_{k}"])
            out[f"ECE_{k}"] = float(self.calibration[k].compute().ece)
        out[f"ECE_{max(self.argoverse_ks)}@2m"] = float(self.within.compute().ece)
        out["count"] = float(nus.count)
        return out


def moving_mask(batch: Batch, min_speed: float = MOVING_SPEED) -> torch.Tensor:
    """``[B]`` bool: the target's speed at the current step (velocity features) is at least ``min_speed``."""
    return batch.agent_features[:, 0, -1, 4:6].double().norm(dim=-1) >= min_speed


def baseline_predictors(num_modes: int = 10) -> dict[str, Predictor]:
    """The deterministic baselines of the table, by row name (:func:`benchmarks._common.baseline_predictors`)."""
    return shared_baselines(num_modes)


def score(
    dataset: torch.utils.data.Dataset,
    predictors: dict[str, Predictor],
    *,
    batch_size: int = 32,
    limit: int | None = None,
    nuscenes_ks: tuple[int, ...] = NUSCENES_KS,
    argoverse_ks: tuple[int, ...] = ARGOVERSE_KS,
) -> dict[str, dict[str, dict[str, float]]]:
    """Every predictor on the same batches of ``dataset`` (in order); all samples and the moving subset.

    ``nuscenes_ks`` and ``argoverse_ks`` are the k of the metrics (see :class:`RowScores`).

    Returns:
        ``{row: {"all": metrics, "moving": metrics}}`` (see :meth:`RowScores.result`).
    """
    n = len(dataset) if limit is None else min(limit, len(dataset))  # type: ignore[arg-type]
    subset = dataset if n == len(dataset) else torch.utils.data.Subset(dataset, range(n))  # type: ignore[arg-type]
    ks = {"nuscenes_ks": tuple(nuscenes_ks), "argoverse_ks": tuple(argoverse_ks)}
    rows = {name: (RowScores(**ks), RowScores(**ks)) for name in predictors}
    for batch in iterate_batches(subset, batch_size):
        moving = moving_mask(batch)
        future, mask = batch.future, batch.future_mask
        for name, predict in predictors.items():
            traj, prob = predict(batch)
            traj, prob = traj.cpu(), prob.cpu()
            rows[name][0].update(traj, prob, future, mask)
            rows[name][1].update(traj[moving], prob[moving], future[moving], mask[moving])
    return {name: {"all": a.result(), "moving": m.result()} for name, (a, m) in rows.items()}


# ----------------------------------------------------------------------------------------------------- machine
def machine_info() -> dict[str, Any]:
    """CPU, cores, torch, threads, load average, UTC date, git commit (and whether the tree had changes).

    :func:`benchmarks._common.machine_info` under the key names of this benchmark's results (``date_utc`` without
    the " UTC", ``cores``, ``torch_threads``), which ``accuracy_real.py`` reads too.
    """
    m = shared_machine_info(git=True)
    return {
        "date_utc": m["date"].removesuffix(" UTC"),
        "cpu": m["cpu"],
        "cores": m["cpu_count"],
        "python": m["python"],
        "torch": m["torch"],
        "torch_threads": m["threads"],
        "load_average": m["load_average"],
        "git_commit": m["git_commit"],
        "git_dirty": m["git_dirty"],
    }


# ---------------------------------------------------------------------------------------------------- training
def run_config(
    args: argparse.Namespace, variant: str, seed: int, train_dir: Path, eval_dir: Path, run_dir: Path
) -> dict[str, Any]:
    """The resolved training config of one run."""
    overrides = [
        f"out={json.dumps(str(run_dir))}",
        f"data.train={json.dumps(str(train_dir))}",
        f"data.val={json.dumps(str(eval_dir))}",
        f"train.seed={seed}",
        f"train.threads={args.threads}",
    ]
    if args.epochs is not None:
        overrides.append(f"train.epochs={args.epochs}")
    if args.max_steps is not None:
        overrides.append(f"train.max_steps={args.max_steps}")
    if variant == "finetune":
        overrides.append(f"train.init_from={json.dumps(str(args.init_from))}")
    return load_config(args.config, overrides + list(args.set))


def train_or_reuse(config: dict[str, Any], fresh: bool) -> tuple[dict[str, Any], bool]:
    """Train one run, or reuse a finished run of the same config; returns ``(summary, reused)``."""
    from fim_predictor.training import train

    out = Path(config["out"])
    summary, written = out / "summary.json", out / "config.yaml"
    if (
        not fresh
        and summary.is_file()
        and written.is_file()
        and (out / "last.pt").is_file()
        and written.read_text() == dump(config)
        and summary.stat().st_mtime >= written.stat().st_mtime
    ):
        return json.loads(summary.read_text()), True
    result = train(config)
    return dict(result.__dict__), False


def train_run(
    config: dict[str, Any], variant: str, seed: int, run_dir: Path, *, fresh: bool
) -> tuple[Predictor, dict[str, Any]]:
    """Train one run (or reuse it, :func:`train_or_reuse`): the predictor of its ``last.pt`` and its record.

    The record (for ``results.json``) holds the variant, seed, folder, epochs, steps, training seconds (the stored
    run's when reused), whether it was reused and, for ``finetune``, what ``init_from`` loaded.
    """
    tick = time.perf_counter()
    summary, reused = train_or_reuse(config, fresh)
    wall = time.perf_counter() - tick
    init = None
    if variant == "finetune":
        init = json.loads((run_dir / "init_from.json").read_text())
        init.pop("loaded_names", None)
    record = {
        "variant": variant,
        "seed": seed,
        "out": str(run_dir),
        "epochs": config["train"]["epochs"],
        "steps": summary.get("step"),
        "train_seconds": float(summary.get("seconds", 0.0)) if reused else wall,
        "reused": reused,
        "init_from": init,
    }
    return model_predictor(load_model(run_dir / "last.pt", device="cpu")), record


def aggregate(values: list[float]) -> dict[str, Any]:
    """Mean, sample standard deviation (ddof 1; 0 for one value) and the values."""
    finite = [v for v in values if math.isfinite(v)]
    mean = statistics.fmean(finite) if finite else math.nan
    std = statistics.stdev(finite) if len(finite) > 1 else 0.0
    return {"mean": mean, "std": std, "values": values}


TABLE_COLUMNS = (
    "minADE_5",
    "MR_5",
    "minADE_10",
    "MR_10",
    "minFDE_10",
    "brier-minFDE_5",
    "brier-minFDE_10",
    "ECE_10",
    "ECE_10@2m",
)


def markdown_table(rows: dict[str, dict[str, Any]], part: str, columns: Sequence[str] = TABLE_COLUMNS) -> str:
    """A markdown table of ``columns``: FiM rows as ``mean +- std``, baselines as single values."""
    head = "| row | " + " | ".join(columns) + " | samples |"
    lines = [head, "|---|" + "---:|" * (len(columns) + 1)]
    for name, row in rows.items():
        cells = []
        for col in columns:
            value = row[part][col]
            if isinstance(value, dict):
                cells.append(f"{value['mean']:.3f} ± {value['std']:.3f}")
            else:
                cells.append(f"{value:.3f}")
        count = row[part]["count"]
        count = count["mean"] if isinstance(count, dict) else count
        lines.append(f"| {name} | " + " | ".join(cells) + f" | {int(count)} |")
    return "\n".join(lines)


# -------------------------------------------------------------------------------------------------------- main
def make_parser() -> argparse.ArgumentParser:
    """The argument parser."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", type=Path, help="nuScenes ScenarioNet folder (default: shared data)")
    p.add_argument("--out", type=Path, default=ROOT / "runs" / "bench_nuscenes", help="output folder")
    p.add_argument("--config", type=Path, default=CONFIG, help="training config (default configs/bench_nuscenes.yaml)")
    p.add_argument("--train-scenes", nargs="+", help=f"training scene ids (default {' '.join(DEFAULT_TRAIN)})")
    p.add_argument("--eval-scenes", nargs="+", help=f"evaluation scene ids (default {' '.join(DEFAULT_EVAL)})")
    add_run_options(p)
    p.add_argument("--epochs", type=int, help="training epochs (default: the config's)")
    p.add_argument("--limit", type=int, help="score only the first N evaluation samples")
    p.add_argument(
        "--set", nargs="*", action="extend", default=[], metavar="KEY=VALUE", help="more training config overrides"
    )
    p.add_argument("--quick", action="store_true", help="smoke run: 1 train / 1 eval scene, 2 steps, 1 seed")
    return p


def add_run_options(p: argparse.ArgumentParser) -> None:
    """The training-run options this benchmark shares with ``benchmarks/accuracy_real.py``."""
    p.add_argument("--init-from", type=Path, default=PRETRAINED, help="checkpoint to fine-tune from")
    p.add_argument("--seeds", nargs="+", type=int, help="training seeds (default 0 1 2; --quick: 0)")
    p.add_argument("--variants", nargs="+", choices=VARIANTS, default=list(VARIANTS))
    p.add_argument("--max-steps", type=int, help="stop each run after this many steps")
    p.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    p.add_argument("--batch-size", type=int, default=32, help="evaluation batch size")
    p.add_argument("--fresh", action="store_true", help="retrain runs even if a finished run of the config exists")


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """Run the benchmark; returns the results (also written to ``<out>/results.json`` and ``results.md``)."""
    args = make_parser().parse_args(argv)
    if args.quick:
        args.train_scenes = args.train_scenes or list(QUICK_TRAIN)
        args.eval_scenes = args.eval_scenes or list(QUICK_EVAL)
        args.seeds = args.seeds or [0]
        args.max_steps = args.max_steps or 2
        args.limit = args.limit or 48
        args.set = [*args.set, "train.val_batch_size=64", "model.qirl.num_rollouts_eval=16"]
    args.seeds = args.seeds or [0, 1, 2]
    torch.set_num_threads(args.threads)
    start = time.perf_counter()
    machine = machine_info()
    data = args.data or shared_data_root() / "nuscenes_scenarionet"
    scenes = find_scenes(data)
    train_ids = list(args.train_scenes or DEFAULT_TRAIN)
    eval_ids = list(args.eval_scenes or DEFAULT_EVAL)
    check_split(train_ids, eval_ids, list(scenes))

    probe = run_config(args, "scratch", 0, Path("-"), Path("-"), Path("-"))
    sample_cfg = sample_config_for(model_config(probe), probe["data"])
    out = Path(args.out)
    data_dir = out / "data"
    train_dir = data_dir / ("train_" + "_".join(sorted(train_ids)))
    eval_dir = data_dir / ("eval_" + "_".join(sorted(eval_ids)))
    train_set = build_split("train", [scenes[s] for s in train_ids], sample_cfg, train_dir)
    eval_set = build_split("eval", [scenes[s] for s in eval_ids], sample_cfg, eval_dir)
    train_counts, eval_counts = scene_counts(train_set), scene_counts(eval_set)
    if set(train_counts) & set(eval_counts):  # the samples themselves: no scene on both sides
        raise RuntimeError(f"scenes {sorted(set(train_counts) & set(eval_counts))} have samples in both splits")
    print(f"split by scene: train {train_counts} ({len(train_set)}), eval {eval_counts} ({len(eval_set)})", flush=True)

    runs: list[dict[str, Any]] = []
    predictors: dict[str, Predictor] = {}
    train_seconds = 0.0
    for variant in args.variants:
        for seed in args.seeds:
            run_dir = out / "runs" / f"{variant}_seed{seed}"
            config = run_config(args, variant, seed, train_dir, eval_dir, run_dir)
            predictors[f"{variant}/{seed}"], record = train_run(config, variant, seed, run_dir, fresh=args.fresh)
            train_seconds += record["train_seconds"]
            runs.append(record)
            print(f"{variant} seed {seed}: {record['steps']} steps, {record['train_seconds']:.0f} s", flush=True)
    tick = time.perf_counter()
    scored = score(eval_set, {**predictors, **baseline_predictors()}, batch_size=args.batch_size, limit=args.limit)
    eval_seconds = time.perf_counter() - tick

    rows: dict[str, dict[str, Any]] = {}
    for variant in args.variants:
        per_seed = [scored[f"{variant}/{s}"] for s in args.seeds]
        rows[ROW_NAMES[variant]] = {
            part: {key: aggregate([r[part][key] for r in per_seed]) for key in per_seed[0][part]}
            for part in ("all", "moving")
        }
    for name in baseline_predictors():
        rows[name] = scored[name]
    cfg = run_config(args, "scratch", args.seeds[0], train_dir, eval_dir, Path("-"))
    results: dict[str, Any] = {
        "benchmark": "benchmarks/accuracy_nuscenes.py",
        "command": command_line(__file__, argv),
        "machine": machine,
        "split": {"by": "scene", "train": train_counts, "eval": eval_counts, "data": str(data)},
        "seeds": list(args.seeds),
        "epochs": cfg["train"]["epochs"],
        "max_steps": cfg["train"]["max_steps"],
        "config": str(args.config),
        "init_from": str(args.init_from),
        "runs": runs,
        "rows": rows,
        "eval_limit": args.limit,
        "train_seconds_total": train_seconds,
        "eval_seconds": eval_seconds,
        "wall_seconds": time.perf_counter() - start,
        "load_average_end": load_average(),
    }
    write_report(out, results, render_markdown(results))
    return results


def render_markdown(results: dict[str, Any]) -> str:
    """The results as markdown: header line, split, the two tables."""
    m = results["machine"]
    split = results["split"]
    steps = sorted({r["steps"] for r in results["runs"]})
    dirty = " (with local changes)" if m["git_dirty"] else ""
    head = (
        f"{m['date_utc']} UTC, {m['cpu']} ({m['cores']} cores, shared), torch {m['torch']} with "
        f"{m['torch_threads']} thread(s), load average {m['load_average']:.1f} at start / "
        f"{results['load_average_end']:.1f} at the end; git {m['git_commit']}{dirty}. "
        f"`{results['command']}`. Split by scene: train {split['train']}, evaluate {split['eval']} (samples per "
        f"scene). Seeds {results['seeds']}, {results['epochs']} epochs ({', '.join(map(str, steps))} steps per run), "
        f"last.pt scored. Training wall time {results['train_seconds_total'] / 60:.1f} min in all, evaluation "
        f"{results['eval_seconds']:.0f} s, total {results['wall_seconds'] / 60:.1f} min."
    )
    return (
        head
        + "\n\nAll targets (mean ± sample std over seeds for FiM; baselines are deterministic):\n\n"
        + markdown_table(results["rows"], "all")
        + f"\n\nTargets moving at the current step (speed >= {MOVING_SPEED:g} m/s):\n\n"
        + markdown_table(results["rows"], "moving")
        + "\n"
    )


if __name__ == "__main__":
    main()
