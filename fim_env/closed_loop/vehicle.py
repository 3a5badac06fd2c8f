"""A highway-env vehicle that follows a given trajectory with a simple tracking controller.

highway-env's maintainers suggest driving background vehicles from a prediction model by creating them as a
plain ``Vehicle`` and setting their actions (HighwayEnv issue #583); this is such a vehicle. Its reference is a
timed trajectory (re-planned from outside, e.g. every second), tracked at every simulation step by

- **steering**: pure pursuit towards the reference point ``lookahead_seconds`` ahead in time (at least
  ``min_lookahead`` metres away), turned into a steering angle through highway-env's kinematic bicycle model
  (heading rate ``v sin(beta) / (L / 2)`` with slip ``beta = atan(tan(delta) / 2)``, so the curvature
  ``kappa = 2 sin(alpha) / l_d`` needs ``sin(beta) = kappa L / 2``);
- **acceleration**: the reference speed (finite differences of the reference) plus a proportional term on the
  along-track position error, clipped to ``[-max_deceleration, max_acceleration]``.

Past the end of its reference the vehicle keeps its speed and steers straight. Coordinates are highway-env's own
(callers that predict in the mirrored stored frame flip ``y`` back).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cache
from typing import Any

import numpy as np

__all__ = ["TrackerConfig", "follower_class", "make_follower"]


@dataclass(frozen=True)
class TrackerConfig:
    """Gains and limits of the tracking controller.

    Attributes:
        lookahead_seconds: Pure-pursuit target this far ahead along the reference [s].
        min_lookahead: Pure-pursuit distance at least this [m] (slow vehicles would otherwise oscillate).
        speed_gain: Acceleration per m/s of speed error [1/s].
        position_gain: Acceleration per metre of along-track position error [1/s^2].
        max_acceleration: [m/s^2].
        max_deceleration: [m/s^2], positive.
        max_steering: Largest steering angle [rad].
    """

    lookahead_seconds: float = 0.5
    min_lookahead: float = 3.0
    speed_gain: float = 1.5
    position_gain: float = 0.5
    max_acceleration: float = 4.0
    max_deceleration: float = 7.0
    max_steering: float = math.pi / 4

    def __post_init__(self) -> None:
        for name in ("lookahead_seconds", "min_lookahead", "max_acceleration", "max_deceleration", "max_steering"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"TrackerConfig.{name} must be positive, got {value!r}")
        for name in ("speed_gain", "position_gain"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"TrackerConfig.{name} must be >= 0, got {value!r}")


def _interp(times: np.ndarray, points: np.ndarray, t: float) -> np.ndarray:
    """The reference at time ``t`` (clamped to its ends), ``[2]``."""
    return np.array([np.interp(t, times, points[:, 0]), np.interp(t, times, points[:, 1])])


@cache
def follower_class() -> type:
    """The ``TrajectoryFollower`` class, a ``highway_env`` ``Vehicle`` (made on first use: lazy highway-env import)."""
    from highway_env.vehicle.kinematics import Vehicle

    class TrajectoryFollower(Vehicle):
        """A vehicle tracking a timed reference trajectory (see the module docstring)."""

        def __init__(
            self,
            road: Any,
            position: Any,
            heading: float = 0.0,
            speed: float = 0.0,
            tracker: TrackerConfig | None = None,
        ) -> None:
            super().__init__(road, position, heading, speed)
            self.tracker = TrackerConfig() if tracker is None else tracker
            self.clock = 0.0
            """Seconds simulated since the vehicle was made (the reference's time axis)."""
            self.ref_times: np.ndarray | None = None
            self.ref_points: np.ndarray | None = None
            self.plans = 0
            """References set so far."""

        def set_reference(self, points: np.ndarray, dt: float) -> None:
            """Follow ``points`` ``[T, 2]`` (highway-env frame), ``points[k]`` due ``(k + 1) * dt`` from now."""
            pts = np.asarray(points, dtype=np.float64)
            if pts.ndim != 2 or pts.shape[1] != 2 or len(pts) < 1 or not np.isfinite(pts).all():
                raise ValueError(f"points must be finite [T, 2], got shape {pts.shape}")
            if not dt > 0:
                raise ValueError(f"dt must be positive, got {dt!r}")
            times = self.clock + dt * np.arange(len(pts) + 1, dtype=np.float64)
            self.ref_times = times
            self.ref_points = np.concatenate([np.asarray(self.position, dtype=np.float64)[None], pts])
            self.plans += 1

        def control(self) -> dict[str, float]:
            """Steering and acceleration now (keep speed, straight, without a reference or past its end)."""
            times, points, cfg = self.ref_times, self.ref_points, self.tracker
            if times is None or points is None or self.clock > times[-1]:
                return {"steering": 0.0, "acceleration": 0.0}
            pos = np.asarray(self.position, dtype=np.float64)
            target = _interp(times, points, self.clock + cfg.lookahead_seconds)
            for extra in np.arange(0.1, 3.0, 0.1):  # far enough for a stable pursuit
                if np.linalg.norm(target - pos) >= cfg.min_lookahead or self.clock + extra > times[-1]:
                    break
                target = _interp(times, points, self.clock + cfg.lookahead_seconds + extra)
            offset = target - pos
            ld = float(np.linalg.norm(offset))
            steering = 0.0
            if ld > 0.5:
                alpha = math.atan2(offset[1], offset[0]) - float(self.heading)
                alpha = (alpha + math.pi) % (2 * math.pi) - math.pi
                kappa = 2.0 * math.sin(alpha) / ld
                beta = math.asin(max(-1.0, min(1.0, kappa * self.LENGTH / 2.0)))
                steering = math.atan(2.0 * math.tan(beta))
                steering = max(-cfg.max_steering, min(cfg.max_steering, steering))
            h = 0.1  # reference speed: forward difference over the next 0.1 s (the reference starts now)
            ahead = _interp(times, points, self.clock + h) - _interp(times, points, self.clock)
            v_ref = float(np.linalg.norm(ahead)) / h
            now = _interp(times, points, self.clock)
            along = float(np.dot(now - pos, [math.cos(self.heading), math.sin(self.heading)]))
            acc = cfg.speed_gain * (v_ref - float(self.speed)) + cfg.position_gain * along
            acc = max(-cfg.max_deceleration, min(cfg.max_acceleration, acc))
            return {"steering": float(steering), "acceleration": float(acc)}

        def act(self, action: Any = None) -> None:
            """Set the tracking action (``action`` from the road is ignored)."""
            self.action = self.control()

        def step(self, dt: float) -> None:
            """Integrate highway-env's bicycle model and advance the reference clock."""
            super().step(dt)
            self.clock += dt

    return TrajectoryFollower


def make_follower(vehicle: Any, tracker: TrackerConfig | None = None) -> Any:
    """A ``TrajectoryFollower`` at ``vehicle``'s state (position, heading, speed, size, route; no reference yet)."""
    cls = follower_class()
    new = cls(vehicle.road, np.array(vehicle.position, dtype=np.float64), vehicle.heading, vehicle.speed, tracker)
    new.LENGTH, new.WIDTH = vehicle.LENGTH, vehicle.WIDTH
    new.diagonal = getattr(vehicle, "diagonal", new.diagonal)
    route = getattr(vehicle, "route", None)
    new.route = None if route is None else list(route)  # intersection-v0 clears vehicles without a route
    new.color = getattr(vehicle, "color", None)
    new.action = dict(getattr(vehicle, "action", None) or {"steering": 0.0, "acceleration": 0.0})
    return new
