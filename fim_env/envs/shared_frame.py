"""The shared scene grid of the multi-agent env: agent selection, the shared frame, resampling between grids.

Frames are :class:`fim_env.rewards.GridFrame` (origin and heading in the scene frame). A grid in a frame puts
the cell ``grid.agent_cell`` on the frame's origin (its centre), +x (``i``) along the heading, +y (``j``) to
the left (:mod:`fim_env.grid`).

Resampling a map ``[..., h, w]`` from a source grid/frame onto a destination grid/frame: every destination cell
centre is mapped to the source frame and read there at fractional cell coordinates ``u = x / d + i0``,
``v = y / d + j0`` (cell ``(i, j)``'s centre is ``u = i, v = j``):

- ``"nearest"``: the source cell containing the point;
- ``"bilinear"``: bilinear interpolation between the four surrounding source cell centres (constant beyond
  the outermost centres, up to the grid's edge).

A point outside the source grid's extent (``u < -0.5`` or ``u >= h - 0.5``, likewise ``v``) gets the ``fill``
value. Coordinates within ``1e-6`` of an integer are snapped to it, so a destination grid that coincides with
the source cell-for-cell (same heading, origins an integer number of cells apart, same resolution) copies the
source values exactly.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace
from typing import Any

import numpy as np

from fim_env.grid import GridSpec, occupancy_maps
from fim_env.rewards import FeatureReward, GridFrame, resolve_target, scene_grid_frame
from fim_env.scenes.scene import Scene

__all__ = [
    "AGENT_SELECTIONS",
    "INTERPOLATIONS",
    "frame_features",
    "frame_occupancy",
    "resample_map",
    "resolve_shared_frame",
    "select_agents",
]

AGENT_SELECTIONS = ("targets", "all_valid")
"""Named agent selections: the scene's ``target_indices`` or every agent, observed at the current step."""

INTERPOLATIONS = ("bilinear", "nearest")

_SNAP = 1e-6
_FRAME_TRACK = "__fim_shared_frame__"


def select_agents(
    scene: Scene,
    agents: str | Sequence[int | str],
    *,
    max_agents: int,
    pick: str = "nearest",
    rng: np.random.Generator | None = None,
) -> np.ndarray:
    """Agent indices of ``scene`` that move in the env, the focal agent (if chosen) first.

    Args:
        scene: The scene.
        agents: ``"targets"`` (``scene.target_indices``), ``"all_valid"`` (every agent) -- both keep the ones
            observed at the current step, ordered focal first then by distance to the focal agent -- or an
            explicit list of track ids (``str``) / agent indices, kept in the given order.
        max_agents: At most this many (a named selection is cut, an explicit list longer than this is an error).
        pick: For a named selection with more candidates than ``max_agents``: ``"nearest"`` keeps the first ones
            in the order above, ``"random"`` keeps the first (the focal agent) and draws the rest with ``rng``.
        rng: Generator for ``pick="random"``.

    Returns:
        ``[n]`` int64 agent indices, ``1 <= n <= max_agents``.

    Raises:
        FiMDataError: An unknown track id / index, or one not observed at the current step.
        ValueError: A bad ``agents`` / ``pick`` value, duplicates, too many agents, or no agent at all.
    """
    if isinstance(agents, str):
        if agents not in AGENT_SELECTIONS:
            raise ValueError(f"agents must be one of {AGENT_SELECTIONS} or a list of track ids, got {agents!r}")
        if pick not in ("nearest", "random"):
            raise ValueError(f"pick must be 'nearest' or 'random', got {pick!r}")
        cur = scene.current_index
        pool = np.asarray(scene.target_indices if agents == "targets" else np.arange(scene.num_agents), np.int64)
        pool = pool[scene.valid[pool, cur]]
        if pool.size == 0:
            raise ValueError(f"scene {scene.scenario_id} has no agent of selection {agents!r} at its current step")
        anchor = scene.focal_index if scene.focal_index in pool else int(pool[0])
        dist = np.linalg.norm(scene.positions[pool, cur] - scene.positions[anchor, cur], axis=1)
        dist[pool == anchor] = -1.0
        order = pool[np.argsort(dist, kind="stable")]
        if len(order) <= max_agents:
            return order
        if pick == "nearest":
            return order[:max_agents]
        gen = np.random.default_rng() if rng is None else rng
        rest = np.sort(gen.choice(len(order) - 1, size=max_agents - 1, replace=False)) + 1
        return np.concatenate([order[:1], order[rest]])
    if isinstance(agents, np.ndarray):
        agents = agents.tolist()
    if not isinstance(agents, Sequence) or len(agents) == 0:
        raise ValueError(f"agents must be 'targets', 'all_valid' or a non-empty list of track ids, got {agents!r}")
    indices = [resolve_target(scene, a) for a in agents]
    if len(set(indices)) != len(indices):
        raise ValueError(f"agents lists an agent twice: {list(agents)}")
    if len(indices) > max_agents:
        raise ValueError(f"{len(indices)} agents requested but max_agents is {max_agents}")
    return np.asarray(indices, np.int64)


def resolve_shared_frame(frame: Any, scene: Scene, indices: np.ndarray) -> GridFrame:
    """The shared frame.

    Args:
        frame: ``"centroid"`` (origin at the mean current position of the chosen agents, +x along the first
            chosen agent's heading), ``"focal"`` (the first chosen agent's own target-centric frame), a
            :class:`GridFrame`, or ``(x, y, theta)`` in the scene frame.
        scene: The scene.
        indices: The chosen agents (the first is the focal agent when it is chosen).

    Raises:
        ValueError: For anything else.
    """
    if isinstance(frame, GridFrame):
        return GridFrame(np.asarray(frame.origin, np.float64).reshape(2), float(frame.theta))
    if isinstance(frame, str):
        first = scene_grid_frame(scene, int(indices[0]))
        if frame == "focal":
            return first
        if frame == "centroid":
            origin = scene.positions[indices, scene.current_index].astype(np.float64).mean(axis=0)
            return GridFrame(origin, first.theta)
    elif isinstance(frame, Sequence | np.ndarray) and len(frame) == 3:
        vals = np.asarray(frame, np.float64)
        if np.isfinite(vals).all():
            return GridFrame(vals[:2].copy(), float(vals[2]))
    raise ValueError(f"frame must be 'centroid', 'focal', a GridFrame or (x, y, theta), got {frame!r}")


def resample_map(
    values: np.ndarray,
    *,
    src_grid: GridSpec,
    src_frame: GridFrame,
    dst_grid: GridSpec,
    dst_frame: GridFrame,
    method: str = "bilinear",
    fill: float | np.ndarray = 0.0,
) -> np.ndarray:
    """Resample ``values [..., h, w]`` on ``src_grid`` in ``src_frame`` onto ``dst_grid`` in ``dst_frame``.

    Args:
        values: Maps on the source grid (leading dimensions are batch).
        src_grid: Source grid (shape ``(h, w)``).
        src_frame: Source frame.
        dst_grid: Destination grid (shape ``(H, W)``).
        dst_frame: Destination frame.
        method: ``"bilinear"`` or ``"nearest"`` (module docstring).
        fill: Value of destination cells outside the source grid: a scalar, or ``[...]`` per leading index.

    Returns:
        ``[..., H, W]`` float64.

    Raises:
        ValueError: On a wrong shape or method.
    """
    v = np.asarray(values, np.float64)
    if v.shape[-2:] != src_grid.shape:
        raise ValueError(f"values must end in the source grid's shape {list(src_grid.shape)}, got {list(v.shape)}")
    if method not in INTERPOLATIONS:
        raise ValueError(f"interpolation must be one of {INTERPOLATIONS}, got {method!r}")
    pts = src_frame.to_local(dst_frame.to_world(dst_grid.cell_centres()))  # [H, W, 2] source-frame metres
    i0, j0 = src_grid.agent_cell
    u = pts[..., 0] / src_grid.resolution + i0
    w = pts[..., 1] / src_grid.resolution + j0
    u = np.where(np.abs(u - np.rint(u)) < _SNAP, np.rint(u), u)
    w = np.where(np.abs(w - np.rint(w)) < _SNAP, np.rint(w), w)
    h, wd = src_grid.shape
    inside = (u >= -0.5) & (u < h - 0.5) & (w >= -0.5) & (w < wd - 0.5)
    if method == "nearest":
        ii = np.clip(np.floor(u + 0.5).astype(np.int64), 0, h - 1)
        jj = np.clip(np.floor(w + 0.5).astype(np.int64), 0, wd - 1)
        out = v[..., ii, jj]
    else:
        uc, wc = np.clip(u, 0.0, h - 1.0), np.clip(w, 0.0, wd - 1.0)
        a, b = np.floor(uc).astype(np.int64), np.floor(wc).astype(np.int64)
        fa, fb = uc - a, wc - b
        a1, b1 = np.minimum(a + 1, h - 1), np.minimum(b + 1, wd - 1)
        out = (
            v[..., a, b] * (1 - fa) * (1 - fb)
            + v[..., a1, b] * fa * (1 - fb)
            + v[..., a, b1] * (1 - fa) * fb
            + v[..., a1, b1] * fa * fb
        )
    fill_arr = np.asarray(fill, np.float64)
    fill_arr = fill_arr.reshape(fill_arr.shape + (1, 1)) if fill_arr.ndim else fill_arr
    return np.where(inside, out, fill_arr)


def frame_features(scene: Scene, frame: GridFrame, grid: GridSpec, features: FeatureReward) -> np.ndarray:
    """``[F, H, W]`` float32 :meth:`FeatureReward.features` of ``grid`` in an arbitrary ``frame``.

    The scene gets a virtual agent at the frame's origin with the frame's heading, observed at the current step
    only, and the features are those of its target-centric grid (its own occupancy is left out by definition;
    every real agent counts). Lane-less scenes give zero lane channels.
    """
    n, cur = scene.num_agents, scene.current_index
    pos = np.concatenate([scene.positions, np.zeros((1, scene.num_steps, 2))], axis=0)
    pos[n, cur] = frame.origin
    head = np.concatenate([scene.headings, np.zeros((1, scene.num_steps))], axis=0)
    head[n, cur] = frame.theta
    valid = np.concatenate([scene.valid, np.zeros((1, scene.num_steps), bool)], axis=0)
    valid[n, cur] = True
    virtual = replace(
        scene,
        track_ids=np.concatenate([scene.track_ids.astype(str), np.asarray([_FRAME_TRACK])]),
        agent_types=np.concatenate([scene.agent_types, scene.agent_types[:1]]),
        positions=pos,
        headings=head,
        velocities=np.concatenate([scene.velocities, np.zeros((1, scene.num_steps, 2))], axis=0),
        valid=valid,
        sizes=np.concatenate([scene.sizes, np.full((1, 2), np.nan)], axis=0),
    )
    return features.features(virtual, n, grid, require_lanes=False)


def frame_occupancy(scene: Scene, frame: GridFrame, grid: GridSpec, agents: np.ndarray) -> np.ndarray:
    """``[H, W]`` bool footprints of ``agents`` (indices) at the scene's current step on ``grid`` in ``frame``."""
    cur = scene.current_index
    agents = np.asarray(agents, np.int64)
    agents = agents[scene.valid[agents, cur]] if agents.size else agents
    if agents.size == 0:
        return np.zeros(grid.shape, bool)
    pos = frame.to_local(scene.positions[agents, cur])[:, None]
    head = (scene.headings[agents, cur] - frame.theta)[:, None]
    occ = occupancy_maps(grid, pos, np.ones((len(agents), 1), bool), headings=head, sizes=scene.sizes[agents])
    return occ[0]
