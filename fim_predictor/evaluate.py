"""``python -m fim_predictor.evaluate`` / ``fim evaluate``: a checkpoint on a built dataset split.

Runs the model in eval mode over every sample of the split (in order, with one rollout generator seeded once, so
a run is reproducible for a given batch size and device), and the constant-velocity baseline
(:mod:`fim_predictor.baselines`) on the same samples. Reports, for both:

- Argoverse metrics at ``--k`` (minADE, minFDE, MR, brier-minFDE, brier, p-minFDE; top-k by probability,
  renormalised; see :mod:`fim_predictor.metrics.argoverse`);
- calibration (ECE/MCE of the top mode's probability against "it is the best mode");
- nuScenes metrics at k = 1, 5, 10 when the split holds nuScenes samples, or with ``--nuscenes``.

Samples that are not finite or hold absurd values (:func:`fim_predictor.data.builder.sample_problem`; a
dataset built before the builder checked them may hold some) are left out and counted by reason; the report
names the shard and position of each (``skipped``, ``skipped_examples``).

The off-road rate is not computed: built samples carry lane centerlines but no drivable-area polygons (the JSON
says so under ``offroad``). The tables are printed as markdown and, with ``--out``, written as JSON (atomically).

Submissions (``--submission FORMAT --submission-out FILE``) hold the model's predictions in the global frame:
``av2`` (challenge parquet, 60 steps), ``av1`` (forecasting h5, 30 steps, integer sequence ids; needs h5py) and
``nuscenes`` (prediction JSON, 12 steps). The nuScenes devkit keys predictions by instance and sample tokens;
built samples keep the ScenarioNet track id (for nuScenes the instance token) and the scene id but not the
keyframe's sample token, so ``instance`` is the track id and ``sample`` is ``"<scene id>_<n>"`` with ``n`` the
0-based count of earlier samples of the same (scene, track) in the split (its n-th window).
"""

from __future__ import annotations

import argparse
import sys
from collections import Counter
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import torch
from tqdm import tqdm

from fim_env.errors import FiMDataError
from fim_predictor.baselines import constant_velocity
from fim_predictor.data.builder import sample_problem
from fim_predictor.data.dataset import Batch, ShardDataset, collate_samples
from fim_predictor.inference import (
    Predictions,
    load_predictor,
    resolve_device,
    rollout_generator,
    run_model,
    set_threads,
)
from fim_predictor.metrics import ArgoverseAccumulator, CalibrationAccumulator, NuScenesAccumulator, format_table
from fim_predictor.model.contract import check_compatible
from fim_predictor.model.fim import FiMModel
from fim_predictor.submissions import FORMATS
from fim_predictor.submissions._io import atomic_write_json, check_output_file

__all__ = [
    "MODEL_ROW",
    "BASELINE_ROW",
    "evaluate_model",
    "main",
    "make_parser",
    "open_split",
    "usable_batches",
    "write_submission",
]

MODEL_ROW = "FiM"
BASELINE_ROW = "constant velocity"
NUSCENES_KS = (1, 5, 10)
OFFROAD_NOTE = "not computed: built samples carry no drivable-area polygons"
_SKIP_EXAMPLES = 10  # unusable samples named in the report (all are counted)


def make_parser() -> argparse.ArgumentParser:
    """The argument parser."""
    p = argparse.ArgumentParser(
        prog="fim evaluate",
        description="Evaluate a FiM checkpoint on a built dataset split against constant velocity.",
        epilog="example: fim evaluate --checkpoint runs/highway/best.pt --data data/highway --split val --out m.json",
    )
    p.add_argument(
        "--checkpoint",
        default="default",
        help="checkpoint file, or a shipped one: 'default' (= 'highway'), 'highway', 'real', 'nuscenes'",
    )
    p.add_argument("--data", required=True, help="dataset folder built by `fim data build` (holds index.json)")
    p.add_argument("--split", help="sub-folder of --data to evaluate (e.g. val); default: --data itself")
    p.add_argument("--k", type=int, default=6, help="top-k of the Argoverse metrics (default 6)")
    p.add_argument("--out", help="write the metrics as JSON here")
    p.add_argument("--submission", choices=FORMATS, help="also write a challenge submission of this format")
    p.add_argument("--submission-out", help="the submission file (required with --submission)")
    p.add_argument("--batch-size", type=int, default=16)
    p.add_argument("--device", default="auto", help="auto (CUDA if available), cpu, cuda, cuda:N")
    p.add_argument("--seed", type=int, help="rollout generator seed (default: the model's qirl.eval_seed)")
    p.add_argument("--nuscenes", action="store_true", help="also report nuScenes metrics (automatic for nuScenes)")
    p.add_argument("--cv-modes", type=int, default=1, help="modes of the constant-velocity baseline (default 1)")
    p.add_argument("--limit", type=int, help="evaluate only the first N samples")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--threads", type=int, help="CPU threads for torch (default: one per core)")
    return p


def open_split(data: str | Path, split: str | None = None) -> ShardDataset:
    """The samples of ``data`` (or its ``split`` sub-folder).

    Raises:
        FileNotFoundError: If the folder or the split is missing (listing the splits found).
        FiMDataError: For an unreadable or unfinished build.
        ValueError: If the split holds no samples.
    """
    root = Path(data)
    if not root.is_dir():
        raise FileNotFoundError(f"dataset folder {root} does not exist")
    folder = root / split if split else root
    if not (folder / "index.json").is_file():
        found = sorted(p.parent.name for p in root.glob("*/index.json"))
        hint = f"; splits found under {root}: {', '.join(found)}" if found else ""
        what = f"split {split!r} ({folder})" if split else f"{folder}"
        raise FileNotFoundError(f"{what} holds no built dataset (index.json){hint}")
    dataset = ShardDataset(folder)
    if len(dataset) == 0:
        skipped = dataset.index.get("skipped") or {}
        raise ValueError(f"dataset split {folder} is empty: 0 samples (skipped while building: {skipped or 'none'})")
    return dataset


class _Scores:
    """The accumulators of one row of the table."""

    def __init__(self, k: int, nuscenes: bool) -> None:
        self.argoverse = ArgoverseAccumulator(k=k)
        self.calibration = CalibrationAccumulator(k=k)
        self.nuscenes = NuScenesAccumulator(ks=NUSCENES_KS) if nuscenes else None

    def update(self, traj: torch.Tensor, prob: torch.Tensor, future: torch.Tensor, mask: torch.Tensor) -> None:
        traj, prob = traj.double().cpu(), prob.double().cpu()
        self.argoverse.update(traj, prob, future, mask)
        self.calibration.update(traj, prob, future, mask)
        if self.nuscenes is not None:
            self.nuscenes.update(traj, prob, future, mask)

    def report(self) -> dict[str, Any]:
        cal = self.calibration.compute()
        out: dict[str, Any] = {
            "argoverse": self.argoverse.compute().as_dict(),
            "calibration": {**cal.as_dict(), "bins": [b._asdict() for b in cal.bins]},
        }
        if self.nuscenes is not None:
            out["nuscenes"] = self.nuscenes.compute().as_dict()
        return out

    def row(self) -> dict[str, float | int]:
        return {**self.argoverse.compute().as_dict(), **self.calibration.compute().as_dict()}


def evaluate_model(
    model: FiMModel,
    dataset: torch.utils.data.Dataset,
    *,
    k: int = 6,
    batch_size: int = 16,
    seed: int | None = None,
    nuscenes: bool | None = None,
    cv_modes: int = 1,
    limit: int | None = None,
    progress: bool = False,
) -> tuple[dict[str, Any], Predictions]:
    """Metrics of a model and of constant velocity on the same samples.

    Args:
        model: The model (put in eval mode).
        dataset: Samples (e.g. a :class:`ShardDataset`).
        k: Top-k of the Argoverse metrics and the calibration.
        batch_size: Samples per forward pass.
        seed: Rollout generator seed (None: ``qirl.eval_seed``).
        nuscenes: Report nuScenes metrics; None: when a sample's source is ``scenarionet/nuscenes``.
        cv_modes: Modes of the constant-velocity baseline.
        limit: Use only the first ``limit`` samples.
        progress: Show a progress bar.

    Returns:
        ``(report, predictions)``: the report holds ``samples`` (evaluated), ``skipped`` (unusable samples left
        out, by reason) and ``skipped_examples`` (where the first ones are stored), ``k``, ``model_modes``, per
        row the metric groups, ``offroad`` and the markdown ``table``; predictions are the model's, in dataset
        order.

    Raises:
        ValueError: For an empty dataset, one without a usable sample, or a batch the model rejects.
        FiMDataError: For a shard that cannot be read.
    """
    n = len(dataset) if limit is None else min(limit, len(dataset))  # type: ignore[arg-type]
    if n <= 0:
        raise ValueError("no samples to evaluate")
    if batch_size < 1:
        raise ValueError(f"batch size must be >= 1, got {batch_size}")
    model.eval()
    generator = rollout_generator(model, seed)
    rows: dict[str, _Scores] | None = None
    parts: list[Predictions] = []
    skipped: Counter[str] = Counter()
    examples: list[str] = []
    batches = tqdm(
        usable_batches(dataset, n, batch_size, skipped, examples),
        total=-(-n // batch_size),
        desc="evaluate",
        unit="batch",
        disable=not progress,
        file=sys.stderr,
    )
    for batch in batches:
        if rows is None:
            use_nus = nuscenes if nuscenes is not None else any(s == "scenarionet/nuscenes" for s in batch.source)
            rows = {MODEL_ROW: _Scores(k, use_nus), BASELINE_ROW: _Scores(k, use_nus)}
        out = run_model(model, batch, generator=generator)
        future, mask = batch.future.double(), batch.future_mask
        rows[MODEL_ROW].update(out.trajectories, out.probabilities, future, mask)
        cv_traj, cv_prob = constant_velocity(batch, num_modes=cv_modes)
        rows[BASELINE_ROW].update(cv_traj, cv_prob, future, mask)
        parts.append(Predictions.from_batch(batch, out.trajectories, out.probabilities))
    if rows is None:
        raise ValueError(f"none of the {n} samples is usable (skipped: {dict(skipped)}; first: {examples[0]})")
    table = format_table({name: r.row() for name, r in rows.items()})
    nus = rows[MODEL_ROW].nuscenes is not None
    if nus:
        table += "\n\nnuScenes convention:\n\n" + format_table(
            {name: r.nuscenes.compute() for name, r in rows.items() if r.nuscenes is not None}
        )
    report: dict[str, Any] = {
        "samples": n - sum(skipped.values()),
        "skipped": dict(sorted(skipped.items())),
        "skipped_examples": examples,
        "k": k,
        "model_modes": model.config.decoder.num_modes,
        "baseline_modes": cv_modes,
        "seed": model.config.qirl.eval_seed if seed is None else seed,
        "batch_size": batch_size,
        "sources": dict(Counter(s for p in parts for s in p.source)),
        "rows": {name: r.report() for name, r in rows.items()},
        "offroad": None,
        "offroad_note": OFFROAD_NOTE,
        "table": table,
    }
    return report, Predictions.concat(parts)


def usable_batches(
    dataset: torch.utils.data.Dataset, n: int, batch_size: int, skipped: Counter[str], examples: list[str]
) -> Iterator[Batch]:
    """Batches of consecutive samples among the first ``n``, leaving out unusable ones.

    Each one left out is counted in ``skipped`` by reason, and the first :data:`_SKIP_EXAMPLES` are described in
    ``examples`` by where they are stored. Without unusable samples the batches are those of
    :func:`fim_predictor.inference.iterate_batches`.
    """
    locate = getattr(dataset, "locate", None)
    chunk = []
    for i in range(n):
        sample = dataset[i]
        problem = sample_problem(sample)
        if problem is not None:
            skipped[problem] += 1
            if len(examples) < _SKIP_EXAMPLES:
                where = locate(i) if locate is not None else f"sample {i}"
                examples.append(f"{where} (scenario {sample.scenario_id}, track {sample.track_id}): {problem}")
            continue
        chunk.append(sample)
        if len(chunk) == batch_size:
            yield collate_samples(chunk)
            chunk = []
    if chunk:
        yield collate_samples(chunk)


def write_submission(fmt: str, path: str | Path, predictions: Predictions) -> Path:
    """Write the predictions as a challenge submission (global frame); see the module docstring for the keys.

    Raises:
        ValueError: For an unknown format, or predictions the format cannot hold (steps, ids, modes).
        RuntimeError: For ``av1`` without h5py.
    """
    from fim_predictor import submissions

    traj, prob = predictions.world_trajectories(), predictions.probabilities
    if fmt == "av2":
        return submissions.write_av2_submission(path, predictions.scenario_id, predictions.track_id, traj, prob)
    if fmt == "av1":
        count = Counter(predictions.scenario_id)
        dup = [s for s, c in count.items() if c > 1]
        if dup:
            raise ValueError(f"Argoverse 1 predicts one agent per sequence; sequence {dup[0]} has {count[dup[0]]}")
        return submissions.write_av1_submission(path, predictions.scenario_id, traj, prob)
    if fmt == "nuscenes":
        seen: Counter[tuple[str, str]] = Counter()
        samples = []
        for scenario, track in zip(predictions.scenario_id, predictions.track_id, strict=True):
            samples.append(f"{scenario}_{seen[(scenario, track)]}")
            seen[(scenario, track)] += 1
        return submissions.write_nuscenes_submission(path, predictions.track_id, samples, traj, prob)
    raise ValueError(f"unknown submission format {fmt!r}; choose one of {FORMATS}")


def main(argv: list[str] | None = None) -> int:
    """Run the CLI; returns the exit status (0 ok, 2 bad arguments, 1 any other error)."""
    from fim_predictor.checkpoint import CheckpointError

    parser = make_parser()
    args = parser.parse_args(argv)
    if args.submission and not args.submission_out:
        parser.error("--submission needs --submission-out FILE")
    if args.k < 1 or args.batch_size < 1 or args.cv_modes < 1:
        parser.error("--k, --batch-size and --cv-modes must be >= 1")
    if args.limit is not None and args.limit < 1:
        parser.error(f"--limit must be >= 1, got {args.limit}")
    try:
        for option, value in (("--out", args.out), ("--submission-out", args.submission_out)):
            if value:  # before the model runs, not after
                check_output_file(value, option)
        set_threads(args.threads)
        device = resolve_device(args.device)
        dataset = open_split(args.data, args.split)
        model, path = load_predictor(args.checkpoint, device)
        check_compatible(model.config, dataset.config, where=f"the data in {dataset.root}")
        if args.k > model.config.decoder.num_modes:
            modes = model.config.decoder.num_modes
            print(f"note: --k {args.k} > the model's {modes} modes: all {modes} are used", file=sys.stderr)
        report, predictions = evaluate_model(
            model,
            dataset,
            k=args.k,
            batch_size=args.batch_size,
            seed=args.seed,
            nuscenes=True if args.nuscenes else None,
            cv_modes=args.cv_modes,
            limit=args.limit,
            progress=not args.no_progress,
        )
        report.update(checkpoint=str(path), data=str(dataset.root), split=args.split, device=str(device))
        if report["skipped"]:
            total = sum(report["skipped"].values())
            print(f"note: {total} unusable samples left out ({report['skipped']}):", file=sys.stderr)
            for example in report["skipped_examples"]:
                print(f"  {example}", file=sys.stderr)
        print(report["table"])
        if args.out:
            print(f"metrics written to {atomic_write_json(args.out, report)}")
        if args.submission:
            written = write_submission(args.submission, args.submission_out, predictions)
            print(f"{args.submission} submission ({len(predictions.track_id)} predictions) written to {written}")
    except (OSError, CheckpointError, FiMDataError, ValueError, RuntimeError) as error:
        print(f"fim evaluate: error: {error}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
