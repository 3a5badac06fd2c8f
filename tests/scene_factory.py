"""Small synthetic scenes for tests: straight lanes and agents at constant speed."""

from __future__ import annotations

import numpy as np

from fim_env.scenes import AgentType, LaneSegment, Scene, SceneMap


def straight_scene(
    *,
    num_agents: int = 3,
    steps: int = 50,
    current_index: int = 19,
    speed: float = 10.0,
    heading: float = 0.0,
    lanes: int = 3,
    rate: float = 10.0,
    seed: int = 0,
) -> Scene:
    """Agents driving along parallel straight lanes (4 m apart) rotated by ``heading``."""
    rng = np.random.default_rng(seed)
    t = np.arange(steps) / rate
    c, s = np.cos(heading), np.sin(heading)
    rot = np.array([[c, -s], [s, c]])
    lane_y = 4.0 * np.arange(lanes)
    x0 = rng.uniform(-20, 20, num_agents)
    y0 = lane_y[np.arange(num_agents) % lanes]
    local = np.stack([x0[:, None] + speed * t[None], np.broadcast_to(y0[:, None], (num_agents, steps))], axis=-1)
    positions = local @ rot.T + np.array([100.0, -50.0])
    vel = np.broadcast_to(np.array([speed, 0.0]) @ rot.T, (num_agents, steps, 2)).copy()
    map_lanes = tuple(
        LaneSegment(
            lane_id=str(k),
            centerline=np.stack([np.linspace(-100, 800, 91), np.full(91, y)], axis=1) @ rot.T
            + np.array([100.0, -50.0]),
            left_neighbor=str(k + 1) if k + 1 < lanes else None,
            right_neighbor=str(k - 1) if k > 0 else None,
        )
        for k, y in enumerate(lane_y)
    )
    return Scene(
        scenario_id="synthetic",
        source="test",
        frame_rate=rate,
        timestamps=t,
        current_index=current_index,
        track_ids=np.asarray([f"a{i}" for i in range(num_agents)]),
        agent_types=np.full(num_agents, int(AgentType.VEHICLE), np.int8),
        positions=positions,
        headings=np.full((num_agents, steps), heading),
        velocities=vel,
        valid=np.ones((num_agents, steps), bool),
        sizes=np.tile([4.5, 2.0], (num_agents, 1)),
        focal_index=0,
        target_indices=np.arange(num_agents, dtype=np.int64),
        map=SceneMap(lanes=map_lanes),
    )
