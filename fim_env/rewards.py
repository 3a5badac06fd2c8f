"""Per-cell map features of a scene on the target-centric grid, and a linear feature reward.

Frame (the same as :mod:`fim_env.sample` and :mod:`fim_env.grid`): origin at the target's position at the
scene's current step, +x along its heading there. Feature maps are ``[F, H, W]`` float32 in the order of
:data:`FEATURE_NAMES`, cell ``(i, j)`` at ``[:, i, j]``; stacked over scenes they are the ``[B, F, H, W]``
input of ``fim_irl.fit_linear_maxent``.

Features (``d`` = distance from a cell centre to the nearest lane centerline segment):

- ``lane``: lane proximity ``exp(-d^2 / (2 sigma^2))`` in ``[0, 1]``.
- ``offroad``: 1 where the cell centre is off the road, else 0. On the road = within ``lane_half_width`` of a
  centerline or inside a drivable-area polygon of the map (where the map has them).
- ``heading``: ``cos`` of the angle between the driving direction of the nearest centerline segment and the
  target's current heading (+x), in ``[-1, 1]``: 1 on lanes driven the target's way, -1 on oncoming lanes.
- ``progress``: ``x / x_max``, the cell centre's longitudinal coordinate over the grid's forward reach
  (``x_max`` = the +x edge of the grid), in ``[-i0 / (H - i0), 1]`` roughly.
- ``occupancy``: 1 where another agent's footprint (box from its size and heading, its centre cell when the
  size is unknown) covers the cell at the current step, else 0. The target itself is left out.

Distances and polygon tests are vectorised in numpy over all cells and all segments/edges, in chunks, after
dropping map elements whose bounding box misses the grid.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from fim_env.errors import FiMDataError
from fim_env.geometry import to_local
from fim_env.grid import GridSpec, occupancy_maps
from fim_env.scenes.scene import Scene

__all__ = [
    "FEATURE_NAMES",
    "MAX_REWARD",
    "FeatureReward",
    "GridFrame",
    "lane_features",
    "resolve_target",
    "scene_grid_frame",
]

FEATURE_NAMES: tuple[str, ...] = ("lane", "offroad", "heading", "progress", "occupancy")
"""Channel order of :meth:`FeatureReward.features`."""

MAX_REWARD = float(np.finfo(np.float32).max)
"""Largest magnitude of a reward (map value or feature weight): rewards are float32, and a larger finite value
(``1e39``) would turn into ``inf`` there."""

_CHUNK = 1 << 21  # cells x segments per vectorised block (~16 MB of float64 per temporary)


class GridFrame(NamedTuple):
    """The target-centric frame of a grid in a scene.

    Attributes:
        origin: ``[2]`` float64, the target's current position in the scene frame.
        theta: The target's current heading in the scene frame (radians).
    """

    origin: np.ndarray
    theta: float

    def to_local(self, points: np.ndarray) -> np.ndarray:
        """Scene-frame points ``[..., 2]`` -> grid-frame metres ``[..., 2]``."""
        return to_local(points, self.origin, self.theta)

    def to_world(self, points: np.ndarray) -> np.ndarray:
        """Grid-frame metres ``[..., 2]`` -> scene-frame points ``[..., 2]``."""
        from fim_env.geometry import to_world

        return to_world(points, self.origin, self.theta)


def resolve_target(scene: Scene, target: int | str | np.integer | None) -> int:
    """Agent index of ``target``: an index, a track id (``str``) or ``None`` (the focal agent).

    The target must be observed at the scene's current step.

    Raises:
        FiMDataError: If the track id is unknown, the index out of range or the target not observed at the
            current step.
    """
    if target is None:
        index = scene.focal_index
    elif isinstance(target, str):
        index = scene.agent_index(target)
    elif isinstance(target, int | np.integer) and not isinstance(target, bool):
        index = int(target)
        if not 0 <= index < scene.num_agents:
            raise FiMDataError(scene._where, "target", f"an agent index in [0, {scene.num_agents})", str(index))
    else:
        raise FiMDataError(scene._where, "target", "an agent index, a track id (str) or None", repr(target))
    scene.require_target_present(index)
    return index


def scene_grid_frame(scene: Scene, target: int | str | None, grid: GridSpec | None = None) -> GridFrame:
    """The grid frame of ``target`` at the scene's current step (``grid`` is accepted for symmetry; unused).

    Raises:
        FiMDataError: As :func:`resolve_target`.
    """
    index = resolve_target(scene, target)
    cur = scene.current_index
    return GridFrame(
        origin=scene.positions[index, cur].astype(np.float64).copy(), theta=float(scene.headings[index, cur])
    )


def _grid_box(grid: GridSpec, margin: float) -> tuple[float, float, float, float]:
    x0, x1, y0, y1 = grid.extent
    return x0 - margin, x1 + margin, y0 - margin, y1 + margin


def _lane_segments(scene: Scene, frame: GridFrame, grid: GridSpec, margin: float) -> np.ndarray:
    """``[S, 2, 2]`` centerline segments in the grid frame whose bounding box comes within ``margin`` of the grid."""
    lanes = [lane.centerline for lane in scene.map.lanes]
    if not lanes:
        return np.zeros((0, 2, 2))
    segs = np.concatenate([np.stack([c[:-1], c[1:]], axis=1) for c in lanes], axis=0)  # [S, 2, 2] world
    segs = frame.to_local(segs)
    x0, x1, y0, y1 = _grid_box(grid, margin)
    lo, hi = segs.min(axis=1), segs.max(axis=1)
    keep = (hi[:, 0] >= x0) & (lo[:, 0] <= x1) & (hi[:, 1] >= y0) & (lo[:, 1] <= y1)
    keep &= np.linalg.norm(segs[:, 1] - segs[:, 0], axis=1) > 1e-9
    return segs[keep]


def _nearest_segment(points: np.ndarray, segs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distance ``[P]`` from each point to its nearest segment and that segment's index ``[P]`` (chunked)."""
    p_count, s_count = len(points), len(segs)
    dist2 = np.full(p_count, np.inf)
    index = np.zeros(p_count, np.int64)
    ax, ay = segs[:, 0, 0], segs[:, 0, 1]  # [S]
    bx, by = segs[:, 1, 0] - ax, segs[:, 1, 1] - ay
    inv = 1.0 / (bx * bx + by * by)
    px, py = points[:, 0:1], points[:, 1:2]  # [P, 1]
    step = max(1, _CHUNK // max(1, p_count))
    rows = np.arange(p_count)
    for s in range(0, s_count, step):
        sl = slice(s, s + step)
        dx, dy = px - ax[sl], py - ay[sl]  # [P, s]
        t = np.clip((dx * bx[sl] + dy * by[sl]) * inv[sl], 0.0, 1.0)
        ex, ey = dx - t * bx[sl], dy - t * by[sl]
        d2 = ex * ex + ey * ey
        k = np.argmin(d2, axis=1)
        best = d2[rows, k]
        better = best < dist2
        dist2[better] = best[better]
        index[better] = k[better] + s
    return np.sqrt(dist2), index


def _inside_polygons(points: np.ndarray, polygons: list[np.ndarray]) -> np.ndarray:
    """``[P]`` bool: points inside any polygon (even-odd rule, vectorised over points and edges)."""
    inside_any = np.zeros(len(points), bool)
    px, py = points[:, 0:1], points[:, 1:2]
    for poly in polygons:
        q = np.asarray(poly, np.float64)[:, :2]
        if len(q) < 3:
            continue
        x1, y1 = q[:, 0], q[:, 1]
        x2, y2 = np.roll(x1, -1), np.roll(y1, -1)
        straddle = (y1 > py) != (y2 > py)  # [P, E]
        with np.errstate(divide="ignore", invalid="ignore"):
            x_cross = (x2 - x1) * (py - y1) / (y2 - y1) + x1
        crossings = np.count_nonzero(straddle & (px < x_cross), axis=1)
        inside_any |= (crossings % 2) == 1
    return inside_any


def _drivable_polygons(scene: Scene, frame: GridFrame, grid: GridSpec) -> list[np.ndarray]:
    x0, x1, y0, y1 = _grid_box(grid, 0.0)
    out = []
    for poly in scene.map.drivable_areas:
        q = frame.to_local(np.asarray(poly, np.float64)[:, :2])
        lo, hi = q.min(axis=0), q.max(axis=0)
        if hi[0] >= x0 and lo[0] <= x1 and hi[1] >= y0 and lo[1] <= y1:
            out.append(q)
    return out


def lane_features(
    scene: Scene,
    target: int | str | None,
    grid: GridSpec,
    *,
    sigma: float = 1.0,
    lane_half_width: float = 2.0,
    require_lanes: bool = True,
) -> dict[str, np.ndarray]:
    """The map-based feature maps ``lane``, ``offroad``, ``heading`` (``[H, W]`` float32 each).

    Without lanes (and ``require_lanes=False``) ``lane`` and ``heading`` are 0 and ``offroad`` is the outside of
    the drivable areas, or 0 everywhere when the map has none either (unknown is not flagged).

    Raises:
        FiMDataError: If ``require_lanes`` and the scene has no lanes, or as :func:`resolve_target`.
    """
    if require_lanes:
        scene.require_lanes()
    frame = scene_grid_frame(scene, target)
    centres = grid.cell_centres().reshape(-1, 2)  # [C, 2]
    shape = grid.shape
    # Lanes up to one lane width plus a generous margin beyond the grid still shape the edge cells.
    segs = _lane_segments(scene, frame, grid, margin=max(20.0, 6.0 * sigma))
    polygons = _drivable_polygons(scene, frame, grid)
    on_road = _inside_polygons(centres, polygons) if polygons else np.zeros(len(centres), bool)
    if len(segs):
        dist, k = _nearest_segment(centres, segs)
        direction = segs[k, 1] - segs[k, 0]
        heading = direction[:, 0] / np.linalg.norm(direction, axis=1)
        lane = np.exp(-(dist**2) / (2.0 * sigma**2))
        on_road |= dist <= lane_half_width + 1e-6
        offroad = ~on_road
    else:
        heading = np.zeros(len(centres))
        lane = np.zeros(len(centres))
        offroad = ~on_road if (polygons or scene.map.drivable_areas) else np.zeros(len(centres), bool)
    return {
        "lane": lane.reshape(shape).astype(np.float32),
        "offroad": offroad.reshape(shape).astype(np.float32),
        "heading": heading.reshape(shape).astype(np.float32),
    }


def progress_feature(grid: GridSpec) -> np.ndarray:
    """``[H, W]`` float32 ``x / x_max`` of the cell centres (``x_max`` = the grid's +x edge)."""
    x = grid.cell_centres()[..., 0]
    return (x / grid.extent[1]).astype(np.float32)


def occupancy_feature(scene: Scene, target: int | str | None, grid: GridSpec) -> np.ndarray:
    """``[H, W]`` float32: cells covered by other agents' footprints at the current step."""
    index = resolve_target(scene, target)
    frame = scene_grid_frame(scene, index)
    cur = scene.current_index
    others = np.flatnonzero(scene.valid[:, cur])
    others = others[others != index]
    if others.size == 0:
        return np.zeros(grid.shape, np.float32)
    pos = frame.to_local(scene.positions[others, cur])[:, None]  # [N, 1, 2]
    head = (scene.headings[others, cur] - frame.theta)[:, None]
    occ = occupancy_maps(grid, pos, np.ones((len(others), 1), bool), headings=head, sizes=scene.sizes[others])
    return occ[0].astype(np.float32)


@dataclass(frozen=True)
class FeatureReward:
    """A linear reward over the features of :data:`FEATURE_NAMES`: ``R = sum_f w_f * feature_f``.

    Usable wherever ``FiM-Grid-v0`` takes a reward (it has ``reward_map(scene, target)`` and is callable).

    Attributes:
        lane: Weight of lane proximity.
        offroad: Weight of the off-road indicator (negative: a penalty).
        heading: Weight of heading alignment with the nearest lane.
        progress: Weight of longitudinal progress ``x / x_max``.
        occupancy: Weight of occupancy by other agents at the current step (negative: a penalty).
        sigma: Lane-proximity length scale [m].
        lane_half_width: Distance [m] from a centerline within which a cell counts as on the road.
        grid: The grid :meth:`reward_map` uses when none is given.
    """

    lane: float = 1.0
    offroad: float = -2.0
    heading: float = 0.5
    progress: float = 1.0
    occupancy: float = -1.0
    sigma: float = 1.0
    lane_half_width: float = 2.0
    grid: GridSpec = GridSpec()

    def __post_init__(self) -> None:
        for name in (*FEATURE_NAMES, "sigma", "lane_half_width"):
            if not np.isfinite(getattr(self, name)):
                raise ValueError(f"FeatureReward.{name} must be finite, got {getattr(self, name)!r}")
        for name in FEATURE_NAMES:
            if abs(getattr(self, name)) > MAX_REWARD:
                raise ValueError(
                    f"FeatureReward.{name} must fit float32 (|w| <= {MAX_REWARD:.3g}), got {getattr(self, name)!r}"
                )
        if not self.sigma > 0 or not self.lane_half_width > 0:
            raise ValueError("FeatureReward.sigma and lane_half_width must be > 0")

    @property
    def weights(self) -> np.ndarray:
        """``[F]`` float32 weights in the order of :data:`FEATURE_NAMES`."""
        return np.asarray([getattr(self, name) for name in FEATURE_NAMES], np.float32)

    def needs_lanes(self) -> bool:
        """Whether a lane-based feature has a nonzero weight (``lane`` or ``heading``)."""
        return self.lane != 0.0 or self.heading != 0.0

    def features(
        self, scene: Scene, target: int | str | None, grid: GridSpec | None = None, *, require_lanes: bool = True
    ) -> np.ndarray:
        """All feature maps of ``target``'s grid.

        Args:
            scene: The scene.
            target: Agent index, track id or ``None`` (focal).
            grid: The grid (default :attr:`grid`).
            require_lanes: Raise for a scene without lanes (else lane-based channels are 0).

        Returns:
            ``[F, H, W]`` float32, channels in the order of :data:`FEATURE_NAMES`.

        Raises:
            FiMDataError: If lanes are required and missing, or the target is unknown / not observed.
        """
        g = self.grid if grid is None else grid
        maps = lane_features(
            scene, target, g, sigma=self.sigma, lane_half_width=self.lane_half_width, require_lanes=require_lanes
        )
        maps["progress"] = progress_feature(g)
        maps["occupancy"] = occupancy_feature(scene, target, g)
        return np.stack([maps[name] for name in FEATURE_NAMES], axis=0)

    def check_map(self, scene: Scene) -> None:
        """Raise unless the scene's map supports the features this reward weighs.

        Raises:
            FiMDataError: ``map.lanes`` when ``lane``/``heading`` weigh in and there are no lanes; ``map`` when
                ``offroad`` weighs in and there are neither lanes nor drivable areas.
        """
        if self.needs_lanes():
            scene.require_lanes()
        if self.offroad != 0.0 and not scene.map.lanes and not scene.map.drivable_areas:
            raise FiMDataError(scene._where, "map", "lanes or drivable areas for the off-road feature", "none")

    def reward_from_features(self, features: np.ndarray) -> np.ndarray:
        """``[H, W]`` float32 ``sum_f w_f features[f]`` from ``[F, H, W]`` features."""
        return np.tensordot(self.weights, np.asarray(features, np.float32), axes=1).astype(np.float32)

    def reward_map(self, scene: Scene, target: int | str | None, grid: GridSpec | None = None) -> np.ndarray:
        """``[H, W]`` float32 reward of ``target``'s grid.

        Raises:
            FiMDataError: See :meth:`check_map`, or an unknown / unobserved target.
        """
        self.check_map(scene)
        return self.reward_from_features(self.features(scene, target, grid, require_lanes=False))

    def __call__(self, scene: Scene, target: int | str | None) -> np.ndarray:
        """Same as :meth:`reward_map` on :attr:`grid`."""
        return self.reward_map(scene, target)
