"""The prediction figure (like the FiM paper's qualitative results), drawn in the scene's global frame.

Layers, bottom to top: the reward heatmap on the target's grid (an image in the target frame, cell ``(i, j)``
at column ``i``, row ``j``, placed with the target's pose as an affine transform: the same map as
:func:`fim_env.geometry.to_world`, see :func:`grid_corners_world`, so the grid turns with the target's
heading); the map and agents of :func:`fim_env.plotting.plot_scene` (the target red: solid history, dashed
ground-truth future where known); a sample of GRTs (thin cyan paths from the target's cell); and the K predicted
trajectories, drawn from the target's current position and coloured by probability, their probabilities
printed at the end points. Uses standalone :class:`matplotlib.figure.Figure` objects (headless, no pyplot).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from fim_env.geometry import to_world
from fim_env.grid import GridSpec
from fim_env.plotting import plot_scene
from fim_env.scenes.scene import Scene
from fim_predictor.submissions._io import atomic_write

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

__all__ = ["grid_corners_world", "plot_prediction", "save_figure"]


def grid_corners_world(grid: GridSpec, origin: np.ndarray, theta: float) -> np.ndarray:
    """``[H + 1, W + 1, 2]`` scene-frame corners of the grid's cells (cell ``(i, j)`` spans corners ``i..i+1``).

    Args:
        grid: The target's grid.
        origin: ``[2]`` the target's position in the scene frame.
        theta: The target's heading in the scene frame.
    """
    ii, jj = np.meshgrid(np.arange(grid.height + 1) - 0.5, np.arange(grid.width + 1) - 0.5, indexing="ij")
    local = grid.cells_to_metres(np.stack([ii, jj], axis=-1))  # cell centres of half-integer "cells" = corners
    return to_world(local, np.asarray(origin, np.float64), float(theta))


def plot_prediction(
    scene: Scene,
    target: int,
    trajectories: np.ndarray,
    probabilities: np.ndarray,
    *,
    grid: GridSpec | None = None,
    reward: np.ndarray | None = None,
    grts: np.ndarray | None = None,
    num_grts: int = 32,
    ax: Axes | None = None,
    radius: float | None = None,
    title: str | None = None,
) -> Axes:
    """Draw one target's prediction over its scene.

    Args:
        scene: The scene (global frame); its current step is the prediction time.
        target: Agent index of the target.
        trajectories: ``[K, Tf, 2]`` predicted trajectories in the scene frame.
        probabilities: ``[K]`` their probabilities.
        grid: The target's grid (needed for ``reward``; also sets the default view).
        reward: ``[H, W]`` reward map in the target frame (cell ``(i, j)`` as in :mod:`fim_env.grid`).
        grts: ``[L, P, 2]`` GRT cell centres in the scene frame; the first ``num_grts`` are drawn.
        num_grts: GRTs drawn.
        ax: Axes to draw on; None makes a standalone 9 x 8 inch figure.
        radius: Half the side of the view in metres; None fits the grid and the predictions.
        title: Axes title; None names the scenario and the target.

    Returns:
        The axes (``ax.figure`` is the figure).
    """
    from matplotlib import colormaps
    from matplotlib.colors import Normalize
    from matplotlib.figure import Figure
    from matplotlib.lines import Line2D
    from matplotlib.transforms import Affine2D

    if ax is None:
        ax = Figure(figsize=(9, 8), dpi=110).add_subplot()
    fig = ax.figure
    cur = scene.current_index
    origin = scene.positions[target, cur]
    theta = float(scene.headings[target, cur])
    traj = np.asarray(trajectories, np.float64)
    prob = np.asarray(probabilities, np.float64)
    view = scene.with_focal(target) if target != scene.focal_index else scene
    if radius is None:
        reach = [30.0]
        if grid is not None:
            reach.append(float(np.abs(grid_corners_world(grid, origin, theta) - origin).max()))
        if traj.size:
            reach.append(float(np.abs(traj - origin).max()))
        radius = max(reach) + 5.0
    plot_scene(view, ax, show_future=True, target=target, radius=radius)
    handles = [
        Line2D([], [], color="red", lw=2.2, label="target history"),
        Line2D([], [], color="red", lw=2.2, ls="--", label="target future (ground truth)"),
    ]
    if reward is not None and grid is not None:
        # one image in the target frame (rows = +y/j, columns = +x/i), placed by the target's pose
        pose = Affine2D().rotate(theta).translate(float(origin[0]), float(origin[1]))
        image = ax.imshow(
            np.asarray(reward, np.float64).T,
            origin="lower",
            extent=grid.extent,
            cmap="viridis",
            alpha=0.5,
            interpolation="nearest",
            transform=pose + ax.transData,
            zorder=0.5,
        )
        fig.colorbar(image, ax=ax, shrink=0.6, pad=0.02, label="reward (target's grid)")
    if grts is not None and num_grts > 0:
        for path in np.asarray(grts)[:num_grts]:
            ax.plot(path[:, 0], path[:, 1], color="tab:cyan", lw=0.6, alpha=0.5, zorder=7)
        handles.append(Line2D([], [], color="tab:cyan", lw=0.8, label=f"GRTs ({min(num_grts, len(grts))} shown)"))
    cmap = colormaps["plasma"]
    norm = Normalize(vmin=0.0, vmax=max(float(prob.max(initial=0.0)), 1e-9))
    for k in np.argsort(prob, kind="stable"):  # most probable drawn last (on top)
        line = np.concatenate([origin[None], traj[k]], axis=0)
        colour = cmap(norm(prob[k]) * 0.85)
        ax.plot(line[:, 0], line[:, 1], color=colour, lw=2.0, zorder=9, solid_capstyle="round")
        ax.plot(*traj[k, -1], marker="o", ms=4, color=colour, zorder=10)
        ax.annotate(
            f"{prob[k]:.2f}",
            traj[k, -1],
            xytext=(3, 3),
            textcoords="offset points",
            fontsize=7,
            zorder=11,
            bbox={"boxstyle": "round,pad=0.15", "fc": "white", "ec": "none", "alpha": 0.7},
        )
    handles.append(Line2D([], [], color=cmap(0.6), lw=2.0, label=f"{len(prob)} predictions (colour: probability)"))
    ax.legend(handles=handles, loc="upper right", fontsize=7, framealpha=0.8)
    ax.set_title(title or f"{scene.scenario_id}: target {scene.track_ids[target]}", fontsize=9)
    return ax


def save_figure(fig: Figure, path: str | os.PathLike[str], *, dpi: int | None = None) -> Path:
    """Save a figure as PNG atomically."""
    return atomic_write(path, lambda tmp: fig.savefig(tmp, format="png", dpi=dpi, bbox_inches="tight"))
