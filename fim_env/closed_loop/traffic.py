"""Part 2 of the closed-loop study: traffic in which some vehicles are driven by a predictor.

An episode runs as :class:`~fim_env.closed_loop.simulation.LiveSimulation` runs it. Once ``history_steps`` are
recorded (the *start* step), the ``num_replaced`` vehicles nearest the ego vehicle with a full history are chosen.
With a predictor they are replaced by :func:`~fim_env.closed_loop.vehicle.make_follower` vehicles at the same
state, which track the predictor's most probable trajectory for themselves, re-planned every ``replan_seconds``
from the live scene; without one (the paired baseline run, same seed) they stay highway-env IDM vehicles. Every
vehicle on the road at the start is followed to the episode's end: whether it crashed, left the road sideways or
drove off the map at a lane's end (all three end its track, as in the generator), the time it stayed, the
distance it travelled and its mean speed.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np

from fim_env.closed_loop.protocol import TrajectoryPredictor, check_simulator_predictor
from fim_env.closed_loop.simulation import LiveSimulation
from fim_env.closed_loop.vehicle import TrackerConfig, make_follower
from fim_env.scenes.highway_config import HighwayConfig

__all__ = ["TrafficConfig", "TrafficEpisode", "TrafficSummary", "VehicleStats", "run_traffic", "summarise_traffic"]


@dataclass(frozen=True)
class TrafficConfig:
    """Which vehicles a predictor drives and how.

    Attributes:
        num_replaced: Vehicles chosen (the nearest to the ego vehicle at the start, the ego excluded).
        replan_seconds: Seconds between two predictions of the driven vehicles.
        tracker: The tracking controller.
    """

    num_replaced: int = 3
    replan_seconds: float = 1.0
    tracker: TrackerConfig = field(default_factory=TrackerConfig)

    def __post_init__(self) -> None:
        if not isinstance(self.num_replaced, int) or self.num_replaced < 1:
            raise ValueError(f"TrafficConfig.num_replaced must be an integer >= 1, got {self.num_replaced!r}")
        if not (math.isfinite(self.replan_seconds) and self.replan_seconds > 0):
            raise ValueError(f"TrafficConfig.replan_seconds must be positive, got {self.replan_seconds!r}")


class VehicleStats(NamedTuple):
    """One vehicle from the start step to the episode's end.

    Attributes:
        track: Recorder track index.
        chosen: Whether it is one of the chosen vehicles.
        driver: ``"predictor"`` (a chosen vehicle driven by the predictor) or ``"idm"``.
        crashed: It collided (and was removed).
        offroad: It left the road sideways (and was removed).
        exited: It drove off the map at the end of a lane (removed; not a failure).
        seconds: Seconds it stayed in the simulation after the start.
        distance: Metres it travelled in that time (path length).
        mean_speed: Mean speed [m/s] over those steps.
        plans: References it was given (0 for IDM vehicles).
    """

    track: int
    chosen: bool
    driver: str
    crashed: bool
    offroad: bool
    exited: bool
    seconds: float
    distance: float
    mean_speed: float
    plans: int


class TrafficEpisode(NamedTuple):
    """One traffic episode.

    Attributes:
        env_id: The scenario type.
        seed: Base seed.
        episode: Episode number.
        predictor: Name of the predictor driving the chosen vehicles, or None (all IDM).
        start_step: Record step at which the chosen vehicles were (or would have been) replaced.
        steps: Record steps simulated.
        vehicles: Every vehicle on the road at the start.
    """

    env_id: str
    seed: int
    episode: int
    predictor: str | None
    start_step: int
    steps: int
    vehicles: list[VehicleStats]


def run_traffic(
    config: HighwayConfig,
    predictor: TrajectoryPredictor | None,
    *,
    seed: int,
    episode: int = 0,
    traffic: TrafficConfig | None = None,
) -> TrafficEpisode:
    """Run one episode with the chosen vehicles driven by ``predictor`` (None: the paired all-IDM run).

    Raises:
        ValueError: For a predictor made for another frame rate or horizon (naming its checkpoint, the field, the
            expected and found values), or bad arguments.
    """
    traffic = TrafficConfig() if traffic is None else traffic
    if predictor is not None:
        check_simulator_predictor(predictor, config)
    hist = config.history_steps
    dt = 1.0 / config.record_hz
    replan = max(1, int(round(traffic.replan_seconds * config.record_hz)))
    with LiveSimulation(config, seed=seed, episode=episode) as sim:
        rec = sim.recorder
        while sim.step < hist - 1:
            sim.advance()
        start = sim.step
        on_road = {rec.track_of(v): v for v in sim.road.vehicles if rec.track_of(v) is not None}
        chosen = _choose(sim, hist, traffic.num_replaced)
        followers: dict[int, Any] = {}
        if predictor is not None:
            for track in chosen:
                new = make_follower(on_road[track], traffic.tracker)
                sim.replace_vehicle(on_road[track], new)
                on_road[track] = followers[track] = new
            _plan(sim, predictor, followers)
        tracks = sorted(on_road)
        speeds: dict[int, list[float]] = {k: [] for k in tracks}
        crashed: set[int] = set()
        offroad: set[int] = set()
        exited: set[int] = set()
        while sim.step < sim.last_step:
            events = sim.advance()
            crashed.update(events.crashed)
            offroad.update(events.offroad)
            exited.update(events.exited)
            present = {rec.track_of(v): v for v in sim.road.vehicles}
            for k in tracks:
                if k in present:
                    speeds[k].append(float(present[k].speed))
            live = {k: v for k, v in followers.items() if k in present}
            if live and (sim.step - start) % replan == 0:
                _plan(sim, predictor, live)
        end = sim.step
        vehicles = []
        for k in tracks:
            valid = rec.valid([k], slice(start, end + 1))[0]
            last = start + int(np.flatnonzero(valid)[-1]) if valid.any() else start
            pos = rec.positions([k], slice(start, last + 1))[0]
            distance = float(np.linalg.norm(np.diff(pos, axis=0), axis=-1).sum()) if len(pos) > 1 else 0.0
            vehicles.append(
                VehicleStats(
                    track=int(k),
                    chosen=k in chosen,
                    driver="predictor" if k in followers else "idm",
                    crashed=k in crashed,
                    offroad=k in offroad,
                    exited=k in exited,
                    seconds=(last - start) * dt,
                    distance=distance,
                    mean_speed=float(np.mean(speeds[k])) if speeds[k] else 0.0,
                    plans=int(getattr(followers.get(k), "plans", 0)),
                )
            )
    name = None if predictor is None else predictor.name
    return TrafficEpisode(config.env_id, sim.seed, sim.episode, name, start, end + 1, vehicles)


def _choose(sim: LiveSimulation, hist: int, count: int) -> list[int]:
    """The ``count`` tracks with a full history nearest the ego vehicle now (the ego excluded)."""
    rec = sim.recorder
    ego = sim.ego
    ego_track = None if ego is None else rec.track_of(ego)
    present = {rec.track_of(v) for v in sim.road.vehicles}
    tracks = [int(k) for k in rec.full_history(hist) if int(k) in present and int(k) != ego_track]
    if not tracks:
        return []
    now = slice(rec.step, rec.step + 1)
    pos = rec.positions(tracks, now)[:, 0]
    here = rec.positions([ego_track], now)[0, 0] if ego_track is not None else pos[0]
    order = np.argsort(np.linalg.norm(pos - here, axis=-1), kind="stable")
    return [tracks[i] for i in order[:count]]


def _plan(sim: LiveSimulation, predictor: TrajectoryPredictor, followers: dict[int, Any]) -> None:
    """Give every follower the most probable trajectory the predictor gives it from the live scene."""
    rec = sim.recorder
    targets = sorted(followers)
    scene, tracks = rec.scene(sim.config.history_steps, targets, ego=sim.ego)
    index = {int(k): i for i, k in enumerate(tracks)}
    forecast = predictor.predict(scene, [index[k] for k in targets])
    flip = np.array([1.0, -1.0]) if sim.config.mirror_y else np.ones(2)
    for row, k in enumerate(targets):
        best = int(np.argmax(forecast.probabilities[row]))  # first of equal maxima: the predictor's order
        followers[k].set_reference(forecast.trajectories[row, best] * flip, 1.0 / sim.config.record_hz)


class TrafficSummary(NamedTuple):
    """Rates and means over a group of vehicles.

    Attributes:
        vehicles: Vehicles in the group.
        collision_rate: Fraction that crashed.
        offroad_rate: Fraction that left the road sideways.
        exit_rate: Fraction that drove off the map at a lane's end.
        mean_speed: Mean over vehicles of their mean speed [m/s].
        progress: Mean distance travelled [m] from the start to the episode's end (or the vehicle's removal).
    """

    vehicles: int
    collision_rate: float
    offroad_rate: float
    exit_rate: float
    mean_speed: float
    progress: float


def summarise_traffic(vehicles: Sequence[VehicleStats]) -> TrafficSummary:
    """The :class:`TrafficSummary` of some vehicles (NaN means when there are none)."""
    n = len(vehicles)
    if n == 0:
        return TrafficSummary(0, math.nan, math.nan, math.nan, math.nan, math.nan)
    return TrafficSummary(
        vehicles=n,
        collision_rate=sum(v.crashed for v in vehicles) / n,
        offroad_rate=sum(v.offroad for v in vehicles) / n,
        exit_rate=sum(v.exited for v in vehicles) / n,
        mean_speed=float(np.mean([v.mean_speed for v in vehicles])),
        progress=float(np.mean([v.distance for v in vehicles])),
    )
