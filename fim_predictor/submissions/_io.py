"""Atomic file writes and input checks shared by the submission writers (and the CLIs)."""

from __future__ import annotations

import contextlib
import errno
import json
import math
import os
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["atomic_write", "atomic_write_json", "check_output_file", "check_predictions", "jsonable", "write_error"]


def check_output_file(path: str | os.PathLike[str], what: str) -> Path:
    """``path`` as a :class:`Path`, checked to be usable as an output *file* before any work is done.

    Args:
        path: Where a file will be written.
        what: How the user named it (e.g. ``"--out"``), for the message.

    Raises:
        IsADirectoryError: If ``path`` is an existing directory.
        NotADirectoryError: If a parent of ``path`` is an existing file.
    """
    target = Path(path)
    if target.is_dir():
        raise IsADirectoryError(errno.EISDIR, f"{what} {target} is a directory; expected a file path")
    for parent in target.parents:
        if parent.exists():
            if not parent.is_dir():
                raise NotADirectoryError(errno.ENOTDIR, f"{what} {target}: {parent} is a file, not a folder")
            break
    return target


def write_error(target: str | os.PathLike[str], error: OSError) -> OSError:
    """An :class:`OSError` like ``error`` (same errno, so the same subclass) whose message names ``target``.

    The bare errno message (``No space left on device``) names no file, and the CLIs print the message as it is.
    """
    message = f"could not write {target} ({error.strerror or error})"
    return OSError(error.errno, message) if error.errno is not None else OSError(message)


def atomic_write(path: str | os.PathLike[str], write: Callable[[Path], None]) -> Path:
    """Write a file through a temporary sibling and ``os.replace`` it over ``path``.

    A crash or an error while writing leaves the previous file (or none) at ``path``, never a partial one.

    Args:
        path: The target file; its folder is created if needed.
        write: Called with the temporary path; must write the whole file there.

    Returns:
        The target path.

    Raises:
        OSError: If the file cannot be written (disk full, read-only or missing permissions, ``path`` a directory);
            the message names ``path``, and the subclass follows the errno (e.g. :class:`PermissionError`).
    """
    target = check_output_file(path, "output")
    tmp = target.with_name(f".{target.name}.{os.getpid()}.tmp")
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
        write(tmp)
        with open(tmp, "rb+") as handle:
            os.fsync(handle.fileno())
        os.replace(tmp, target)
    except OSError as error:
        raise write_error(target, error) from error
    finally:
        with contextlib.suppress(OSError):  # a cleanup failure must not hide the write error
            tmp.unlink(missing_ok=True)
    return target


def jsonable(value: Any) -> Any:
    """``value`` with numpy scalars/arrays turned into Python objects and NaN/inf into ``None`` (strict JSON)."""
    if isinstance(value, dict):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return jsonable(value.tolist())
    if isinstance(value, np.generic):
        return jsonable(value.item())
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def atomic_write_json(path: str | os.PathLike[str], data: Any, *, indent: int | None = 1) -> Path:
    """Write ``data`` as strict JSON (see :func:`jsonable`) atomically."""
    text = json.dumps(jsonable(data), indent=indent, allow_nan=False)
    return atomic_write(path, lambda tmp: tmp.write_text(text + "\n"))


def check_predictions(
    keys: Sequence[tuple[str, ...]],
    trajectories: np.ndarray,
    probabilities: np.ndarray,
    *,
    steps: int | None,
    max_modes: int | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Validate submission inputs and normalise the probabilities of each prediction to sum to 1.

    Args:
        keys: One identifier tuple per prediction (must be unique).
        trajectories: ``[N, K, T, 2]`` global-frame trajectories.
        probabilities: ``[N, K]`` finite, non-negative mode scores (not all zero).
        steps: The ``T`` the format requires (None: any).
        max_modes: Most modes the format allows (None: any).

    Returns:
        ``(trajectories float64, probabilities float64 normalised per row)``.

    Raises:
        ValueError: Naming the first problem.
    """
    traj = np.asarray(trajectories, dtype=np.float64)
    prob = np.asarray(probabilities, dtype=np.float64)
    n = len(keys)
    if traj.ndim != 4 or traj.shape[0] != n or traj.shape[-1] != 2:
        raise ValueError(f"trajectories must be [N={n}, K, T, 2], got {list(traj.shape)}")
    if steps is not None and traj.shape[2] != steps:
        raise ValueError(f"this format needs {steps} future steps per trajectory, got {traj.shape[2]}")
    if max_modes is not None and traj.shape[1] > max_modes:
        raise ValueError(f"this format allows at most {max_modes} modes, got {traj.shape[1]}")
    if prob.shape != traj.shape[:2]:
        raise ValueError(f"probabilities must be [N, K] = {list(traj.shape[:2])}, got {list(prob.shape)}")
    if not np.isfinite(traj).all():
        raise ValueError("trajectories must be finite")
    if not np.isfinite(prob).all() or (prob < 0).any():
        raise ValueError("probabilities must be finite and >= 0")
    total = prob.sum(axis=1, keepdims=True)
    if (total <= 0).any():
        raise ValueError(f"the probabilities of prediction {keys[int(np.argmin(total[:, 0]))]} are all zero")
    seen: set[tuple[str, ...]] = set()
    for key in keys:
        if key in seen:
            raise ValueError(f"duplicate prediction for {key}")
        seen.add(key)
    return traj, prob / total
