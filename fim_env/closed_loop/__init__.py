"""Closed-loop sanity checks of a trajectory predictor in highway-env's own scenarios.

- :func:`run_online_prediction` (part 1): predict live every second, score each prediction once its future has
  happened, beside any other predictor (constant velocity) on the same moments.
- :func:`run_traffic` (part 2): some of highway-env's IDM vehicles replaced by vehicles that track the
  predictor's most probable trajectory, re-planned every second (:class:`ReplayPredictor`, the true future of
  the all-IDM run, checks the tracking controller).
- :class:`SceneRewardWrapper` (part 3): a highway-env task whose reward adds a bonus from the learned reward map
  of the ego vehicle's current scene (for SB3 agents); :func:`run_driving_episode` scores a policy on it.

``fim_env`` does not import ``fim_predictor``: predictors and reward sources are protocols
(:class:`TrajectoryPredictor`, :class:`RewardMapSource`); :mod:`fim_predictor.online` adapts a FiM checkpoint.
Live states are converted with the scene generator's recording (:class:`LiveRecorder`, :class:`LiveSimulation`).
"""

from fim_env.closed_loop.driving import DrivingEpisode, DrivingSummary, run_driving_episode, summarise_driving
from fim_env.closed_loop.online import OnlineConfig, OnlineEpisode, PredictionRecord, run_online_prediction
from fim_env.closed_loop.protocol import Forecast, RewardMapSource, TrajectoryPredictor, check_timing
from fim_env.closed_loop.recorder import LiveRecorder
from fim_env.closed_loop.replay import ReplayPredictor
from fim_env.closed_loop.reward import SceneRewardConfig, SceneRewardWrapper, reached_cell_bonus
from fim_env.closed_loop.simulation import LiveSimulation, StepEvents
from fim_env.closed_loop.traffic import (
    TrafficConfig,
    TrafficEpisode,
    TrafficSummary,
    VehicleStats,
    run_traffic,
    summarise_traffic,
)
from fim_env.closed_loop.vehicle import TrackerConfig, follower_class, make_follower

__all__ = [
    "DrivingEpisode",
    "DrivingSummary",
    "Forecast",
    "LiveRecorder",
    "LiveSimulation",
    "OnlineConfig",
    "OnlineEpisode",
    "PredictionRecord",
    "ReplayPredictor",
    "RewardMapSource",
    "SceneRewardConfig",
    "SceneRewardWrapper",
    "StepEvents",
    "TrackerConfig",
    "TrafficConfig",
    "TrafficEpisode",
    "TrafficSummary",
    "TrajectoryPredictor",
    "VehicleStats",
    "check_timing",
    "follower_class",
    "make_follower",
    "reached_cell_bonus",
    "run_driving_episode",
    "run_online_prediction",
    "run_traffic",
    "summarise_driving",
    "summarise_traffic",
]
