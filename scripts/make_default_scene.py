"""Generate the scene ``FiM-Grid-v0`` serves by default: ``fim_env/assets/default_scene.npz``.

One highway-env ``highway-v0`` window (10 Hz, 2 s history, 3 s future) whose focal vehicle changes lane in
its future, from a fixed seed, so the file is reproducible::

    .venv/bin/python scripts/make_default_scene.py [--out PATH] [--seed 7]

Map elements are cropped around the window's agents by the generator; the file stays far below 200 KB.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from fim_env.scenes.highway import HighwayConfig, focal_lane_changed, generate_scenes
from fim_env.scenes.scene_io import save_scene_npz

DEFAULT_OUT = Path(__file__).resolve().parent.parent / "fim_env" / "assets" / "default_scene.npz"


def make_default_scene(*, seed: int = 7, max_episodes: int = 8):
    """The first window of the seeded episodes whose focal vehicle changes lane (else the first window).

    Args:
        seed: Base seed of the generator.
        max_episodes: Episodes to try before falling back to the first window.

    Returns:
        The :class:`~fim_env.scenes.Scene`.
    """
    config = HighwayConfig(
        env_id="highway-v0",
        env_ranges={"vehicles_count": (12, 12), "vehicles_density": (1.2, 1.2), "lanes_count": (3, 3)},
        episode_seconds=12.0,
        maneuver_focal_prob=1.0,
        map_margin=40.0,
    )
    first = None
    for scene in generate_scenes(config, seed=seed, num_episodes=max_episodes):
        first = first or scene
        if focal_lane_changed(scene):
            return scene
    if first is None:
        raise RuntimeError("the generator produced no scene")
    return first


def main() -> None:
    """Command line entry point."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT, help="output .npz (default: %(default)s)")
    parser.add_argument("--seed", type=int, default=7, help="generator seed (default: %(default)s)")
    args = parser.parse_args()
    scene = make_default_scene(seed=args.seed)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    path = save_scene_npz(scene, args.out)
    print(
        f"wrote {path} ({path.stat().st_size / 1024:.1f} KB): {scene.source} {scene.scenario_id}, "
        f"{scene.num_agents} agents, {scene.num_steps} steps, {len(scene.map.lanes)} lanes, "
        f"focal {scene.focal_track_id} lane change: {focal_lane_changed(scene)}"
    )


if __name__ == "__main__":
    main()
