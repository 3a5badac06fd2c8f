"""Shift / neighbour primitives over ``[..., H, W]`` tensors (internal).

"Neighbour gather" for a move ``(di, dj)`` means ``y[..., i, j] = x[..., i + di, j + dj]`` where the target is on
the grid (and a fill value elsewhere). No dense transition matrix is ever formed.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch


def gather_shifted(x: torch.Tensor, di: int, dj: int, fill: float) -> torch.Tensor:
    """``y[..., i, j] = x[..., i + di, j + dj]`` if on the grid else ``fill`` (a new tensor, autograd-friendly)."""
    H, W = x.shape[-2:]
    p = max(abs(di), abs(dj))
    if p == 0:
        return x
    xp = torch.nn.functional.pad(x, (p, p, p, p), value=fill)
    return xp[..., p + di : p + di + H, p + dj : p + dj + W]


def stack_neighbours(x: torch.Tensor, moves: list[tuple[int, int]], fill: float) -> torch.Tensor:
    """``[B, H, W]`` -> ``[B, A, H, W]`` with ``out[:, a, i, j] = x[:, (i, j) + move_a]`` (``fill`` off-grid).

    One padded copy of ``x``; every move is a strided view of it (no per-move padding).
    """
    p = max(max(abs(di), abs(dj)) for di, dj in moves)
    H, W = x.shape[-2:]
    xp = torch.nn.functional.pad(x, (p, p, p, p), value=fill) if p else x
    return torch.stack([xp[..., p + di : p + di + H, p + dj : p + dj + W] for di, dj in moves], dim=-3)


def _sum_into(out: torch.Tensor, parts: Sequence[torch.Tensor]) -> None:
    """``out = sum(parts)`` with no temporaries (``out`` must not overlap any part)."""
    if len(parts) == 1:
        out.copy_(parts[0])
        return
    torch.add(parts[0], parts[1], out=out)
    for x in parts[2:]:
        out.add_(x)


class GutterGrid:
    """Flat, contiguous "gutter" layout of a batch of grids for fast neighbour sums (internal).

    With ``p`` the largest move offset and ``Wp = W + p``, every grid row is stored as ``Wp`` cells (``p`` gutter
    columns on the right) and every scene as ``H + p`` rows (``p`` gutter rows below it, which also serve as the
    rows above the next scene); ``p + 1`` gutter rows come before the first scene. So ``L = (H + p) * Wp`` cells
    per scene, ``pre = (p + 1) * Wp`` and ``n = pre + B * L`` rounded up to a multiple of 64 (more gutter cells at
    the end, so that rows of ``[T, n]`` buffers stay 64-byte aligned). A move ``(di, dj)`` is then a *flat* shift
    by ``di * Wp + dj``: a row that runs off the left or right edge lands in a gutter column, one that runs off
    the top or bottom lands in a gutter row, so every neighbour sum is a handful of contiguous 1-D slice additions
    over the whole batch at once. Gutter cells are treated as blocked (value ``-inf``, weight 0), which keeps
    them out of every sum. Sharing the rows between scenes saves ~5% of the cells at 32x32 (~2% of the time).
    """

    def __init__(self, B: int, H: int, W: int, moves: list[tuple[int, int]]) -> None:
        self.B, self.H, self.W = B, H, W
        self.p = p = max(1, max(max(abs(di), abs(dj)) for di, dj in moves))
        self.Wp = W + p
        self.pre = (p + 1) * self.Wp  # one row more than p: the written range then starts before cell (0, 0)
        self.L = (H + p) * self.Wp
        self.end = self.pre + B * self.L  # gutter cells from here on, up to a multiple of 64 cells
        self.n = -(-self.end // 64) * 64  # 64-byte aligned rows, also where 2 or 4 threads split them
        self.moves = moves
        dis = sorted({m[0] for m in moves})
        djs = sorted({m[1] for m in moves})
        self.separable = len(dis) * len(djs) == len(moves) and len(moves) > 1
        self.row_offsets = [di * self.Wp for di in dis]
        self.col_offsets = list(djs)
        self.offsets = [di * self.Wp + dj for di, dj in moves]
        self._scene_base: torch.Tensor | None = None  # [B] flat position of each scene's cell (0, 0), cached

    def scenes(self, flat: torch.Tensor) -> torch.Tensor:
        """Flat ``[..., n]`` -> ``[..., B, L]``: each scene with its own gutter rows (a view)."""
        return flat[..., self.pre : self.end].unflatten(-1, (self.B, self.L))

    def pad(self, x: torch.Tensor, fill: float) -> torch.Tensor:
        """``[..., B, H, W]`` -> flat ``[..., n]`` with ``fill`` in the gutters (a new contiguous tensor)."""
        out = torch.full((*x.shape[:-3], self.n), fill, dtype=x.dtype, device=x.device)
        self.interior(out).copy_(x)
        return out

    def interior(self, flat: torch.Tensor) -> torch.Tensor:
        """Flat ``[..., n]`` -> the on-grid view ``[..., B, H, W]``."""
        v = self.scenes(flat).unflatten(-1, (self.H + self.p, self.Wp))
        return v[..., : self.H, : self.W]

    def start_index(self, cells: torch.Tensor) -> torch.Tensor:
        """``[B]`` flat positions of one long cell ``(i, j)`` per scene (``cells`` ``[B, 2]``)."""
        base = self._scene_base
        if base is None or base.device != cells.device:
            base = self._scene_base = torch.arange(self.B, device=cells.device) * self.L + self.pre
        return torch.add(base, cells[:, 0], alpha=self.Wp).add_(cells[:, 1])

    def flat_index(self, b: torch.Tensor, i: torch.Tensor, j: torch.Tensor) -> torch.Tensor:
        """Flat positions of cells ``(b, i, j)`` (any broadcastable integer tensors)."""
        return b * self.L + i * self.Wp + j + self.pre

    @staticmethod
    def _shift_sum(out: torch.Tensor, x: torch.Tensor, offsets: list[int], lo: int, hi: int) -> None:
        """``out[k] = sum_d x[k + d]`` for ``lo <= k < hi``."""
        _sum_into(out[lo:hi], [x[lo + d : hi + d] for d in offsets])

    def neighbour_sum(self, x: torch.Tensor, out: torch.Tensor, tmp: torch.Tensor, sign: int = 1) -> torch.Tensor:
        """``out[k] = sum_a x[k + sign * offset_a]`` over on-grid cells (flat ``[n]``; ``x`` zero in gutters).

        ``out`` and ``tmp`` are ``[n]`` buffers; only ``out[q : n - q]`` with ``q = p * Wp + p`` (which covers
        every on-grid cell) is written, so the rest of ``out`` must be zero already; ``tmp`` needs no init.
        ``sign = -1`` sums over the reversed moves (the transpose, used by the forward pass).
        """
        n, p, Wp = self.n, self.p, self.Wp
        if self.separable:
            q = p * Wp
            self._shift_sum(tmp, x, [sign * d for d in self.row_offsets], q, n - q)
            self._shift_sum(out, tmp, [sign * d for d in self.col_offsets], q + p, n - q - p)
        else:
            q = p * Wp + p
            self._shift_sum(out, x, [sign * d for d in self.offsets], q, n - q)
        return out


class StepNeighbourSums:
    """Neighbour sums between rows of time-major ``[T, n]`` buffers, with every slice view made up front.

    Inside the solvers' time loops the per-op cost (~4 us) is comparable to the arithmetic itself at 32x32, and
    cutting ``~10`` slice/select views per step out of the loop removes about a fifth of the time (the fast path
    keeps these objects in its pooled workspaces, so they are built once per shape). ``src`` and
    ``dst`` are 2-D ``[T_src, n]`` / ``[T_dst, n]`` flat gutter buffers; :meth:`__call__` computes
    ``dst[t_dst] = neighbour_sum(src[t_src])`` exactly like :meth:`GutterGrid.neighbour_sum` (only the written
    range of ``dst`` is touched). ``tmp`` is a ``[n]`` scratch buffer.
    """

    def __init__(self, g: GutterGrid, src: torch.Tensor, dst: torch.Tensor, tmp: torch.Tensor, sign: int = 1) -> None:
        n, p, Wp = g.n, g.p, g.Wp
        self.separable = g.separable
        if g.separable:
            q = p * Wp
            self.first = [src[:, q + sign * d : n - q + sign * d].unbind(0) for d in g.row_offsets]
            self.tmp_out = tmp[q : n - q]
            self.second = tuple(tmp[q + p + sign * d : n - q - p + sign * d] for d in g.col_offsets)
            self.out = dst[:, q + p : n - q - p].unbind(0)
        else:
            q = p * Wp + p
            self.first = [src[:, q + sign * d : n - q + sign * d].unbind(0) for d in g.offsets]
            self.out = dst[:, q : n - q].unbind(0)
        self.rows = list(zip(*self.first, strict=True))  # per source row: its shifted views
        self.box3 = g.separable and len(g.row_offsets) == 3 and len(g.col_offsets) == 3

    def __call__(self, t_src: int, t_dst: int) -> None:
        """``dst[t_dst] = N[src[t_src]]`` on the written range."""
        if self.separable:
            parts = self.rows[t_src]
            if self.box3:  # MOVES_8's 3x3 box, unrolled: this runs 2T times per solve
                torch.add(parts[0], parts[1], out=self.tmp_out)
                self.tmp_out.add_(parts[2])
                a, b, c = self.second
                out = self.out[t_dst]
                torch.add(a, b, out=out)
                out.add_(c)
                return
            _sum_into(self.tmp_out, parts)
            _sum_into(self.out[t_dst], self.second)
        else:
            _sum_into(self.out[t_dst], self.rows[t_src])
