"""Training precision (``train.precision``): float32, or bfloat16 autocast where the hardware has it.

- ``fp32`` (default): every operation in float32.
- ``bf16``: the forward pass and the loss run under ``torch.autocast(dtype=torch.bfloat16)``: matrix products,
  convolutions and attention in bfloat16, reductions and the optimiser in float32. The reward map and the IRL solve
  stay in float32 (:meth:`~fim_predictor.model.qirl_head.QIRLHead.reward` leaves autocast: a 30-step logsumexp
  recursion in bfloat16 would lose the policy). An error where the device has no bfloat16 support.
- ``auto``: ``bf16`` on a CUDA device that supports it and on a CPU with native bfloat16 instructions (AVX512-BF16
  or AMX-BF16, read from ``/proc/cpuinfo``), else ``fp32``.

Validation always runs in float32, so validation metrics (and the checkpoint chosen by them) are comparable across
precisions. Measured gains are in ``benchmarks/RESULTS.md`` (``benchmarks/train_speed.py --set
train.precision=bf16``).
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from pathlib import Path

import torch

__all__ = ["PRECISIONS", "autocast", "cpu_has_bf16", "resolve_precision"]

PRECISIONS = ("fp32", "bf16", "auto")
_CPU_BF16_FLAGS = ("avx512_bf16", "amx_bf16")


def cpu_has_bf16(cpuinfo: str | Path = "/proc/cpuinfo") -> bool:
    """Whether this CPU has native bfloat16 instructions (AVX512-BF16 or AMX-BF16); False where it cannot tell."""
    try:
        text = Path(cpuinfo).read_text(errors="replace")
    except OSError:
        return False
    for line in text.splitlines():
        if line.startswith("flags"):
            flags = set(line.split(":", 1)[-1].split())
            return any(flag in flags for flag in _CPU_BF16_FLAGS)
    return False


def resolve_precision(name: str, device: torch.device, *, cpuinfo: str | Path = "/proc/cpuinfo") -> str:
    """``"fp32"`` or ``"bf16"`` for ``train.precision`` on ``device``.

    Raises:
        ValueError: For an unknown name, or ``bf16`` on a device without bfloat16 support.
    """
    if name not in PRECISIONS:
        raise ValueError(f"train.precision must be one of {PRECISIONS}, got {name!r}")
    if device.type == "cuda":
        supported = torch.cuda.is_available() and torch.cuda.is_bf16_supported()
    elif device.type == "cpu":
        supported = cpu_has_bf16(cpuinfo)
    else:
        supported = False
    if name == "auto":
        return "bf16" if supported else "fp32"
    if name == "bf16" and not supported:
        what = "this CPU has neither AVX512-BF16 nor AMX-BF16" if device.type == "cpu" else f"{device} has none"
        raise ValueError(f"train.precision=bf16 needs native bfloat16 support: {what} (use fp32 or auto)")
    return name


@contextlib.contextmanager
def autocast(precision: str, device: torch.device) -> Iterator[None]:
    """The autocast context of a resolved precision (a no-op for ``fp32``)."""
    if precision == "bf16":
        with torch.autocast(device.type, dtype=torch.bfloat16):
            yield
    else:
        yield
