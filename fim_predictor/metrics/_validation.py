"""Argument validation shared by the metric functions (internal)."""

from __future__ import annotations

import numbers
from collections.abc import Sequence
from typing import NamedTuple

import torch


class Inputs(NamedTuple):
    """Validated metric inputs.

    Attributes:
        pred: ``[B, K, T, 2]`` floating predictions (float32 or float64).
        prob: ``[B, K]`` non-negative finite mode scores, same dtype as ``pred``.
        target: ``[B, T, 2]`` ground truth, same dtype as ``pred``; invalid steps are zeroed.
        mask: ``[B, T]`` bool, the valid future steps.
    """

    pred: torch.Tensor
    prob: torch.Tensor
    target: torch.Tensor
    mask: torch.Tensor


def _float_dtype(t: torch.Tensor) -> torch.dtype:
    return torch.float64 if t.dtype == torch.float64 else torch.float32


def check_pred(pred: object) -> torch.Tensor:
    """A finite floating ``[B, K, T, 2]`` tensor (``K, T >= 1``), promoted to at least float32."""
    if not isinstance(pred, torch.Tensor):
        raise ValueError(f"pred must be a torch.Tensor [B, K, T, 2], got {type(pred).__name__}")
    if pred.ndim != 4 or pred.shape[-1] != 2 or pred.shape[1] < 1 or pred.shape[2] < 1:
        raise ValueError(f"pred must have shape [B, K, T, 2] with K, T >= 1, got {tuple(pred.shape)}")
    if not pred.is_floating_point():
        raise ValueError(f"pred must be a floating tensor, got dtype {pred.dtype}")
    pred = pred.detach().to(_float_dtype(pred))
    if not bool(torch.isfinite(pred).all()):
        raise ValueError("pred must be finite (no NaN or inf)")
    return pred


def check_prob(prob: object, B: int, K: int, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """A finite, non-negative ``[B, K]`` tensor (it need not sum to 1)."""
    if not isinstance(prob, torch.Tensor):
        raise ValueError(f"prob must be a torch.Tensor [B, K], got {type(prob).__name__}")
    if tuple(prob.shape) != (B, K):
        raise ValueError(f"prob must have shape [{B}, {K}] (matching pred [B, K, T, 2]), got {tuple(prob.shape)}")
    if prob.dtype == torch.bool or prob.is_complex():
        raise ValueError(f"prob must be a real numeric tensor, got dtype {prob.dtype}")
    prob = prob.detach().to(device=device, dtype=dtype)
    if not bool(torch.isfinite(prob).all()):
        raise ValueError("prob must be finite (no NaN or inf)")
    if bool((prob < 0).any()):
        raise ValueError("prob must be >= 0")
    return prob


def check_target(
    target: object, pred: torch.Tensor, target_mask: object | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Validate ``target [B, T, 2]`` and an optional bool ``target_mask [B, T]`` against a checked ``pred``.

    ``target`` may hold anything (e.g. NaN padding) at steps where ``target_mask`` is False; those steps are zeroed.

    Returns:
        ``(target, mask)``: target in ``pred``'s dtype/device with invalid steps zeroed, and the ``[B, T]`` mask.
    """
    B, _, T, _ = pred.shape
    if not isinstance(target, torch.Tensor):
        raise ValueError(f"target must be a torch.Tensor [B, T, 2], got {type(target).__name__}")
    if tuple(target.shape) != (B, T, 2):
        raise ValueError(
            f"target must have shape [{B}, {T}, 2] (matching pred [B, K, T, 2]), got {tuple(target.shape)}"
        )
    if not target.is_floating_point():
        raise ValueError(f"target must be a floating tensor, got dtype {target.dtype}")
    tg = target.detach().to(device=pred.device, dtype=pred.dtype)
    if target_mask is None:
        mask = torch.ones(B, T, dtype=torch.bool, device=pred.device)
    else:
        if not isinstance(target_mask, torch.Tensor) or target_mask.dtype != torch.bool:
            raise ValueError("target_mask must be a bool torch.Tensor [B, T]")
        if tuple(target_mask.shape) != (B, T):
            raise ValueError(f"target_mask must have shape [{B}, {T}], got {tuple(target_mask.shape)}")
        mask = target_mask.detach().to(pred.device)
    if not bool(torch.isfinite(tg[mask]).all()):
        raise ValueError("target must be finite at every valid step (mask out NaN padding with target_mask)")
    tg = torch.where(mask[..., None], tg, torch.zeros((), dtype=tg.dtype, device=tg.device))
    return tg, mask


def check_inputs(pred: object, prob: object, target: object, target_mask: object | None = None) -> Inputs:
    """Validate ``pred [B, K, T, 2]``, ``prob [B, K]``, ``target [B, T, 2]`` and an optional bool ``[B, T]`` mask.

    Raises:
        ValueError: On a wrong type, shape or dtype, non-finite ``pred``, non-finite or negative ``prob``, or
            non-finite ``target`` at a valid step.
    """
    p = check_pred(pred)
    B, K, _, _ = p.shape
    pr = check_prob(prob, B, K, p.dtype, p.device)
    tg, mask = check_target(target, p, target_mask)
    return Inputs(p, pr, tg, mask)


def check_k(k: object, name: str = "k") -> int | None:
    """``None`` or an integer ``>= 1``."""
    if k is None:
        return None
    if isinstance(k, bool) or not isinstance(k, numbers.Integral):
        raise ValueError(f"{name} must be an integer >= 1 or None, got {k!r}")
    if int(k) < 1:
        raise ValueError(f"{name} must be >= 1, got {k}")
    return int(k)


def check_ks(ks: object) -> tuple[int, ...]:
    """A non-empty sequence of integers ``>= 1`` (or one integer), returned deduplicated and sorted."""
    if isinstance(ks, numbers.Integral) and not isinstance(ks, bool):
        ks = (int(ks),)
    if isinstance(ks, str) or not isinstance(ks, Sequence) or len(ks) == 0:
        raise ValueError(f"ks must be a non-empty sequence of integers >= 1, got {ks!r}")
    out: set[int] = set()
    for k in ks:
        kk = check_k(k, "ks entries")
        if kk is None:
            raise ValueError("ks entries must be integers >= 1, got None")
        out.add(kk)
    return tuple(sorted(out))


def check_threshold(value: object, name: str) -> float:
    """A finite float ``> 0``."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not (0 < float(value) < float("inf")):
        raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
    return float(value)
