"""A small pool of CPU work buffers reused across solver calls (internal).

Large fresh allocations are returned to the OS by ``free`` and page-faulted back in by the next call; on small
VMs that costs as much as the solve itself (~2 ms for 9 MB measured here). The solvers therefore take their
private buffers (never exposed to callers) from this pool and give them back when done, or, for buffers that a
:class:`~fim_irl.SoftVIResult` keeps, when that result is garbage-collected. Buffers from the pool hold garbage.
"""

from __future__ import annotations

import threading
import weakref

import torch

_MAX_BYTES = 256 * 2**20  # at most this much is kept idle
_lock = threading.Lock()
_free: dict[tuple, list[torch.Tensor]] = {}
_idle_bytes = 0


def empty(shape: tuple[int, ...], dtype: torch.dtype, device: torch.device | str) -> torch.Tensor:
    """An uninitialised tensor, from the pool when one of that exact shape/dtype/device is idle."""
    dev = torch.device(device)
    if dev.type != "cpu":
        return torch.empty(shape, dtype=dtype, device=dev)
    key = (tuple(shape), dtype)
    global _idle_bytes
    with _lock:
        lst = _free.get(key)
        if lst:
            t = lst.pop()
            _idle_bytes -= t.numel() * t.element_size()
            return t
    return torch.empty(shape, dtype=dtype, device=dev)


def give_back(*tensors: torch.Tensor) -> None:
    """Return buffers to the pool (the caller must hold no other reference or view to them)."""
    global _idle_bytes
    with _lock:
        for t in tensors:
            if t.device.type != "cpu" or not t.is_contiguous():
                continue
            nbytes = t.numel() * t.element_size()
            if _idle_bytes + nbytes > _MAX_BYTES:
                continue
            _free.setdefault((tuple(t.shape), t.dtype), []).append(t)
            _idle_bytes += nbytes


def give_back_when_dead(owner: object, *tensors: torch.Tensor) -> None:
    """Return ``tensors`` to the pool once ``owner`` is garbage-collected."""
    weakref.finalize(owner, give_back, *tensors)


def clear() -> None:
    """Drop every idle buffer."""
    global _idle_bytes
    with _lock:
        _free.clear()
        _idle_bytes = 0
