"""Selective scan (the S6 recurrence of Mamba) in pure PyTorch, fast on CPU.

The recurrence, per sequence ``b``, channel ``e`` (of ``ED``) and state ``n`` (of ``N``)::

    h_t = exp(delta_t * A) * h_{t-1} + delta_t * B_t * x_t        h_{-1} = 0
    y_t = sum_n C_t[n] * h_t[:, n] + D * x_t

Three implementations, selected by ``method`` (the default ``"auto"`` takes the first that applies):

- ``"native"``: :mod:`fim_predictor.model.native_scan`, one fused C loop per sequence (compiled on first use with
  the system C compiler; float32 on the CPU only). About 2x the chunked scan forward + backward at the mode
  decoder's shapes on one AVX-512 core. ``"auto"`` uses it wherever it applies and falls back to ``"chunked"``.
- ``"sequential"``: :func:`selective_scan_reference`, the plain step-by-step loop differentiated by autograd.
  Simple and obviously right; slow (autograd records a graph node per step and keeps every state).
- ``"chunked"`` (``"auto"``'s fallback, and its choice off the CPU): :class:`_ChunkedSelectiveScan`, a custom
  ``autograd.Function``. The batch is cut into chunks of sequences small enough that the chunk's ``(b, L, ED, N)``
  work buffers stay in cache (about 2M elements each, 8 sequences at L=62, ED=256, N=16); per chunk the forward
  builds ``exp(delta A)`` and ``delta B x`` with vectorised ops, runs the time recurrence as one fused in-place
  ``addcmul_`` per step, and contracts with ``C`` by a batched matmul. Only the inputs are saved: the backward
  recomputes a chunk's states (checkpointing per chunk), runs the reverse-time adjoint recurrence ``g_t = C_t gy_t +
  exp(delta_{t+1} A) g_{t+1}`` the same way, and forms every input gradient with batched matmuls. Three work buffers
  are allocated once per call and reused across chunks (fresh multi-megabyte allocations page-fault on every chunk).
  Memory: O(inputs) saved per layer instead of several ``(B, L, ED, N)`` tensors. On a non-CPU device the whole
  batch is one chunk (large kernels, few launches).

Why not a parallel (Blelloch) or an SSD-style chunked-matmul scan: on CPU there is no idle parallel hardware to
trade extra work for fewer sequential steps, and with a per-channel diagonal ``A`` the intra-chunk "attention"
form costs ``O(c)`` times the work of the recurrence; at these sequence lengths (30-80 tokens) the cost is
memory passes and per-op overhead, which the fused loop with a hand-written backward minimises. Figures are in
``benchmarks/RESULTS.md`` (``benchmarks/mamba_speed.py``).
"""

from __future__ import annotations

import math

import torch
from torch.autograd.function import once_differentiable

from fim_predictor.model import native_scan

SCAN_METHODS: tuple[str, ...] = ("auto", "native", "chunked", "sequential")

# target number of elements of one chunk's (b, L, ED, N) work buffer on CPU (2M float32 = 8 MiB)
_CPU_CHUNK_ELEMENTS = 1 << 21


def _check_inputs(
    x: torch.Tensor, delta: torch.Tensor, A: torch.Tensor, B: torch.Tensor, C: torch.Tensor, D: torch.Tensor
) -> None:
    """Raise ValueError unless the shapes follow the selective_scan contract."""
    if x.dim() != 3:
        raise ValueError(f"x must be (B, L, ED), got shape {tuple(x.shape)}")
    Bn, L, ED = x.shape
    if delta.shape != x.shape:
        raise ValueError(f"delta must have the shape of x {tuple(x.shape)}, got {tuple(delta.shape)}")
    if A.dim() != 2 or A.shape[0] != ED:
        raise ValueError(f"A must be (ED={ED}, N), got shape {tuple(A.shape)}")
    N = A.shape[1]
    for name, t in (("B", B), ("C", C)):
        if t.shape != (Bn, L, N):
            raise ValueError(f"{name} must be (B, L, N) = {(Bn, L, N)}, got {tuple(t.shape)}")
    if D.shape != (ED,):
        raise ValueError(f"D must be (ED,) = ({ED},), got {tuple(D.shape)}")


def selective_scan_reference(
    x: torch.Tensor, delta: torch.Tensor, A: torch.Tensor, B: torch.Tensor, C: torch.Tensor, D: torch.Tensor
) -> torch.Tensor:
    """Selective scan as the plain step-by-step loop (the reference; autograd differentiates it).

    Args:
        x: Input sequence, (B, L, ED).
        delta: Positive step sizes (after softplus), (B, L, ED).
        A: State matrix diagonal per channel (negative for a stable scan), (ED, N).
        B: Input projection per step, (B, L, N).
        C: Output projection per step, (B, L, N).
        D: Skip connection per channel, (ED,).

    Returns:
        y: (B, L, ED), ``y_t = C_t . h_t + D x_t`` with ``h_t = exp(delta_t A) h_{t-1} + delta_t B_t x_t``.
    """
    _check_inputs(x, delta, A, B, C, D)
    Bn, L, ED = x.shape
    N = A.shape[1]
    if L == 0:
        return x * D  # y: (B, 0, ED)
    h = x.new_zeros(Bn, ED, N)  # h: (B, ED, N)
    ys = []
    for t in range(L):
        decay = torch.exp(delta[:, t].unsqueeze(-1) * A)  # decay: (B, ED, N)
        drive = (delta[:, t] * x[:, t]).unsqueeze(-1) * B[:, t].unsqueeze(1)  # drive: (B, ED, N)
        h = decay * h + drive  # h: (B, ED, N)
        ys.append((h * C[:, t].unsqueeze(1)).sum(-1))  # y_t: (B, ED)
    y = torch.stack(ys, dim=1)  # y: (B, L, ED)
    return y + D * x  # y: (B, L, ED)


def _workspace(buffer: torch.Tensor, shape: tuple[int, ...]) -> torch.Tensor:
    """A contiguous view of the first prod(shape) elements of a flat buffer."""
    return buffer[: math.prod(shape)].view(shape)


def _chunk_states(
    x: torch.Tensor, delta: torch.Tensor, A: torch.Tensor, B: torch.Tensor, decay: torch.Tensor, h: torch.Tensor
) -> None:
    """Fill ``decay`` with exp(delta A) and ``h`` with the states of one chunk of sequences, in place.

    Args:
        x: (b, L, ED).
        delta: (b, L, ED).
        A: (ED, N).
        B: (b, L, N).
        decay: Output buffer, (b, L, ED, N).
        h: Output buffer, (b, L, ED, N).
    """
    torch.mul(delta.unsqueeze(-1), A, out=decay)  # decay: (b, L, ED, N), = delta A <= 0
    decay.exp_()  # decay: (b, L, ED, N)
    torch.mul((delta * x).unsqueeze(-1), B.unsqueeze(2), out=h)  # h: (b, L, ED, N), = delta B x
    for t in range(1, x.shape[1]):
        h[:, t].addcmul_(decay[:, t], h[:, t - 1])  # h_t: (b, ED, N), += decay_t * h_{t-1}


class _ChunkedSelectiveScan(torch.autograd.Function):
    """Chunked selective scan with a hand-written reverse-time backward (see the module docstring)."""

    @staticmethod
    def forward(
        ctx,
        x: torch.Tensor,
        delta: torch.Tensor,
        A: torch.Tensor,
        B: torch.Tensor,
        C: torch.Tensor,
        D: torch.Tensor,
        chunk: int,
    ) -> torch.Tensor:
        Bn, L, ED = x.shape
        N = A.shape[1]
        b0 = min(chunk, Bn)
        buf_decay = x.new_empty(b0 * L * ED * N)  # flat work buffer for (b, L, ED, N)
        buf_h = x.new_empty(b0 * L * ED * N)  # flat work buffer for (b, L, ED, N)
        y = x.new_empty(Bn, L, ED)  # y: (B, L, ED)
        for s in range(0, Bn, chunk):
            nb = min(chunk, Bn - s)
            sl = slice(s, s + nb)
            decay = _workspace(buf_decay, (nb, L, ED, N))  # decay: (b, L, ED, N)
            h = _workspace(buf_h, (nb, L, ED, N))  # h: (b, L, ED, N)
            _chunk_states(x[sl], delta[sl], A, B[sl], decay, h)
            k = nb * L
            torch.bmm(h.view(k, ED, N), C[sl].reshape(k, N, 1), out=y[sl].view(k, ED, 1))  # y: (b*L, ED, 1)
        y.addcmul_(x, D)  # y: (B, L, ED), += D x
        ctx.save_for_backward(x, delta, A, B, C, D)
        ctx.chunk = chunk
        return y

    @staticmethod
    @once_differentiable
    def backward(ctx, gy: torch.Tensor):
        x, delta, A, B, C, D = ctx.saved_tensors
        chunk = ctx.chunk
        gy = gy.contiguous()  # gy: (B, L, ED)
        Bn, L, ED = x.shape
        N = A.shape[1]
        b0 = min(chunk, Bn)
        buf_decay = x.new_empty(b0 * L * ED * N)  # flat work buffer for (b, L, ED, N)
        buf_h = x.new_empty(b0 * L * ED * N)  # flat work buffer for (b, L, ED, N)
        buf_g = x.new_empty(b0 * L * ED * N)  # flat work buffer for (b, L, ED, N)
        gx = torch.empty_like(x)  # gx: (B, L, ED)
        gdelta = torch.empty_like(delta)  # gdelta: (B, L, ED)
        gB = torch.empty_like(B)  # gB: (B, L, N)
        gC = torch.empty_like(C)  # gC: (B, L, N)
        gA = torch.zeros_like(A)  # gA: (ED, N)
        ones_n = A.new_ones(N)  # ones_n: (N,)
        for s in range(0, Bn, chunk):
            nb = min(chunk, Bn - s)
            sl = slice(s, s + nb)
            k = nb * L
            xb, db, Bb, Cb, gb = x[sl], delta[sl], B[sl], C[sl], gy[sl]  # (b, L, ED) / (b, L, N)
            decay = _workspace(buf_decay, (nb, L, ED, N))  # decay: (b, L, ED, N)
            h = _workspace(buf_h, (nb, L, ED, N))  # h: (b, L, ED, N)
            gh = _workspace(buf_g, (nb, L, ED, N))  # gh: (b, L, ED, N), dLoss/dh_t
            _chunk_states(xb, db, A, Bb, decay, h)  # recompute this chunk's states
            # y_t = C_t . h_t: gC_t = gy_t . h_t
            torch.bmm(gb.reshape(k, 1, ED), h.view(k, ED, N), out=gC[sl].view(k, 1, N))  # gC: (b*L, 1, N)
            # adjoint recurrence, reverse time: gh_t = gy_t C_t + decay_{t+1} gh_{t+1}
            torch.mul(gb.unsqueeze(-1), Cb.unsqueeze(2), out=gh)  # gh: (b, L, ED, N)
            for t in range(L - 2, -1, -1):
                gh[:, t].addcmul_(decay[:, t + 1], gh[:, t + 1])  # gh_t: (b, ED, N)
            # drive_t = (delta_t x_t) B_t
            dx = db * xb  # dx: (b, L, ED)
            torch.bmm(dx.view(k, 1, ED), gh.view(k, ED, N), out=gB[sl].view(k, 1, N))  # gB: (b*L, 1, N)
            gdx = torch.bmm(gh.view(k, ED, N), Bb.reshape(k, N, 1)).view(nb, L, ED)  # gdx: (b, L, ED)
            # decay_t = exp(delta_t A): dLoss/d(delta_t A) = gh_t * h_{t-1} * decay_t (zero at t = 0)
            q = decay  # q: (b, L, ED, N), reuses the decay buffer
            q[:, 1:].mul_(h[:, :-1])
            q[:, 1:].mul_(gh[:, 1:])
            q[:, 0].zero_()
            torch.mul(q, A, out=gh)  # gh: (b, L, ED, N), reused for q A
            gdA = torch.mv(gh.view(k * ED, N), ones_n)  # gdA: (b*L*ED,), sum_n q A
            # gA = sum_k q delta: scaled in place and summed over the leading dim (an einsum "ken,ke->en" became a
            # batched matmul over ED with strided operands, 5x slower on CPU)
            q.mul_(db.unsqueeze(-1))  # q: (b, L, ED, N), = q delta
            gA.add_(q.view(k, ED * N).sum(0).view(ED, N))  # gA: (ED, N)
            torch.addcmul(gb * D, gdx, db, out=gx[sl])  # gx: (b, L, ED)
            torch.addcmul(gdA.view(nb, L, ED), gdx, xb, out=gdelta[sl])  # gdelta: (b, L, ED)
        gD = (gy * x).sum((0, 1))  # gD: (ED,)
        return gx, gdelta, gA, gB, gC, gD, None


def _default_chunk(x: torch.Tensor, N: int) -> int:
    """Sequences per chunk: about 2M buffer elements on CPU, the whole batch elsewhere."""
    Bn, L, ED = x.shape
    if x.device.type != "cpu":
        return max(1, Bn)
    return max(1, _CPU_CHUNK_ELEMENTS // max(1, L * ED * N))


def selective_scan(
    x: torch.Tensor,
    delta: torch.Tensor,
    A: torch.Tensor,
    B: torch.Tensor,
    C: torch.Tensor,
    D: torch.Tensor,
    *,
    method: str = "auto",
    chunk_size: int | None = None,
) -> torch.Tensor:
    """Selective scan ``y_t = C_t . h_t + D x_t``, ``h_t = exp(delta_t A) h_{t-1} + delta_t B_t x_t``, ``h_{-1} = 0``.

    All inputs are cast to the dtype of ``x``. Both methods agree to rounding, in values and gradients
    (``tests/test_mamba.py``); ``"chunked"`` supports one backward pass (no double backward).

    Args:
        x: Input sequence, (B, L, ED).
        delta: Positive step sizes (after softplus), (B, L, ED).
        A: State matrix diagonal per channel, (ED, N); negative (``-exp(A_log)``) for a stable scan.
        B: Input projection per step, (B, L, N).
        C: Output projection per step, (B, L, N).
        D: Skip connection per channel, (ED,).
        method: ``"auto"`` (``"native"`` for float32 CPU inputs where the C scan loaded, else ``"chunked"``),
            ``"native"`` (the fused C loop of :mod:`~fim_predictor.model.native_scan`), ``"chunked"`` (fused
            PyTorch loop over time with a hand-written backward, chunks of sequences recomputed in the backward)
            or ``"sequential"`` (:func:`selective_scan_reference`).
        chunk_size: Sequences per chunk for ``"chunked"``; default about 2M elements of ``(b, L, ED, N)``
            buffer on CPU, the whole batch on other devices.

    Returns:
        y: (B, L, ED).

    Raises:
        ValueError: On an unknown method, a chunk size < 1, or inconsistent shapes.
        RuntimeError: For ``"native"`` on inputs it cannot take (not float32 on the CPU) or without the library.
    """
    if method not in SCAN_METHODS:
        raise ValueError(f"unknown selective scan method {method!r}; choose one of {SCAN_METHODS}")
    _check_inputs(x, delta, A, B, C, D)
    dtype = x.dtype
    delta, A, B, C, D = (t.to(dtype) for t in (delta, A, B, C, D))
    if method == "sequential":
        return selective_scan_reference(x, delta, A, B, C, D)
    if method in ("auto", "native") and x.shape[0] and x.shape[1]:
        tensors = (x, delta, A, B, C, D)
        if native_scan.supports(*tensors):
            return native_scan.NativeSelectiveScan.apply(*(t.contiguous() for t in tensors))
        if method == "auto" and x.device.type == "cpu" and dtype in (torch.bfloat16, torch.float16):
            if native_scan.available():  # under autocast: the scan in float32, as the chunked scan's buffers
                y = native_scan.NativeSelectiveScan.apply(*(t.float().contiguous() for t in tensors))
                return y.to(dtype)  # y: (B, L, ED)
        if method == "native":
            why = native_scan.unavailable_reason() or f"needs float32 CPU tensors, got {x.dtype} on {x.device}"
            raise RuntimeError(f"selective_scan(method='native'): {why}")
    if chunk_size is None:
        chunk_size = _default_chunk(x, A.shape[1])
    elif chunk_size < 1:
        raise ValueError(f"chunk_size must be >= 1, got {chunk_size}")
    if x.shape[0] == 0 or x.shape[1] == 0:
        return x * D  # y: (B, L, ED), empty
    x, delta, A, B, C, D = (t.contiguous() for t in (x, delta, A, B, C, D))
    return _ChunkedSelectiveScan.apply(x, delta, A, B, C, D, chunk_size)
