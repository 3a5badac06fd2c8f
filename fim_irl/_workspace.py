"""A small pool of CPU work buffers reused across solver calls (internal).

Large fresh allocations are returned to the OS by ``free`` and page-faulted back in by the next call; on small
VMs that costs as much as the solve itself (~2 ms for 9 MB measured here). The solvers therefore take their
private buffers (never exposed to callers) from this pool and give them back when done, or, for buffers that a
:class:`~fim_irl.SoftVIResult` keeps, when that result is garbage-collected. Buffers from the pool hold garbage.

Besides plain tensors (:func:`empty`), the pool keeps whole workspace objects (:func:`take` / :func:`put`): a
set of buffers together with the strided views the solver's time loops use (building them took ~0.1 ms per pass
at 32x32, about a tenth of the pass).
"""

from __future__ import annotations

import threading
import weakref
from collections.abc import Hashable

import torch

_MAX_BYTES = 256 * 2**20  # at most this much is kept idle
_MAX_ITEMS = 256  # and at most this many items (take() scans them)
# reentrant: a result's finaliser (put) can run from a garbage collection triggered inside take() or put()
_lock = threading.RLock()
_idle: list[tuple[Hashable, object, int]] = []  # (key, item, bytes), least recently returned first
_idle_bytes = 0


def take(key: Hashable) -> object | None:
    """The most recently returned idle item stored under ``key``, or None."""
    global _idle_bytes
    with _lock:
        for k in range(len(_idle) - 1, -1, -1):
            if _idle[k][0] == key:
                _, item, nbytes = _idle.pop(k)
                _idle_bytes -= nbytes
                return item
    return None


def put(key: Hashable, item: object) -> None:
    """Keep ``item`` under ``key`` for reuse. ``item`` must be a tensor or have ``nbytes``.

    When the pool would exceed its caps, the least recently returned items are dropped first (the shapes in use
    now are the likely next ones); an item larger than the whole cap is not kept.
    """
    global _idle_bytes
    nbytes = _nbytes(item)
    if nbytes > _MAX_BYTES:
        return
    with _lock:
        _idle.append((key, item, nbytes))
        _idle_bytes += nbytes
        while _idle_bytes > _MAX_BYTES or len(_idle) > _MAX_ITEMS:
            _idle_bytes -= _idle.pop(0)[2]


def _nbytes(item: object) -> int:
    if isinstance(item, torch.Tensor):
        return item.numel() * item.element_size()
    return int(item.nbytes)  # type: ignore[attr-defined]


def empty(shape: tuple[int, ...], dtype: torch.dtype, device: torch.device | str) -> torch.Tensor:
    """An uninitialised tensor, from the pool when one of that exact shape/dtype/device is idle."""
    dev = torch.device(device)
    if dev.type != "cpu":
        return torch.empty(shape, dtype=dtype, device=dev)
    t = take((tuple(shape), dtype))
    return t if t is not None else torch.empty(shape, dtype=dtype, device=dev)  # type: ignore[return-value]


def give_back(*tensors: torch.Tensor) -> None:
    """Return buffers to the pool (the caller must hold no other reference or view to them)."""
    for t in tensors:
        if t.device.type == "cpu" and t.is_contiguous():
            put((tuple(t.shape), t.dtype), t)


def put_when_dead(owner: object, key: Hashable, item: object) -> None:
    """:func:`put` ``item`` under ``key`` once ``owner`` is garbage-collected."""
    weakref.finalize(owner, put, key, item)


def clear() -> None:
    """Drop every idle buffer."""
    global _idle_bytes
    with _lock:
        _idle.clear()
        _idle_bytes = 0
