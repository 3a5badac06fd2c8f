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

    A ``[B, H, W]`` grid is stored as ``[B, Hp, Wp]`` with ``Hp = H + 2p + 1`` (``p + 1`` gutter rows above, ``p``
    below) and
    ``Wp = W + p`` (``p`` zero columns on the right), ``p`` = the largest move offset, then flattened to
    ``B * Hp * Wp``. A move ``(di, dj)`` is then a *flat* shift by ``di * Wp + dj``: a row that runs off the left
    or right edge lands in a gutter column, one that runs off the top or bottom lands in a gutter row, so every
    neighbour sum is a handful of contiguous 1-D slice additions over the whole batch at once. Gutter cells are
    treated as blocked (value ``-inf``, weight 0), which keeps them out of every sum.
    """

    def __init__(self, B: int, H: int, W: int, moves: list[tuple[int, int]]) -> None:
        self.B, self.H, self.W = B, H, W
        self.p = p = max(1, max(max(abs(di), abs(dj)) for di, dj in moves))
        self.top = p + 1
        self.Hp, self.Wp = H + 2 * p + 1, W + p
        self.L = self.Hp * self.Wp
        self.n = B * self.L
        self.moves = moves
        dis = sorted({m[0] for m in moves})
        djs = sorted({m[1] for m in moves})
        self.separable = len(dis) * len(djs) == len(moves) and len(moves) > 1
        self.row_offsets = [di * self.Wp for di in dis]
        self.col_offsets = list(djs)
        self.offsets = [di * self.Wp + dj for di, dj in moves]
        self._scene_base: torch.Tensor | None = None  # [B] flat position of each scene's cell (0, 0), cached

    def pad(self, x: torch.Tensor, fill: float) -> torch.Tensor:
        """``[..., B, H, W]`` -> flat ``[..., B * L]`` with ``fill`` in the gutters (a new contiguous tensor)."""
        p = self.top
        lead = x.shape[:-3]
        out = torch.full((*lead, self.B, self.Hp, self.Wp), fill, dtype=x.dtype, device=x.device)
        out[..., p : p + self.H, : self.W] = x
        return out.reshape(*lead, self.n)

    def interior(self, flat: torch.Tensor) -> torch.Tensor:
        """Flat ``[..., B * L]`` -> the on-grid view ``[..., B, H, W]``."""
        p = self.top
        v = flat.view(*flat.shape[:-1], self.B, self.Hp, self.Wp)
        return v[..., p : p + self.H, : self.W]

    def start_index(self, cells: torch.Tensor) -> torch.Tensor:
        """``[B]`` flat positions of one long cell ``(i, j)`` per scene (``cells`` ``[B, 2]``)."""
        base = self._scene_base
        if base is None or base.device != cells.device:
            base = self._scene_base = torch.arange(self.B, device=cells.device) * self.L + self.top * self.Wp
        return torch.add(base, cells[:, 0], alpha=self.Wp).add_(cells[:, 1])

    def flat_index(self, b: torch.Tensor, i: torch.Tensor, j: torch.Tensor) -> torch.Tensor:
        """Flat positions of cells ``(b, i, j)`` (any broadcastable integer tensors)."""
        return b * self.L + (i + self.top) * self.Wp + j

    @staticmethod
    def _shift_sum(out: torch.Tensor, x: torch.Tensor, offsets: list[int], lo: int, hi: int) -> None:
        """``out[k] = sum_d x[k + d]`` for ``lo <= k < hi``."""
        _sum_into(out[lo:hi], [x[lo + d : hi + d] for d in offsets])

    def written_range(self) -> tuple[int, int]:
        """``(lo, hi)``: the flat range :meth:`neighbour_sum` writes."""
        n, p, Wp = self.n, self.p, self.Wp
        q = p * Wp + p
        return q, n - q

    def neighbour_sum(self, x: torch.Tensor, out: torch.Tensor, tmp: torch.Tensor, sign: int = 1) -> torch.Tensor:
        """``out[k] = sum_a x[k + sign * offset_a]`` over on-grid cells (flat ``[B * L]``; ``x`` zero in gutters).

        ``out`` and ``tmp`` are ``[B * L]`` buffers; only ``out[lo:hi]`` (:meth:`written_range`, which covers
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
