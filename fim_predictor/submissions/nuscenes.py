"""nuScenes prediction challenge submission (JSON), as the devkit's ``eval/prediction`` reads it.

A JSON list of ``{"instance": str, "sample": str, "prediction": [K][12][2], "probabilities": [K]}`` with
``K <= 25`` modes of 12 steps (6 s at 2 Hz) in the global frame. The devkit identifies a prediction by the
instance token and the sample (keyframe) token; see :mod:`fim_predictor.evaluate` for what the toolkit uses
when the data carries no sample tokens.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from fim_predictor.submissions._io import atomic_write_json, check_predictions

__all__ = ["NUSCENES_FUTURE_STEPS", "NUSCENES_MAX_MODES", "read_nuscenes_submission", "write_nuscenes_submission"]

NUSCENES_FUTURE_STEPS = 12
NUSCENES_MAX_MODES = 25


def write_nuscenes_submission(
    path: str | os.PathLike[str],
    instances: Sequence[str],
    samples: Sequence[str],
    trajectories: np.ndarray,
    probabilities: np.ndarray,
    *,
    future_steps: int = NUSCENES_FUTURE_STEPS,
) -> Path:
    """Write a nuScenes prediction JSON.

    More than 25 modes are cut to the 25 most probable (stable order) before normalising.

    Args:
        path: The output ``.json`` file.
        instances: ``[N]`` instance tokens.
        samples: ``[N]`` sample tokens.
        trajectories: ``[N, K, 12, 2]`` global-frame trajectories.
        probabilities: ``[N, K]`` mode scores, normalised here per prediction.
        future_steps: Required future steps (12 for the challenge).

    Returns:
        The path written.

    Raises:
        ValueError: On bad shapes, non-finite values or duplicate (instance, sample) pairs.
    """
    traj = np.asarray(trajectories, np.float64)
    prob = np.asarray(probabilities, np.float64)
    if traj.ndim == 4 and prob.ndim == 2 and prob.shape[1] > NUSCENES_MAX_MODES:
        keep = np.argsort(-prob, axis=1, kind="stable")[:, :NUSCENES_MAX_MODES]
        traj = np.take_along_axis(traj, keep[:, :, None, None], axis=1)
        prob = np.take_along_axis(prob, keep, axis=1)
    keys = [(str(i), str(s)) for i, s in zip(instances, samples, strict=True)]
    traj, prob = check_predictions(keys, traj, prob, steps=future_steps, max_modes=NUSCENES_MAX_MODES)
    records = [
        {"instance": i, "sample": s, "prediction": traj[n].tolist(), "probabilities": prob[n].tolist()}
        for n, (i, s) in enumerate(keys)
    ]
    return atomic_write_json(path, records, indent=None)


def read_nuscenes_submission(path: str | os.PathLike[str]) -> list[dict]:
    """Read and check a nuScenes prediction JSON; returns its records.

    Raises:
        ValueError: If it is not a list of records with the four keys and consistent shapes.
    """
    records = json.loads(Path(path).read_text())
    if not isinstance(records, list):
        raise ValueError(f"{path}: expected a JSON list of predictions, got {type(records).__name__}")
    for r in records:
        if not isinstance(r, dict) or set(r) != {"instance", "sample", "prediction", "probabilities"}:
            raise ValueError(f"{path}: bad record {str(r)[:120]}")
        pred = np.asarray(r["prediction"], np.float64)
        if pred.ndim != 3 or pred.shape[0] > NUSCENES_MAX_MODES or pred.shape[2] != 2:
            raise ValueError(f"{path}: prediction of {r['instance']} has shape {list(pred.shape)}")
        if len(r["probabilities"]) != pred.shape[0]:
            raise ValueError(f"{path}: {r['instance']} has {pred.shape[0]} modes but {len(r['probabilities'])} probs")
    return records
