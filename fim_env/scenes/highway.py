"""Scenes from highway-env: run seeded episodes, record every vehicle at 10 Hz, cut windows into :class:`Scene`.

How an episode runs (see :class:`~fim_env.scenes.highway_config.HighwayConfig` for the knobs):

1. ``reset`` with a seed derived from ``(seed, episode)`` and per-episode traffic drawn from ``env_ranges``.
2. The controlled vehicle is replaced by an ``IDMVehicle`` (``IDMVehicle.create_from``), so it drives itself;
   every ``IDMVehicle`` (the ego too) gets a driver kind and its own IDM/MOBIL parameters, and so does every
   vehicle spawned later (intersection-v0), at the first record step it appears.
3. ``policy_frequency = record_hz``: one ``env.step(None)`` of the unwrapped env is one record step
   (``sim_substeps`` simulation steps). Its observation, reward and info are switched off on the instance;
   this is as fast as stepping ``road.act(); road.step(dt)`` by hand and keeps each env's own step logic
   (intersection-v0 spawns and clears vehicles there).
4. At each record step every vehicle is recorded: position, heading (the body heading), velocity
   ``speed * (cos, sin)(heading + beta)`` with highway-env's slip angle ``beta = atan(tan(steering) / 2)``
   (the direction it actually moves; ``vehicle.velocity`` leaves beta out, and beta reaches 0.3-0.7 rad in
   sharp turns), size, highway-env lane. Vehicles that crash or leave the road (no longer on
   their lane, 1 m margin) are removed from the simulation and are invalid from that step on. Windows in which
   a crash happens are dropped (``drop_crash_windows``).
5. Static obstacles (``road.objects``, e.g. the end of merge-v0's ramp) are recorded as ``AgentType.STATIC``.

Coordinates are highway-env's own metres. Its headings satisfy ``velocity = speed * (cos h, sin h)`` in the
same ``(x, y)``, so the stored frame is consistent with :class:`Scene` (headings counter-clockwise from +x in a
y-up plot); highway-env's renderer draws +y downwards, so pictures here are its screen images mirrored (set
``mirror_y`` for right-hand traffic in the stored frame).
"""

from __future__ import annotations

import os
import warnings
from collections import deque
from collections.abc import Iterator, Sequence
from typing import Any

import numpy as np

from fim_env.errors import FiMDataError
from fim_env.geometry import wrap_angle
from fim_env.scenes.agent_types import AgentType
from fim_env.scenes.highway_config import HighwayConfig, Range
from fim_env.scenes.highway_drivers import (
    DriverAssigner,
    make_ego_autonomous,
    restore_idm_class_attributes,
    snapshot_idm_class_attributes,
)
from fim_env.scenes.highway_map import LaneNetwork, crop_lanes, extract_lane_network
from fim_env.scenes.scene import Scene, SceneMap

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
os.environ.setdefault("SDL_AUDIODRIVER", "dummy")
os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")

__all__ = ["HighwayConfig", "generate_many", "generate_scene_list", "generate_scenes", "iter_many", "make_env"]


# ---------------------------------------------------------------------- environment
def _check_env_id(env_id: str) -> None:
    import gymnasium as gym
    import highway_env  # noqa: F401  (registers the ids)

    name = env_id.split(":")[-1]
    spec = gym.registry.get(name)
    if spec is None or not str(spec.entry_point).startswith("highway_env"):
        known = sorted(k for k, s in gym.registry.items() if str(s.entry_point).startswith("highway_env"))
        raise ValueError(f"HighwayConfig.env_id {env_id!r} is not a highway-env environment; known ids: {known}")


def make_env(config: HighwayConfig) -> Any:
    """A headless highway-env env for ``config`` (``render_mode=None``, no pygame window).

    Raises:
        ValueError: If ``config.env_id`` is not a highway-env id.
    """
    import gymnasium as gym

    _check_env_id(config.env_id)
    saved = snapshot_idm_class_attributes()  # gym.make resets the env once
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # "merge-v0 is out of date" and similar
            return gym.make(config.env_id, render_mode=None, config=config.resolved_env_config())
    finally:
        restore_idm_class_attributes(saved)


def _silence(env: Any) -> None:
    """Skip observation, reward and info in ``env.step`` (the generator records the road itself)."""
    env.observation_type.observe = lambda: None
    env._reward = lambda action: 0.0
    env._info = lambda obs, action=None: {}


def _sample_ranges(ranges: dict[str, Range], known: dict[str, Any], rng: np.random.Generator) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key in sorted(ranges):
        if key not in known:
            continue
        low, high = ranges[key]
        if isinstance(low, int) and isinstance(high, int):
            out[key] = int(rng.integers(low, high + 1))
        else:
            out[key] = float(rng.uniform(low, high))
    return out


# ---------------------------------------------------------------------- recording
class _Recording:
    """Growing per-track arrays of one episode."""

    def __init__(self, steps: int, lane_codes: dict[tuple, int], mirror_y: bool) -> None:
        self.steps = steps
        self.lane_codes = lane_codes
        self.flip = np.array([1.0, -1.0]) if mirror_y else None
        self.objects: list[Any] = []  # keeps every recorded object alive, so id() stays unique
        self.index: dict[int, int] = {}
        self.types: list[int] = []
        self.sizes: list[tuple[float, float]] = []
        self.ego: int | None = None
        cap = 64
        self.positions = np.zeros((cap, steps, 2))
        self.headings = np.zeros((cap, steps))
        self.velocities = np.zeros((cap, steps, 2))
        self.valid = np.zeros((cap, steps), dtype=bool)
        self.lanes = np.full((cap, steps), -1, dtype=np.int32)
        self.crash_steps: list[int] = []

    def _track(self, obj: Any, agent_type: AgentType) -> int:
        k = self.index.get(id(obj))
        if k is not None:
            return k
        k = len(self.objects)
        if k == self.positions.shape[0]:
            for name in ("positions", "headings", "velocities", "valid", "lanes"):
                arr = getattr(self, name)
                fill = np.full_like(arr, -1) if name == "lanes" else np.zeros_like(arr)
                setattr(self, name, np.concatenate([arr, fill]))
        self.objects.append(obj)
        self.index[id(obj)] = k
        self.types.append(int(agent_type))
        self.sizes.append((float(obj.LENGTH), float(obj.WIDTH)))
        return k

    def record(self, t: int, obj: Any, agent_type: AgentType) -> None:
        k = self._track(obj, agent_type)
        pos = np.asarray(obj.position, dtype=np.float64)
        heading = float(obj.heading)
        # highway-env moves a vehicle along heading + slip angle beta (kinematic bicycle) while its
        # ``.velocity`` ignores beta; record the velocity it actually moves with.
        steering = float(getattr(obj, "action", {}).get("steering", 0.0))
        course = heading + float(np.arctan(0.5 * np.tan(steering)))
        vel = float(getattr(obj, "speed", 0.0)) * np.array([np.cos(course), np.sin(course)])
        if self.flip is not None:
            pos, vel, heading = pos * self.flip, vel * self.flip, -heading
        self.positions[k, t] = pos
        self.headings[k, t] = heading
        self.velocities[k, t] = vel
        self.valid[k, t] = True
        lane = getattr(obj, "lane_index", None)
        if lane is not None:
            self.lanes[k, t] = self.lane_codes.get(tuple(lane), -1)


def _step_and_record(u: Any, assigner: DriverAssigner, rec: _Recording | None, t: int) -> None:
    """One record step: step the env, randomise new vehicles, drop crashed/off-road ones, record the rest."""
    from highway_env.vehicle.objects import Obstacle

    u.step(None)
    road = u.road
    for vehicle in road.vehicles:
        assigner.assign(vehicle)
    keep = []
    for vehicle in road.vehicles:
        if vehicle.crashed:
            if rec is not None:
                rec.crash_steps.append(t)
        elif vehicle.lane is None or vehicle.lane.on_lane(vehicle.position, margin=1.0):
            keep.append(vehicle)
    road.vehicles[:] = keep
    if rec is None:
        return
    for vehicle in keep:
        rec.record(t, vehicle, AgentType.VEHICLE)
    for obj in road.objects:
        if isinstance(obj, Obstacle):
            rec.record(t, obj, AgentType.STATIC)


def _record_episode(
    env: Any, config: HighwayConfig, seed: int, episode: int
) -> tuple[_Recording, LaneNetwork, dict[str, Any], DriverAssigner]:
    ss = np.random.SeedSequence([int(seed), int(episode)])
    env_seed = int(ss.generate_state(1)[0])
    rng = np.random.default_rng(ss.spawn(1)[0])
    u = env.unwrapped
    sampled = _sample_ranges(config.resolved_env_ranges(), u.config, rng)
    saved = snapshot_idm_class_attributes()
    try:
        u.reset(seed=env_seed, options={"config": {**config.resolved_env_config(), **sampled}})
        _silence(u)
        make_ego_autonomous(u)
        assigner = DriverAssigner(config, rng)
        assigner.limit_lanes(u.road)
        for vehicle in u.road.vehicles:
            assigner.assign(vehicle)
        network = extract_lane_network(u.road.network, spacing=config.lane_spacing, mirror_y=config.mirror_y)
        codes = {(a, b, i): n for n, (a, b, i) in enumerate(_lane_indices(u.road.network))}
        for _ in range(config.warmup_steps):
            _step_and_record(u, assigner, None, 0)
        rec = _Recording(config.episode_steps, codes, config.mirror_y)
        for t in range(config.episode_steps):
            if t == 0:
                _record_now(u, rec)
            else:
                _step_and_record(u, assigner, rec, t)
        if u.controlled_vehicles and id(u.controlled_vehicles[0]) in rec.index:
            rec.ego = rec.index[id(u.controlled_vehicles[0])]
    finally:
        restore_idm_class_attributes(saved)
    return rec, network, sampled, assigner


def _record_now(u: Any, rec: _Recording) -> None:
    from highway_env.vehicle.objects import Obstacle

    for vehicle in u.road.vehicles:
        rec.record(0, vehicle, AgentType.VEHICLE)
    for obj in u.road.objects:
        if isinstance(obj, Obstacle):
            rec.record(0, obj, AgentType.STATIC)


def _lane_indices(network: Any) -> list[tuple[str, str, int]]:
    g = network.graph
    return [(a, b, i) for a in g for b in g[a] for i in range(len(g[a][b]))]


# ---------------------------------------------------------------------- windows
def _episode_scenes(env: Any, config: HighwayConfig, seed: int, episode: int) -> list[Scene]:
    rec, network, sampled, assigner = _record_episode(env, config, seed, episode)
    n = len(rec.objects)
    valid = rec.valid[:n]
    types = np.asarray(rec.types, dtype=np.int8)
    is_vehicle = types == int(AgentType.VEHICLE)
    kinds = np.asarray([assigner.kind_of.get(id(o), "none") for o in rec.objects])
    focal_rng = np.random.default_rng(np.random.SeedSequence([int(seed), int(episode), 1]))
    length = config.window_steps
    times = np.arange(length, dtype=np.float64) / config.record_hz
    lane_ids = network.lane_ids()
    roads = {lid.split("#")[0]: None for lid in lane_ids}
    road_code = {r: k for k, r in enumerate(roads)}
    road_of = np.asarray([road_code[lid.split("#")[0]] for lid in lane_ids] + [-1], dtype=np.int64)
    scenes = []
    for w, start in enumerate(range(0, config.episode_steps - length + 1, config.stride_steps)):
        stop = start + length
        if config.drop_crash_windows and any(start <= c < stop for c in rec.crash_steps):
            continue
        vw = valid[:, start:stop]
        agents = np.flatnonzero(vw.any(axis=1))
        pos = rec.positions[agents, start:stop]
        full = vw[agents].all(axis=1) & is_vehicle[agents]
        travelled = np.linalg.norm(np.diff(pos, axis=1), axis=-1).sum(axis=1)
        candidates = np.flatnonzero(full & (travelled >= config.min_focal_distance))
        if candidates.size == 0:
            continue
        now = start + config.history_steps - 1
        maneuvering = _maneuvering(rec.lanes[agents, now:stop], rec.headings[agents, now:stop], road_of)
        focal = _pick_focal(candidates, maneuvering, focal_rng, config.maneuver_focal_prob)
        targets = np.asarray([focal, *[int(i) for i in np.flatnonzero(full) if i != focal]], dtype=np.int64)
        mask = vw[agents]
        pts = pos[mask]
        low, high = pts.min(axis=0) - config.map_margin, pts.max(axis=0) + config.map_margin
        lanes = crop_lanes(network, low, high)
        ego = None if rec.ego is None else np.flatnonzero(agents == rec.ego)
        scenes.append(
            Scene(
                scenario_id=f"{config.env_id}-s{seed}-e{episode}-w{w}",
                source=f"highway-env/{config.env_id}",
                frame_rate=float(config.record_hz),
                timestamps=times.copy(),
                current_index=config.history_steps - 1,
                track_ids=np.asarray([str(a) for a in agents]),
                agent_types=types[agents],
                positions=np.where(mask[..., None], pos, 0.0),
                headings=np.where(mask, wrap_angle(rec.headings[agents, start:stop]), 0.0),
                velocities=np.where(mask[..., None], rec.velocities[agents, start:stop], 0.0),
                valid=mask.copy(),
                sizes=np.asarray([rec.sizes[a] for a in agents], dtype=np.float64),
                focal_index=focal,
                target_indices=targets,
                map=SceneMap(lanes=lanes),
                ego_index=None if ego is None or ego.size == 0 else int(ego[0]),
                metadata={
                    "seed": int(seed),
                    "episode": int(episode),
                    "window_index": w,
                    "episode_steps": (int(start), int(stop)),
                    "env_config": dict(sampled),
                    "traffic_speed_factor": assigner.traffic_speed,
                    "lane_speed_limits": assigner.lane_speed_limits,
                    "driver_kinds": tuple(str(k) for k in kinds[agents]),
                    "lane_ids": lane_ids,
                    "lane_index": rec.lanes[agents, start:stop].copy(),
                    "lane_widths": {lane.lane_id: network.widths[lane.lane_id] for lane in lanes},
                    "crashes_in_episode": len(rec.crash_steps),
                },
            )
        )
        if config.both_sides:
            scenes.append(scenes[-1].mirrored())
    return scenes


def _maneuvering(lanes: np.ndarray, headings: np.ndarray, road_of: np.ndarray) -> np.ndarray:
    """``[N]`` whether each agent changes lane on a road or turns by more than 20 deg over these steps.

    Args:
        lanes: ``[N, T]`` lane codes (``-1`` unknown; ``road_of[-1]`` is ``-1``).
        headings: ``[N, T]`` radians.
        road_of: Road code of each lane code, with a trailing ``-1``.
    """
    a, b = lanes[:, :-1], lanes[:, 1:]
    same_road = (road_of[a] == road_of[b]) & (a >= 0) & (b >= 0)
    lane_change = (same_road & (a != b)).any(axis=1)
    turn = np.abs(wrap_angle(headings[:, -1] - headings[:, 0])) > np.radians(20.0)
    return lane_change | turn


def _pick_focal(candidates: np.ndarray, maneuvering: np.ndarray, rng: np.random.Generator, prob: float) -> int:
    """A focal agent among ``candidates``, from the maneuvering ones with probability ``prob``."""
    busy = candidates[maneuvering[candidates]]
    use_busy = rng.random() < prob
    pool = busy if use_busy and busy.size else candidates
    return int(rng.choice(pool))


# ---------------------------------------------------------------------- public API
def generate_scenes(config: HighwayConfig, *, seed: int, num_episodes: int) -> Iterator[Scene]:
    """Scenes of ``num_episodes`` episodes, episode ``e`` seeded from ``(seed, e)``.

    Each episode gives the windows ``[k * stride, k * stride + history + future)`` that have a focal candidate
    (a vehicle valid over the whole window that travels at least ``min_focal_distance``); the focal agent is
    drawn at random among them, ``target_indices`` holds all vehicles valid over the whole window. The same
    seed gives identical scenes.

    Args:
        config: What to generate.
        seed: Base seed.
        num_episodes: Episodes to run.

    Returns:
        An iterator of scenes (the env is made lazily, on the first scene).

    Raises:
        ValueError: If the config or the env id is bad (raised at once, not on iteration).
    """
    if not isinstance(config, HighwayConfig):
        raise ValueError(f"config must be a HighwayConfig, got {type(config).__name__}")
    if num_episodes < 0:
        raise ValueError(f"num_episodes must be >= 0, got {num_episodes}")
    _check_env_id(config.env_id)

    def _scenes() -> Iterator[Scene]:
        env = make_env(config)
        try:
            for episode in range(num_episodes):
                yield from _episode_scenes(env, config, seed, episode)
        finally:
            env.close()

    return _scenes()


def generate_scene_list(config: HighwayConfig, *, seed: int, num_episodes: int) -> list[Scene]:
    """:func:`generate_scenes` as a list."""
    return list(generate_scenes(config, seed=seed, num_episodes=num_episodes))


_WORKER: dict[str, Any] = {}


def _init_worker(configs: tuple[HighwayConfig, ...], seed: int) -> None:
    _WORKER.clear()
    _WORKER.update(configs=configs, seed=seed, envs={})


def _episode_task(episode: int) -> list[Scene]:
    configs = _WORKER["configs"]
    index = episode % len(configs)
    envs = _WORKER["envs"]
    if index not in envs:
        envs[index] = make_env(configs[index])
    return _episode_scenes(envs[index], configs[index], _WORKER["seed"], episode)


def iter_many(
    configs: HighwayConfig | Sequence[HighwayConfig],
    *,
    seed: int,
    num_scenes: int,
    workers: int = 2,
    start_method: str = "spawn",
    max_empty_episodes: int = 50,
) -> Iterator[Scene]:
    """``num_scenes`` scenes from episodes ``0, 1, 2, ...`` run in ``workers`` processes, in episode order.

    Episode ``e`` uses ``configs[e % len(configs)]`` and the seed ``(seed, e)``, so the scenes do not depend on
    ``workers``; with one config they are the first ``num_scenes`` of :func:`generate_scenes`.

    Args:
        configs: One config or several, used in turn.
        seed: Base seed.
        num_scenes: Scenes to yield.
        workers: Processes; ``<= 1`` runs in this process.
        start_method: ``multiprocessing`` start method of the workers.
        max_empty_episodes: Give up after this many consecutive episodes without a scene.

    Raises:
        ValueError: On a bad config or env id.
        RuntimeError: If ``max_empty_episodes`` episodes in a row give no scene.
    """
    configs = (configs,) if isinstance(configs, HighwayConfig) else tuple(configs)
    if not configs or not all(isinstance(c, HighwayConfig) for c in configs):
        raise ValueError("configs must be a HighwayConfig or a non-empty sequence of them")
    for c in configs:
        _check_env_id(c.env_id)
    if num_scenes <= 0:
        return
    emitted = empty = 0

    def _take(batch: list[Scene]) -> Iterator[Scene]:
        nonlocal emitted, empty
        empty = 0 if batch else empty + 1
        if empty >= max_empty_episodes:
            raise RuntimeError(f"{max_empty_episodes} episodes in a row gave no scene; check the config")
        for scene in batch[: num_scenes - emitted]:
            emitted += 1
            yield scene

    if workers <= 1:
        _init_worker(configs, seed)
        episode = 0
        while emitted < num_scenes:
            yield from _take(_episode_task(episode))
            episode += 1
        return
    import multiprocessing as mp

    ctx = mp.get_context(start_method)
    with ctx.Pool(workers, initializer=_init_worker, initargs=(configs, seed)) as pool:
        pending: deque = deque()
        episode = 0
        while emitted < num_scenes:
            while len(pending) < 2 * workers:
                pending.append(pool.apply_async(_episode_task, (episode,)))
                episode += 1
            yield from _take(pending.popleft().get())


def generate_many(
    configs: HighwayConfig | Sequence[HighwayConfig],
    *,
    seed: int,
    num_scenes: int,
    workers: int = 2,
    start_method: str = "spawn",
) -> list[Scene]:
    """:func:`iter_many` as a list: ``num_scenes`` scenes made in parallel, deterministic for ``seed``."""
    return list(iter_many(configs, seed=seed, num_scenes=num_scenes, workers=workers, start_method=start_method))


def focal_lane_changed(scene: Scene) -> bool:
    """Whether the focal agent moves to another lane of the same road (``a->b#i`` to ``a->b#j``) in the future.

    Following successor lanes (a turn at an intersection, a roundabout exit) does not count; turns show in the
    heading. Lanes are highway-env's closest lane at each step.

    Raises:
        FiMDataError: If the scene has no ``lane_index`` metadata (not made by this module).
    """
    codes = scene.metadata.get("lane_index")
    if codes is None:
        raise FiMDataError(scene.scenario_id, "metadata.lane_index", "highway-env lane indices per step")
    ids = scene.metadata["lane_ids"]
    seq = [ids[c] for c in codes[scene.focal_index, scene.current_index :] if c >= 0]
    return any(b != a and b.split("#")[0] == a.split("#")[0] for a, b in zip(seq, seq[1:], strict=False))
