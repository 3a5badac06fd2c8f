"""FiM on real nuScenes (2 Hz, issue 30): fine-tuned with early stopping, shipped only if it beats lane-CV-10.

Data: the ScenarioNet nuScenes v1.0-mini scenes of the shared data (``../shared/data/nuscenes_scenarionet`` or
``$FIM_SHARED_DATA/nuscenes_scenarionet``), cut into the standard 2 Hz windows (4 past keyframes + the current one,
12 future = 6 s, stride 1 keyframe) with every vehicle observed at the current and every future step a target
(the builder's ``--targets all``, as ``benchmarks/accuracy_nuscenes.py``). Split three ways **by scene**:
:data:`TRAIN_SCENES` train, :data:`VAL_SCENES` validates (early stopping, ``best.pt``, the ship rule, the
temperature), and :data:`EVAL_SCENES`, ``accuracy_nuscenes.py``'s evaluation scenes, evaluate (reported, never
chosen by).

Recipe: ``configs/real_nuscenes.yaml`` (``configs/real.yaml``'s model on the nuScenes horizons and the highway grid,
K = 10; a validation every epoch, ``train.patience`` 3, at most 20 epochs, EMA 0.9), run **from scratch** (at
``--scratch-lr``, no ``init_from``) and **fine-tuned** from ``fim_predictor/assets/fim_highway.pt`` (every tensor
whose name and shape match), seeds 0, 1, 2. Each run's ``best.pt`` and the baselines (constant velocity and lane-CV
with 1 and 10 modes) are scored on the validation and on the evaluation scene(s), all rows on the same samples and
batches, with ``accuracy_nuscenes.py``'s metrics (nuScenes-convention minADE_k / minFDE_k / MR_k, brier-minFDE_k,
ECE_k).

Ship rule (:func:`ship_decision`, fixed in the recipe before any run): the run with the lowest best validation
brier-minFDE_10 (``real_pooled.choose_run``) ships only if that figure is lower than lane-CV-10's on the same
validation split. ``--ship`` then calibrates its ``best.pt`` on the validation split, exports it to ``--ship-to``
(default ``fim_predictor/assets/fim_nuscenes.pt``), scores the exported file as one more row and writes
``<out>/ship.json``; when the rule says no, ``ship.json`` says why and nothing is exported.

Usage::

    .venv/bin/python -m benchmarks.real_nuscenes                  # build, train 6 runs (<= 20 x 63 steps), score
    .venv/bin/python -m benchmarks.real_nuscenes --ship           # ... and apply the ship rule
    .venv/bin/python -m benchmarks.real_nuscenes --quick --out /tmp/nus   # smoke run: 2 windows per split, 2 steps

It writes ``<out>/results.json`` and ``results.md`` (default ``runs/bench_real_nuscenes``); shards and finished runs
are reused as in ``accuracy_real.py`` (``--fresh`` retrains). Not part of CI (``tests/test_real_nuscenes.py`` runs
``--quick``).
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks import accuracy_nuscenes as nus
from benchmarks import accuracy_real as real
from benchmarks import real_pooled as pooled
from benchmarks._common import ROOT, command_line, load_average, model_predictor, shared_data_root, write_report
from fim_predictor.checkpoint import load_model
from fim_predictor.data.dataset import ShardDataset
from fim_predictor.data.sources import SourceOptions, unit_scenes

__all__ = [
    "EVAL_SCENES",
    "LANE_CV",
    "METRIC",
    "TRAIN_SCENES",
    "VAL_SCENES",
    "main",
    "plan_split",
    "ship_decision",
]

CONFIG = ROOT / "configs" / "real_nuscenes.yaml"
TRAIN_SCENES = ("scene-0061", "scene-0553", "scene-1077")
"""Training scenes: singapore-onenorth, boston-seaport (right-hand traffic), singapore-hollandvillage."""
VAL_SCENES = ("scene-1100",)
"""The validation scene (singapore-hollandvillage): early stopping, ``best.pt``, the ship rule and the temperature."""
EVAL_SCENES = nus.DEFAULT_EVAL
"""Evaluation scenes: ``accuracy_nuscenes.py``'s (scene-0796, scene-1094), so that its figures compare; never chosen
by."""
HISTORY = 5
"""History steps of a window, the current one included (2 s at 2 Hz)."""
NUM_MODES = 10
"""K of the model, of the multi-modal baselines and of the ship metric."""
METRIC = f"brier-minFDE_{NUM_MODES}"
"""The selection and ship metric (the recipe's ``train.best_metric``)."""
LANE_CV = f"lane constant velocity, {NUM_MODES} modes"
"""The baseline row the chosen run must beat on validation (lane-CV-10)."""
SHIP_TO = ROOT / "fim_predictor" / "assets" / "fim_nuscenes.pt"
"""Where ``--ship`` exports by default."""
PARTS = ("val", "eval")
"""The splits every row is scored on."""
ROWS = {**nus.ROW_NAMES, "shipped": "FiM, the shipped nuScenes file (calibrated)"}


# ------------------------------------------------------------------------------------------------------ splits
def read_scene(path: Path, scene_id: str) -> list[real.Window]:
    """The builder's 2 Hz windows of a scene with their targets (vehicles seen at the current and every later step)."""
    options = SourceOptions(source="scenarionet", targets="all")
    out = []
    for window, targets in unit_scenes(options, {"path": str(path)}):
        if targets.size:
            start, stop = window.metadata["window"]
            out.append(real.Window(scene_id, int(start), int(stop), window, np.asarray(targets, np.int64)))
    return out


def plan_split(root: Path, *, quick: bool = False) -> pooled.PooledSplit:
    """The checked three-way split by scene (``quick``: the first :data:`~benchmarks.accuracy_real.QUICK_WINDOWS`
    windows of each part).

    Args:
        root: The shared data folder (holding ``nuscenes_scenarionet/``).
        quick: Keep only the first windows of each part.

    Raises:
        FileNotFoundError: If the nuScenes folder is missing or empty.
        ValueError: If a scene is unknown or in two parts, or two parts share a recording.
    """
    scenes = nus.find_scenes(root / "nuscenes_scenarionet")
    nus.check_split(TRAIN_SCENES, VAL_SCENES + EVAL_SCENES, list(scenes))
    nus.check_split(VAL_SCENES, EVAL_SCENES, list(scenes))
    split = pooled.PooledSplit(
        "nuscenes",
        HISTORY,
        f"by scene: train {', '.join(TRAIN_SCENES)}; validate {', '.join(VAL_SCENES)}; evaluate "
        f"{', '.join(EVAL_SCENES)} (2 Hz windows, stride 1 keyframe, every vehicle a target)",
    )
    for part, ids in (("train", TRAIN_SCENES), ("val", VAL_SCENES), ("eval", EVAL_SCENES)):
        windows = getattr(split, part)
        for scene_id in ids:
            windows.extend(real.read_counted(split, scene_id, lambda s=scene_id: read_scene(scenes[s], s)))
    real.check_disjoint(split.train, split.val, "scene")
    real.check_disjoint(split.train, split.eval, "scene")
    real.check_disjoint(split.val, split.eval, "scene")
    if quick:
        n = real.QUICK_WINDOWS
        split.train, split.val, split.eval = split.train[:n], split.val[:n], split.eval[:n]
    return split


# ------------------------------------------------------------------------------------------------------ the rule
def ship_decision(runs: list[dict[str, Any]], baselines_val: dict[str, Any]) -> dict[str, Any]:
    """The ship rule: the run with the lowest best validation brier-minFDE_10 ships only if it beats lane-CV-10 there.

    The run is :func:`benchmarks.real_pooled.choose_run`'s (the lowest ``val_best``, the trainer's best validation
    brier-minFDE_10; ties: fine-tuned, then the lower seed). It ships only if that figure is strictly lower than the
    brier-minFDE_10 of lane constant velocity with 10 modes (:data:`LANE_CV`) on the same validation split. No test
    figure is read.

    Args:
        runs: Run records with ``variant``, ``seed`` and ``val_best``.
        baselines_val: Rows scored on the validation split (``{row: {"all": metrics}}``) holding :data:`LANE_CV`.

    Returns:
        ``{"ship": bool, "reason": str, "rule": the first line of this docstring, "metric", "run": the chosen run or
        None, "val_best": its figure or None, "lane_cv_10": lane-CV-10's figure}``.

    Raises:
        KeyError: If ``baselines_val`` has no :data:`LANE_CV` row.
    """
    if LANE_CV not in baselines_val:
        raise KeyError(f"the validation rows hold no {LANE_CV!r} row (got {sorted(baselines_val)})")
    lane = float(baselines_val[LANE_CV]["all"][METRIC])
    record: dict[str, Any] = {
        "rule": (ship_decision.__doc__ or "").splitlines()[0],
        "metric": METRIC,
        "lane_cv_10": lane,
    }
    try:
        run = pooled.choose_run(runs)
    except ValueError as error:
        return record | {"ship": False, "reason": str(error), "run": None, "val_best": None}
    best = float(run["val_best"])
    name = f"{run['variant']} seed {run['seed']}"
    if best < lane:
        reason = f"{name} validates at {METRIC} {best:.3f}, lower than lane-CV-10's {lane:.3f}"
    else:
        reason = f"{name}, the best run, validates at {METRIC} {best:.3f}, not lower than lane-CV-10's {lane:.3f}"
    return record | {"ship": best < lane, "reason": reason, "run": run, "val_best": best}


def ship(decision: dict[str, Any], val_dir: Path, out: Path, args: argparse.Namespace) -> dict[str, Any]:
    """Apply a decision: calibrate and export the chosen run if it ships; write ``<out>/ship.json`` either way."""
    target = Path(args.ship_to or SHIP_TO)
    record: dict[str, Any] = dict(decision)
    if decision["ship"]:
        # real_pooled.ship calibrates on val_dir and exports to ship_to, which is always set here (never fim_real.pt)
        exported = pooled.ship(decision["run"], val_dir, out, argparse.Namespace(ship_to=target, threads=args.threads))
        record |= {k: exported[k] for k in ("calibrated", "shipped", "bytes")}
    else:
        record |= {"calibrated": None, "shipped": None, "bytes": 0}
    (out / "ship.json").write_text(json.dumps(record, indent=1))
    return record


# ------------------------------------------------------------------------------------------------------ running
def _init_summary(run_dir: Path) -> dict[str, Any] | None:
    """What a warm start copied (``init_from.json`` without the names), or None for a run from scratch."""
    path = run_dir / "init_from.json"
    if not path.is_file():
        return None
    init = json.loads(path.read_text())
    init.pop("loaded_names", None)
    return init


def _rows(scored: dict[str, Any], args: argparse.Namespace) -> dict[str, Any]:
    """Per variant the mean ± std over the seeds; the shipped file and the baselines as they are."""
    rows: dict[str, Any] = {}
    for variant, seeds in [(v, args.seeds) for v in args.variants] + [("shipped", [0])]:
        per_seed = [scored[f"{variant}/{s}"] for s in seeds if f"{variant}/{s}" in scored]
        if per_seed:
            rows[ROWS[variant]] = {
                part: {key: nus.aggregate([r[part][key] for r in per_seed]) for key in per_seed[0][part]}
                for part in ("all", "moving")
            }
    for name in nus.baseline_predictors(NUM_MODES):
        rows[name] = scored[name]
    return rows


def ratios(rows: dict[str, Any]) -> dict[str, float]:
    """Each FiM row's mean brier-minFDE_10 over lane-CV-10's (below 1: FiM is better)."""
    lane = float(rows[LANE_CV]["all"][METRIC])
    return {name: row["all"][METRIC]["mean"] / lane for name, row in rows.items() if name.startswith("FiM")}


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """Run the benchmark; returns the results (also written to ``<out>/results.json`` and ``results.md``)."""
    args = make_parser().parse_args(argv)
    real.run_defaults(args)
    start = time.perf_counter()
    machine = nus.machine_info()
    root = Path(args.data) if args.data else shared_data_root()
    out = Path(args.out)
    sample = real.config_samples(args.config)

    split = plan_split(root, quick=args.quick)
    folders, infos = {}, {}
    for part in ("train", *PARTS):
        folders[part], infos[part] = real.write_windows(getattr(split, part), sample, out / "data", f"nuscenes_{part}")
        if not infos[part]["samples"]:
            raise SystemExit(f"error: the {part} split holds no samples: {infos[part]}")
    described = pooled._describe(split, infos)
    print(f"[nuscenes] {split.description}; samples {described['samples']}", flush=True)

    runs = []
    for variant in args.variants:
        for seed in args.seeds:
            record = pooled._train(args, variant, seed, folders["train"], folders["val"], out)
            record["init_from"] = _init_summary(Path(record["out"])) if variant == "finetune" else None
            runs.append(record)
            print(
                f"[nuscenes] {variant} seed {seed}: {record['steps']} steps, val best {record['val_best']}, "
                f"stopped early {record['stopped_early']}, {record['train_seconds']:.0f} s",
                flush=True,
            )
    predictors = {
        f"{r['variant']}/{r['seed']}": model_predictor(load_model(Path(r["out"]) / "best.pt", device="cpu"))
        for r in runs
    } | nus.baseline_predictors(NUM_MODES)
    tick = time.perf_counter()
    datasets = {part: ShardDataset(folders[part]) for part in PARTS}
    scored = {part: nus.score(datasets[part], predictors, batch_size=args.batch_size) for part in PARTS}
    for r in runs:  # best.pt as scored here, beside the trainer's own validation figure (its own GRT draws)
        r["val_scored"] = scored["val"][f"{r['variant']}/{r['seed']}"]["all"][METRIC]
    decision = ship_decision(runs, {name: scored["val"][name] for name in nus.baseline_predictors(NUM_MODES)})
    print(f"[nuscenes] ship rule: {'ships' if decision['ship'] else 'does not ship'}: {decision['reason']}", flush=True)
    if args.ship:
        shipped = ship(decision, folders["val"], out, args)
        if shipped["shipped"]:  # the file as exported (calibrated) gets a row of its own, on the same batches
            exported = {"shipped/0": model_predictor(load_model(shipped["shipped"], device="cpu"))}
            for part in PARTS:
                scored[part] |= nus.score(datasets[part], exported, batch_size=args.batch_size)
    eval_seconds = time.perf_counter() - tick
    rows = {part: _rows(scored[part], args) for part in PARTS}
    results: dict[str, Any] = {
        "benchmark": "benchmarks/real_nuscenes.py",
        "command": command_line(__file__, argv),
        "machine": machine,
        "config": str(args.config),
        "seeds": list(args.seeds),
        "variants": list(args.variants),
        "init_from": str(args.init_from),
        "data": str(root),
        "split": described | {"train_dir": str(folders["train"]), "val_dir": str(folders["val"])},
        "runs": runs,
        "scores": rows,
        "vs_lane_cv_10": {part: ratios(rows[part]) for part in PARTS},
        "decision": decision,
        "eval_seconds": eval_seconds,
    }
    if args.ship:
        results["ship"] = shipped
    results["wall_seconds"] = time.perf_counter() - start
    results["load_average_end"] = load_average()
    write_report(out, results, render_markdown(results))
    return results


def make_parser() -> argparse.ArgumentParser:
    """The argument parser."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    pooled.add_run_options(
        p,
        out=ROOT / "runs" / "bench_real_nuscenes",
        config=CONFIG,
        ship="apply the ship rule: export the chosen run if it passes",
        ship_to="export there instead of fim_predictor/assets/fim_nuscenes.pt",
    )
    return p


def _cell(value: Any) -> str:
    return "n/a" if value is None or not math.isfinite(float(value)) else f"{float(value):.3f}"


def _loaded(init: dict[str, Any] | None) -> str:
    """The share of the model's values a warm start copied ("-" from scratch)."""
    return f"{init['loaded_elements'] / init['total_elements']:.1%}" if init else "-"


def render_markdown(results: dict[str, Any]) -> str:
    """Machine line, the split, the runs, the validation and evaluation tables, the ratios and the ship line."""
    m = results["machine"]
    s = results["split"]
    n = s["samples"]
    parts = [
        f"{m['date_utc']} UTC, {m['cpu']} ({m['cores']} cores, shared), torch {m['torch']} with {m['torch_threads']} "
        f"thread(s), load average {m['load_average']:.1f} at start / {results['load_average_end']:.1f} at the end; "
        f"git {m['git_commit']}{' (with local changes)' if m['git_dirty'] else ''}. `{results['command']}`. "
        f"Seeds {results['seeds']}, best.pt (by validation) scored; total {results['wall_seconds'] / 60:.1f} min. "
        "FiM rows: mean ± sample std over the seeds; baselines are deterministic.",
        f"Split {s['description']}: {n['train']} / {n['val']} / {n['eval']} samples (train / validate / evaluate), "
        f"windows per scene {s['recordings']}.",
    ]
    runs = "\n".join(
        f"| {r['variant']} | {r['seed']} | {r['steps']} | {r['epoch']} | {r['stopped_early']} | "
        f"{_cell(r['val_best'])} | {_cell(r['val_scored'])} | "
        f"{_loaded(r['init_from'])} | {r['train_seconds'] / 60:.1f} |"
        for r in results["runs"]
    )
    parts.append(
        f"| run | seed | steps | epochs | stopped early | val {METRIC} (trainer) | val {METRIC} (scored) | "
        "values from highway-env | min |\n|---|---:|---:|---:|---|---:|---:|---:|---:|\n" + runs
    )
    titles = {"val": f"Validation ({', '.join(VAL_SCENES)})", "eval": f"Evaluation ({', '.join(EVAL_SCENES)})"}
    for part in PARTS:
        parts.append(f"## {titles[part]}\n\n" + nus.markdown_table(results["scores"][part], "all"))
        parts.append("\n".join(f"- {row}: {x:.2f}x lane-CV-10" for row, x in results["vs_lane_cv_10"][part].items()))
    d = results["decision"]
    line = f"Ship rule ({d['rule']}): {'ships' if d['ship'] else 'does not ship'}: {d['reason']}."
    if "ship" in results:
        shipped = results["ship"]
        line += (
            f" Exported `{shipped['shipped']}` ({shipped['bytes'] / 1e6:.1f} MB, calibrated on validation)."
            if shipped["shipped"]
            else " Nothing exported."
        )
    else:
        line += " (Without --ship: nothing exported.)"
    parts.append(line)
    return "\n\n".join(parts) + "\n"


if __name__ == "__main__":
    main()
