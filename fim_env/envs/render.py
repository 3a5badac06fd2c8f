"""Frames of ``FiM-Grid-v0`` in numpy (no matplotlib needed for ``rgb_array``).

Layout: forward (+x, grid index ``i``) points up and left (+y, ``j``) to the left, as seen from above; cell
``(i, j)`` fills pixels ``[(H - 1 - i) p, (H - i) p) x [(W - 1 - j) p, (W - j) p)`` with ``p = cell_pixels``.

Layers, bottom to top: the reward heatmap (viridis, min-max normalised; off-road cells dimmed, blocked cells
dark grey), lane centerlines (light grey), cells occupied by other agents at the current step (red), goal cells
(yellow outline), sampled GRTs (thin orange), the demonstration (green), the agent's path (white) with its start
(blue) and current cell (magenta).

``human`` mode shows frames in a matplotlib window when a display is available (``DISPLAY`` /
``WAYLAND_DISPLAY`` on Linux, always on macOS and Windows) and an interactive backend loads; headless, it
warns once through ``gymnasium.logger`` and does nothing else (``render()`` returns None in human mode anyway).
"""

from __future__ import annotations

import os
import sys
from typing import Any

import numpy as np

from fim_env.grid import GridSpec

__all__ = ["close_figure", "display_available", "render_episode", "show_human"]

_VIRIDIS = np.array(
    [[68, 1, 84], [72, 40, 120], [62, 74, 137], [49, 104, 142], [38, 130, 142], [31, 158, 137], [53, 183, 121],
     [109, 205, 89], [180, 222, 44], [253, 231, 37]],
    np.float64,
)  # fmt: skip
_LANE = (215, 215, 215)
_AGENT = (230, 60, 60)
_GRT = (255, 150, 0)
_DEMO = (40, 220, 90)
_PATH = (255, 255, 255)
_START = (60, 120, 255)
_CURRENT = (255, 0, 255)
_GOAL = (255, 230, 0)
_warned_headless = False


def _colormap(values: np.ndarray) -> np.ndarray:
    """``[...]`` values in ``[0, 1]`` -> ``[..., 3]`` float viridis colours."""
    x = np.clip(values, 0.0, 1.0) * (len(_VIRIDIS) - 1)
    lo = np.floor(x).astype(int)
    hi = np.minimum(lo + 1, len(_VIRIDIS) - 1)
    f = (x - lo)[..., None]
    return _VIRIDIS[lo] * (1 - f) + _VIRIDIS[hi] * f


def _cell_image(maps: np.ndarray, p: int) -> np.ndarray:
    """``[H, W, ...]`` per-cell values -> ``[H p, W p, ...]`` pixels in the display layout."""
    flipped = maps[::-1, ::-1]
    return np.repeat(np.repeat(flipped, p, axis=0), p, axis=1)


def _to_pixels(grid: GridSpec, metres: np.ndarray, p: int) -> np.ndarray:
    """Grid-frame metres ``[N, 2]`` -> fractional pixel ``(row, col)`` ``[N, 2]``."""
    i0, j0 = grid.agent_cell
    u = metres[:, 0] / grid.resolution + i0
    v = metres[:, 1] / grid.resolution + j0
    return np.stack([(grid.height - 0.5 - u) * p, (grid.width - 0.5 - v) * p], axis=1)


def _draw_polyline(img: np.ndarray, pix: np.ndarray, colour: tuple[int, int, int], *, width: int, alpha: float) -> None:
    """Draw a polyline of fractional pixel points (``[N, 2]``, row/col) in place, blended with ``alpha``."""
    if len(pix) == 0:
        return
    if len(pix) == 1:
        pts = pix
    else:
        seg = np.diff(pix, axis=0)
        n = np.maximum(1, np.ceil(np.abs(seg).max(axis=1) * 2).astype(int))
        idx = np.repeat(np.arange(len(seg)), n)
        frac = (np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n)) / np.repeat(n, n)
        pts = np.concatenate([pix[idx] + seg[idx] * frac[:, None], pix[-1:]], axis=0)
    base = np.floor(pts).astype(int)
    offs = np.arange(width) - (width - 1) // 2
    rr = (base[:, 0:1, None] + offs[None, :, None]).repeat(width, axis=2).reshape(-1)
    cc = (base[:, 1:2, None] + offs[None, None, :]).repeat(width, axis=1).reshape(-1)
    ok = (rr >= 0) & (rr < img.shape[0]) & (cc >= 0) & (cc < img.shape[1])
    flat = np.unique(rr[ok] * img.shape[1] + cc[ok])
    r, c = np.divmod(flat, img.shape[1])
    img[r, c] = img[r, c] * (1 - alpha) + np.asarray(colour, np.float64) * alpha


def _cell_pixels_of(grid: GridSpec, cells: np.ndarray, p: int) -> np.ndarray:
    """Cell centres ``[N, 2]`` -> fractional pixel points (the centre of each cell's pixel block)."""
    c = np.asarray(cells, np.float64).reshape(-1, 2)
    return np.stack([(grid.height - 1 - c[:, 0] + 0.5) * p, (grid.width - 1 - c[:, 1] + 0.5) * p], axis=1)


def _fill_cells(img: np.ndarray, mask: np.ndarray, colour, p: int, *, inset: int, alpha: float) -> None:
    """Fill the pixel blocks of cells in ``mask [H, W]`` (shrunk by ``inset`` pixels) with ``colour``."""
    block = np.zeros((p, p), bool)
    block[inset : p - inset or None, inset : p - inset or None] = True
    pix = _cell_image(mask, p) & np.tile(block, mask.shape)
    img[pix] = img[pix] * (1 - alpha) + np.asarray(colour, np.float64) * alpha


def render_episode(
    *,
    grid: GridSpec,
    reward: np.ndarray,
    lanes: tuple[np.ndarray, ...] = (),
    offroad: np.ndarray | None = None,
    blocked: np.ndarray | None = None,
    occupancy: np.ndarray | None = None,
    path: np.ndarray | None = None,
    demo: np.ndarray | None = None,
    grts: np.ndarray | None = None,
    goal: np.ndarray | None = None,
    cell_pixels: int = 8,
) -> np.ndarray:
    """Draw one frame.

    Args:
        grid: The grid.
        reward: ``[H, W]`` reward map.
        lanes: Centerlines ``[P, 2]`` in grid-frame metres.
        offroad: ``[H, W]`` bool, dimmed.
        blocked: ``[H, W]`` bool, dark grey.
        occupancy: ``[H, W]`` bool, other agents.
        path: ``[P, 2]`` cells of the agent's path (start first).
        demo: ``[P, 2]`` cells of the demonstration.
        grts: ``[L, P, 2]`` cells of sampled paths.
        goal: ``[H, W]`` bool goal cells.
        cell_pixels: ``p``, pixels per cell side (>= 2).

    Returns:
        ``uint8 [H p, W p, 3]``.
    """
    p = max(2, int(cell_pixels))
    lo, hi = float(reward.min()), float(reward.max())
    norm = (reward - lo) / (hi - lo) if hi > lo else np.full(reward.shape, 0.5)
    colours = _colormap(norm)
    if offroad is not None:
        colours = np.where(offroad[..., None], colours * 0.6, colours)
    if blocked is not None:
        colours = np.where(blocked[..., None], np.array([45.0, 45.0, 45.0]), colours)
    img = _cell_image(colours, p).astype(np.float64)
    for lane in lanes:
        _draw_polyline(img, _to_pixels(grid, lane, p), _LANE, width=1, alpha=0.8)
    if occupancy is not None and occupancy.any():
        _fill_cells(img, occupancy, _AGENT, p, inset=1, alpha=0.85)
    if goal is not None and goal.any():
        ring = _cell_image(goal, p) & ~np.tile(np.pad(np.ones((p - 2, p - 2), bool), 1), goal.shape)
        img[ring] = _GOAL
    if grts is not None:
        for g in grts:
            _draw_polyline(img, _cell_pixels_of(grid, g, p), _GRT, width=1, alpha=0.35)
    if demo is not None:
        _draw_polyline(img, _cell_pixels_of(grid, demo, p), _DEMO, width=2, alpha=0.9)
    if path is not None and len(path):
        _draw_polyline(img, _cell_pixels_of(grid, path, p), _PATH, width=2, alpha=1.0)
        start = np.zeros(grid.shape, bool)
        start[tuple(path[0])] = True
        _fill_cells(img, start, _START, p, inset=max(1, p // 4), alpha=1.0)
        current = np.zeros(grid.shape, bool)
        current[tuple(path[-1])] = True
        _fill_cells(img, current, _CURRENT, p, inset=max(1, p // 4), alpha=1.0)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def display_available() -> bool:
    """Whether a window can be opened (a display on Linux; always assumed on macOS and Windows)."""
    if sys.platform in ("darwin", "win32"):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def show_human(frame: np.ndarray | None, figure: Any, *, fps: float) -> Any:
    """Show ``frame`` in a matplotlib window (created on first use); headless: warn once, return None."""
    global _warned_headless
    if frame is None or (figure is None and not display_available()):
        if not _warned_headless:
            from gymnasium import logger

            logger.warn("render_mode='human' needs a display; none found, frames are not shown (use 'rgb_array')")
            _warned_headless = True
        return None
    import matplotlib.pyplot as plt

    if figure is None:
        plt.ion()
        fig, ax = plt.subplots(num="FiM-Grid-v0")
        ax.set_axis_off()
        figure = (fig, ax.imshow(frame))
    else:
        figure[1].set_data(frame)
    figure[0].canvas.draw_idle()
    plt.pause(1.0 / fps)
    return figure


def close_figure(figure: Any) -> None:
    """Close a window made by :func:`show_human`."""
    import matplotlib.pyplot as plt

    plt.close(figure[0])
