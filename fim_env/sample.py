"""Target-centric samples: one scene seen from one target agent, as fixed-size padded arrays.

The frame is the target's pose at the current step: origin at its position, +x along its heading. Every
array has a fixed size set by :class:`SampleConfig` (padding plus masks), so samples stack into shards and
batches without ragged storage. Agent 0 is always the target.
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass, fields

import numpy as np

from fim_env.errors import FiMDataError
from fim_env.geometry import resample_polyline, to_local, wrap_angle
from fim_env.grid import GridSpec, demo_path, occupancy_maps
from fim_env.scenes.checks import MAX_AGENT_STEPS, MAX_MAP_POINTS, MAX_STEPS
from fim_env.scenes.scene import Scene, SceneMap

AGENT_FEATURES = ("x", "y", "cos_heading", "sin_heading", "vx", "vy")
LANE_FEATURES = ("x", "y", "dir_x", "dir_y")
LANE_TYPES = ("VEHICLE", "BIKE", "BUS", "OTHER")


@dataclass(frozen=True)
class SampleConfig:
    """Sizes and ranges of a target-centric sample.

    Attributes:
        history_steps: ``Th``, observed steps including the current one.
        future_steps: ``Tf``, predicted steps.
        long_future_steps: ``Tl >= Tf``, the longer future kept for long-horizon intention supervision
            (GRT-M/L use 1.5x / 2x the prediction horizon); steps past the scene's end are masked.
        demo_future_steps: Future steps the grid demonstration is rasterised from (``Tf`` for GRT-S,
            ``1.5 Tf`` for GRT-M, ``2 Tf`` for GRT-L); must be ``<= long_future_steps``.
        max_agents: ``Na``, agents kept (the target plus the nearest others at the current step).
        agent_radius: Metres; agents farther than this at the current step are dropped.
        max_lanes: ``Nm``, lane pieces kept (nearest first).
        lane_points: ``Ns``, points each lane piece is resampled to.
        lane_piece_length: Metres; lanes are split into pieces no longer than this.
        lane_radius: Metres; lane pieces whose nearest point is farther are dropped.
        grid: The planning grid (demonstration path and occupancy); ``None`` skips both.
        plan_horizon: ``H_plan``, moves of the demonstration path.
        ogm_steps: ``T_ogm``, future steps of the occupancy targets.
        ogm_stride: Scene steps between occupancy frames.
        require_lanes: Raise :class:`FiMDataError` for a scene without lanes.
    """

    history_steps: int = 20
    future_steps: int = 30
    long_future_steps: int = 60
    demo_future_steps: int = 30
    max_agents: int = 32
    agent_radius: float = 80.0
    max_lanes: int = 96
    lane_points: int = 10
    lane_piece_length: float = 20.0
    lane_radius: float = 80.0
    grid: GridSpec | None = GridSpec(height=32, width=32, resolution=2.0)
    plan_horizon: int = 30
    ogm_steps: int = 6
    ogm_stride: int = 5
    require_lanes: bool = True

    def __post_init__(self) -> None:
        if self.history_steps < 1 or self.future_steps < 1:
            raise ValueError("history_steps and future_steps must be >= 1")
        if self.long_future_steps < self.future_steps:
            raise ValueError("long_future_steps must be >= future_steps")
        if not 1 <= self.demo_future_steps <= self.long_future_steps:
            raise ValueError("demo_future_steps must lie in [1, long_future_steps]")
        if self.max_agents < 1 or self.max_lanes < 1 or self.lane_points < 2:
            raise ValueError("max_agents, max_lanes must be >= 1 and lane_points >= 2")
        # a sample's arrays are sized by these numbers: bound them before anything is allocated
        steps = max(self.history_steps, self.long_future_steps, self.plan_horizon + 1)
        if steps > MAX_STEPS or self.max_agents * steps > MAX_AGENT_STEPS:
            raise ValueError(
                f"max_agents={self.max_agents} x {steps} steps exceeds the limit of {MAX_AGENT_STEPS} agent steps "
                f"(and {MAX_STEPS} steps) of a sample"
            )
        if self.max_lanes * self.lane_points > MAX_MAP_POINTS:
            raise ValueError(
                f"max_lanes={self.max_lanes} x lane_points={self.lane_points} exceeds the limit of {MAX_MAP_POINTS} "
                "lane points of a sample"
            )


@dataclass
class TargetSample:
    """One target's view of a scene. Shapes use the sizes of :class:`SampleConfig`.

    Attributes:
        scenario_id: Scene id.
        track_id: The target's track id.
        source: The scene's source.
        origin: ``[2]`` float64, the target's current position in the scene frame.
        theta: ``[]`` float64, the target's current heading in the scene frame.
        agent_features: ``[Na, Th, 6]`` float32 (x, y, cos h, sin h, vx, vy) in the target frame.
        agent_mask: ``[Na, Th]`` bool, observed steps.
        agent_types: ``[Na]`` int8 AgentType (0 on padding).
        agent_count: ``[]`` int64, real agents (the rest is padding).
        lane_features: ``[Nm, Ns, 4]`` float32 (x, y, unit direction) in the target frame.
        lane_types: ``[Nm]`` int8 index into :data:`LANE_TYPES`.
        lane_intersection: ``[Nm]`` bool.
        lane_count: ``[]`` int64, real lane pieces.
        future: ``[Tf, 2]`` float32 target future in the target frame.
        future_mask: ``[Tf]`` bool.
        long_future: ``[Tl, 2]`` float32.
        long_future_mask: ``[Tl]`` bool.
        demo_path: ``[H_plan + 1, 2]`` int16 grid cells (empty ``[0, 2]`` without a grid).
        demo_length: ``[]`` int64 real moves of the demonstration.
        occupancy: ``[T_ogm, H, W]`` bool future occupancy of all kept agents (empty without a grid).
    """

    scenario_id: np.ndarray
    track_id: np.ndarray
    source: np.ndarray
    origin: np.ndarray
    theta: np.ndarray
    agent_features: np.ndarray
    agent_mask: np.ndarray
    agent_types: np.ndarray
    agent_count: np.ndarray
    lane_features: np.ndarray
    lane_types: np.ndarray
    lane_intersection: np.ndarray
    lane_count: np.ndarray
    future: np.ndarray
    future_mask: np.ndarray
    long_future: np.ndarray
    long_future_mask: np.ndarray
    demo_path: np.ndarray
    demo_length: np.ndarray
    occupancy: np.ndarray

    @classmethod
    def field_names(cls) -> tuple[str, ...]:
        """Names of all array fields, in storage order."""
        return tuple(f.name for f in fields(cls))


def build_sample(scene: Scene, target: int, config: SampleConfig) -> TargetSample:
    """Build the sample of agent ``target`` at the scene's current step.

    Args:
        scene: The scene.
        target: Agent index of the target.
        config: Sizes and ranges.

    Returns:
        The padded, target-centric sample.

    Raises:
        FiMDataError: If the target is not observed at the current step, the scene has no lanes (when
            ``config.require_lanes``), or the target has no observed future step.
    """
    scene.require_target_present(target)
    if config.require_lanes:
        scene.require_lanes()
    cur = scene.current_index
    origin = scene.positions[target, cur].copy()
    theta = float(scene.headings[target, cur])

    agents = _select_agents(scene, target, origin, config)
    h0 = max(0, cur - config.history_steps + 1)
    hist = slice(h0, cur + 1)
    pad_t = config.history_steps - (cur + 1 - h0)  # missing steps before the scene's start

    na, th = config.max_agents, config.history_steps
    features = np.zeros((na, th, len(AGENT_FEATURES)), np.float32)
    mask = np.zeros((na, th), bool)
    types = np.zeros(na, np.int8)
    k = len(agents)
    valid = scene.valid[agents, hist]  # [k, Th']
    pos = to_local(scene.positions[agents, hist], origin, theta)  # [k, Th', 2]
    head = wrap_angle(scene.headings[agents, hist] - theta)
    vel = to_local(scene.velocities[agents, hist], np.zeros(2), theta)
    feat = np.concatenate([pos, np.cos(head)[..., None], np.sin(head)[..., None], vel], axis=-1)
    features[:k, pad_t:] = np.where(valid[..., None], feat, 0.0)
    mask[:k, pad_t:] = valid
    types[:k] = scene.agent_types[agents]

    lane_feat, lane_types, lane_inter, lane_count = _lane_pieces(scene, origin, theta, config)

    fut_len = config.long_future_steps
    fut_pos = np.zeros((fut_len, 2))
    fut_mask = np.zeros(fut_len, bool)
    avail = min(fut_len, scene.future_steps)
    steps = slice(cur + 1, cur + 1 + avail)
    fut_mask[:avail] = scene.valid[target, steps]
    fut_pos[:avail] = to_local(scene.positions[target, steps], origin, theta)
    fut_pos[~fut_mask] = 0.0
    if not fut_mask[: config.future_steps].any():
        raise FiMDataError(
            scene._where, "valid", f"target track {scene.track_ids[target]} observed after the current step"
        )

    demo, demo_len, occ = _grid_targets(scene, agents, origin, theta, fut_pos, fut_mask, config)
    tf = config.future_steps
    return TargetSample(
        scenario_id=np.asarray(scene.scenario_id),
        track_id=np.asarray(str(scene.track_ids[target])),
        source=np.asarray(scene.source),
        origin=origin.astype(np.float64),
        theta=np.asarray(theta, np.float64),
        agent_features=features,
        agent_mask=mask,
        agent_types=types,
        agent_count=np.asarray(k, np.int64),
        lane_features=lane_feat,
        lane_types=lane_types,
        lane_intersection=lane_inter,
        lane_count=np.asarray(lane_count, np.int64),
        future=fut_pos[:tf].astype(np.float32),
        future_mask=fut_mask[:tf].copy(),
        long_future=fut_pos.astype(np.float32),
        long_future_mask=fut_mask,
        demo_path=demo,
        demo_length=np.asarray(demo_len, np.int64),
        occupancy=occ,
    )


def _select_agents(scene: Scene, target: int, origin: np.ndarray, config: SampleConfig) -> np.ndarray:
    """Agent indices: the target first, then others present at the current step, nearest first."""
    cur = scene.current_index
    dist = np.linalg.norm(scene.positions[:, cur] - origin, axis=1)
    ok = scene.valid[:, cur] & (dist <= config.agent_radius)
    ok[target] = False
    others = np.flatnonzero(ok)
    others = others[np.argsort(dist[others], kind="stable")][: config.max_agents - 1]
    return np.concatenate([[target], others]).astype(np.int64)


def _lane_pieces(
    scene: Scene, origin: np.ndarray, theta: float, config: SampleConfig
) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """Lane pieces near the target, resampled and sorted by distance."""
    nm, ns = config.max_lanes, config.lane_points
    out = np.zeros((nm, ns, len(LANE_FEATURES)), np.float32)
    types = np.zeros(nm, np.int8)
    inter = np.zeros(nm, bool)
    points, piece_types, piece_inter = _scene_lane_pieces(scene.map, config.lane_piece_length, ns)
    if len(points) == 0:
        return out, types, inter, 0
    local = to_local(points, origin, theta)  # [P, Ns, 2]
    dmin = np.linalg.norm(local, axis=-1).min(axis=1)  # [P]
    near = np.flatnonzero(dmin <= config.lane_radius)
    near = near[np.argsort(dmin[near], kind="stable")][:nm]
    k = len(near)
    pts = local[near]  # [k, Ns, 2]
    direction = np.gradient(pts, axis=1)
    direction /= np.maximum(np.linalg.norm(direction, axis=-1, keepdims=True), 1e-9)
    out[:k] = np.concatenate([pts, direction], axis=-1)
    types[:k] = piece_types[near]
    inter[:k] = piece_inter[near]
    return out, types, inter, k


_PIECE_CACHE: dict[tuple[int, float, int], tuple[weakref.ref, tuple[np.ndarray, np.ndarray, np.ndarray]]] = {}


def _scene_lane_pieces(
    scene_map: SceneMap, piece_length: float, num_points: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``[P, Ns, 2]`` lane pieces in the scene frame with their type ids ``[P]`` and intersection flags ``[P]``.

    Cached per map object, because every window and target of a scene shares one map.
    """
    key = (id(scene_map), float(piece_length), int(num_points))
    hit = _PIECE_CACHE.get(key)
    if hit is not None and hit[0]() is scene_map:
        return hit[1]
    points, types, inter = [], [], []
    for lane in scene_map.lanes:
        type_id = LANE_TYPES.index(lane.lane_type) if lane.lane_type in LANE_TYPES else len(LANE_TYPES) - 1
        for piece in _split_polyline(lane.centerline, piece_length):
            points.append(resample_polyline(piece, num_points))
            types.append(type_id)
            inter.append(lane.is_intersection)
    result = (
        np.asarray(points, np.float64).reshape(-1, num_points, 2),
        np.asarray(types, np.int8),
        np.asarray(inter, bool),
    )
    if len(_PIECE_CACHE) >= 16:
        _PIECE_CACHE.clear()
    _PIECE_CACHE[key] = (weakref.ref(scene_map), result)
    return result


def _split_polyline(points: np.ndarray, max_length: float) -> list[np.ndarray]:
    """Cut a polyline into consecutive pieces of at most ``max_length`` metres of arc length."""
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    total = float(seg.sum())
    if total <= max_length:
        return [points]
    n = int(np.ceil(total / max_length))
    s = np.concatenate([[0.0], np.cumsum(seg)])
    bounds = np.linspace(0.0, total, n + 1)
    pieces = []
    for a, b in zip(bounds[:-1], bounds[1:], strict=True):
        inner = (s > a) & (s < b)
        ends = np.stack([np.interp([a, b], s, points[:, 0]), np.interp([a, b], s, points[:, 1])], axis=1)
        pieces.append(np.concatenate([ends[:1], points[inner], ends[1:]], axis=0))
    return pieces


def _grid_targets(
    scene: Scene,
    agents: np.ndarray,
    origin: np.ndarray,
    theta: float,
    fut_pos: np.ndarray,
    fut_mask: np.ndarray,
    config: SampleConfig,
) -> tuple[np.ndarray, int, np.ndarray]:
    """Demonstration cell path and future occupancy maps."""
    grid = config.grid
    if grid is None:
        return np.zeros((0, 2), np.int16), 0, np.zeros((0, 0, 0), bool)
    n_demo = config.demo_future_steps
    observed = fut_mask[:n_demo]
    last = int(np.flatnonzero(observed)[-1]) + 1 if observed.any() else 0
    # A gap inside the future is bridged by the straight segment between observed points.
    path_pts = fut_pos[:last][observed[:last]]
    demo, demo_len = demo_path(grid, path_pts, horizon=config.plan_horizon)

    cur = scene.current_index
    frames = cur + config.ogm_stride * np.arange(1, config.ogm_steps + 1)
    in_scene = frames < scene.num_steps
    frames_c = np.minimum(frames, scene.num_steps - 1)
    pos = to_local(scene.positions[agents][:, frames_c], origin, theta)  # [k, T_ogm, 2]
    head = scene.headings[agents][:, frames_c] - theta
    valid = scene.valid[agents][:, frames_c] & in_scene[None]
    occ = occupancy_maps(grid, pos, valid, headings=head, sizes=scene.sizes[agents])
    return demo.astype(np.int16), demo_len, occ
