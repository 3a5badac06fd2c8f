"""Argoverse 1 motion-forecasting challenge submission (gzip HDF5), as argoverse-api's ``generate_forecasting_h5``.

One dataset ``argoverse_forecasting`` of float64 rows ``[sequence_id, x, y, probability]``, one row per (mode,
step): ``K * 30`` rows per sequence, modes in order, city frame, gzip level 9. Sequence ids are the integer
names of the AV1 ``<id>.csv`` files (the scenario id of :func:`fim_env.scenes.load_av1`); AV1 predicts one agent
per sequence. Needs ``h5py`` (not a core dependency).
"""

from __future__ import annotations

import importlib.util
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from fim_predictor.submissions._io import atomic_write, check_predictions

__all__ = ["AV1_DATASET", "AV1_FUTURE_STEPS", "read_av1_submission", "write_av1_submission"]

AV1_DATASET = "argoverse_forecasting"
AV1_FUTURE_STEPS = 30


def _h5py():  # noqa: ANN202 - the module
    if importlib.util.find_spec("h5py") is None:
        raise RuntimeError(
            "the Argoverse 1 submission format is HDF5 and needs the h5py package (`pip install h5py`); "
            "it is not installed"
        )
    import h5py

    return h5py


def _sequence_id(value: str) -> int:
    try:
        return int(str(value))
    except ValueError:
        raise ValueError(
            f"Argoverse 1 sequence ids are integers (the csv file names), got scenario id {value!r}"
        ) from None


def write_av1_submission(
    path: str | os.PathLike[str],
    sequence_ids: Sequence[str | int],
    trajectories: np.ndarray,
    probabilities: np.ndarray,
    *,
    future_steps: int = AV1_FUTURE_STEPS,
) -> Path:
    """Write an AV1 forecasting h5 file.

    Args:
        path: The output ``.h5`` file.
        sequence_ids: ``[N]`` integer sequence ids (or their strings), one prediction each.
        trajectories: ``[N, K, 30, 2]`` city-frame trajectories.
        probabilities: ``[N, K]`` mode scores, normalised here per sequence.
        future_steps: Required future steps (30 for the challenge).

    Returns:
        The path written.

    Raises:
        RuntimeError: If h5py is not installed.
        ValueError: On bad shapes, non-integer or duplicate sequence ids, non-finite values.
    """
    h5py = _h5py()
    ids = [_sequence_id(s) for s in sequence_ids]
    traj, prob = check_predictions([(str(i),) for i in ids], trajectories, probabilities, steps=future_steps)
    n, k, t, _ = traj.shape
    rows = np.empty((n, k, t, 4), np.float64)
    rows[..., 0] = np.asarray(ids, np.float64)[:, None, None]
    rows[..., 1:3] = traj.astype(np.float32)  # argoverse-api stores float32-rounded coordinates
    rows[..., 3] = prob[:, :, None]

    def write(tmp: Path) -> None:
        with h5py.File(tmp, "w") as handle:
            handle.create_dataset(AV1_DATASET, data=rows.reshape(-1, 4), compression="gzip", compression_opts=9)

    return atomic_write(path, write)


def read_av1_submission(
    path: str | os.PathLike[str], *, future_steps: int = AV1_FUTURE_STEPS
) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """Read an AV1 h5 submission: ``{sequence_id: (trajectories [K, T, 2], probabilities [K])}``.

    Raises:
        RuntimeError: If h5py is not installed.
        ValueError: If the dataset is missing or a sequence's row count is not a multiple of ``future_steps``.
    """
    h5py = _h5py()
    with h5py.File(path, "r") as handle:
        if AV1_DATASET not in handle:
            raise ValueError(f"{path}: no {AV1_DATASET!r} dataset; found {list(handle)}")
        rows = np.asarray(handle[AV1_DATASET])
    out = {}
    for seq in dict.fromkeys(rows[:, 0].tolist()):
        block = rows[rows[:, 0] == seq]
        if len(block) % future_steps:
            raise ValueError(f"{path}: sequence {int(seq)} has {len(block)} rows, not a multiple of {future_steps}")
        block = block.reshape(-1, future_steps, 4)
        out[int(seq)] = (block[..., 1:3], block[:, 0, 3])
    return out
