"""Per-dataset sample settings (the FiM paper does not publish its grid; these are our documented defaults)."""

from __future__ import annotations

from fim_env.grid import GridSpec
from fim_env.sample import SampleConfig

PRESETS: dict[str, SampleConfig] = {
    # Argoverse 2: 10 Hz, 5 s history, 6 s future. A 48 x 32 grid of 2 m sees 71 m ahead, 25 m behind and
    # +-32 m to the sides, enough for 6 s at urban speeds; 40 moves reach the far edge.
    "av2": SampleConfig(
        history_steps=50,
        future_steps=60,
        long_future_steps=60,
        demo_future_steps=60,
        max_agents=48,
        agent_radius=100.0,
        max_lanes=128,
        lane_points=10,
        lane_radius=100.0,
        grid=GridSpec(height=48, width=32, resolution=2.0),
        plan_horizon=40,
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
    # highway-env at 10 Hz, 2 s history / 3 s future like Argoverse 1.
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
        grid=GridSpec(height=32, width=32, resolution=2.0),
        plan_horizon=30,
        ogm_steps=6,
        ogm_stride=5,
    ),
}


def preset(name: str) -> SampleConfig:
    """The sample settings of a dataset preset.

    Raises:
        ValueError: For an unknown name.
    """
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; choose one of {sorted(PRESETS)}")
    return PRESETS[name]
