"""Does the planning grid see where the agents go? Coverage of the highway-env futures by each grid preset.

For every grid below and every generated scene's focal agent (highway, merge, roundabout, intersection; fixed
seeds, 10 Hz, the 3 s and the 6 s future), in the agent's frame:

* ``endpoint outside``: the ground-truth position at the horizon lies off the grid;
* ``demo clipped``: the rasterised demonstration leaves the grid before the horizon (the reward then learns
  nothing about where it ends), or needs more moves than ``plan_horizon`` (cut at the horizon);
* ``demo ends on edge``: its last cell is on the grid border (what a clipped demonstration looks like to the IRL);
* ``moves``: the median and 95th percentile of the demonstration's moves.

    .venv/bin/python benchmarks/grid_coverage.py                  # 400 scenes per future, ~2 min on 2 cores
    .venv/bin/python benchmarks/grid_coverage.py --episodes 2     # smoke run
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

from benchmarks._common import HIGHWAY_ENVS, utc_stamp
from fim_env.geometry import to_local
from fim_env.grid import GridSpec, demo_path, rasterize_path
from fim_env.scenes import HighwayConfig, generate_scenes
from fim_predictor.data.presets import PRESETS

# (name, grid, plan horizon): the presets, and a longer grid for a 6 s horizon at highway speeds
GRIDS: dict[str, tuple[GridSpec, int]] = {
    "highway_2m (before)": (PRESETS["highway_2m"].grid, PRESETS["highway_2m"].plan_horizon),
    "highway": (PRESETS["highway"].grid, PRESETS["highway"].plan_horizon),
    "48 x 20 of 4 m (6 s)": (GridSpec(height=48, width=20, resolution=4.0, agent_cell=(4, 10)), 44),
}


def focal_futures(future_seconds: float, episodes: int, seed: int) -> list[np.ndarray]:
    """``[T, 2]`` future of each window's focal agent in its own frame (valid steps only)."""
    out = []
    for k, env_id in enumerate(HIGHWAY_ENVS):
        config = HighwayConfig(env_id=env_id, future_seconds=future_seconds, maneuver_focal_prob=0.25)
        for scene in generate_scenes(config, seed=seed + k, num_episodes=episodes):
            f, cur = scene.focal_index, scene.current_index
            origin, theta = scene.positions[f, cur], float(scene.headings[f, cur])
            steps = slice(cur + 1, scene.num_steps)
            valid = scene.valid[f, steps]
            out.append(to_local(scene.positions[f, steps], origin, theta)[valid])
    return out


def coverage(futures: list[np.ndarray], grid: GridSpec, horizon: int) -> dict[str, float]:
    """The shares described in the module docstring."""
    outside = clipped = edge = 0
    moves = []
    for fut in futures:
        end = grid.metres_to_cells(fut[-1])
        outside += not bool(grid.contains(end))
        path = rasterize_path(grid, fut)
        cells, length = demo_path(grid, fut, horizon=horizon)
        left_grid = not bool(grid.contains(grid.metres_to_cells(fut)).all())
        clipped += left_grid or len(path) - 1 > horizon
        i, j = cells[-1]
        edge += i in (0, grid.height - 1) or j in (0, grid.width - 1)
        moves.append(length)
    n = max(1, len(futures))
    return {
        "samples": len(futures),
        "endpoint_outside": outside / n,
        "demo_clipped": clipped / n,
        "demo_on_edge": edge / n,
        "moves_median": float(np.median(moves)) if moves else float("nan"),
        "moves_p95": float(np.percentile(moves, 95)) if moves else float("nan"),
        "cells": grid.height * grid.width,
    }


def main(argv: list[str] | None = None) -> int:
    """Print the coverage table (markdown) and the figures as JSON."""
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes", type=int, default=12, help="episodes per env id and future length")
    ap.add_argument("--seed", type=int, default=7000)
    args = ap.parse_args(argv)
    rows = []
    for seconds in (3.0, 6.0):
        futures = focal_futures(seconds, args.episodes, args.seed)
        for name, (grid, horizon) in GRIDS.items():
            rows.append({"future_s": seconds, "grid": name, **coverage(futures, grid, horizon)})
    head = ["future", "grid", "cells", "samples", "endpoint outside", "demo clipped", "demo ends on edge", "moves"]
    print("| " + " | ".join(head) + " (median / p95) |")
    print("| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: |")
    for r in rows:
        shares = " | ".join(f"{100 * r[k]:.1f}%" for k in ("endpoint_outside", "demo_clipped", "demo_on_edge"))
        moves = f"{r['moves_median']:.0f} / {r['moves_p95']:.0f}"
        print(f"| {r['future_s']:.0f} s | {r['grid']} | {r['cells']} | {r['samples']} | {shares} | {moves} |")
    print(json.dumps({"date": utc_stamp(), "rows": rows}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
