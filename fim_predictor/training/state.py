"""Training state: per-step seeds, random-state capture/restore for checkpoints, and warm starts.

Per-step seeds make training deterministic; the random states go into checkpoints for exact resume; a warm start
initialises a model from another run's checkpoint (fine-tuning).

Warm start (``train.init_from`` / ``--init-from PATH``). Every tensor of the model's ``state_dict`` (parameters
and buffers) whose name and shape equal a tensor of the checkpoint's ``model_state`` is copied; the rest keep
their fresh initialisation and are listed in an :class:`InitReport`: ``shape_mismatch`` (e.g. the grid queries
of another grid size, the regression head of another future length), ``missing`` (not in the file) and
``unexpected`` (in the file, not in the model). Optimiser, scheduler, step counter and random states are *not*
taken from the file: the run starts at step 0 with its own seed, unlike ``--resume``.
"""

from __future__ import annotations

import os
import random
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

__all__ = ["InitReport", "capture_rng", "init_from_checkpoint", "restore_rng", "step_seed"]


def step_seed(seed: int, step: int, rank: int = 0) -> int:
    """A 63-bit seed for one training step of one rank, mixed from ``(seed, step, rank)``.

    Each step seeds torch's global generator (dropout) and the rollout generator with it, so the randomness of
    step ``s`` does not depend on what ran before: a resumed run draws exactly what an uninterrupted one would.
    """
    words = np.random.SeedSequence([int(seed), int(step), int(rank)]).generate_state(2, dtype=np.uint32)
    return int((int(words[0]) << 31) ^ int(words[1])) & ((1 << 63) - 1)


def capture_rng() -> dict[str, Any]:
    """Random states of torch (CPU and CUDA), numpy and python random states as tensors and plain containers."""
    np_state = np.random.get_state()
    py_state = random.getstate()
    state: dict[str, Any] = {
        "torch": torch.get_rng_state(),
        "numpy": {
            "keys": torch.from_numpy(np.asarray(np_state[1], dtype=np.int64)),
            "pos": int(np_state[2]),
            "has_gauss": int(np_state[3]),
            "cached_gaussian": float(np_state[4]),
        },
        "python": [py_state[0], list(py_state[1]), py_state[2]],
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def restore_rng(state: dict[str, Any] | None) -> None:
    """Restore what :func:`capture_rng` saved (missing parts are left alone)."""
    if not state:
        return
    if "torch" in state:
        torch.set_rng_state(state["torch"].cpu())
    if "numpy" in state:
        n = state["numpy"]
        keys = n["keys"].cpu().numpy().astype(np.uint32)
        np.random.set_state(("MT19937", keys, n["pos"], n["has_gauss"], n["cached_gaussian"]))
    if "python" in state:
        version, internal, gauss = state["python"]
        random.setstate((version, tuple(internal), gauss))
    if "cuda" in state and torch.cuda.is_available() and len(state["cuda"]) == torch.cuda.device_count():
        torch.cuda.set_rng_state_all([s.cpu() for s in state["cuda"]])


@dataclass
class InitReport:
    """What :func:`init_from_checkpoint` copied into a model and what it left at initialisation.

    Attributes:
        path: The checkpoint file.
        loaded: Names of the tensors copied (name and shape matched), in ``state_dict`` order.
        shape_mismatch: ``{name: (shape in the file, shape in the model)}`` of tensors left at initialisation.
        missing: Names of model tensors the file does not hold (left at initialisation).
        unexpected: Names of file tensors the model does not have (ignored).
        loaded_elements: Number of scalar values copied.
        total_elements: Number of scalar values in the model's ``state_dict``.
    """

    path: str
    loaded: list[str] = field(default_factory=list)
    shape_mismatch: dict[str, tuple[list[int], list[int]]] = field(default_factory=dict)
    missing: list[str] = field(default_factory=list)
    unexpected: list[str] = field(default_factory=list)
    loaded_elements: int = 0
    total_elements: int = 0

    def as_dict(self) -> dict[str, Any]:
        """A JSON-able dict (shapes as lists)."""
        return {
            "path": self.path,
            "loaded": len(self.loaded),
            "loaded_elements": self.loaded_elements,
            "total_elements": self.total_elements,
            "shape_mismatch": {k: [list(a), list(b)] for k, (a, b) in self.shape_mismatch.items()},
            "missing": list(self.missing),
            "unexpected": list(self.unexpected),
            "loaded_names": list(self.loaded),
        }

    def summary(self) -> str:
        """One paragraph for the log: counts, then every tensor left at initialisation and why."""
        frac = self.loaded_elements / max(self.total_elements, 1)
        count = len(self.loaded) + len(self.shape_mismatch) + len(self.missing)
        lines = [
            f"init_from {self.path}: loaded {len(self.loaded)} of {count} tensors "
            f"({self.loaded_elements:,} of {self.total_elements:,} values, {frac:.1%})"
        ]
        for name, (src, dst) in self.shape_mismatch.items():
            lines.append(f"  skipped {name}: shape {tuple(src)} in the file, {tuple(dst)} in the model (left at init)")
        for name in self.missing:
            lines.append(f"  skipped {name}: not in the file (left at init)")
        if self.unexpected:
            shown = ", ".join(self.unexpected)
            lines.append(f"  ignored {len(self.unexpected)} tensor(s) of the file the model lacks: {shown}")
        return "\n".join(lines)


def init_from_checkpoint(model: nn.Module, path: str | os.PathLike[str]) -> InitReport:
    """Copy every tensor of a checkpoint whose name and shape match into ``model`` (in place).

    Args:
        model: The (unwrapped) model, freshly initialised.
        path: A FiM checkpoint (:func:`fim_predictor.checkpoint.save_checkpoint` output: a run's ``last.pt`` /
            ``best.pt``, or an exported weights-only file such as ``fim_predictor/assets/fim_highway.pt``).

    Returns:
        The :class:`InitReport`.

    Raises:
        fim_predictor.checkpoint.CheckpointError: If the file is missing, not a FiM checkpoint, corrupt, holds no
            model weights, or not one tensor matches the model by name and shape.
    """
    from fim_predictor.checkpoint import CheckpointError, load_checkpoint

    file = Path(path)
    if not file.is_file():
        raise CheckpointError(f"train.init_from: {file} does not exist (expected a FiM checkpoint file)")
    try:
        checkpoint = load_checkpoint(file, map_location="cpu")
    except CheckpointError as error:
        raise CheckpointError(
            f"train.init_from: {file} is not a usable FiM checkpoint (expected a file written by "
            f"fim_predictor.checkpoint.save_checkpoint, e.g. a run's best.pt): {error}"
        ) from error
    source = checkpoint.weights  # the moving average when the run kept one
    if not isinstance(source, dict) or not source:
        raise CheckpointError(f"train.init_from: {file} holds no model weights (model_state is empty)")
    target = model.state_dict()
    report = InitReport(path=str(file), total_elements=sum(int(t.numel()) for t in target.values()))
    for name, tensor in target.items():
        if name not in source:
            report.missing.append(name)
        elif not isinstance(source[name], torch.Tensor) or tuple(source[name].shape) != tuple(tensor.shape):
            shape = list(source[name].shape) if isinstance(source[name], torch.Tensor) else []
            report.shape_mismatch[name] = (shape, list(tensor.shape))
        else:
            report.loaded.append(name)
    report.unexpected = [name for name in source if name not in target]
    if not report.loaded:
        example = ", ".join(list(target)[:3])
        raise CheckpointError(
            f"train.init_from: no tensor of {file} matches the model by name and shape (the model has "
            f"{len(target)} tensors, e.g. {example}; the file has {len(source)}, "
            f"{len(report.shape_mismatch)} of them with the same name but another shape): is it a FiM checkpoint "
            "of a compatible architecture?"
        )
    with torch.no_grad():
        for name in report.loaded:
            target[name].copy_(source[name].to(dtype=target[name].dtype, device=target[name].device))
            report.loaded_elements += int(target[name].numel())
    return report
