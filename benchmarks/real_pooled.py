"""One FiM for every real 10 Hz dataset (issue 30): pooled fine-tuning with early stopping, scored per dataset.

Every 10 Hz source of the shared data (``../shared/data`` or ``$FIM_SHARED_DATA``) is cut into windows at **its own
history** (steps up to and including the current one) and 3 s (30 steps) of future, and split three ways, by scene
or by time (never by window of one track):

* ``waymo``: 1.1 s of history (11 steps; the official current step of a Waymo scenario is its 11th), a window
  every 0.5 s. The ScenarioNet scenario ``2a1e44d405a6833f`` trains on its windows ending by step
  :data:`WAYMO_VAL_FROM` and validates on those starting there; the TFRecord scenario ``637f20cafde22ff8``
  evaluates (``benchmarks/accuracy_real.py``'s split by scene).
* ``interaction``: 1 s (10 frames, the INTERACTION benchmark's), a window every 1 s; by time: the first 60 % of
  the recording trains, the next 15 % validates, the last 25 % evaluates (the evaluation part of
  ``accuracy_real.py``); windows across a boundary are dropped.
* ``ngsim``: 1 s (10 steps), a window every 0.5 s; US 101 trains on its windows ending by step
  :data:`NGSIM_VAL_FROM` and validates on the later ones; Lankershim evaluates (by scene).
* ``av2``: the one Argoverse 2 scenario at the model's 2 s (20 of its 50 history steps); by time: windows ending by
  step :data:`AV2_EVAL_FROM` train, those starting there evaluate (one scenario gives no third part; it has no
  validation windows).

The strides above are those of the validation and evaluation windows; training windows are cut every
:data:`TRAIN_STRIDE` (0.2 s) in every dataset, so each recorded second trains alike (``--train-stride own``: each
dataset's own stride, the recipes before the fifth). A window shorter than the model's 2 s is padded at its start
(``fim_env.sample.build_sample``). The pooled training and validation shards hold every dataset's training /
validation windows; each dataset's evaluation windows are scored alone and all together (``pooled``).

Rows, on the same evaluation samples and batches: **zero-shot** (the shipped highway-env file, untrained here),
**from scratch** and **fine-tuned** from the highway-env file (``configs/real.yaml``: history truncation, a
validation every epoch, early stopping; ``best.pt`` scored), seeds 0, 1, 2; constant velocity and lane-CV with 1
and 6 modes. ``--ship`` then picks, by the pooled validation figure alone (the lowest best ``brier-minFDE_6`` of
the runs; ties: fine-tuned, then the lower seed), one run, fits its temperature on the pooled validation split,
exports it to ``fim_predictor/assets/fim_real.pt`` (``--checkpoint real``), writes ``<out>/ship.json`` and scores the
exported file as one more row.

Usage::

    .venv/bin/python benchmarks/real_pooled.py                       # build, train 6 runs, score (1 h+ of 1 core)
    .venv/bin/python benchmarks/real_pooled.py --ship                # ... and ship the run chosen on validation
    .venv/bin/python benchmarks/real_pooled.py --quick               # smoke run: 2 windows per split, 2 steps

It writes ``<out>/results.json`` and ``results.md`` (default ``runs/bench_real_pooled``); shards and finished runs
are reused as in ``accuracy_real.py``. Not part of CI (``tests/test_real_pooled.py`` runs ``--quick``).
"""

from __future__ import annotations

import argparse
import functools
import json
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from torch.utils.data import ConcatDataset

from benchmarks import accuracy_nuscenes as nus
from benchmarks import accuracy_real as real
from benchmarks._common import (
    ROOT,
    command_line,
    load_average,
    model_predictor,
    shared_data_root,
    write_report,
)
from fim_env.sample import SampleConfig
from fim_predictor.checkpoint import SHIPPED, load_model
from fim_predictor.data.dataset import ShardDataset

__all__ = ["DATASETS", "HISTORY", "PooledSplit", "add_run_options", "choose_run", "main", "plan_dataset"]

CONFIG = ROOT / "configs" / "real.yaml"
FUTURE = 30
"""Future steps of every window (3 s at 10 Hz): the model's."""
HISTORY = {"waymo": 11, "interaction": 10, "ngsim": 10, "av2": 20}
"""Each dataset's own history in steps (the current one included)."""
DATASETS = tuple(HISTORY)
WAYMO_VAL_FROM = 50
"""Waymo ScenarioNet scenario: training windows end by this step, validation windows start at it (91 steps)."""
NGSIM_VAL_FROM = 60
"""US 101: training windows end by this step, validation windows start at it (101 steps)."""
AV2_EVAL_FROM = 60
"""The AV2 scenario: training windows end by this step, evaluation windows start at it (110 steps)."""
INTERACTION_PARTS = (0.60, 0.75)
"""INTERACTION: the shares of the recording (from its first frame, whole seconds) where validation and evaluation
begin."""
TRAIN_STRIDE = 0.2
"""Seconds between training windows in every dataset (the fifth recipe, ``configs/real.yaml``); validation and
evaluation windows keep each dataset's own stride (0.5 s; INTERACTION 1 s)."""
VARIANTS = ("scratch", "finetune")
ROWS = {
    "zeroshot": "FiM, zero-shot (highway-env file)",
    **nus.ROW_NAMES,
    "shipped": "FiM, the shipped real file (calibrated)",
}


@dataclass
class PooledSplit:
    """One dataset's training, validation and evaluation windows (:class:`benchmarks.accuracy_real.Window`)."""

    name: str
    history: int
    description: str
    train: list[real.Window] = field(default_factory=list)
    val: list[real.Window] = field(default_factory=list)
    eval: list[real.Window] = field(default_factory=list)
    skipped: dict[str, int] = field(default_factory=dict)
    examples: list[str] = field(default_factory=list)
    dropped: int = 0


def _by_time(split: PooledSplit, windows: list[real.Window], boundary: int) -> tuple[list, list]:
    before, after, dropped = real.split_by_time(windows, boundary)
    split.dropped += dropped
    return before, after


def _native(scene, recording: str, history: int, stride: int = real.WINDOW_STRIDE_10HZ) -> list[real.Window]:
    return real.native_windows(scene, recording, history, FUTURE, 10.0, stride)


def _strides(train_stride: int | None, default: int) -> tuple[int, str]:
    """``(steps between training windows, the words for them)``: ``train_stride`` or the dataset's own stride."""
    steps = default if train_stride is None else train_stride
    return steps, ("" if steps == default else f"; training windows every {steps / 10:g} s")


def _both_strides(
    split: PooledSplit, what: str, read: Callable[[int], list[real.Window]], own: int, train: int
) -> tuple[list[real.Window], list[real.Window]]:
    """``(windows at the dataset's own stride, windows at the training stride)`` of ``read(stride)``.

    A recording that cannot be read is counted once in ``split``, not once a stride.
    """
    skipped = sum(split.skipped.values())
    windows = real.read_counted(split, what, lambda: read(own))
    if train == own:
        return windows, windows
    if sum(split.skipped.values()) > skipped:
        return windows, []
    return windows, real.read_counted(split, what, lambda: read(train))


def _dense_train(windows: list[real.Window], boundary: int) -> list[real.Window]:
    """The windows ending by ``boundary`` (the training part) of a cut at the training stride."""
    return real.split_by_time(windows, boundary)[0]


def plan_waymo(root: Path, train_stride: int | None = None) -> PooledSplit:
    from fim_env.scenes import iter_womd, load_scenarionet

    h = HISTORY["waymo"]
    dense, words = _strides(train_stride, real.WINDOW_STRIDE_10HZ)
    split = PooledSplit(
        "waymo",
        h,
        f"by scene: {real.WAYMO_TRAIN} (ScenarioNet) trains on windows ending by step {WAYMO_VAL_FROM} and validates "
        f"on those starting there; {real.WAYMO_EVAL} (TFRecord) evaluates; 1.1 s history, a window every 0.5 s" + words,
    )

    scenes = functools.cache(lambda: [load_scenarionet(p) for p in sorted((root / "waymo_scenarionet").glob("*.pkl"))])

    def pickles(stride: int) -> list[real.Window]:
        return [w for scene in scenes() for w in _native(scene, str(scene.scenario_id), h, stride)]

    def tfrecords() -> list[real.Window]:
        return [
            w
            for path in sorted((root / "waymo_open_motion").glob("*.tfrecord*"))
            for scene in iter_womd(path)
            for w in _native(scene, str(scene.scenario_id), h)
        ]

    windows, training = _both_strides(split, "waymo_scenarionet", pickles, real.WINDOW_STRIDE_10HZ, dense)
    _, split.val = _by_time(split, windows, WAYMO_VAL_FROM)
    split.train = _dense_train(training, WAYMO_VAL_FROM)
    split.eval = real.read_counted(split, "waymo_open_motion", tfrecords)
    return split


def plan_interaction(root: Path, train_stride: int | None = None) -> PooledSplit:
    from fim_env.scenes import load_interaction

    h = HISTORY["interaction"]
    dense, words = _strides(train_stride, real.INTERACTION_STRIDE)
    split = PooledSplit("interaction", h, "")
    parts = []
    for path in sorted((root / "interaction" / "recorded_trackfiles").rglob("vehicle_tracks_*.csv")):

        def read(stride: int, p: Path = path) -> list[real.Window]:
            out = []
            for scene in load_interaction(p, history_steps=h, future_steps=FUTURE, stride=stride):
                start = int(scene.metadata["first_frame"])
                recording = f"{scene.metadata['location']}/{p.stem}"
                out.append(real.Window(recording, start, start + scene.num_steps, scene, scene.target_indices))
            return out

        windows, training = _both_strides(split, str(path), read, real.INTERACTION_STRIDE, dense)
        if not windows:
            continue
        first, last = min(w.start for w in windows), max(w.stop for w in windows)
        rate = windows[0].scene.frame_rate
        val_at, eval_at = (first + round(round(f * (last - first) / rate) * rate) for f in INTERACTION_PARTS)
        _, rest = _by_time(split, windows, val_at)
        val, evaluate = _by_time(split, rest, eval_at)
        split.train += _dense_train(training, val_at)
        split.val += val
        split.eval += evaluate
        parts.append(
            f"{windows[0].recording}: frames [{first}, {val_at}) train, [{val_at}, {eval_at}) validate, "
            f"[{eval_at}, {last}) evaluate"
        )
    split.description = f"by time: {'; '.join(parts) or 'no recording'}; 1 s history, a window every 1 s" + words
    return split


def plan_ngsim(root: Path, train_stride: int | None = None) -> PooledSplit:
    from fim_env.scenes import load_commonroad

    h = HISTORY["ngsim"]
    dense, words = _strides(train_stride, real.WINDOW_STRIDE_10HZ)
    split = PooledSplit(
        "ngsim",
        h,
        f"by scene: {real.NGSIM_TRAIN} trains on windows ending by step {NGSIM_VAL_FROM} and validates on the later "
        f"ones; {real.NGSIM_EVAL} evaluates; 1 s history, a window every 0.5 s" + words,
    )
    folder = root / "commonroad_ngsim"

    load = functools.cache(lambda name: load_commonroad(folder / f"{name}.xml"))

    def read(name: str, stride: int = real.WINDOW_STRIDE_10HZ) -> list[real.Window]:
        return _native(load(name), name, h, stride)

    own = real.WINDOW_STRIDE_10HZ
    windows, training = _both_strides(split, real.NGSIM_TRAIN, lambda s: read(real.NGSIM_TRAIN, s), own, dense)
    _, split.val = _by_time(split, windows, NGSIM_VAL_FROM)
    split.train = _dense_train(training, NGSIM_VAL_FROM)
    split.eval = real.read_counted(split, real.NGSIM_EVAL, lambda: read(real.NGSIM_EVAL))
    return split


def plan_av2(root: Path, train_stride: int | None = None) -> PooledSplit:
    from fim_env.scenes import load_av2

    h = HISTORY["av2"]
    dense, words = _strides(train_stride, real.WINDOW_STRIDE_10HZ)
    split = PooledSplit(
        "av2",
        h,
        f"by time: the scenario's windows ending by step {AV2_EVAL_FROM} train, those starting there evaluate; the "
        "model's 2 s of history, a window every 0.5 s; no validation windows" + words,
    )

    paths = sorted((root / "argoverse2" / "forecasting_scenarios").rglob("scenario_*.parquet"))
    scenes = functools.cache(lambda: [load_av2(path) for path in paths])  # each window sets its own current step

    def read(stride: int) -> list[real.Window]:
        return [w for scene in scenes() for w in _native(scene, str(scene.scenario_id), h, stride)]

    windows, training = _both_strides(split, "argoverse2", read, real.WINDOW_STRIDE_10HZ, dense)
    _, split.eval = _by_time(split, windows, AV2_EVAL_FROM)
    split.train = _dense_train(training, AV2_EVAL_FROM)
    return split


PLANS: dict[str, Callable[..., PooledSplit]] = {
    "waymo": plan_waymo,
    "interaction": plan_interaction,
    "ngsim": plan_ngsim,
    "av2": plan_av2,
}


def plan_dataset(name: str, root: Path, *, quick: bool = False, train_stride: int | None = None) -> PooledSplit:
    """The checked three-way split of one dataset (``quick``: the first windows of each part).

    ``train_stride``: steps (10 Hz) between the starts of training windows; None: the dataset's own stride (0.5 s,
    INTERACTION 1 s). Validation and evaluation windows keep the dataset's own stride either way.

    Raises:
        ValueError: If an evaluation or validation window shares a recording (split by scene) or a step (by time)
            with a training window, or evaluation with validation.
    """
    split = PLANS[name](root, train_stride)
    by = "time" if name in ("interaction", "av2") else "scene"
    real.check_disjoint(split.train, split.eval, by)
    real.check_disjoint(split.train, split.val, "time")
    real.check_disjoint(split.val, split.eval, by)
    if quick:
        n = real.QUICK_WINDOWS
        split.train, split.val, split.eval = split.train[:n], split.val[:n], split.eval[:n]
    return split


def _train_stride_steps(text: str | None) -> int | None:
    """``--train-stride`` in 10 Hz steps (every pooled dataset is 10 Hz); None for ``own`` (each dataset's stride).

    Raises:
        SystemExit: For a stride that is not ``own`` or a positive multiple of 0.1 s.
    """
    if text is None or text == "own":
        return None
    try:
        seconds = float(text)
    except ValueError:
        seconds = math.nan
    steps = round(seconds * 10) if math.isfinite(seconds) else 0
    if steps < 1 or abs(steps - seconds * 10) > 1e-6:
        raise SystemExit(f"error: --train-stride must be 'own' or a positive multiple of 0.1 s, got {text!r}")
    return steps


def choose_run(runs: list[dict[str, Any]]) -> dict[str, Any]:
    """The run to ship: the lowest best validation figure; ties: fine-tuned first, then the lower seed.

    Raises:
        ValueError: If no run has a finite validation figure.
    """
    finite = [r for r in runs if r.get("val_best") is not None and math.isfinite(r["val_best"])]
    if not finite:
        raise ValueError("no run has a finite validation figure to choose by")
    return min(finite, key=lambda r: (r["val_best"], r["variant"] != "finetune", r["seed"]))


# ------------------------------------------------------------------------------------------------------- running
def _run_args(args: argparse.Namespace) -> argparse.Namespace:
    return argparse.Namespace(
        config=args.config,
        epochs=args.epochs,
        max_steps=args.max_steps,
        init_from=args.init_from,
        set=list(args.set),
        threads=args.threads,
    )


def _train(args: argparse.Namespace, variant: str, seed: int, train_dir: Path, val_dir: Path, out: Path) -> dict:
    run_dir = out / "runs" / f"{variant}_seed{seed}"
    config = nus.run_config(_run_args(args), variant, seed, train_dir, val_dir, run_dir)
    if variant == "scratch":  # the recipe's warm start is the fine-tuning; from scratch trains at a scratch rate
        config["train"]["init_from"] = None
        config["optim"]["lr"] = args.scratch_lr
    tick = time.perf_counter()
    summary, reused = nus.train_or_reuse(config, args.fresh)
    return {
        "variant": variant,
        "seed": seed,
        "out": str(run_dir),
        "steps": summary.get("step"),
        "epoch": summary.get("epoch"),
        "stopped_early": summary.get("stopped_early"),
        "val_best": summary.get("best"),
        "train_seconds": float(summary.get("seconds", 0.0)) if reused else time.perf_counter() - tick,
        "reused": reused,
    }


def _describe(split: PooledSplit, infos: dict[str, dict]) -> dict[str, Any]:
    return {
        "history_steps": split.history,
        "description": split.description,
        "windows": {part: infos[part]["windows"] for part in infos},
        "samples": {part: infos[part]["samples"] for part in infos},
        "skipped_samples": {part: infos[part]["skipped"] for part in infos},
        "unreadable": split.skipped,
        "unreadable_examples": split.examples,
        "dropped_across_boundary": split.dropped,
        "recordings": {part: real.recording_counts(getattr(split, part)) for part in ("train", "val", "eval")},
    }


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """Run the benchmark; returns the results (also written to ``<out>/results.json`` and ``results.md``)."""
    args = make_parser().parse_args(argv)
    real.run_defaults(args)
    start = time.perf_counter()
    machine = nus.machine_info()
    root = Path(args.data) if args.data else shared_data_root()
    out = Path(args.out)
    sample: SampleConfig = real.config_samples(args.config)
    names = [n for v in args.datasets for n in v.split(",") if n]
    unknown = sorted(set(names) - set(DATASETS))
    if unknown:
        raise SystemExit(f"error: unknown dataset(s) {unknown}; choose from {', '.join(DATASETS)}")

    splits: dict[str, PooledSplit] = {}
    described: dict[str, Any] = {}
    evals: dict[str, ShardDataset] = {}
    pooled: dict[str, list[real.Window]] = {"train": [], "val": []}
    train_stride = _train_stride_steps(args.train_stride)
    for name in names:
        try:
            split = plan_dataset(name, root, quick=args.quick, train_stride=train_stride)
        except Exception as error:  # noqa: BLE001 - one dataset failing must not lose the others
            described[name] = {"error": f"{type(error).__name__}: {error}"}
            print(f"[{name}] FAILED: {described[name]['error']}", flush=True)
            continue
        splits[name] = split
        infos = {}
        for part in ("train", "val", "eval"):
            folder, infos[part] = real.write_windows(getattr(split, part), sample, out / "data", f"{name}_{part}")
            if part == "eval" and infos[part]["samples"]:
                evals[name] = ShardDataset(folder)
        pooled["train"] += split.train
        pooled["val"] += split.val
        described[name] = _describe(split, infos)
        print(f"[{name}] {split.description}; samples {described[name]['samples']}", flush=True)
    train_dir, train_info = real.write_windows(pooled["train"], sample, out / "data", "pooled_train")
    val_dir, val_info = real.write_windows(pooled["val"], sample, out / "data", "pooled_val")
    if not train_info["samples"] or not val_info["samples"] or not evals:
        raise SystemExit(f"error: too few samples: train {train_info}, val {val_info}, evaluation sets {list(evals)}")

    runs = []
    for variant in args.variants:
        for seed in args.seeds:
            record = _train(args, variant, seed, train_dir, val_dir, out)
            runs.append(record)
            print(
                f"[pooled] {variant} seed {seed}: {record['steps']} steps, val best {record['val_best']}, "
                f"stopped early {record['stopped_early']}, {record['train_seconds']:.0f} s",
                flush=True,
            )
    predictors = {"zeroshot/0": model_predictor(load_model(args.init_from, device="cpu"))}
    for r in runs:
        predictors[f"{r['variant']}/{r['seed']}"] = model_predictor(
            load_model(Path(r["out"]) / "best.pt", device="cpu")
        )
    shipped = Path(args.ship_to or SHIPPED["real"])
    if args.ship:  # the file as shipped (calibrated) gets a row of its own; its run is among the rows above
        results_ship = ship(choose_run(runs), val_dir, out, args)
        predictors["shipped/0"] = model_predictor(load_model(shipped, device="cpu"))
    predictors |= nus.baseline_predictors(6)

    tick = time.perf_counter()
    scored: dict[str, Any] = {}
    for name, dataset in [*evals.items(), ("pooled", ConcatDataset(list(evals.values())))]:
        scored[name] = _rows(
            nus.score(dataset, predictors, batch_size=args.batch_size, nuscenes_ks=(1, 6), argoverse_ks=(6,)), args
        )
    eval_seconds = time.perf_counter() - tick
    results: dict[str, Any] = {
        "benchmark": "benchmarks/real_pooled.py",
        "command": command_line(__file__, argv),
        "machine": machine,
        "config": str(args.config),
        "seeds": list(args.seeds),
        "variants": list(args.variants),
        "init_from": str(args.init_from),
        "train_stride": args.train_stride,
        "data": str(root),
        "datasets": described,
        "pooled": {"train": train_info, "val": val_info, "train_dir": str(train_dir), "val_dir": str(val_dir)},
        "runs": runs,
        "scores": scored,
        "verdict": {name: verdict(rows) for name, rows in scored.items()},
        "eval_seconds": eval_seconds,
    }
    if args.ship:
        results["ship"] = results_ship
    results["wall_seconds"] = time.perf_counter() - start
    results["load_average_end"] = load_average()
    write_report(out, results, render_markdown(results))
    return results


def _rows(scored: dict[str, Any], args: argparse.Namespace) -> dict[str, Any]:
    rows: dict[str, Any] = {}
    groups = [("zeroshot", [0])] + [(v, args.seeds) for v in args.variants] + [("shipped", [0])]
    for variant, seeds in groups:
        per_seed = [scored[f"{variant}/{s}"] for s in seeds if f"{variant}/{s}" in scored]
        if per_seed:
            rows[ROWS[variant]] = {
                part: {key: nus.aggregate([r[part][key] for r in per_seed]) for key in per_seed[0][part]}
                for part in ("all", "moving")
            }
    for name in nus.baseline_predictors(6):
        rows[name] = scored[name]
    return rows


def verdict(rows: dict[str, Any]) -> dict[str, Any]:
    """Each FiM row's brier-minFDE_6 as a ratio to constant velocity (1 mode) and whether it beats CV and lane-CV-6."""

    def value(row: dict[str, Any]) -> float:
        v = row["all"]["brier-minFDE_6"]
        return float(v["mean"] if isinstance(v, dict) else v)

    cv = next(n for n in rows if n.startswith("constant velocity") and "6" not in n)
    lane = next(n for n in rows if "lane" in n and "6" in n)
    return {
        name: {
            "brier-minFDE_6": value(rows[name]),
            "vs_cv": value(rows[name]) / value(rows[cv]),
            "vs_lane_cv_6": value(rows[name]) / value(rows[lane]),
            "beats_cv": value(rows[name]) < value(rows[cv]),
            "beats_lane_cv_6": value(rows[name]) < value(rows[lane]),
        }
        for name in rows
        if name.startswith("FiM")
    } | {"baselines": {"cv": cv, "lane_cv_6": lane}}


def ship(run: dict[str, Any], val_dir: Path, out: Path, args: argparse.Namespace) -> dict[str, Any]:
    """Calibrate the chosen run's best.pt on the pooled validation split and export it as the shipped real file."""
    from fim_predictor.export import export_weights
    from fim_predictor.temperature import main as calibrate

    best = Path(run["out"]) / "best.pt"
    calibrated = Path(run["out"]) / "calibrated.pt"
    code = calibrate(
        ["--checkpoint", str(best), "--data", str(val_dir), "--out", str(calibrated), "--threads", str(args.threads)]
    )
    if code:
        raise SystemExit(f"error: calibrating {best} failed ({code})")
    target = args.ship_to or SHIPPED["real"]
    export_weights(calibrated, target)
    record = {
        "run": run,
        "rule": choose_run.__doc__.splitlines()[0],
        "calibrated": str(calibrated),
        "shipped": str(target),
        "bytes": target.stat().st_size,
    }
    (out / "ship.json").write_text(json.dumps(record, indent=1))
    return record


def add_run_options(p: argparse.ArgumentParser, *, out: Path, config: Path, ship: str, ship_to: str) -> None:
    """The options of a benchmark that trains, scores and ships runs (this one and ``real_nuscenes.py``).

    Args:
        p: The parser.
        out: The default output folder.
        config: The default recipe.
        ship: Help of ``--ship``.
        ship_to: Help of ``--ship-to``.
    """
    p.add_argument("--data", type=Path, help="shared data folder (default: $FIM_SHARED_DATA or ../shared/data)")
    p.add_argument("--out", type=Path, default=out, help="output folder")
    p.add_argument("--config", type=Path, default=config, help=f"the recipe (default {config.relative_to(ROOT)})")
    p.add_argument("--init-from", type=Path, default=SHIPPED["highway"], help="the pretrained file (fine-tuning)")
    p.add_argument("--seeds", nargs="+", type=int, help="training seeds (default 0 1 2; --quick: 0)")
    p.add_argument("--variants", nargs="+", choices=VARIANTS, default=list(VARIANTS))
    p.add_argument("--scratch-lr", type=float, default=3e-3, help="peak learning rate from scratch (default 3e-3)")
    p.add_argument("--epochs", type=int, help="epochs at most (default: the recipe's)")
    p.add_argument("--max-steps", type=int, help="stop each run after this many steps")
    p.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    p.add_argument("--batch-size", type=int, default=32, help="evaluation batch size")
    p.add_argument("--fresh", action="store_true", help="retrain runs even if a finished run of the config exists")
    p.add_argument("--set", nargs="*", action="extend", default=[], metavar="KEY=VALUE", help="config overrides")
    p.add_argument("--ship", action="store_true", help=ship)
    p.add_argument("--ship-to", type=Path, help=ship_to)
    p.add_argument("--quick", action="store_true", help="smoke run: 2 windows per split, 2 steps, 1 seed")


def make_parser() -> argparse.ArgumentParser:
    """The argument parser."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_run_options(
        p,
        out=ROOT / "runs" / "bench_real_pooled",
        config=CONFIG,
        ship="export the run chosen on validation as fim_real.pt",
        ship_to="export there instead of fim_predictor/assets/fim_real.pt",
    )
    p.add_argument("--datasets", nargs="+", default=[",".join(DATASETS)], help="comma-separated (default: all)")
    p.add_argument(
        "--train-stride",
        default=str(TRAIN_STRIDE),
        metavar="SECONDS|own",
        help=f"seconds between training windows, a multiple of 0.1 (default {TRAIN_STRIDE:g}, the recipe's; 'own': "
        "each dataset's own, 0.5 s and INTERACTION's 1 s); validation and evaluation windows keep their own",
    )
    return p


def _fmt_cell(value: Any) -> str:
    return f"{value['mean']:.3f} ± {value['std']:.3f}" if isinstance(value, dict) else f"{value:.3f}"


def render_markdown(results: dict[str, Any]) -> str:
    """Machine line, the splits, the runs, and per dataset (and pooled) the table and the ratios."""
    m = results["machine"]
    parts = [
        f"{m['date_utc']} UTC, {m['cpu']} ({m['cores']} cores, shared), torch {m['torch']} with {m['torch_threads']} "
        f"thread(s); git {m['git_commit']}{' (with local changes)' if m['git_dirty'] else ''}. "
        f"`{results['command']}`. Seeds {results['seeds']}, best.pt (by pooled validation) scored; total "
        f"{results['wall_seconds'] / 60:.1f} min. FiM rows: mean ± sample std over the seeds.",
        "| dataset | history | split | samples train / val / eval |\n|---|---:|---|---|",
    ]
    for name, d in results["datasets"].items():
        if "error" in d:
            parts[-1] += f"\n| {name} | - | FAILED: {d['error']} | - |"
            continue
        s = d["samples"]
        parts[-1] += (
            f"\n| {name} | {d['history_steps']} | {d['description']} | {s['train']} / {s['val']} / {s['eval']} |"
        )
    runs = "\n".join(
        f"| {r['variant']} | {r['seed']} | {r['steps']} | {r['epoch']} | {r['stopped_early']} | "
        f"{_fmt_cell(r['val_best']) if r['val_best'] is not None else 'n/a'} | {r['train_seconds'] / 60:.1f} |"
        for r in results["runs"]
    )
    parts.append(
        "| run | seed | steps | epochs | stopped early | val brier-minFDE_6 | min |\n"
        + "|---|---:|---:|---:|---|---:|---:|\n"
        + runs
    )
    columns = ["brier-minFDE_6", "minFDE_6", "minADE_6", "MR_6", "minADE_1", "minFDE_1", "ECE_6"]
    for name, rows in results["scores"].items():
        parts.append(f"## {name}\n\n" + nus.markdown_table(rows, "all", columns))
        v = results["verdict"][name]
        parts.append(
            "\n".join(
                f"- {row}: {x['vs_cv']:.2f}x constant velocity, {x['vs_lane_cv_6']:.2f}x lane-CV-6"
                for row, x in v.items()
                if row != "baselines"
            )
        )
    if "ship" in results:
        s = results["ship"]
        parts.append(
            f"Shipped: {s['run']['variant']} seed {s['run']['seed']} (val {s['run']['val_best']:.3f}) -> "
            f"`{s['shipped']}` ({s['bytes'] / 1e6:.1f} MB); rule: {s['rule']}"
        )
    return "\n\n".join(parts) + "\n"


if __name__ == "__main__":
    main()
