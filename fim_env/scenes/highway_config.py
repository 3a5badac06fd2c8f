"""Configuration of the highway-env scene generator (:mod:`fim_env.scenes.highway`).

Everything that varies between episodes is a range here: the generator draws one value per episode (traffic) or
per vehicle (driver behaviour) from a seeded numpy generator, so a seed fixes every scene.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

Range = tuple[float, float]
"""A closed interval ``(low, high)`` sampled uniformly (integers when both ends are ``int``)."""

BEHAVIOUR_PARAMETERS = (
    "TIME_WANTED",
    "DISTANCE_WANTED",
    "COMFORT_ACC_MAX",
    "COMFORT_ACC_MIN",
    "DELTA",
    "POLITENESS",
    "LANE_CHANGE_MIN_ACC_GAIN",
    "LANE_CHANGE_DELAY",
    "LANE_CHANGE_MAX_BRAKING_IMPOSED",
)
"""``IDMVehicle`` attributes a :class:`DriverProfile` sets, in the order of its fields."""


@dataclass(frozen=True)
class DriverProfile:
    """Ranges of IDM (longitudinal) and MOBIL (lane change) parameters for one kind of driver.

    Each vehicle of this kind gets one value drawn uniformly from every range, set as an instance attribute on
    its ``highway_env`` ``IDMVehicle`` (the class attributes of the same names stay untouched).

    Attributes:
        time_wanted: IDM desired time gap to the leader ``TIME_WANTED`` [s].
        distance_wanted: IDM jam distance ``DISTANCE_WANTED`` [m] (highway-env counts the vehicle length in it).
        comfort_acc_max: IDM comfortable acceleration ``COMFORT_ACC_MAX`` [m/s^2].
        comfort_acc_min: IDM comfortable deceleration ``COMFORT_ACC_MIN`` [m/s^2], negative.
        delta: IDM velocity exponent ``DELTA``.
        politeness: MOBIL ``POLITENESS`` in ``[0, 1]``.
        lane_change_min_acc_gain: MOBIL threshold ``LANE_CHANGE_MIN_ACC_GAIN`` [m/s^2].
        lane_change_delay: Seconds between two MOBIL decisions ``LANE_CHANGE_DELAY``.
        max_braking_imposed: MOBIL safety limit ``LANE_CHANGE_MAX_BRAKING_IMPOSED`` [m/s^2] on the braking a
            lane change may force on the new follower.
        target_speed_factor: Multiplier of the vehicle's own target speed (which highway-env sets to its
            initial speed; the lane speed limit still caps it).
    """

    time_wanted: Range = (1.2, 1.8)
    distance_wanted: Range = (8.0, 11.0)
    comfort_acc_max: Range = (2.5, 3.5)
    comfort_acc_min: Range = (-5.0, -4.0)
    delta: Range = (3.5, 4.5)
    politeness: Range = (0.0, 0.3)
    lane_change_min_acc_gain: Range = (0.05, 0.2)
    lane_change_delay: Range = (0.7, 1.5)
    max_braking_imposed: Range = (2.0, 3.0)
    target_speed_factor: Range = (0.85, 1.15)

    def parameter_ranges(self) -> dict[str, Range]:
        """``{IDMVehicle attribute name: range}`` for the behaviour parameters (target speed excluded)."""
        values = (
            self.time_wanted,
            self.distance_wanted,
            self.comfort_acc_max,
            self.comfort_acc_min,
            self.delta,
            self.politeness,
            self.lane_change_min_acc_gain,
            self.lane_change_delay,
            self.max_braking_imposed,
        )
        return dict(zip(BEHAVIOUR_PARAMETERS, values, strict=True))


NORMAL_DRIVER = DriverProfile()
"""Close to highway-env's IDM/MOBIL defaults, a little more eager to change lane."""

AGGRESSIVE_DRIVER = DriverProfile(
    time_wanted=(0.6, 1.0),
    distance_wanted=(6.0, 8.0),
    comfort_acc_max=(3.5, 5.0),
    comfort_acc_min=(-6.0, -5.0),
    delta=(4.0, 5.0),
    politeness=(0.0, 0.1),
    lane_change_min_acc_gain=(0.0, 0.08),
    lane_change_delay=(0.3, 0.8),
    max_braking_imposed=(3.0, 4.5),
    target_speed_factor=(1.15, 1.4),
)
"""Short gaps, strong acceleration, impolite and quick lane changes, faster than the flow."""

DEFENSIVE_DRIVER = DriverProfile(
    time_wanted=(1.8, 2.6),
    distance_wanted=(11.0, 15.0),
    comfort_acc_max=(1.5, 2.5),
    comfort_acc_min=(-4.0, -3.0),
    delta=(3.0, 4.0),
    politeness=(0.3, 0.8),
    lane_change_min_acc_gain=(0.2, 0.5),
    lane_change_delay=(1.5, 3.0),
    max_braking_imposed=(1.0, 1.5),
    target_speed_factor=(0.65, 0.85),
)
"""Long gaps, gentle acceleration, polite and reluctant lane changes, slower than the flow."""


def _default_drivers() -> dict[str, DriverProfile]:
    return {"normal": NORMAL_DRIVER, "aggressive": AGGRESSIVE_DRIVER, "defensive": DEFENSIVE_DRIVER}


def _default_mix() -> dict[str, float]:
    return {"normal": 0.5, "aggressive": 0.3, "defensive": 0.2}


@dataclass(frozen=True)
class EnvDefaults:
    """What the generator uses for an env family unless the :class:`HighwayConfig` says otherwise.

    Attributes:
        episode_seconds: Recorded seconds per episode.
        env_config: highway-env config overrides (the user's ``env_config`` is applied on top).
        env_ranges: Per-episode ranges of highway-env config keys.
    """

    episode_seconds: float
    env_config: Mapping[str, Any] = field(default_factory=dict)
    env_ranges: Mapping[str, Range] = field(default_factory=dict)


ENV_DEFAULTS: dict[str, EnvDefaults] = {
    # 20-30 vehicles (highway-env's 50 costs ~3x the time for little gain) on 3-4 lanes.
    "highway": EnvDefaults(
        episode_seconds=40.0,
        env_ranges={"vehicles_count": (20, 30), "vehicles_density": (0.8, 1.6), "lanes_count": (3, 4)},
    ),
    "merge": EnvDefaults(episode_seconds=16.0),
    "roundabout": EnvDefaults(episode_seconds=20.0),
    # highway-env spawns with this probability at every env.step, i.e. every record step (10 Hz) here instead
    # of its 1 Hz default: 0.04-0.1 per step is 0.3-0.65 per second. ``destination: None`` randomises the ego's.
    "intersection": EnvDefaults(
        episode_seconds=30.0,
        env_config={"destination": None},
        env_ranges={"initial_vehicle_count": (8, 14), "spawn_probability": (0.04, 0.1)},
    ),
}
"""Defaults per env family: the env id's prefix before the first ``-`` (``"highway-fast-v0"`` -> highway)."""

_FALLBACK_DEFAULTS = EnvDefaults(episode_seconds=20.0)


def _whole(value: float) -> float | int:
    """``value`` as an ``int`` when it is whole (some highway-env envs use the frequencies in ``range``)."""
    return int(value) if float(value).is_integer() else float(value)


def env_family(env_id: str) -> str:
    """The family of an env id: ``"highway-fast-v0"`` -> ``"highway"``, ``"highway_env:merge-v0"`` -> merge."""
    return env_id.split(":")[-1].split("-")[0]


@dataclass(frozen=True)
class HighwayConfig:
    """How to generate scenes from one highway-env environment.

    Attributes:
        env_id: Any highway-env id, e.g. ``"highway-v0"``, ``"highway-fast-v0"``, ``"merge-v0"``,
            ``"roundabout-v0"``, ``"intersection-v0"``.
        env_config: highway-env config overrides (applied on top of the family defaults of ``ENV_DEFAULTS``).
        record_hz: Recording rate; one ``env.step`` is one record step (``policy_frequency = record_hz``).
        sim_substeps: Simulation steps per record step (``simulation_frequency = record_hz * sim_substeps``).
        episode_seconds: Recorded seconds per episode; ``None`` takes the family default.
        warmup_seconds: Seconds simulated after reset before recording starts (lets the artificial initial
            state, every vehicle on a lane centre, settle).
        history_seconds: Observed seconds per scene, the current step included (2 s = 20 steps at 10 Hz).
        future_seconds: Predicted seconds per scene (3 s = 30 steps at 10 Hz).
        window_stride_seconds: Seconds between the starts of two windows of one episode.
        env_ranges: Per-episode ranges of highway-env config keys (traffic density, vehicle counts, ...);
            ``None`` takes the family default, keys the env does not know are ignored.
        initial_speed_factor: Range of a per-vehicle factor on the initial speed at reset (and at spawn).
        traffic_speed_factor: Range of a per-episode factor on the speed and the target speed of every IDM
            vehicle of the episode (spawned ones too), drawn once per episode. ``(1, 1)`` (the default) keeps
            highway-env's traffic and draws nothing, so the scenes of existing seeds stay the same. Below 1 the
            whole road drives slowly, as in congestion: otherwise only 4% of the accuracy corpus's highway and merge
            windows are below 12 m/s, and slow driving comes mostly at intersections and roundabouts, with turns.
        lane_speed_limit: Range [m/s] of per-episode lane speed limits: one limit is drawn for each lane index
            and set on the lane of that index of every road segment (lane 0 of every segment gets the first
            draw), so parallel lanes drive at different speeds, as beside a queue for an exit. highway-env's IDM
            caps every vehicle's target speed at its lane's limit, and vehicles faster than their lane's limit at
            reset start at it. ``None`` (the default) keeps highway-env's limits and draws nothing.
        driver_mix: Fractions of driver kinds, keys of ``drivers``, summing to 1.
        drivers: The driver kinds.
        min_focal_distance: The focal agent travels at least this far [m] in its window.
        maneuver_focal_prob: With this probability the focal agent is drawn among the candidates that change
            lane or turn (heading change > 20 deg) in the future, when there are any; otherwise among all
            candidates. Like the "interesting agent" mining of Argoverse; 0 gives an unbiased focal agent.
        drop_crash_windows: Drop windows in which a crash happens. Crashed vehicles are always removed from the
            simulation (their tracks end) so that windows after a crash are clean.
        map_margin: Lanes are cropped to the box around all agents of a window plus this margin [m].
        lane_spacing: Spacing of the lane polyline points [m].
        mirror_y: Store ``y -> -y`` (headings and lane sides follow): highway-env draws +y downwards, so its
            roads are right-hand traffic on screen but left-hand traffic in a y-up frame; mirroring gives
            right-hand traffic in the stored (y-up, counter-clockwise) frame.
        both_sides: Each window is stored twice: as ``mirror_y`` says and reflected (:meth:`Scene.mirrored`, the
            id suffixed ``-mirrored``), i.e. the same traffic driving on the right and on the left. The mirrored
            copy costs no simulation; both copies share the focal agent.
        lane_speed_limit_prob: The probability that an episode draws ``lane_speed_limit`` (otherwise it keeps
            highway-env's limits and draws nothing more); ``1`` (the default) draws it for every episode.
    """

    env_id: str = "highway-v0"
    env_config: Mapping[str, Any] = field(default_factory=dict)
    record_hz: float = 10.0
    sim_substeps: int = 1
    episode_seconds: float | None = None
    warmup_seconds: float = 1.0
    history_seconds: float = 2.0
    future_seconds: float = 3.0
    window_stride_seconds: float = 1.0
    env_ranges: Mapping[str, Range] | None = None
    initial_speed_factor: Range = (0.85, 1.15)
    traffic_speed_factor: Range = (1.0, 1.0)
    lane_speed_limit: Range | None = None
    driver_mix: Mapping[str, float] = field(default_factory=_default_mix)
    drivers: Mapping[str, DriverProfile] = field(default_factory=_default_drivers)
    min_focal_distance: float = 2.0
    maneuver_focal_prob: float = 0.25
    drop_crash_windows: bool = True
    map_margin: float = 30.0
    lane_spacing: float = 2.0
    mirror_y: bool = True
    both_sides: bool = False
    lane_speed_limit_prob: float = 1.0

    def __post_init__(self) -> None:
        self.validate()

    # ------------------------------------------------------------------ derived values
    @property
    def defaults(self) -> EnvDefaults:
        """The family defaults of :attr:`env_id`."""
        return ENV_DEFAULTS.get(env_family(self.env_id), _FALLBACK_DEFAULTS)

    @property
    def history_steps(self) -> int:
        """Observed steps per scene, the current one included."""
        return int(round(self.history_seconds * self.record_hz))

    @property
    def future_steps(self) -> int:
        """Predicted steps per scene."""
        return int(round(self.future_seconds * self.record_hz))

    @property
    def window_steps(self) -> int:
        """Steps per scene."""
        return self.history_steps + self.future_steps

    @property
    def stride_steps(self) -> int:
        """Steps between window starts."""
        return max(1, int(round(self.window_stride_seconds * self.record_hz)))

    @property
    def episode_steps(self) -> int:
        """Recorded steps per episode (the first recorded state included)."""
        seconds = self.episode_seconds if self.episode_seconds is not None else self.defaults.episode_seconds
        return int(round(seconds * self.record_hz)) + 1

    @property
    def warmup_steps(self) -> int:
        """Record steps simulated before recording starts."""
        return int(round(self.warmup_seconds * self.record_hz))

    def resolved_env_config(self) -> dict[str, Any]:
        """The highway-env config of every episode (before the per-episode ranges)."""
        return {
            **self.defaults.env_config,
            **self.env_config,
            "simulation_frequency": _whole(self.record_hz * self.sim_substeps),
            "policy_frequency": _whole(self.record_hz),
        }

    def resolved_env_ranges(self) -> dict[str, Range]:
        """The per-episode ranges of highway-env config keys."""
        return dict(self.defaults.env_ranges if self.env_ranges is None else self.env_ranges)

    # ------------------------------------------------------------------ checks
    def validate(self) -> None:
        """Check the values.

        Raises:
            ValueError: Naming the field and what it must be.
        """
        if not isinstance(self.env_id, str) or not self.env_id:
            raise ValueError(f"HighwayConfig.env_id must be a highway-env id such as 'highway-v0', got {self.env_id!r}")
        positive = {
            "record_hz": self.record_hz,
            "history_seconds": self.history_seconds,
            "future_seconds": self.future_seconds,
            "window_stride_seconds": self.window_stride_seconds,
            "lane_spacing": self.lane_spacing,
        }
        for name, value in positive.items():
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise ValueError(f"HighwayConfig.{name} must be a positive number, got {value!r}")
        if self.episode_seconds is not None and not self.episode_seconds > 0:
            raise ValueError(f"HighwayConfig.episode_seconds must be positive or None, got {self.episode_seconds!r}")
        if self.warmup_seconds < 0 or self.map_margin < 0 or self.min_focal_distance < 0:
            raise ValueError("HighwayConfig.warmup_seconds, map_margin and min_focal_distance must be >= 0")
        if not isinstance(self.sim_substeps, int) or self.sim_substeps < 1:
            raise ValueError(f"HighwayConfig.sim_substeps must be an integer >= 1, got {self.sim_substeps!r}")
        if self.history_steps < 1 or self.future_steps < 1:
            raise ValueError(
                f"history_seconds and future_seconds must each cover at least one step at {self.record_hz} Hz, "
                f"got {self.history_seconds} s and {self.future_seconds} s"
            )
        if self.window_steps > self.episode_steps:
            raise ValueError(
                f"a window ({self.window_steps} steps) is longer than an episode ({self.episode_steps} steps): "
                "raise episode_seconds or lower history_seconds/future_seconds"
            )
        if not (isinstance(self.lane_speed_limit_prob, int | float) and 0.0 <= self.lane_speed_limit_prob <= 1.0):
            raise ValueError(
                f"HighwayConfig.lane_speed_limit_prob must lie in [0, 1], got {self.lane_speed_limit_prob!r}"
            )
        if not 0.0 <= self.maneuver_focal_prob <= 1.0:
            raise ValueError(f"HighwayConfig.maneuver_focal_prob must lie in [0, 1], got {self.maneuver_focal_prob!r}")
        self._validate_mix()
        low_traffic = self.traffic_speed_factor[0]
        if not (isinstance(low_traffic, int | float) and math.isfinite(low_traffic) and low_traffic > 0):
            raise ValueError(f"HighwayConfig.traffic_speed_factor must lie above 0, got {self.traffic_speed_factor!r}")
        if self.lane_speed_limit is not None:
            low_limit = self.lane_speed_limit[0]
            if not (isinstance(low_limit, int | float) and math.isfinite(low_limit) and low_limit > 0):
                raise ValueError(
                    f"HighwayConfig.lane_speed_limit must be None or a range above 0 m/s, got {self.lane_speed_limit!r}"
                )
        ranges = {
            "initial_speed_factor": self.initial_speed_factor,
            "traffic_speed_factor": self.traffic_speed_factor,
            **({} if self.lane_speed_limit is None else {"lane_speed_limit": self.lane_speed_limit}),
            **self.resolved_env_ranges(),
        }
        for kind, profile in self.drivers.items():
            ranges.update({f"drivers[{kind!r}].{k}": v for k, v in profile.parameter_ranges().items()})
            ranges[f"drivers[{kind!r}].target_speed_factor"] = profile.target_speed_factor
        for name, (low, high) in ranges.items():
            if not (math.isfinite(low) and math.isfinite(high) and low <= high):
                raise ValueError(
                    f"HighwayConfig range {name} must be finite (low, high) with low <= high, got {(low, high)}"
                )

    def _validate_mix(self) -> None:
        if not self.driver_mix:
            raise ValueError("HighwayConfig.driver_mix must name at least one driver kind")
        unknown = sorted(set(self.driver_mix) - set(self.drivers))
        if unknown:
            raise ValueError(
                f"HighwayConfig.driver_mix names unknown driver kinds {unknown}; known: {sorted(self.drivers)}"
            )
        fractions = list(self.driver_mix.values())
        if any(f < 0 for f in fractions) or not math.isclose(sum(fractions), 1.0, abs_tol=1e-6):
            raise ValueError(
                f"HighwayConfig.driver_mix fractions must be >= 0 and sum to 1, got {dict(self.driver_mix)} "
                f"(sum {sum(fractions):.6g})"
            )
