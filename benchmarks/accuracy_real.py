"""Accuracy of FiM on every shared real dataset: from scratch vs fine-tuned from the highway-env model, per dataset.

Data (``../shared/data`` or ``$FIM_SHARED_DATA``), each cut into prediction windows at its native rate, every
window's vehicles observed at the current and at every future step its targets (parked cars included):

* ``nuscenes``: the six ScenarioNet nuScenes v1.0-mini scenes, the standard 2 Hz windows (4 past keyframes + the
  current one, 12 future = 6 s, stride 1 keyframe; the builder's ``--targets all``, as
  ``benchmarks/accuracy_nuscenes.py``). Split **by scene**: that benchmark's 4 training / 2 evaluation scenes.
* ``waymo``: Waymo Open Motion at 10 Hz, 1 s of history (10 steps, the last the current one) + 3 s of future
  (30 steps), a window every 0.5 s. The shared data hold two different Waymo scenarios of 9.1 s each: ScenarioNet's
  ``2a1e44d405a6833f`` (``waymo_scenarionet/``, 211 tracks) and the Scenario-proto TFRecord ``637f20cafde22ff8``
  (``waymo_open_motion/``, 83 tracks). Split **by scene**: the larger one trains, the TFRecord one evaluates, so no
  agent, place or moment of the evaluation scenario is trained on (a split by time inside a 9.1 s scenario would
  leave one 4 s window per side; one by target agent would train on the evaluation agents' futures through the
  occupancy targets of their neighbours' samples).
* ``interaction``: INTERACTION ``DR_USA_Intersection_EP0`` (the first 200 s of the recording, 10 Hz), the reader's
  windows (1 s history + 3 s future, :func:`fim_env.scenes.load_interaction`, its targets: vehicles seen at every
  step of the window) started every 1 s. Split **by time**: the first 150 s (:data:`INTERACTION_TRAIN_FRACTION`
  of the recording, rounded to whole seconds) train, the last 50 s evaluate; windows reaching across the boundary
  are dropped (counted), so no training window shares a frame with an evaluation window. The same vehicles may
  appear on both sides of the boundary (one intersection, one camera).
* ``ngsim``: the two CommonRoad scenarios recorded from NGSIM at the rate read from the file (``timeStepSize``
  0.1 s: 10 Hz), windows as Waymo's. Split **by scene**: US 101 (101 steps, freeway) trains, Lankershim Boulevard
  (41 steps, an urban arterial with an intersection) evaluates. A split by time inside each scenario is impossible:
  Lankershim's 41 steps hold exactly one 4 s window. The split is therefore also a change of road type, and the
  evaluation set is one window of about 20 targets: read its numbers as anecdotal.

Models: nuScenes uses ``configs/bench_real_nuscenes.yaml`` (``configs/bench_nuscenes.yaml``, K = 10, on the grid
below: the nuScenes preset's 25 x 25 cells of 2 m see 40 m ahead, and 37.5 % of this split's evaluation targets end
their 6 s beyond it), the three 10 Hz datasets ``configs/bench_real_10hz.yaml`` (10 history / 30 future steps,
K = 6). Both use the highway preset's grid (32 x 20 cells of 4 m, 110 m ahead, planning horizon 28: at most 0.2 % of
any split's endpoints fall off it, see ``endpoint_outside_grid`` in the results) and the shipped highway-env
model's architecture. Each dataset trains for :attr:`DatasetSpec.epochs` epochs, about 65-80 optimiser steps
(batch 16) per run, sized so that the whole benchmark (24 runs) takes about 40 minutes on 2 busy CPU cores with one
torch thread (one INTERACTION epoch, 34 steps, took 68 s with its validation: 0.8-2.7 s a step with the load);
seeds 0, 1, 2, (a) from scratch and (b) initialised from ``fim_predictor/assets/fim_highway.pt`` (``train.init_from``:
every tensor whose name and shape match, see each run's ``init_from.json``). No checkpoint is picked on the
evaluation windows, which the training process never reads (its end-of-run validation uses the first
:data:`TRAINER_VAL_WINDOWS` training windows): ``last.pt`` is scored.

Rows, per dataset and all on the same evaluation samples and batches (one scoring pass for every row): the FiM
variants (mean +- sample std over the seeds) and :func:`fim_predictor.baselines.constant_velocity` and
:func:`fim_predictor.baselines.lane_constant_velocity`, each with 1 and with K modes. Metrics as
``benchmarks/accuracy_nuscenes.py`` (:func:`accuracy_nuscenes.score`): minADE_k / minFDE_k / MR_k in the nuScenes
convention (top-k by probability, independent minima, miss = max pointwise error >= 2 m), brier-minFDE_k in the
Argoverse one, ECE_k; all targets and those moving at the current step (>= 1 m/s). Every result file also says, per
dataset, whether each FiM row beats every baseline, and where it does not.

Usage::

    .venv/bin/python benchmarks/accuracy_real.py                              # the benchmark (~40 min)
    .venv/bin/python benchmarks/accuracy_real.py --datasets waymo,ngsim       # some datasets
    .venv/bin/python benchmarks/accuracy_real.py --quick                      # smoke run: 2 windows, 2 steps, 1 seed
    .venv/bin/python benchmarks/accuracy_real.py --pooled [--ship]            # one model, pooled (real_pooled.py)

It writes ``<out>/results.json`` and ``<out>/results.md`` (default ``runs/bench_real``). Shards are stored under a
digest of their windows and sample settings and finished runs whose config is unchanged are reused (``--fresh``
retrains). A reader or sample that fails is skipped and counted; a dataset that cannot be built at all is reported
as failed and the others still run (the exit status is then 1). Not part of CI.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import shutil
import sys
import time
from collections import Counter
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from benchmarks import accuracy_nuscenes as nus
from benchmarks._common import ROOT, command_line, load_average, shared_data_root, write_report
from fim_env.errors import FiMDataError
from fim_env.sample import SampleConfig, build_sample
from fim_env.scenes import AgentType, Scene
from fim_predictor.data.builder import FORMAT_VERSION, sample_config_to_dict, sample_problem, stack_samples
from fim_predictor.data.dataset import ShardDataset
from fim_predictor.data.sources import SourceOptions, unit_scenes
from fim_predictor.submissions._io import atomic_write
from fim_predictor.training.config import load_config, model_config
from fim_predictor.training.data import sample_config_for

__all__ = [
    "DATASETS",
    "DatasetSpec",
    "Split",
    "Window",
    "check_disjoint",
    "config_samples",
    "cut_windows",
    "main",
    "plan_split",
    "split_by_time",
    "window_targets",
    "write_windows",
]

CONFIG_10HZ = ROOT / "configs" / "bench_real_10hz.yaml"
CONFIG_NUSCENES = ROOT / "configs" / "bench_real_nuscenes.yaml"
TARGET_TYPES = (AgentType.VEHICLE, AgentType.BUS, AgentType.MOTORCYCLIST)
"""Agent types that can be a target of a 10 Hz window (the INTERACTION reader's choice)."""
WINDOW_STRIDE_10HZ = 5
"""Steps between the starts of consecutive Waymo / NGSIM windows (0.5 s)."""
INTERACTION_STRIDE = 10
"""Frames between the starts of consecutive INTERACTION windows (1 s; the recording is 200 s long)."""
INTERACTION_TRAIN_FRACTION = 0.75
"""Share of the INTERACTION recording (from its first frame, rounded to whole seconds) that trains."""
WAYMO_TRAIN = "2a1e44d405a6833f"
WAYMO_EVAL = "637f20cafde22ff8"
NGSIM_TRAIN = "USA_US101-4_1_T-1"
NGSIM_EVAL = "USA_Lanker-1_1_T-1"
QUICK_WINDOWS = 2
"""``--quick``: windows kept per split (the first ones)."""
TRAINER_VAL_WINDOWS = 2
"""Training windows (the first ones) the trainer validates on at the end of a run (``data.val``; not scored)."""


# ------------------------------------------------------------------------------------------------------- windows
@dataclass(frozen=True)
class Window:
    """One prediction window of a recording.

    Attributes:
        recording: Id of the recording it was cut from (scene id, or location/file for INTERACTION).
        start: First step of the window, in the recording's native steps (INTERACTION: frame ids).
        stop: One past its last step.
        scene: The window as a scene (its current step is the last history step).
        targets: Agent indices (into ``scene``) of its targets.
    """

    recording: str
    start: int
    stop: int
    scene: Scene
    targets: np.ndarray

    def key(self) -> list[Any]:
        """``[recording, start, stop, targets]``: what identifies the window in a build's header."""
        return [self.recording, self.start, self.stop, [str(self.scene.track_ids[t]) for t in self.targets]]


@dataclass
class Split:
    """The training and evaluation windows of one dataset.

    Attributes:
        by: ``"scene"`` or ``"time"``.
        description: One sentence for the results.
        train: Training windows.
        eval: Evaluation windows.
        skipped: Recordings that could not be read, by reason.
        examples: Their error messages (the first few).
        dropped: Windows left out because they reach across a time boundary.
    """

    by: str
    description: str
    train: list[Window]
    eval: list[Window]
    skipped: dict[str, int] = field(default_factory=dict)
    examples: list[str] = field(default_factory=list)
    dropped: int = 0


def window_targets(window: Scene, types: Iterable[AgentType] = TARGET_TYPES) -> np.ndarray:
    """Agents of ``types`` observed at the window's current step and at every later step (``[K]`` int64)."""
    cur = window.current_index
    ok = np.isin(window.agent_types, [int(t) for t in types]) & window.valid[:, cur:].all(axis=1)
    return np.flatnonzero(ok).astype(np.int64)


def cut_windows(scene: Scene, recording: str, history: int, future: int, stride: int) -> list[Window]:
    """Windows of ``history + future`` steps every ``stride`` steps from step 0; those without a target are left out.

    Each window's current step is ``history - 1``, its scenario id ``"<recording>@<start>"`` and its targets
    :func:`window_targets` (the first one focal).

    Raises:
        ValueError: For ``history < 1``, ``future < 1`` or ``stride < 1``.
    """
    if history < 1 or future < 1 or stride < 1:
        raise ValueError(f"need history, future and stride >= 1, got {history}, {future}, {stride}")
    length = history + future
    out = []
    for start in range(0, scene.num_steps - length + 1, stride):
        window = scene.window(start, start + length, history - 1)
        targets = window_targets(window)
        if targets.size == 0:
            continue
        window = replace(
            window, scenario_id=f"{recording}@{start}", focal_index=int(targets[0]), target_indices=targets
        )
        out.append(Window(recording, start, start + length, window, targets))
    return out


def split_by_time(windows: Sequence[Window], boundary: int) -> tuple[list[Window], list[Window], int]:
    """``(windows ending at or before boundary, windows starting at or after it, count of those across it)``."""
    before = [w for w in windows if w.stop <= boundary]
    after = [w for w in windows if w.start >= boundary]
    return before, after, len(windows) - len(before) - len(after)


def check_disjoint(train: Sequence[Window], evaluate: Sequence[Window], by: str) -> None:
    """Check that no evaluation window shares a recording (``by="scene"``) or a step (``"time"``) with training.

    Raises:
        ValueError: Naming the first offending pair, or for an unknown ``by``.
    """
    if by not in ("scene", "time"):
        raise ValueError(f"by must be 'scene' or 'time', got {by!r}")
    if by == "scene":
        both = sorted({w.recording for w in train} & {w.recording for w in evaluate})
        if both:
            raise ValueError(f"recording(s) {both} have windows in both the training and the evaluation split")
        return
    spans: dict[str, list[tuple[int, int]]] = {}
    for w in train:
        spans.setdefault(w.recording, []).append((w.start, w.stop))
    for w in evaluate:
        for start, stop in spans.get(w.recording, []):
            if w.start < stop and start < w.stop:
                raise ValueError(
                    f"evaluation window {w.recording} [{w.start}, {w.stop}) overlaps training window [{start}, {stop})"
                )


# ------------------------------------------------------------------------------------------------------ readers
def _skip(split: Split, reason: str, error: BaseException | str) -> None:
    split.skipped[reason] = split.skipped.get(reason, 0) + 1
    if len(split.examples) < 10:
        split.examples.append(str(error))


def read_counted(split: Split, what: str, read: Callable[[], list[Window]]) -> list[Window]:
    """The windows ``read()`` returns, or none (the failure counted in ``split``, a Split or PooledSplit)."""
    try:
        return read()
    except Exception as error:  # noqa: BLE001 - a benchmark counts what it cannot read, never aborts
        _skip(split, f"recording: {type(error).__name__}", f"{what}: {error}")
        return []


def native_windows(
    scene: Scene, recording: str, history: int, future: int, rate: float, stride: int = WINDOW_STRIDE_10HZ
) -> list[Window]:
    """:func:`cut_windows` (by default at the Waymo / NGSIM stride), after checking the recording's rate is ``rate``.

    Raises:
        FiMDataError: If the scene's frame rate is not ``rate``.
    """
    if abs(scene.frame_rate - rate) > 1e-3 * rate:
        raise FiMDataError(scene.source_file or recording, "frame_rate", f"{rate:g} Hz", f"{scene.frame_rate:g} Hz")
    return cut_windows(scene, recording, history, future, stride)


def plan_nuscenes(root: Path, sample: SampleConfig, quick: bool) -> Split:
    """nuScenes: the builder's 2 Hz windows and targets, split by scene (``accuracy_nuscenes``'s split)."""
    train_ids = list(nus.QUICK_TRAIN if quick else nus.DEFAULT_TRAIN)
    eval_ids = list(nus.QUICK_EVAL if quick else nus.DEFAULT_EVAL)
    scenes = nus.find_scenes(root / "nuscenes_scenarionet")
    nus.check_split(train_ids, eval_ids, list(scenes))
    options = SourceOptions(source="scenarionet", targets="all")
    split = Split(
        "scene",
        f"by scene: train {', '.join(train_ids)}; evaluate {', '.join(eval_ids)} (2 Hz windows, stride 1 keyframe)",
        [],
        [],
    )

    def read(scene_id: str) -> list[Window]:
        out = []
        for window, targets in unit_scenes(options, {"path": str(scenes[scene_id])}):
            if targets.size:
                start, stop = window.metadata["window"]
                out.append(Window(scene_id, int(start), int(stop), window, np.asarray(targets, np.int64)))
        return out

    for ids, side in ((train_ids, split.train), (eval_ids, split.eval)):
        for scene_id in ids:
            side.extend(read_counted(split, scene_id, lambda s=scene_id: read(s)))
    return split


def plan_waymo(root: Path, sample: SampleConfig, quick: bool) -> Split:
    """Waymo: the ScenarioNet scenario trains, the Scenario-proto TFRecord one evaluates (split by scene)."""
    from fim_env.scenes import iter_womd, load_scenarionet

    h, f = sample.history_steps, sample.long_future_steps
    split = Split(
        "scene",
        f"by scene: train Waymo scenario {WAYMO_TRAIN} (waymo_scenarionet), evaluate {WAYMO_EVAL} (waymo_open_motion "
        "TFRecord); 10 Hz windows every 0.5 s",
        [],
        [],
    )

    def files(folder: str, pattern: str) -> list[Path]:
        found = sorted((root / folder).glob(pattern))
        if not found:
            raise FileNotFoundError(f"no {pattern} in {root / folder}")
        return found

    def read_pickles() -> list[Window]:
        out = []
        for path in files("waymo_scenarionet", "*.pkl"):
            scene = load_scenarionet(path)
            out.extend(native_windows(scene, str(scene.scenario_id), h, f, 10.0))
        return out

    def read_tfrecords() -> list[Window]:
        out = []
        for path in files("waymo_open_motion", "*.tfrecord*"):
            for scene in iter_womd(path):
                out.extend(native_windows(scene, str(scene.scenario_id), h, f, 10.0))
        return out

    split.train = read_counted(split, "waymo_scenarionet", read_pickles)
    split.eval = read_counted(split, "waymo_open_motion", read_tfrecords)
    return split


def plan_interaction(root: Path, sample: SampleConfig, quick: bool) -> Split:
    """INTERACTION: the reader's windows every 1 s, the first 75 % of the recording trains (split by time)."""
    from fim_env.scenes import load_interaction

    h, f = sample.history_steps, sample.long_future_steps
    split = Split("time", "", [], [])
    files = sorted((root / "interaction" / "recorded_trackfiles").rglob("vehicle_tracks_*.csv"))
    if not files:
        _skip(split, "recording: FileNotFoundError", f"no vehicle_tracks_*.csv under {root / 'interaction'}")
    parts = []
    for path in files:

        def read(p: Path = path) -> list[Window]:
            out = []
            for scene in load_interaction(p, history_steps=h, future_steps=f, stride=INTERACTION_STRIDE):
                recording = f"{scene.metadata['location']}/{p.stem}"
                start = int(scene.metadata["first_frame"])
                out.append(Window(recording, start, start + scene.num_steps, scene, scene.target_indices))
            return out

        windows = read_counted(split, str(path), read)
        if not windows:
            continue
        first, last = min(w.start for w in windows), max(w.stop for w in windows)
        rate = windows[0].scene.frame_rate
        seconds = round(INTERACTION_TRAIN_FRACTION * (last - first) / rate)
        boundary = first + round(seconds * rate)
        train, evaluate, dropped = split_by_time(windows, boundary)
        split.train += train
        split.eval += evaluate
        split.dropped += dropped
        parts.append(
            f"{windows[0].recording}: frames [{first}, {boundary}) train, [{boundary}, {last}) evaluate "
            f"(the first {seconds} s / the last {(last - first) / rate - seconds:.0f} s)"
        )
    split.description = (
        f"by time: {'; '.join(parts) or 'no recording'}; 10 Hz windows every 1 s, {split.dropped} across the "
        "boundary dropped"
    )
    return split


def plan_ngsim(root: Path, sample: SampleConfig, quick: bool) -> Split:
    """CommonRoad/NGSIM: US 101 trains, Lankershim evaluates (split by scene), at the files' own rate."""
    from fim_env.scenes import load_commonroad

    h, f = sample.history_steps, sample.long_future_steps
    split = Split(
        "scene",
        f"by scene: train {NGSIM_TRAIN} (US 101 freeway), evaluate {NGSIM_EVAL} (Lankershim Blvd, urban); 10 Hz "
        "windows every 0.5 s",
        [],
        [],
    )
    folder = root / "commonroad_ngsim"
    for name, side in ((NGSIM_TRAIN, split.train), (NGSIM_EVAL, split.eval)):

        def read(n: str = name) -> list[Window]:
            scene = load_commonroad(folder / f"{n}.xml")
            return native_windows(scene, n, h, f, 10.0)

        side.extend(read_counted(split, name, read))
    return split


# -------------------------------------------------------------------------------------------------- the datasets
@dataclass(frozen=True)
class DatasetSpec:
    """One dataset of the benchmark.

    Attributes:
        name: The ``--datasets`` name.
        title: Its name in the results.
        config: The training config.
        epochs: Training epochs of a full run.
        k: The modes scored (the model's K).
        nuscenes_ks: The k of minADE_k / minFDE_k / MR_k.
        argoverse_ks: The k of brier-minFDE_k / ECE_k.
        plan: ``(shared data root, sample config, quick) -> Split``.
    """

    name: str
    title: str
    config: Path
    epochs: int
    k: int
    nuscenes_ks: tuple[int, ...]
    argoverse_ks: tuple[int, ...]
    plan: Callable[[Path, SampleConfig, bool], Split]


DATASETS: dict[str, DatasetSpec] = {
    "nuscenes": DatasetSpec(
        "nuscenes", "nuScenes (2 Hz, 2 s + 6 s)", CONFIG_NUSCENES, 1, 10, (1, 5, 10), (5, 10), plan_nuscenes
    ),
    "waymo": DatasetSpec("waymo", "Waymo Open Motion (10 Hz, 1 s + 3 s)", CONFIG_10HZ, 3, 6, (1, 6), (6,), plan_waymo),
    "interaction": DatasetSpec(
        "interaction", "INTERACTION (10 Hz, 1 s + 3 s)", CONFIG_10HZ, 2, 6, (1, 6), (6,), plan_interaction
    ),
    "ngsim": DatasetSpec("ngsim", "CommonRoad / NGSIM (10 Hz, 1 s + 3 s)", CONFIG_10HZ, 8, 6, (1, 6), (6,), plan_ngsim),
}
"""The datasets, in the order they run. Epochs per run (training samples / 16 per step): nuScenes 1 (1,224: 77
steps), Waymo 3 (422: 81), INTERACTION 2 (529: 68), NGSIM 8 (117: 64)."""


def config_samples(config: Path) -> SampleConfig:
    """The sample settings a training config's model needs."""
    probe = load_config(config, ['data.train="-"', 'data.val="-"'])
    return sample_config_for(model_config(probe), probe["data"])


def plan_split(name: str, root: Path, *, quick: bool = False, config: Path | None = None) -> tuple[Split, SampleConfig]:
    """The checked split of dataset ``name`` and the sample settings of its config.

    Raises:
        ValueError: If a window of the evaluation split shares a recording / step with training.
        FileNotFoundError: If the dataset's folder is missing (nuScenes; the other readers count it as skipped).
    """
    spec = DATASETS[name]
    sample = config_samples(config or spec.config)
    split = spec.plan(root, sample, quick)
    check_disjoint(split.train, split.eval, split.by)
    if quick:
        split.train, split.eval = split.train[:QUICK_WINDOWS], split.eval[:QUICK_WINDOWS]
    return split, sample


# -------------------------------------------------------------------------------------------------------- shards
def write_windows(windows: Sequence[Window], config: SampleConfig, parent: Path, name: str) -> tuple[Path, dict]:
    """Build the samples of ``windows`` into a shard folder under ``parent`` (reused if already built).

    The folder is ``<parent>/<name>_<digest>``, the digest of the windows and the sample settings, so a changed
    split or config gets a new folder (and every run trained on it is retrained). Samples that fail or hold values
    no real scene has are skipped and counted, as the dataset builder does.

    Returns:
        ``(folder, {"windows", "samples", "skipped", "examples"})``.
    """
    header = {
        "format_version": FORMAT_VERSION,
        "options": {"benchmark": "benchmarks/accuracy_real.py", "windows": [w.key() for w in windows]},
        "sample_config": sample_config_to_dict(config),
    }
    text = json.dumps(header, sort_keys=True)
    out = parent / f"{name}_{hashlib.sha1(text.encode()).hexdigest()[:10]}"
    index_path = out / "index.json"
    if index_path.is_file():
        try:
            index = json.loads(index_path.read_text())
            if index.get("complete") and json.dumps({k: index.get(k) for k in header}, sort_keys=True) == text:
                return out, {k: index[k] for k in ("windows", "samples", "skipped", "examples")}
        except (OSError, ValueError, KeyError):
            pass
        shutil.rmtree(out)
    samples, skipped, examples = [], Counter[str](), []
    for window in windows:
        for target in window.targets:
            try:
                with np.errstate(over="ignore", invalid="ignore"):
                    sample = build_sample(window.scene, int(target), config)
                problem = sample_problem(sample)
            except FiMDataError as error:
                problem, reason = str(error), f"sample: {error.field}"
            except Exception as error:  # noqa: BLE001 - a bad sample is counted, never aborts the benchmark
                problem, reason = str(error), f"sample: {type(error).__name__}"
            else:
                reason = f"sample: {problem}"
            if problem is None:
                samples.append(sample)
                continue
            skipped[reason] += 1
            if len(examples) < 10:
                examples.append(f"{window.scene.scenario_id} track {window.scene.track_ids[target]}: {problem}")
    (out / "shards").mkdir(parents=True, exist_ok=True)
    shards = []
    if samples:
        arrays = stack_samples(samples)

        def save(tmp: Path) -> None:
            with open(tmp, "wb") as handle:
                np.savez(handle, **arrays)

        atomic_write(out / "shards" / "shard_00000.npz", save)
        shards = [{"name": "shard_00000", "samples": len(samples)}]
    info = {
        "windows": len(windows),
        "samples": len(samples),
        "skipped": dict(sorted(skipped.items())),
        "examples": examples,
    }
    index = {**header, "complete": True, "shards": shards, "shards_done": 1, "shards_planned": 1, **info}
    atomic_write(index_path, lambda tmp: tmp.write_text(json.dumps(index, indent=1)))
    return out, info


def endpoint_outside(dataset: ShardDataset, config: SampleConfig) -> float:
    """Share of samples whose last observed future position lies off the planning grid."""
    assert config.grid is not None
    outside = 0
    for i in range(len(dataset)):
        s = dataset[i]
        valid = np.flatnonzero(s.future_mask)
        end = config.grid.metres_to_cells(np.asarray(s.future[valid[-1]], np.float64))
        outside += not bool(config.grid.contains(end))
    return outside / max(len(dataset), 1)


def recording_counts(windows: Sequence[Window]) -> dict[str, int]:
    """Windows per recording."""
    return dict(sorted(Counter(w.recording for w in windows).items()))


# -------------------------------------------------------------------------------------------------------- verdict
def key_metrics(spec: DatasetSpec) -> tuple[str, ...]:
    """The metrics of the verdict and of the tables' first columns."""
    k = spec.k
    return (f"brier-minFDE_{k}", f"minFDE_{k}", f"minADE_{k}", f"MR_{k}")


def verdict(rows: dict[str, dict[str, Any]], spec: DatasetSpec, part: str = "all") -> dict[str, dict[str, Any]]:
    """For each FiM row and key metric: its mean, the best baseline, and whether FiM is lower (better)."""
    baselines = {n: r for n, r in rows.items() if n not in nus.ROW_NAMES.values()}
    out: dict[str, dict[str, Any]] = {}
    for name in (n for n in nus.ROW_NAMES.values() if n in rows):
        out[name] = {}
        for metric in key_metrics(spec):
            value = rows[name][part][metric]
            best = min(baselines, key=lambda b: baselines[b][part][metric])
            base = float(baselines[best][part][metric])
            out[name][metric] = {
                "fim": value["mean"],
                "std": value["std"],
                "best_baseline": best,
                "baseline": base,
                "beats": bool(value["mean"] < base),
            }
    return out


def verdict_lines(result: dict[str, Any], spec: DatasetSpec) -> list[str]:
    """Plain sentences: where each FiM row beats every baseline, and where it does not."""
    lines = []
    for name, metrics in result["verdict"].items():
        lost = {m: v for m, v in metrics.items() if not v["beats"]}
        if not lost:
            lines.append(f"- {name}: **beats every baseline** on {', '.join(metrics)}.")
            continue
        detail = "; ".join(
            f"{m} {v['fim']:.3f} ± {v['std']:.3f} vs {v['baseline']:.3f} ({v['best_baseline']})"
            for m, v in lost.items()
        )
        won = [m for m in metrics if m not in lost]
        tail = f" It does beat them on {', '.join(won)}." if won else ""
        lines.append(f"- {name}: **does not beat every baseline**: {detail}.{tail}")
    return lines


# ------------------------------------------------------------------------------------------------------ one dataset
def run_dataset(spec: DatasetSpec, args: argparse.Namespace, root: Path, out: Path) -> dict[str, Any]:
    """Split, build, train every (variant, seed) and score one dataset; returns its results."""
    tick = time.perf_counter()
    split, sample = plan_split(spec.name, root, quick=args.quick)
    print(f"[{spec.name}] {split.description}", flush=True)
    if split.skipped:
        print(f"[{spec.name}] unreadable recordings skipped: {split.skipped} {split.examples}", flush=True)
    data_dir = out / "data"
    train_dir, train_info = write_windows(split.train, sample, data_dir, "train")
    eval_dir, eval_info = write_windows(split.eval, sample, data_dir, "eval")
    # the trainer's own end-of-run validation (not used: last.pt is scored) reads training windows only, so the
    # training process never touches an evaluation window and no run spends time validating on all of them
    val_dir, _ = write_windows(split.train[:TRAINER_VAL_WINDOWS], sample, data_dir, "trainer_val")
    for side, info in (("train", train_info), ("eval", eval_info)):
        if info["samples"] == 0:
            raise ValueError(
                f"the {side} split holds no samples (windows {info['windows']}, skipped samples {info['skipped']}, "
                f"unreadable recordings {split.skipped}: {split.examples[:2]})"
            )
    train_set, eval_set = ShardDataset(train_dir), ShardDataset(eval_dir)
    build_seconds = time.perf_counter() - tick
    print(
        f"[{spec.name}] windows train {train_info['windows']} / eval {eval_info['windows']}, samples train "
        f"{len(train_set)} / eval {len(eval_set)}, skipped {train_info['skipped']} / {eval_info['skipped']} "
        f"({build_seconds:.0f} s)",
        flush=True,
    )

    run_args = argparse.Namespace(
        config=spec.config,
        epochs=None if args.quick and args.epochs is None else (args.epochs or spec.epochs),
        max_steps=args.max_steps,
        init_from=args.init_from,
        set=list(args.set),
        threads=args.threads,
    )
    runs: list[dict[str, Any]] = []
    predictors: dict[str, nus.Predictor] = {}
    train_seconds = 0.0
    for variant in args.variants:
        for seed in args.seeds:
            run_dir = out / "runs" / f"{variant}_seed{seed}"
            config = nus.run_config(run_args, variant, seed, train_dir, val_dir, run_dir)
            predictors[f"{variant}/{seed}"], record = nus.train_run(config, variant, seed, run_dir, fresh=args.fresh)
            train_seconds += record["train_seconds"]
            runs.append(record)
            print(
                f"[{spec.name}] {variant} seed {seed}: {record['steps']} steps, {record['train_seconds']:.0f} s",
                flush=True,
            )

    tick = time.perf_counter()
    scored = nus.score(
        eval_set,
        {**predictors, **nus.baseline_predictors(spec.k)},
        batch_size=args.batch_size,
        limit=args.limit,
        nuscenes_ks=spec.nuscenes_ks,
        argoverse_ks=spec.argoverse_ks,
    )
    eval_seconds = time.perf_counter() - tick
    rows: dict[str, dict[str, Any]] = {}
    for variant in args.variants:
        per_seed = [scored[f"{variant}/{s}"] for s in args.seeds]
        rows[nus.ROW_NAMES[variant]] = {
            part: {key: nus.aggregate([r[part][key] for r in per_seed]) for key in per_seed[0][part]}
            for part in ("all", "moving")
        }
    for name in nus.baseline_predictors(spec.k):
        rows[name] = scored[name]
    result = {
        "title": spec.title,
        "config": str(spec.config.relative_to(ROOT) if spec.config.is_relative_to(ROOT) else spec.config),
        "k": spec.k,
        "split": {
            "by": split.by,
            "description": split.description,
            "train_windows": recording_counts(split.train),
            "eval_windows": recording_counts(split.eval),
            "dropped_across_boundary": split.dropped,
            "unreadable": split.skipped,
            "unreadable_examples": split.examples,
        },
        "samples": {"train": len(train_set), "eval": len(eval_set)},
        "windows": {"train": train_info["windows"], "eval": eval_info["windows"]},
        "skipped_samples": {"train": train_info["skipped"], "eval": eval_info["skipped"]},
        "skipped_examples": train_info["examples"][:3] + eval_info["examples"][:3],
        "endpoint_outside_grid": {
            "train": endpoint_outside(train_set, sample),
            "eval": endpoint_outside(eval_set, sample),
        },
        "data": {"train": str(train_dir), "eval": str(eval_dir)},
        "epochs": runs[0]["epochs"] if runs else None,
        "runs": runs,
        "rows": rows,
        "eval_limit": args.limit,
        "build_seconds": build_seconds,
        "train_seconds": train_seconds,
        "eval_seconds": eval_seconds,
    }
    result["verdict"] = verdict(rows, spec) if args.variants else {}
    return result


# ---------------------------------------------------------------------------------------------------------- main
def _dataset_names(values: Sequence[str]) -> list[str]:
    names = [n.strip() for v in values for n in v.split(",") if n.strip()]
    unknown = [n for n in names if n not in DATASETS]
    if unknown:
        raise SystemExit(f"error: unknown dataset(s) {unknown}; choose from {', '.join(DATASETS)}")
    return list(dict.fromkeys(names))


def make_parser() -> argparse.ArgumentParser:
    """The argument parser."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", type=Path, help="shared data folder (default: $FIM_SHARED_DATA or ../shared/data)")
    p.add_argument("--out", type=Path, default=ROOT / "runs" / "bench_real", help="output folder")
    p.add_argument(
        "--datasets", nargs="+", default=[",".join(DATASETS)], help=f"comma-separated (default {','.join(DATASETS)})"
    )
    nus.add_run_options(p)
    p.add_argument("--epochs", type=int, help="training epochs of every dataset (default: each dataset's own)")
    p.add_argument("--limit", type=int, help="score only the first N evaluation samples of each dataset")
    p.add_argument(
        "--set",
        nargs="*",
        action="extend",
        default=[],
        metavar="KEY=VALUE",
        help="more training config overrides (all)",
    )
    p.add_argument(
        "--quick", action="store_true", help=f"smoke run: {QUICK_WINDOWS} windows per split, 2 steps, 1 seed"
    )
    p.add_argument("--pooled", action="store_true", help="one model for every 10 Hz dataset: see real_pooled.py")
    return p


def run_defaults(args: argparse.Namespace) -> None:
    """Fill the seeds (0 1 2; ``--quick``: 0, 2 steps, small validation) and set torch's threads, in place."""
    if args.quick:
        args.seeds = args.seeds or [0]
        args.max_steps = args.max_steps or 2
        args.set = [*args.set, "train.val_batch_size=64", "model.qirl.num_rollouts_eval=16"]
    args.seeds = args.seeds or [0, 1, 2]
    torch.set_num_threads(args.threads)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """Run the benchmark; returns the results (also written to ``<out>/results.json`` and ``results.md``).

    ``--pooled`` runs :mod:`benchmarks.real_pooled` instead (one model for every 10 Hz dataset) with the other
    arguments.
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    if "--pooled" in argv:
        from benchmarks import real_pooled

        return real_pooled.main([a for a in argv if a != "--pooled"])
    args = make_parser().parse_args(argv)
    names = _dataset_names(args.datasets)
    run_defaults(args)
    start = time.perf_counter()
    machine = nus.machine_info()
    root = Path(args.data) if args.data else shared_data_root()
    out = Path(args.out)
    datasets: dict[str, dict[str, Any]] = {}
    for name in names:
        try:
            datasets[name] = run_dataset(DATASETS[name], args, root, out / name)
        except Exception as error:  # noqa: BLE001 - one dataset failing must not lose the others' results
            datasets[name] = {"title": DATASETS[name].title, "error": f"{type(error).__name__}: {error}"}
            print(f"[{name}] FAILED: {datasets[name]['error']}", flush=True)
    results: dict[str, Any] = {
        "benchmark": "benchmarks/accuracy_real.py",
        "command": command_line(__file__, argv),
        "machine": machine,
        "seeds": list(args.seeds),
        "variants": list(args.variants),
        "max_steps": args.max_steps,
        "init_from": str(args.init_from),
        "data": str(root),
        "datasets": datasets,
        "wall_seconds": time.perf_counter() - start,
        "load_average_end": load_average(),
    }
    write_report(out, results, render_markdown(results))
    return results


def _count(value: float | dict[str, Any]) -> int:
    """A row's sample count (a FiM row holds it per seed)."""
    return int(value["mean"] if isinstance(value, dict) else value)


def _fmt(value: float | None, spec: str = ".1f") -> str:
    return "n/a" if value is None or not math.isfinite(value) else format(value, spec)


def render_markdown(results: dict[str, Any]) -> str:
    """The results as markdown: the machine line, then per dataset its split, counts, table and verdict."""
    m = results["machine"]
    dirty = " (with local changes)" if m["git_dirty"] else ""
    parts = [
        f"{m['date_utc']} UTC, {m['cpu']} ({m['cores']} cores, shared), torch {m['torch']} with "
        f"{m['torch_threads']} thread(s), load average {_fmt(m['load_average'])} at start / "
        f"{_fmt(results['load_average_end'])} at the end; git {m['git_commit']}{dirty}. `{results['command']}`. "
        f"Seeds {results['seeds']}, last.pt scored, total {results['wall_seconds'] / 60:.1f} min. FiM rows: mean ± "
        "sample std over the seeds; baselines are deterministic and scored on the same samples and batches."
    ]
    for name, res in results["datasets"].items():
        parts.append(f"## {res['title']} (`{name}`)")
        if "error" in res:
            parts.append(f"**FAILED, no results**: {res['error']}")
            continue
        spec = DATASETS[name]
        steps = sorted({r["steps"] for r in res["runs"]})
        skipped = {k: v for k, v in res["skipped_samples"].items() if v}
        grid = res["endpoint_outside_grid"]
        parts.append(
            f"Split {res['split']['description']}. Windows train {res['windows']['train']} / evaluate "
            f"{res['windows']['eval']}; samples (targets) train **{res['samples']['train']}** / evaluate "
            f"**{res['samples']['eval']}**"
            + (f" (first {res['eval_limit']} scored)" if res["eval_limit"] else "")
            + f"; skipped samples {skipped or 'none'}; unreadable recordings {res['split']['unreadable'] or 'none'}. "
            f"Ground-truth endpoints off the planning grid: {grid['train']:.1%} train / {grid['eval']:.1%} evaluate. "
            f"`{res['config']}`, K = {res['k']}, {res['epochs']} epochs ({', '.join(map(str, steps))} steps per run). "
            f"Build {res['build_seconds']:.0f} s, training {res['train_seconds'] / 60:.1f} min in all, evaluation "
            f"{res['eval_seconds']:.0f} s."
        )
        columns = [*key_metrics(spec), "minADE_1", "minFDE_1", f"ECE_{spec.k}"]
        moving = "/".join(str(c) for c in sorted({_count(row["moving"]["count"]) for row in res["rows"].values()}))
        parts.append("All targets:\n\n" + nus.markdown_table(res["rows"], "all", columns))
        parts.append(
            f"Targets moving at the current step (>= {nus.MOVING_SPEED:g} m/s, {moving}):\n\n"
            + nus.markdown_table(res["rows"], "moving", columns)
        )
        if res["verdict"]:
            parts.append(
                "Does FiM beat both baselines (all targets, lower is better)?\n\n" + "\n".join(verdict_lines(res, spec))
            )
    return "\n\n".join(parts) + "\n"


if __name__ == "__main__":
    _results = main()
    sys.exit(1 if any("error" in d for d in _results["datasets"].values()) else 0)
