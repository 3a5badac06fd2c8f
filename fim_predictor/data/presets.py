"""Per-dataset sample settings (the FiM paper does not publish its grid; these are our documented defaults).

The grid must cover where agents go within the horizon: a demonstration clipped at the grid's edge teaches the
reward nothing about where it ends, and a GRT cannot plan beyond it. ``benchmarks/grid_coverage.py`` measures the
share of ground-truth endpoints outside each grid and of clipped demonstrations (figures in
``benchmarks/RESULTS.md``). The earlier grids of 2 m cells stay available as ``highway_2m`` and ``av2_2m``.
"""

from __future__ import annotations

from dataclasses import replace

from fim_env.grid import GridSpec
from fim_env.sample import SampleConfig

PRESETS: dict[str, SampleConfig] = {
    # Argoverse 2: 10 Hz, 5 s history, 6 s future. 48 x 32 cells of 3 m with the agent in row 8 see 118 m ahead
    # (6 s at 20 m/s), 25 m behind and +-48 m to the sides; 44 moves reach the far edge.
    "av2": SampleConfig(
        history_steps=50,
        future_steps=60,
        long_future_steps=60,
        demo_future_steps=60,
        max_agents=48,
        agent_radius=120.0,
        max_lanes=128,
        lane_points=10,
        lane_radius=120.0,
        grid=GridSpec(height=48, width=32, resolution=3.0, agent_cell=(8, 16)),
        plan_horizon=44,
        ogm_steps=6,
        ogm_stride=10,
    ),
    # nuScenes (via ScenarioNet) at its native 2 Hz: 4 past keyframes + current, 12 future (6 s). The grid
    # follows P2T's 25 x 25 cells of 2 m with the agent near the back.
    "nuscenes": SampleConfig(
        history_steps=5,
        future_steps=12,
        long_future_steps=12,
        demo_future_steps=12,
        max_agents=32,
        agent_radius=80.0,
        max_lanes=96,
        lane_points=10,
        lane_radius=80.0,
        grid=GridSpec(height=25, width=25, resolution=2.0, agent_cell=(5, 12)),
        plan_horizon=40,
        ogm_steps=6,
        ogm_stride=2,
    ),
    # highway-env at 10 Hz, 2 s history / 3 s future like Argoverse 1. 32 x 20 cells of 4 m (one cell per lane)
    # with the agent in row 4: 110 m ahead (a car at 30 m/s covers 90 m in 3 s), 18 m behind, 42 m to the right
    # and 38 m to the left (roundabout and intersection turns); 28 moves reach the far edge. On the quickstart
    # scenes 1.3% of 3 s endpoints lie outside it (55% outside highway_2m).
    "highway": SampleConfig(
        history_steps=20,
        future_steps=30,
        long_future_steps=30,
        demo_future_steps=30,
        max_agents=32,
        agent_radius=80.0,
        max_lanes=64,
        lane_points=10,
        lane_radius=80.0,
        grid=GridSpec(height=32, width=20, resolution=4.0, agent_cell=(4, 10)),
        plan_horizon=28,
        ogm_steps=6,
        ogm_stride=5,
    ),
}
# The grids before the ones above (issue 13), otherwise the same settings.
# AV2: 48 x 32 cells of 2 m, 71 m ahead.
PRESETS["av2_2m"] = replace(
    PRESETS["av2"],
    agent_radius=100.0,
    lane_radius=100.0,
    grid=GridSpec(height=48, width=32, resolution=2.0),
    plan_horizon=40,
)
# highway-env: 32 x 32 cells of 2 m (P2T's resolution), 47 m ahead.
PRESETS["highway_2m"] = replace(PRESETS["highway"], grid=GridSpec(height=32, width=32, resolution=2.0), plan_horizon=30)


def preset(name: str) -> SampleConfig:
    """The sample settings of a dataset preset.

    Raises:
        ValueError: For an unknown name.
    """
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; choose one of {sorted(PRESETS)}")
    return PRESETS[name]
