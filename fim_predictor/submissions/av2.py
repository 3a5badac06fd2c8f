"""Argoverse 2 motion-forecasting challenge submission (parquet), as av2 <= 0.2.1 ``ChallengeSubmission`` writes it.

One row per (scenario, track, mode) with columns ``scenario_id`` (string), ``track_id`` (string),
``probability`` (float64) and ``predicted_trajectory_x`` / ``predicted_trajectory_y`` (lists of 60 float64, city
frame). The probabilities of each (scenario, track) sum to 1. av2 >= 0.3.0 reads a different, multi-world form;
this file is the single-agent challenge format of av2 0.2.x.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from fim_predictor.submissions._io import atomic_write, check_predictions

__all__ = ["AV2_COLUMNS", "AV2_FUTURE_STEPS", "read_av2_submission", "write_av2_submission"]

AV2_COLUMNS = ("scenario_id", "track_id", "probability", "predicted_trajectory_x", "predicted_trajectory_y")
AV2_FUTURE_STEPS = 60
_SCHEMA = pa.schema(
    [
        ("scenario_id", pa.string()),
        ("track_id", pa.string()),
        ("probability", pa.float64()),
        ("predicted_trajectory_x", pa.list_(pa.float64())),
        ("predicted_trajectory_y", pa.list_(pa.float64())),
    ]
)


def write_av2_submission(
    path: str | os.PathLike[str],
    scenario_ids: Sequence[str],
    track_ids: Sequence[str],
    trajectories: np.ndarray,
    probabilities: np.ndarray,
    *,
    future_steps: int = AV2_FUTURE_STEPS,
) -> Path:
    """Write an AV2 challenge parquet and read it back to check it.

    Args:
        path: The output ``.parquet`` file.
        scenario_ids: ``[N]`` scenario ids.
        track_ids: ``[N]`` track ids (one prediction per (scenario, track)).
        trajectories: ``[N, K, 60, 2]`` city-frame trajectories.
        probabilities: ``[N, K]`` mode scores, normalised here per prediction.
        future_steps: Required future steps (60 for the challenge; other values only for tests of other data).

    Returns:
        The path written.

    Raises:
        ValueError: On bad shapes, non-finite values, duplicates, or a file that does not read back right.
    """
    keys = [(str(s), str(t)) for s, t in zip(scenario_ids, track_ids, strict=True)]
    traj, prob = check_predictions(keys, trajectories, probabilities, steps=future_steps)
    n, k = prob.shape
    table = pa.Table.from_arrays(
        [
            pa.array(np.repeat([s for s, _ in keys], k).tolist(), pa.string()),
            pa.array(np.repeat([t for _, t in keys], k).tolist(), pa.string()),
            pa.array(prob.reshape(-1), pa.float64()),
            pa.array(list(traj[..., 0].reshape(n * k, -1)), pa.list_(pa.float64())),
            pa.array(list(traj[..., 1].reshape(n * k, -1)), pa.list_(pa.float64())),
        ],
        schema=_SCHEMA,
    )
    target = atomic_write(path, lambda tmp: pq.write_table(table, tmp))
    back = read_av2_submission(target)
    if len(back) != n:
        raise ValueError(f"{target}: read back {len(back)} predictions, wrote {n}")
    return target


def read_av2_submission(path: str | os.PathLike[str]) -> dict[tuple[str, str], tuple[np.ndarray, np.ndarray]]:
    """Read an AV2 submission parquet: ``{(scenario_id, track_id): (trajectories [K, T, 2], probabilities [K])}``.

    Raises:
        ValueError: If a column is missing, or a prediction's probabilities do not sum to 1 or its trajectories
            have unequal lengths.
    """
    table = pq.read_table(path)
    missing = [c for c in AV2_COLUMNS if c not in table.column_names]
    if missing:
        raise ValueError(f"{path}: missing columns {missing}; found {table.column_names}")
    cols = {c: table.column(c).to_pylist() for c in AV2_COLUMNS}
    grouped: dict[tuple[str, str], tuple[list, list]] = {}
    for s, t, p, x, y in zip(*(cols[c] for c in AV2_COLUMNS), strict=True):
        trajs, probs = grouped.setdefault((s, t), ([], []))
        if len(x) != len(y):
            raise ValueError(f"{path}: ({s}, {t}) has x and y of lengths {len(x)} and {len(y)}")
        trajs.append(np.stack([x, y], axis=-1))
        probs.append(p)
    out = {}
    for key, (trajs, probs) in grouped.items():
        p = np.asarray(probs, np.float64)
        if not np.isclose(p.sum(), 1.0):
            raise ValueError(f"{path}: probabilities of {key} sum to {p.sum()}, not 1")
        if len({len(tr) for tr in trajs}) != 1:
            raise ValueError(f"{path}: trajectories of {key} have unequal lengths")
        out[key] = (np.stack(trajs), p)
    return out
