"""Episodes of a driving policy on a highway-env task: return under the default reward, collision, speed."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import gymnasium as gym
import numpy as np

__all__ = ["DrivingEpisode", "DrivingSummary", "run_driving_episode", "summarise_driving"]


class DrivingEpisode(NamedTuple):
    """One episode of a policy.

    Attributes:
        seed: The reset seed.
        default_return: Sum of the env's own (default) reward (``info["default_reward"]`` where the env is a
            :class:`~fim_env.closed_loop.reward.SceneRewardWrapper`, else the step reward).
        bonus_return: Sum of the reward-map bonus (``info["fim_bonus"]``; 0 without one).
        bonus_std: Standard deviation of the per-step bonus within the episode.
        crashed: The ego vehicle crashed.
        mean_speed: Mean ego speed over the decision steps [m/s].
        steps: Decision steps.
    """

    seed: int
    default_return: float
    bonus_return: float
    bonus_std: float
    crashed: bool
    mean_speed: float
    steps: int


def run_driving_episode(env: gym.Env, policy: Callable[[Any], Any], *, seed: int) -> DrivingEpisode:
    """Run ``policy`` (observation -> action) for one episode from ``env.reset(seed=seed)``."""
    obs, _ = env.reset(seed=int(seed))
    total = 0.0
    speeds: list[float] = []
    bonuses: list[float] = []
    done = False
    steps = 0
    while not done:
        obs, reward, terminated, truncated, info = env.step(policy(obs))
        total += float(info.get("default_reward", reward))
        bonuses.append(float(info.get("fim_bonus", 0.0)))
        speeds.append(float(env.unwrapped.vehicle.speed))
        steps += 1
        done = terminated or truncated
    crashed = bool(env.unwrapped.vehicle.crashed)
    return DrivingEpisode(
        seed=int(seed),
        default_return=total,
        bonus_return=float(np.sum(bonuses)),
        bonus_std=float(np.std(bonuses)) if bonuses else 0.0,
        crashed=crashed,
        mean_speed=float(np.mean(speeds)) if speeds else 0.0,
        steps=steps,
    )


class DrivingSummary(NamedTuple):
    """Means over episodes.

    Attributes:
        episodes: Episodes.
        default_return: Mean return under the default reward.
        bonus_return: Mean summed bonus.
        bonus_std: Mean within-episode standard deviation of the per-step bonus.
        collision_rate: Fraction of episodes in which the ego crashed.
        mean_speed: Mean of the episodes' mean speeds [m/s].
        steps: Mean decision steps per episode.
    """

    episodes: int
    default_return: float
    bonus_return: float
    bonus_std: float
    collision_rate: float
    mean_speed: float
    steps: float


def summarise_driving(episodes: Sequence[DrivingEpisode]) -> DrivingSummary:
    """The :class:`DrivingSummary` of some episodes.

    Raises:
        ValueError: If there are none.
    """
    if not episodes:
        raise ValueError("episodes: give at least one episode")
    return DrivingSummary(
        episodes=len(episodes),
        default_return=float(np.mean([e.default_return for e in episodes])),
        bonus_return=float(np.mean([e.bonus_return for e in episodes])),
        bonus_std=float(np.mean([e.bonus_std for e in episodes])),
        collision_rate=float(np.mean([e.crashed for e in episodes])),
        mean_speed=float(np.mean([e.mean_speed for e in episodes])),
        steps=float(np.mean([e.steps for e in episodes])),
    )
