"""Speed and behaviour of the highway-env scene generator, per env.

Prints, per env: scenes/second (wall clock, ``workers`` processes, process start included), the fraction of
windows whose focal agent changes lane / turns (|heading change| > 20 deg over the future) / either, and the
constant-velocity FDE and miss rate (FDE > 2 m) of the focal agent over the future.

    .venv/bin/python benchmarks/highway_scenes_speed.py --scenes 400 --workers 2
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from benchmarks._common import HIGHWAY_ENVS, machine_line
from fim_env.geometry import wrap_angle
from fim_env.scenes.highway import HighwayConfig, focal_lane_changed, generate_many


def focal_turned(scene, threshold_deg: float = 20.0) -> bool:
    f, c = scene.focal_index, scene.current_index
    return bool(abs(wrap_angle(scene.headings[f, -1] - scene.headings[f, c])) > np.radians(threshold_deg))


def cv_fde(scene) -> float:
    f, c = scene.focal_index, scene.current_index
    horizon = (scene.num_steps - 1 - c) / scene.frame_rate
    guess = scene.positions[f, c] + scene.velocities[f, c] * horizon
    return float(np.linalg.norm(guess - scene.positions[f, -1]))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--scenes", type=int, default=200, help="scenes per env")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--envs", nargs="+", default=list(HIGHWAY_ENVS))
    parser.add_argument("--maneuver-prob", type=float, default=None, help="override maneuver_focal_prob")
    parser.add_argument("--vehicles", type=int, nargs=2, default=None, help="highway vehicles_count range")
    args = parser.parse_args()
    print(f"{machine_line()}, workers={args.workers}")
    header = f"{'env':18s} {'scenes':>6s} {'sec':>6s} {'scenes/s':>8s} {'agents':>6s} {'lanechg':>7s} {'turn':>6s}"
    header += f" {'either':>6s} {'cvFDE':>6s} {'miss':>6s} {'crash/ep':>8s}"
    print(header)
    for env_id in args.envs:
        kwargs = {} if args.maneuver_prob is None else {"maneuver_focal_prob": args.maneuver_prob}
        if args.vehicles and env_id.startswith("highway"):
            kwargs["env_ranges"] = {"vehicles_count": tuple(args.vehicles), "lanes_count": (3, 4)}
        config = HighwayConfig(env_id=env_id, **kwargs)
        t0 = time.perf_counter()
        scenes = generate_many(config, seed=args.seed, num_scenes=args.scenes, workers=args.workers)
        dt = time.perf_counter() - t0
        lc = np.array([focal_lane_changed(s) for s in scenes])
        turn = np.array([focal_turned(s) for s in scenes])
        fde = np.array([cv_fde(s) for s in scenes])
        agents = np.mean([s.num_agents for s in scenes])
        crashes = {s.metadata["episode"]: s.metadata["crashes_in_episode"] for s in scenes}
        print(
            f"{env_id:18s} {len(scenes):6d} {dt:6.1f} {len(scenes) / dt:8.1f} {agents:6.1f} {lc.mean():7.1%} "
            f"{turn.mean():6.1%} {(lc | turn).mean():6.1%} {fde.mean():6.2f} {(fde > 2).mean():6.1%} "
            f"{np.mean(list(crashes.values())):8.2f}"
        )


if __name__ == "__main__":
    main()
