"""Argument validation shared by the solvers (internal)."""

from __future__ import annotations

import numbers

import torch

FLOAT_DTYPES = (torch.float32, torch.float64)


def check_reward(reward: object, name: str = "reward") -> torch.Tensor:
    """A float32/float64 ``[B, H, W]`` tensor without NaN or +inf (-inf allowed)."""
    if not isinstance(reward, torch.Tensor):
        raise ValueError(f"{name} must be a torch.Tensor [B, H, W], got {type(reward).__name__}")
    if reward.ndim != 3:
        raise ValueError(f"{name} must have shape [B, H, W], got {tuple(reward.shape)}")
    if reward.dtype not in FLOAT_DTYPES:
        raise ValueError(f"{name} must be float32 or float64, got {reward.dtype}")
    if min(reward.shape) < 1:
        raise ValueError(f"{name} must have B, H, W >= 1, got {tuple(reward.shape)}")
    with torch.no_grad():
        top = float(reward.amax())  # NaN if any NaN, +inf if any +inf: one reduction checks both
        if not top < float("inf"):  # NaN compares False
            raise ValueError(f"{name} must not contain NaN or +inf (-inf marks forbidden cells)")
    return reward


def check_valid(valid: object, shape: tuple[int, int, int], name: str = "valid") -> torch.Tensor | None:
    """``None`` or a bool mask broadcastable to ``shape`` = ``(B, H, W)``; returned expanded to ``[B, H, W]``."""
    if valid is None:
        return None
    if not isinstance(valid, torch.Tensor):
        raise ValueError(f"{name} must be a bool torch.Tensor [B, H, W], got {type(valid).__name__}")
    if valid.dtype != torch.bool:
        raise ValueError(f"{name} must have dtype torch.bool, got {valid.dtype}")
    B, H, W = shape
    if valid.ndim == 2 and tuple(valid.shape) == (H, W):
        valid = valid[None]
    if valid.ndim != 3 or tuple(valid.shape[1:]) != (H, W) or valid.shape[0] not in (1, B):
        raise ValueError(f"{name} must have shape [{B}, {H}, {W}] (or [{H}, {W}]), got {tuple(valid.shape)}")
    return valid.expand(B, H, W)


def check_horizon(horizon: object) -> int:
    """A Python/numpy/torch integer >= 1."""
    if isinstance(horizon, bool) or not isinstance(horizon, numbers.Integral | torch.Tensor):
        raise ValueError(f"horizon must be an integer >= 1, got {horizon!r}")
    if isinstance(horizon, torch.Tensor):
        if horizon.numel() != 1 or horizon.is_floating_point():
            raise ValueError(f"horizon must be an integer >= 1, got {horizon!r}")
        horizon = int(horizon)
    h = int(horizon)
    if h < 1:
        raise ValueError(f"horizon must be >= 1, got {h}")
    return h


def check_start(
    start: object, B: int, H: int, W: int, valid: torch.Tensor | None, device: torch.device
) -> torch.Tensor:
    """Start cells ``[B, 2]`` (or ``[2]``, shared) as long, on the grid and on enterable cells."""
    if not isinstance(start, torch.Tensor):
        try:
            start = torch.as_tensor(start)
        except (TypeError, ValueError, RuntimeError) as exc:
            raise ValueError(f"start must be a [B, 2] integer tensor of (i, j) cells, got {start!r}") from exc
    if start.is_floating_point() or start.is_complex() or start.dtype == torch.bool:
        raise ValueError(f"start must hold integer (i, j) cells, got dtype {start.dtype}")
    if start.ndim == 1 and start.shape[0] == 2:
        start = start[None].expand(B, 2)
    if start.ndim != 2 or tuple(start.shape) != (B, 2):
        raise ValueError(f"start must have shape [{B}, 2] holding (i, j), got {tuple(start.shape)}")
    start = start.to(device=device, dtype=torch.long)
    i, j = start[:, 0], start[:, 1]
    lo, hi = torch.aminmax(start, dim=0)  # one reduction for the common, all-on-grid case
    (ilo, jlo), (ihi, jhi) = lo.tolist(), hi.tolist()
    if ilo < 0 or jlo < 0 or ihi >= H or jhi >= W:
        off = (i < 0) | (i >= H) | (j < 0) | (j >= W)
        b = int(off.nonzero()[0, 0])
        raise ValueError(
            f"start must lie on the {H}x{W} grid (0 <= i < {H}, 0 <= j < {W}); scene {b} has {start[b].tolist()}"
        )
    if valid is not None:
        ok = valid[torch.arange(B, device=device), i, j]
        if not bool(ok.all()):
            b = int((~ok).nonzero()[0, 0])
            raise ValueError(f"start must be a valid (unblocked) cell; scene {b} starts on blocked {start[b].tolist()}")
    return start
