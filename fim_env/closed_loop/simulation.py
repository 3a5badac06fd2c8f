"""One seeded highway-env episode run record step by record step, set up exactly as the scene generator does.

:class:`LiveSimulation` follows :mod:`fim_env.scenes.highway` (same seeds from ``(seed, episode)``, per-episode
traffic from ``env_ranges``, the ego replaced by an autonomous IDM vehicle, randomised driver profiles, warm-up,
one ``env.step`` per record step, crashed vehicles and vehicles off their lane removed) and records with a
:class:`~fim_env.closed_loop.recorder.LiveRecorder`. On top of the generator it reports *which* vehicles
crashed or left the road at each step, and lets vehicles be replaced (prediction-driven traffic).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np

from fim_env.closed_loop.recorder import LiveRecorder
from fim_env.scenes.highway import _sample_ranges, _silence, make_env
from fim_env.scenes.highway_config import HighwayConfig
from fim_env.scenes.highway_drivers import (
    DriverAssigner,
    make_ego_autonomous,
    restore_idm_class_attributes,
    snapshot_idm_class_attributes,
)

__all__ = ["LiveSimulation", "StepEvents"]


class StepEvents(NamedTuple):
    """What happened in one record step.

    Attributes:
        step: The record step.
        crashed: Track indices of the vehicles that crashed (and were removed).
        offroad: Track indices of the vehicles that left the road sideways (more than 1 m off the side of their
            nearest lane; removed).
        exited: Track indices of the vehicles that drove past the end of a lane without successor, i.e. off the
            map (removed too; not a failure: roundabout-v0's exits end that way).
    """

    step: int
    crashed: tuple[int, ...]
    offroad: tuple[int, ...]
    exited: tuple[int, ...] = ()


class LiveSimulation:
    """A highway-env episode stepped at ``config.record_hz`` and recorded live.

    Args:
        config: The generator config (env id, rates, episode length, traffic, driver mix, ``mirror_y``).
        seed: Base seed.
        episode: Episode number (the episode's seeds come from ``(seed, episode)`` as in the generator).
        env: An env made by :func:`fim_env.scenes.highway.make_env` for ``config`` to reuse (closed by the caller);
            ``None`` makes one (closed by :meth:`close`).
        extra_steps: Record steps beyond ``config.episode_steps`` the recorder can hold.

    Raises:
        ValueError: For a bad config, seed or episode.
    """

    def __init__(
        self, config: HighwayConfig, *, seed: int, episode: int = 0, env: Any | None = None, extra_steps: int = 0
    ) -> None:
        if not isinstance(config, HighwayConfig):
            raise ValueError(f"config must be a HighwayConfig, got {type(config).__name__}")
        for name, value in (("seed", seed), ("episode", episode), ("extra_steps", extra_steps)):
            if not isinstance(value, int | np.integer) or value < 0:
                raise ValueError(f"{name} must be an integer >= 0, got {value!r}")
        self.config = config
        self.seed = int(seed)
        self.episode = int(episode)
        self._own_env = env is None
        self.env = make_env(config) if env is None else env
        self._saved = snapshot_idm_class_attributes()
        ss = np.random.SeedSequence([self.seed, self.episode])
        env_seed = int(ss.generate_state(1)[0])
        self.rng = np.random.default_rng(ss.spawn(1)[0])
        u = self.env.unwrapped
        self.sampled = _sample_ranges(config.resolved_env_ranges(), u.config, self.rng)
        u.reset(seed=env_seed, options={"config": {**config.resolved_env_config(), **self.sampled}})
        _silence(u)
        make_ego_autonomous(u)
        self.assigner = DriverAssigner(config, self.rng)
        for vehicle in u.road.vehicles:
            self.assigner.assign(vehicle)
        for _ in range(config.warmup_steps):
            self._advance_road()
        self.recorder = LiveRecorder(
            u.road,
            config.episode_steps + int(extra_steps),
            record_hz=config.record_hz,
            mirror_y=config.mirror_y,
            lane_spacing=config.lane_spacing,
            map_margin=config.map_margin,
            source=f"highway-env/{config.env_id}",
            scenario_id=f"{config.env_id}-s{self.seed}-e{self.episode}",
        )
        self.recorder.record(u.road)

    # ------------------------------------------------------------------ access
    @property
    def unwrapped(self) -> Any:
        """The unwrapped highway-env env."""
        return self.env.unwrapped

    @property
    def road(self) -> Any:
        """The env's road."""
        return self.env.unwrapped.road

    @property
    def ego(self) -> Any | None:
        """The ego (controlled) vehicle while it is on the road, else None."""
        u = self.env.unwrapped
        if not u.controlled_vehicles:
            return None
        ego = u.controlled_vehicles[0]
        return ego if ego in u.road.vehicles else None

    @property
    def step(self) -> int:
        """The last recorded step."""
        return self.recorder.step

    @property
    def last_step(self) -> int:
        """The last step of the episode (``config.episode_steps - 1``)."""
        return self.config.episode_steps - 1

    # ------------------------------------------------------------------ stepping
    def _advance_road(self) -> StepEvents:
        """``env.step(None)``, drivers for new vehicles, crashed and off-road vehicles removed (generator rules)."""
        u = self.env.unwrapped
        u.step(None)
        road = u.road
        for vehicle in road.vehicles:
            self.assigner.assign(vehicle)
        keep, crashed, offroad, exited = [], [], [], []
        for vehicle in road.vehicles:
            if vehicle.crashed:
                crashed.append(vehicle)
            elif vehicle.lane is None or vehicle.lane.on_lane(vehicle.position, margin=1.0):
                keep.append(vehicle)
            elif vehicle.lane.local_coordinates(vehicle.position)[0] >= vehicle.lane.length:
                exited.append(vehicle)  # the generator removes these too; here they are told apart
            else:
                offroad.append(vehicle)
        road.vehicles[:] = keep
        rec = getattr(self, "recorder", None)

        def tracks(vs: list[Any]) -> tuple[int, ...]:
            if rec is None:
                return ()
            return tuple(k for k in (rec.track_of(v) for v in vs) if k is not None)

        return StepEvents(-1 if rec is None else rec.step + 1, tracks(crashed), tracks(offroad), tracks(exited))

    def advance(self) -> StepEvents:
        """Simulate one record step and record it.

        Raises:
            RuntimeError: Past the recorder's capacity.
        """
        if self.recorder.step + 1 >= self.recorder.capacity:
            raise RuntimeError(f"the episode is over (step {self.recorder.step} of {self.recorder.capacity})")
        events = self._advance_road()
        self.recorder.record(self.road)
        return events

    def replace_vehicle(self, old: Any, new: Any) -> None:
        """Put ``new`` on the road in place of ``old``; its recording continues ``old``'s track.

        Raises:
            ValueError: If ``old`` is not on the road or is the ego vehicle.
        """
        vehicles = self.road.vehicles
        if old not in vehicles:
            raise ValueError("old: the vehicle to replace is not on the road")
        if old in self.env.unwrapped.controlled_vehicles:
            raise ValueError("old: the ego vehicle cannot be replaced")
        vehicles[vehicles.index(old)] = new
        self.recorder.alias(new, old)

    def close(self) -> None:
        """Restore highway-env's class attributes (and close the env if this object made it)."""
        restore_idm_class_attributes(self._saved)
        if self._own_env:
            self.env.close()

    def __enter__(self) -> LiveSimulation:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
