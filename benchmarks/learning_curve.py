"""The learning curve of a recipe: validation brier-minFDE_6 against samples seen, one line per run (issue 27).

Reads the ``val_log.csv`` and ``config.yaml`` of each run folder (samples seen = step x batch size: runs of one
process; a run warm-started with ``train.init_from`` from another run folder's checkpoint counts that run's samples
first, so a continuation is drawn where its starting point ended), draws every run's validation figure over the
samples it has seen, and writes a PNG and a markdown table (each run's validation after every evaluation, and its
best). Runs still training are drawn as far as they have validated. Nothing here reads a test split.

    .venv/bin/python benchmarks/learning_curve.py runs/broad_1x_s0 runs/broad_3x_s0 \\
        --out docs/learning_curve.png --metric brier-minFDE_6
"""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass
from pathlib import Path

import yaml

from fim_predictor.training.logs import read_csv

__all__ = ["Curve", "read_curve", "markdown", "plot"]


@dataclass(frozen=True)
class Curve:
    """One run's validation figures.

    Attributes:
        name: The run folder's name.
        samples: Samples seen at each validation.
        values: The metric at each validation.
        budget: The run's ``train.time_budget`` (or its step count), as written.
        planned_samples: The samples the run will have seen when it ends (None: unknown).
        start_from: The run folder it was warm-started from (None: from scratch), whose samples ``samples`` include.
    """

    name: str
    samples: tuple[int, ...]
    values: tuple[float, ...]
    budget: str
    planned_samples: int | None
    start_from: str | None = None


def _samples_before(init_from: str | None) -> tuple[int, str | None]:
    """Samples seen by the run folder holding the ``train.init_from`` checkpoint (0 if it is not a run's)."""
    if not init_from:
        return 0, None
    folder = Path(init_from).parent
    summary, config = folder / "summary.json", folder / "config.yaml"
    if not (summary.is_file() and config.is_file()):
        return 0, None  # an exported file or a checkpoint whose run is not here: counted from 0
    train = yaml.safe_load(config.read_text())["train"]
    own = int(json.loads(summary.read_text())["step"]) * int(train["batch_size"])
    before, _ = _samples_before(train.get("init_from"))
    return before + own, folder.name


def read_curve(run: str | Path, metric: str = "brier-minFDE_6") -> Curve:
    """The validation curve of a run folder.

    Raises:
        ValueError: If the folder has no ``config.yaml`` or its validation log lacks ``metric``.
    """
    run = Path(run)
    config_path = run / "config.yaml"
    if not config_path.is_file():
        raise ValueError(f"{run}: no config.yaml (not a training run folder)")
    config = yaml.safe_load(config_path.read_text())
    train = config["train"]
    per_step = int(train["batch_size"])
    summary = run / "summary.json"
    planned = None
    if summary.is_file():
        planned = int(json.loads(summary.read_text()).get("planned_steps") or 0) * per_step or None
    rows = read_csv(run / "val_log.csv")
    if rows and metric not in rows[0]:
        raise ValueError(f"{run / 'val_log.csv'}: no column {metric!r}; columns: {sorted(rows[0])}")
    offset, start_from = _samples_before(train.get("init_from"))
    samples = tuple(offset + int(float(r["step"])) * per_step for r in rows)
    values = tuple(float(r[metric]) for r in rows)
    budget = str(train.get("time_budget") or f"{train.get('max_steps') or train['epochs']} steps/epochs")
    if planned is None and train.get("time_budget"):
        from fim_predictor.training.budget import parse_budget

        parsed = parse_budget(train["time_budget"])
        planned = None if parsed.samples is None else parsed.steps_for_samples(per_step) * per_step
    planned = None if planned is None else planned + offset
    if start_from is not None:
        budget = f"{budget} after {start_from}"
    return Curve(run.name, samples, values, budget, planned, start_from)


def markdown(curves: list[Curve], metric: str) -> str:
    """A table: each run's budget, validations (samples seen: value), best and whether it has finished."""
    lines = [f"| run | budget | validation {metric} at k samples seen | best | finished |", "|---|---|---|---:|---|"]
    for c in curves:
        points = ", ".join(f"{s / 1000:.0f}k: {v:.3f}" for s, v in zip(c.samples, c.values, strict=True))
        best = f"{min(c.values):.3f}" if c.values else "-"
        done = "yes" if c.planned_samples and c.samples and c.samples[-1] >= c.planned_samples else "no"
        lines.append(f"| {c.name} | {c.budget} | {points or '-'} | {best} | {done} |")
    return "\n".join(lines)


def plot(curves: list[Curve], metric: str, out: Path, *, baseline: float | None = None) -> Path:
    """Draw the curves (samples seen on a log axis) into ``out``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    for c in curves:
        if c.values:
            ax.plot(c.samples, c.values, marker="o", label=f"{c.name} ({c.budget})")
    if baseline is not None:
        ax.axhline(baseline, color="grey", linestyle="--", label="lane-CV-6 on the same split")
    ax.set_xscale("log")
    ax.set_xlabel("training samples seen")
    ax.set_ylabel(f"validation {metric}")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp.png")
    fig.savefig(tmp, dpi=120)
    plt.close(fig)
    tmp.replace(out)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("runs", nargs="+", type=Path, help="training run folders")
    ap.add_argument("--metric", default="brier-minFDE_6")
    ap.add_argument("--out", type=Path, default=Path("docs/learning_curve.png"))
    ap.add_argument("--baseline", type=float, default=None, help="a baseline's figure on the same split (a line)")
    args = ap.parse_args(argv)
    try:
        curves = [read_curve(run, args.metric) for run in args.runs]
    except ValueError as error:
        raise SystemExit(f"learning_curve: {error}") from error
    print(markdown(curves, args.metric))
    print(f"\npicture: {plot(curves, args.metric, args.out, baseline=args.baseline)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
