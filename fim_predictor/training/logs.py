"""Run logs: CSV files (one row per step / validation) and TensorBoard scalars, written by rank 0 only.

``train_log.csv``: ``step, epoch, lr, total, irl, ogm, reg_proposal, reg_all, reg_refined, cls, grad_norm, spread,
far_share, samples_per_s, skipped`` (loss terms averaged over ranks, full float precision; ``spread`` and
``far_share`` the batch's mode diversity). ``val_log.csv``: ``step, epoch`` and every
validation metric (the model's, and constant velocity's with a ``cv/`` prefix). On resume, rows past the
checkpoint's step (written by the interrupted run after its last checkpoint) are dropped, and TensorBoard purges
them too, so the logs read like one uninterrupted run.
"""

from __future__ import annotations

import csv
import os
from pathlib import Path
from typing import Any

__all__ = ["TRAIN_COLUMNS", "RunLogger", "read_csv"]

TRAIN_COLUMNS = [
    "step",
    "epoch",
    "lr",
    "total",
    "irl",
    "ogm",
    "reg_proposal",
    "reg_all",
    "reg_refined",
    "cls",
    "grad_norm",
    "spread",
    "far_share",
    "samples_per_s",
    "skipped",
]


def read_csv(path: str | Path) -> list[dict[str, str]]:
    """The rows of a CSV log (empty if the file does not exist)."""
    p = Path(path)
    if not p.exists():
        return []
    with open(p, newline="") as handle:
        return list(csv.DictReader(handle))


def _truncate(path: Path, last_step: int) -> None:
    """Drop rows with ``step > last_step`` (atomically)."""
    if not path.exists():
        return
    with open(path, newline="") as handle:
        reader = csv.reader(handle)
        rows = list(reader)
    if not rows:
        return
    header, body = rows[0], rows[1:]
    keep = [r for r in body if r and int(float(r[0])) <= last_step]
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(header)
        writer.writerows(keep)
    os.replace(tmp, path)


class RunLogger:
    """CSV + TensorBoard logging of one run (a no-op object on ranks other than 0).

    Args:
        out: The run folder.
        csv_on: Write the CSV files.
        tensorboard: Write TensorBoard events under ``out/tensorboard``.
        enabled: False on non-main ranks.
        resume_step: The step a resumed run continues after (rows past it are dropped); None for a new run.
    """

    def __init__(
        self, out: Path, *, csv_on: bool, tensorboard: bool, enabled: bool, resume_step: int | None = None
    ) -> None:
        self.enabled = enabled
        self.csv_on = csv_on and enabled
        self.train_path = out / "train_log.csv"
        self.val_path = out / "val_log.csv"
        if self.csv_on:
            out.mkdir(parents=True, exist_ok=True)
            for path in (self.train_path, self.val_path):
                if resume_step is None:
                    path.unlink(missing_ok=True)
                else:
                    _truncate(path, resume_step)
        self.writer: Any = None
        if tensorboard and enabled:
            from torch.utils.tensorboard import SummaryWriter

            purge = None if resume_step is None else resume_step + 1
            self.writer = SummaryWriter(log_dir=str(out / "tensorboard"), purge_step=purge)

    def _append(self, path: Path, row: dict[str, Any], columns: list[str]) -> None:
        new = not path.exists() or path.stat().st_size == 0
        if not new:
            with open(path, newline="") as handle:
                columns = next(csv.reader(handle))
        with open(path, "a", newline="") as handle:
            writer = csv.writer(handle)
            if new:
                writer.writerow(columns)
            writer.writerow([_fmt(row.get(c, "")) for c in columns])
            handle.flush()

    def train_step(self, row: dict[str, Any]) -> None:
        """Log one training step (keys of :data:`TRAIN_COLUMNS`)."""
        if not self.enabled:
            return
        if self.csv_on:
            self._append(self.train_path, row, TRAIN_COLUMNS)
        if self.writer is not None:
            for key in TRAIN_COLUMNS[2:]:
                if key in row and row[key] != "":
                    self.writer.add_scalar(f"train/{key}", float(row[key]), row["step"])

    def validation(self, step: int, epoch: int, metrics: dict[str, float]) -> None:
        """Log one validation."""
        if not self.enabled:
            return
        row = {"step": step, "epoch": epoch, **metrics}
        if self.csv_on:
            self._append(self.val_path, row, list(row))
        if self.writer is not None:
            for key, value in metrics.items():
                tag = key if key.startswith("cv/") else f"val/{key}"
                self.writer.add_scalar(tag, float(value), step)
            self.writer.flush()

    def close(self) -> None:
        """Flush and close TensorBoard."""
        if self.writer is not None:
            self.writer.close()
            self.writer = None


def _fmt(value: Any) -> str:
    if isinstance(value, float):
        return repr(value)
    return str(value)
