"""A picture of a :class:`~fim_env.scenes.Scene`: map, histories, current boxes, futures.

No global backend is chosen: without an ``ax`` a standalone :class:`matplotlib.figure.Figure` is made (it renders
with Agg when saved), so this works headless and never opens a window.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from fim_env.scenes.agent_types import AgentType
from fim_env.scenes.scene import Scene

if TYPE_CHECKING:
    from matplotlib.axes import Axes

TYPE_COLOURS: dict[int, str] = {
    AgentType.VEHICLE: "tab:blue",
    AgentType.PEDESTRIAN: "tab:green",
    AgentType.CYCLIST: "tab:purple",
    AgentType.MOTORCYCLIST: "tab:pink",
    AgentType.BUS: "tab:cyan",
    AgentType.STATIC: "dimgrey",
    AgentType.BACKGROUND: "silver",
    AgentType.CONSTRUCTION: "tab:brown",
    AgentType.RIDERLESS_BICYCLE: "tab:olive",
    AgentType.UNKNOWN: "grey",
}
"""Colour of each agent type; the focal agent is red and other targets orange."""

DEFAULT_SIZE = (4.5, 2.0)
"""(length, width) [m] drawn where an agent's size is unknown."""


def _draw_map(ax: Axes, scene: Scene) -> None:
    from matplotlib.patches import Polygon

    m = scene.map
    for area in m.drivable_areas:
        ax.add_patch(Polygon(area, closed=True, facecolor="0.93", edgecolor="none", zorder=0))
    for crossing in m.crosswalks:
        ax.add_patch(Polygon(crossing, closed=True, facecolor="none", edgecolor="0.6", hatch="///", zorder=1))
    for line in m.road_lines:
        ax.plot(line[:, 0], line[:, 1], color="0.55", lw=0.8, ls="--", zorder=1)
    for lane in m.lanes:
        for bound in (lane.left_boundary, lane.right_boundary):
            if bound is not None and len(bound) > 1:
                ax.plot(bound[:, 0], bound[:, 1], color="0.8", lw=0.6, zorder=1)
        c = lane.centerline
        ax.plot(c[:, 0], c[:, 1], color="0.7", lw=0.8, zorder=2)
        if len(c) > 1:  # a small arrow shows the driving direction
            k = len(c) // 2
            d = c[min(k + 1, len(c) - 1)] - c[max(k - 1, 0)]
            if np.linalg.norm(d) > 0:
                ax.annotate(
                    "",
                    xy=c[k] + 0.5 * d,
                    xytext=c[k],
                    arrowprops={"arrowstyle": "->", "color": "0.7", "lw": 0.8},
                    zorder=2,
                )


def _draw_box(ax: Axes, centre: np.ndarray, heading: float, size: np.ndarray, colour: str, z: int) -> None:
    from matplotlib.patches import Polygon

    length, width = size if np.all(np.isfinite(size)) else DEFAULT_SIZE
    c, s = np.cos(heading), np.sin(heading)
    corners = np.array([[1, 1], [1, -1], [-1, -1], [-1, 1]]) * np.array([length / 2, width / 2])
    world = corners @ np.array([[c, s], [-s, c]]) + centre
    ax.add_patch(Polygon(world, closed=True, facecolor=colour, edgecolor="black", lw=0.6, alpha=0.85, zorder=z))
    tip = centre + np.array([c, s]) * length / 2
    ax.plot([centre[0], tip[0]], [centre[1], tip[1]], color="black", lw=0.6, zorder=z + 1)


def plot_scene(
    scene: Scene,
    ax: Axes | None = None,
    *,
    show_future: bool = True,
    target: int | None = None,
    radius: float = 60.0,
) -> Axes:
    """Draw ``scene`` around one agent.

    Lane centerlines are light grey (boundaries lighter, drivable areas filled, crosswalks hatched, road lines
    dashed), histories solid in the agent type's colour, current poses as oriented boxes (the agent's size, else
    4.5 x 2 m), futures dashed. The focal agent is red, other targets orange.

    Args:
        scene: The scene.
        ax: Axes to draw on; ``None`` makes a new standalone figure (``ax.figure.savefig(...)`` to save it).
        show_future: Draw the steps after the current one.
        target: Agent index to centre on; ``None`` is the focal agent.
        radius: Half the side of the square view [m].

    Returns:
        The axes.
    """
    if ax is None:
        from matplotlib.figure import Figure

        ax = Figure(figsize=(8, 8), dpi=100).add_subplot()
    centre_index = scene.focal_index if target is None else int(target)
    cur = scene.current_index
    targets = {int(i) for i in scene.target_indices}
    _draw_map(ax, scene)
    for i in range(scene.num_agents):
        valid = scene.valid[i]
        if not valid.any():
            continue
        if i == scene.focal_index:
            colour, lw, z = "red", 2.2, 6
        elif i in targets:
            colour, lw, z = "darkorange", 1.4, 5
        else:
            colour, lw, z = TYPE_COLOURS.get(int(scene.agent_types[i]), "grey"), 1.0, 4
        p = scene.positions[i]
        past = np.flatnonzero(valid[: cur + 1])
        if past.size > 1:
            ax.plot(p[past, 0], p[past, 1], color=colour, lw=lw, zorder=z)
        if show_future:
            fut = np.flatnonzero(valid[cur:]) + cur
            if fut.size > 1:
                ax.plot(p[fut, 0], p[fut, 1], color=colour, lw=lw, ls="--", zorder=z)
        if valid[cur]:
            _draw_box(ax, p[cur], float(scene.headings[i, cur]), scene.sizes[i], colour, z + 1)
    seen = np.flatnonzero(scene.valid[centre_index])
    at = seen[np.argmin(np.abs(seen - cur))] if seen.size else None
    centre = scene.positions[centre_index, at] if at is not None else np.zeros(2)
    ax.set_xlim(centre[0] - radius, centre[0] + radius)
    ax.set_ylim(centre[1] - radius, centre[1] + radius)
    ax.set_aspect("equal")
    ax.set_title(f"{scene.scenario_id} (focal {scene.focal_track_id})", fontsize=9)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    return ax
