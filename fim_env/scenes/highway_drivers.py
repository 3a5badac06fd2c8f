"""Per-vehicle driver models for highway-env traffic.

highway-env drives its traffic with ``IDMVehicle`` (IDM longitudinally, MOBIL for lane changes) whose
parameters are class attributes shared by every vehicle. Here every vehicle gets its own values, set as instance
attributes, drawn from the :class:`~fim_env.scenes.highway_config.DriverProfile` of a driver kind picked by the
configured mix. The controlled (ego) vehicle is replaced by an ``IDMVehicle`` at the same state, so it drives
itself like the rest of the traffic.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from fim_env.scenes.highway_config import BEHAVIOUR_PARAMETERS, HighwayConfig


def _idm_class() -> type:
    from highway_env.vehicle.behavior import IDMVehicle

    return IDMVehicle


def snapshot_idm_class_attributes() -> dict[str, Any]:
    """The current ``IDMVehicle`` class attributes that highway-env envs overwrite (intersection-v0 does)."""
    cls = _idm_class()
    return {name: getattr(cls, name) for name in (*BEHAVIOUR_PARAMETERS, "ACC_MAX")}


def restore_idm_class_attributes(values: dict[str, Any]) -> None:
    """Undo class-level changes made by an env (``IntersectionEnv._make_vehicles`` sets three globally)."""
    cls = _idm_class()
    for name, value in values.items():
        setattr(cls, name, value)


def make_ego_autonomous(env: Any) -> None:
    """Replace each controlled vehicle of ``env`` (unwrapped) by an ``IDMVehicle`` at the same state.

    ``IDMVehicle.create_from`` copies position, heading, speed, target lane, target speed and route, so the ego
    keeps its planned route (roundabout, intersection) and then follows IDM/MOBIL; the actions of ``env.step``
    are ignored (the generator passes none).
    """
    idm = _idm_class()
    road = env.road
    replaced = []
    for vehicle in env.controlled_vehicles:
        if isinstance(vehicle, idm):
            replaced.append(vehicle)
            continue
        new = idm.create_from(vehicle)
        new.crashed = vehicle.crashed
        road.vehicles[road.vehicles.index(vehicle)] = new
        replaced.append(new)
    env.controlled_vehicles = replaced


class DriverAssigner:
    """Gives every new ``IDMVehicle`` a driver kind and its own behaviour parameters, once.

    Args:
        config: Source of the mix, the profiles and the initial speed range.
        rng: The episode's generator (the only randomness used).
    """

    def __init__(self, config: HighwayConfig, rng: np.random.Generator) -> None:
        self._rng = rng
        self._kinds = list(config.driver_mix)
        self._p = np.asarray([config.driver_mix[k] for k in self._kinds], dtype=np.float64)
        self._p /= self._p.sum()
        self._profiles = dict(config.drivers)
        self._speed_factor = config.initial_speed_factor
        low, high = (float(v) for v in config.traffic_speed_factor)
        # Drawn only for a real range, so that configs without one keep their random streams (and scenes).
        self.traffic_speed = float(rng.uniform(low, high)) if high > low else low
        """This episode's factor on every IDM vehicle's speed and target speed (``traffic_speed_factor``)."""
        self._lane_speed_range = config.lane_speed_limit
        self._lane_speed_prob = float(config.lane_speed_limit_prob)
        self.lane_speed_limits: tuple[float, ...] = ()
        """This episode's limit by lane index (``lane_speed_limit``; empty without one), set by :meth:`limit_lanes`."""
        self._idm = _idm_class()
        self.kind_of: dict[int, str] = {}
        """Driver kind by ``id(vehicle)`` of the vehicles seen."""
        self._alive: list[Any] = []  # keeps seen vehicles alive so that their id() is never reused

    def limit_lanes(self, road: Any) -> tuple[float, ...]:
        """Draw ``lane_speed_limit`` once per lane index and set it on that lane of every segment of ``road``.

        Vehicles faster than their lane's new limit are slowed to it, so that no episode starts with a hard brake.
        Without a ``lane_speed_limit`` nothing is drawn or changed; with ``lane_speed_limit_prob < 1`` one more
        number is drawn first, and an episode that loses that draw keeps highway-env's limits.

        Args:
            road: A highway-env ``Road`` just after ``reset``.

        Returns:
            :attr:`lane_speed_limits`, the limit of each lane index [m/s].
        """
        if self._lane_speed_range is None:
            return self.lane_speed_limits
        # the extra draw only below 1, so that configs without a probability keep their random streams (and scenes)
        if self._lane_speed_prob < 1.0 and not self._rng.random() < self._lane_speed_prob:
            return self.lane_speed_limits
        graph = road.network.graph
        count = max(len(graph[a][b]) for a in graph for b in graph[a])
        low, high = (float(v) for v in self._lane_speed_range)
        self.lane_speed_limits = tuple(float(v) for v in self._rng.uniform(low, high, size=count))
        for a in graph:
            for b in graph[a]:
                for i, lane in enumerate(graph[a][b]):
                    lane.speed_limit = self.lane_speed_limits[i]
        for vehicle in road.vehicles:
            lane = getattr(vehicle, "lane", None)
            if lane is not None and vehicle.speed > lane.speed_limit:
                vehicle.speed = float(lane.speed_limit)
        return self.lane_speed_limits

    def assign(self, vehicle: Any, *, jitter_speed: bool = True) -> str | None:
        """Randomise ``vehicle`` if it is an ``IDMVehicle`` not seen before; returns its kind (``None``: not IDM).

        Args:
            vehicle: A highway-env vehicle.
            jitter_speed: Multiply its current speed by a factor from ``initial_speed_factor``.
        """
        key = id(vehicle)
        if key in self.kind_of:
            return self.kind_of[key]
        if not isinstance(vehicle, self._idm):
            return None
        kind = self._kinds[int(self._rng.choice(len(self._kinds), p=self._p))]
        profile = self._profiles[kind]
        for name, (low, high) in profile.parameter_ranges().items():
            setattr(vehicle, name, float(self._rng.uniform(low, high)))
        if jitter_speed:
            vehicle.speed = float(vehicle.speed * self._rng.uniform(*self._speed_factor))
        vehicle.speed = float(vehicle.speed * self.traffic_speed)
        target = getattr(vehicle, "target_speed", None)
        if target is not None:
            vehicle.target_speed = float(target * self._rng.uniform(*profile.target_speed_factor) * self.traffic_speed)
        # Desynchronise the MOBIL decision clocks (highway-env derives them from the position).
        vehicle.timer = float(self._rng.uniform(0.0, vehicle.LANE_CHANGE_DELAY))
        self.kind_of[key] = kind
        self._alive.append(vehicle)
        return kind
