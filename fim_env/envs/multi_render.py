"""Frames of the multi-agent env: the shared grid with every agent's path (numpy only).

Layout as :mod:`fim_env.envs.render` (forward up, left to the left). The heatmap is the per-cell maximum of the
agents' min-max normalised reward maps; lanes, off-road / blocked cells, the footprints of agents that do not
move and the goal cells are drawn as in ``FiM-Grid-v0``. Each agent gets a colour of :data:`PALETTE` (cycled):
its demonstration thin, its path thick, its start cell a small square and its current cell a larger one
(outlined in black when the agent has finished).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from fim_env.envs.observations import normalise_reward
from fim_env.envs.render import _cell_pixels_of, _draw_polyline, _fill_cells, render_episode
from fim_env.grid import GridSpec

__all__ = ["PALETTE", "render_agents"]

PALETTE: tuple[tuple[int, int, int], ...] = (
    (255, 255, 255),
    (255, 0, 255),
    (0, 230, 255),
    (255, 140, 0),
    (255, 60, 60),
    (120, 255, 120),
    (255, 255, 0),
    (150, 120, 255),
)


def render_agents(
    *,
    grid: GridSpec,
    layout: object,
    paths: Sequence[np.ndarray],
    alive: np.ndarray,
    demos: Sequence[np.ndarray | None] | None = None,
    cell_pixels: int = 8,
) -> np.ndarray:
    """Draw one frame of the shared grid.

    Args:
        grid: The shared grid.
        layout: The env's :class:`fim_env.envs.multi_layout.Layout`.
        paths: ``[P_k, 2]`` cells of each agent's path so far (start first).
        alive: ``[n]`` bool, agents still moving.
        demos: Each agent's demonstration cells (or None), drawn when given.
        cell_pixels: ``p``, pixels per cell side.

    Returns:
        ``uint8 [H p, W p, 3]``.
    """
    p = max(2, int(cell_pixels))
    heat = np.max(np.stack([normalise_reward(r) for r in layout.reward]), axis=0)
    base = render_episode(
        grid=grid,
        reward=heat,
        lanes=layout.lanes,
        offroad=layout.feature("offroad") > 0.5,
        blocked=~layout.valid.any(axis=0),
        occupancy=layout.occupancy,
        goal=layout.goal.any(axis=0),
        cell_pixels=p,
    )
    img = base.astype(np.float64)
    for k, path in enumerate(paths):
        colour = PALETTE[k % len(PALETTE)]
        if demos is not None and demos[k] is not None:
            _draw_polyline(img, _cell_pixels_of(grid, demos[k], p), colour, width=1, alpha=0.5)
        _draw_polyline(img, _cell_pixels_of(grid, path, p), colour, width=2, alpha=1.0)
        start = np.zeros(grid.shape, bool)
        start[tuple(path[0])] = True
        _fill_cells(img, start, colour, p, inset=max(1, p // 3), alpha=1.0)
        current = np.zeros(grid.shape, bool)
        current[tuple(path[-1])] = True
        if not alive[k]:
            _fill_cells(img, current, (0, 0, 0), p, inset=max(0, p // 8), alpha=1.0)
        _fill_cells(img, current, colour, p, inset=max(1, p // 5), alpha=1.0)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)
