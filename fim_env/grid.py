"""Grid geometry of the target-centric frame: metres <-> cells, path rasterisation, occupancy maps.

Frame: the target agent sits at the origin facing +x (forward), +y to its left. Cell ``(i, j)`` has its centre
at ``x = (i - i0) * d``, ``y = (j - j0) * d`` with ``(i0, j0) = agent_cell`` and ``d = resolution``; ``i``
runs along +x (rows of an ``[H, W]`` map), ``j`` along +y (columns). Cell ``(i, j)`` covers
``[x - d/2, x + d/2) x [y - d/2, y + d/2)``. ``fim_irl`` uses the same ``(i, j)`` order for its moves.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

MAX_GRID_CELLS = 1 << 18
"""The most cells a grid may have (512 x 512; the presets use at most 48 x 32), checked before anything is sized."""


@dataclass(frozen=True)
class GridSpec:
    """A ``height x width`` grid of square cells around the target agent.

    Attributes:
        height: ``H``, cells along +x (forward).
        width: ``W``, cells along +y (left).
        resolution: ``d``, cell side in metres.
        agent_cell: ``(i0, j0)``, the agent's cell; ``None`` puts it a quarter of the way along +x and
            centred laterally, since agents mostly move forward.
    """

    height: int = 32
    width: int = 32
    resolution: float = 2.0
    agent_cell: tuple[int, int] | None = None

    def __post_init__(self) -> None:
        if self.height < 1 or self.width < 1:
            raise ValueError(f"grid height and width must be >= 1, got {self.height} x {self.width}")
        if self.height * self.width > MAX_GRID_CELLS:
            raise ValueError(
                f"a {self.height} x {self.width} grid has more than {MAX_GRID_CELLS} cells (every cell is a token "
                "of the grid reasoner and a state of the MDP)"
            )
        if not self.resolution > 0:
            raise ValueError(f"resolution must be > 0 metres, got {self.resolution}")
        if self.agent_cell is None:
            object.__setattr__(self, "agent_cell", (self.height // 4, self.width // 2))
        i0, j0 = self.agent_cell
        if not (0 <= i0 < self.height and 0 <= j0 < self.width):
            raise ValueError(f"agent_cell {self.agent_cell} lies outside the {self.height} x {self.width} grid")
        object.__setattr__(self, "agent_cell", (int(i0), int(j0)))

    @property
    def shape(self) -> tuple[int, int]:
        """``(H, W)``."""
        return (self.height, self.width)

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """``(x_min, x_max, y_min, y_max)`` in metres covered by the grid."""
        i0, j0 = self.agent_cell
        d = self.resolution
        return ((-i0 - 0.5) * d, (self.height - i0 - 0.5) * d, (-j0 - 0.5) * d, (self.width - j0 - 0.5) * d)

    def metres_to_cells(self, points: np.ndarray) -> np.ndarray:
        """``[..., 2]`` metres -> ``[..., 2]`` int64 cells ``(i, j)`` (may lie outside the grid)."""
        p = np.asarray(points, dtype=np.float64)
        offset = np.asarray(self.agent_cell, dtype=np.float64)
        return np.floor(p / self.resolution + offset + 0.5).astype(np.int64)

    def cells_to_metres(self, cells: np.ndarray) -> np.ndarray:
        """``[..., 2]`` integer cells ``(i, j)`` -> ``[..., 2]`` metres of the cell centres.

        Accepts numpy arrays or torch tensors (returning the same kind), so it can be passed to
        ``fim_irl.sample_rollouts(to_metres=...)``.
        """
        offset = self.agent_cell
        if hasattr(cells, "detach"):  # a torch tensor; torch is imported lazily to keep this module numpy-only
            import torch

            base = cells if cells.is_floating_point() else cells.to(torch.get_default_dtype())
            return (base - base.new_tensor(offset)) * self.resolution
        return (np.asarray(cells, dtype=np.float64) - np.asarray(offset, dtype=np.float64)) * self.resolution

    def contains(self, cells: np.ndarray) -> np.ndarray:
        """``[...]`` bool: whether each cell ``[..., 2]`` lies on the grid."""
        c = np.asarray(cells)
        return (c[..., 0] >= 0) & (c[..., 0] < self.height) & (c[..., 1] >= 0) & (c[..., 1] < self.width)

    def cell_centres(self) -> np.ndarray:
        """``[H, W, 2]`` metres of every cell centre."""
        ii, jj = np.meshgrid(np.arange(self.height), np.arange(self.width), indexing="ij")
        return self.cells_to_metres(np.stack([ii, jj], axis=-1))


def rasterize_path(grid: GridSpec, trajectory: np.ndarray, *, start: np.ndarray | None = None) -> np.ndarray:
    """The 8-connected cell path a trajectory traverses, from the agent's cell until it leaves the grid.

    The polyline ``start -> trajectory[0] -> ... -> trajectory[-1]`` is sampled every quarter cell, so
    consecutive samples differ by at most one cell along each axis; repeated cells are merged. The path is
    cut at the first sample off the grid. Every returned cell contains a point of the polyline, so the
    path follows the trajectory within one cell.

    Args:
        grid: The grid.
        trajectory: ``[T, 2]`` metres in the grid's frame (non-finite rows end the path).
        start: ``[2]`` metres where the path begins; defaults to the origin (the agent).

    Returns:
        ``[P, 2]`` int64 cells, ``P >= 1`` when the start lies on the grid (``P = 0`` otherwise),
        consecutive cells 8-neighbours (never equal).
    """
    traj = np.asarray(trajectory, dtype=np.float64).reshape(-1, 2)
    finite = np.isfinite(traj).all(axis=1)
    if not finite.all():
        traj = traj[: int(np.argmin(finite))]
    origin = np.zeros(2) if start is None else np.asarray(start, dtype=np.float64)
    pts = np.concatenate([origin[None], traj], axis=0)  # [T+1, 2]
    step = grid.resolution / 4.0
    seg = np.diff(pts, axis=0)  # [T, 2]
    seg_len = np.linalg.norm(seg, axis=1)
    counts = np.maximum(1, np.ceil(seg_len / step).astype(np.int64))  # samples per segment
    seg_index = np.repeat(np.arange(len(seg)), counts)
    frac = (np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts) + 1) / np.repeat(counts, counts)
    dense = np.concatenate([origin[None], pts[seg_index] + seg[seg_index] * frac[:, None]], axis=0)
    cells = grid.metres_to_cells(dense)  # [S, 2]
    inside = grid.contains(cells)
    if not inside.all():
        cells = cells[: int(np.argmin(inside))]
    if len(cells) == 0:
        return cells.reshape(0, 2)
    change = np.concatenate([[True], np.any(cells[1:] != cells[:-1], axis=1)])
    return cells[change]


def demo_path(grid: GridSpec, trajectory: np.ndarray, *, horizon: int) -> tuple[np.ndarray, int]:
    """A demonstration for the grid MDP: the rasterised path padded with *stay* to ``horizon`` moves.

    Args:
        grid: The grid.
        trajectory: ``[T, 2]`` metres in the grid's frame.
        horizon: ``H_plan``, the number of moves.

    Returns:
        ``(cells, length)``: ``[horizon + 1, 2]`` int64 cells starting at the agent's cell, and the number of
        real moves (``<= horizon``; a path with more cells than that is cut at the horizon).
    """
    if horizon < 1:
        raise ValueError(f"horizon must be >= 1, got {horizon}")
    path = rasterize_path(grid, trajectory)
    if len(path) == 0:
        raise ValueError("the agent's cell lies outside the grid")
    path = path[: horizon + 1]
    length = len(path) - 1
    pad = np.repeat(path[-1:], horizon + 1 - len(path), axis=0)
    return np.concatenate([path, pad], axis=0), length


def occupancy_maps(
    grid: GridSpec,
    positions: np.ndarray,
    valid: np.ndarray,
    *,
    headings: np.ndarray | None = None,
    sizes: np.ndarray | None = None,
) -> np.ndarray:
    """Occupancy of the grid by agents over time.

    An agent marks the cell of its centre; with ``headings`` and ``sizes`` it marks every cell its oriented
    footprint covers (sampled every half cell). Unknown (NaN) sizes fall back to the centre cell.

    Args:
        grid: The grid.
        positions: ``[N, T, 2]`` metres in the grid's frame.
        valid: ``[N, T]`` bool.
        headings: ``[N, T]`` radians in the grid's frame (optional).
        sizes: ``[N, 2]`` (length, width) metres (optional).

    Returns:
        ``[T, H, W]`` bool occupancy.
    """
    pos = np.asarray(positions, dtype=np.float64)
    n, t, _ = pos.shape
    occ = np.zeros((t, grid.height, grid.width), dtype=bool)
    time_index = np.broadcast_to(np.arange(t), (n, t))
    points = pos[..., None, :]  # [N, T, 1, 2]
    if headings is not None and sizes is not None:
        points = points + _footprint_offsets(grid, np.asarray(headings, np.float64), np.asarray(sizes, np.float64))
    cells = grid.metres_to_cells(points)  # [N, T, P, 2]
    keep = np.asarray(valid, bool)[..., None] & grid.contains(cells)
    tt = np.broadcast_to(time_index[..., None], keep.shape)
    occ[tt[keep], cells[..., 0][keep], cells[..., 1][keep]] = True
    return occ


def _footprint_offsets(grid: GridSpec, headings: np.ndarray, sizes: np.ndarray) -> np.ndarray:
    """``[N, T, P, 2]`` offsets of points covering each agent's box; NaN sizes collapse to the centre."""
    size = np.where(np.isfinite(sizes), sizes, 0.0)  # [N, 2]
    step = grid.resolution / 2.0
    max_len = float(size.max(initial=0.0))
    k = int(np.ceil(max_len / step / 2.0))
    # Fractions of length/width; the box shrinks by a hair so that an edge lying exactly on a cell boundary
    # does not mark the neighbour cell (which would make occupancy depend on rounding noise).
    half = 0.5 - 1e-6
    u = np.linspace(-half, half, 2 * k + 1) if k > 0 else np.zeros(1)
    uu, vv = np.meshgrid(u, u, indexing="ij")
    local = np.stack([uu.ravel(), vv.ravel()], axis=-1)  # [P, 2]
    local = local[None, None] * size[:, None, None, :]  # [N, 1, P, 2]
    c, s = np.cos(headings)[..., None], np.sin(headings)[..., None]  # [N, T, 1]
    return np.stack([c * local[..., 0] - s * local[..., 1], s * local[..., 0] + c * local[..., 1]], axis=-1)
