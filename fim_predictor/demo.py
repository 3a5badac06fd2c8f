"""``fim demo``: generate highway-env scenes, read the real samples, draw them with their grid demonstrations.

Each panel shows one scene around its focal agent (lanes, histories, current boxes, futures) and, on top, the
planning grid of the focal agent with the 8-connected demonstration path the grid MDP learns from. Needs no
data: the highway-env scenes are generated on the spot; the real Argoverse 2 and nuScenes samples are added
when the shared data folder is found (``--data`` or ``$FIM_SHARED_DATA`` or ``../shared/data``).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

from fim_env.errors import FiMDataError
from fim_env.geometry import to_local, to_world
from fim_env.grid import GridSpec, demo_path
from fim_env.plotting import plot_scene
from fim_env.scenes import HighwayConfig, Scene, generate_scenes, load_av2, load_scenarionet, nuscenes_windows

HIGHWAY_ENVS = ("highway-v0", "merge-v0", "roundabout-v0", "intersection-v0")


def make_parser() -> argparse.ArgumentParser:
    """The argument parser."""
    parser = argparse.ArgumentParser(prog="fim demo", description=__doc__)
    parser.add_argument("--out", default="outputs/demo", help="output folder (default: outputs/demo)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--data", help="shared real-data folder (default: $FIM_SHARED_DATA or ../shared/data)")
    return parser


def find_data(explicit: str | None) -> Path | None:
    """The real-data folder, or ``None`` when there is none."""
    candidates = [explicit, os.environ.get("FIM_SHARED_DATA"), Path(__file__).resolve().parents[2] / "shared" / "data"]
    for candidate in candidates:
        if candidate and Path(candidate).is_dir():
            return Path(candidate)
    return None


def demo_scenes(seed: int, data: Path | None) -> list[tuple[str, Scene, GridSpec]]:
    """``(title, scene, grid)`` for every panel."""
    panels = []
    for env_id in HIGHWAY_ENVS:
        config = HighwayConfig(env_id=env_id, maneuver_focal_prob=1.0)
        scene = next(iter(generate_scenes(config, seed=seed, num_episodes=3)))
        panels.append((f"highway-env {env_id}", scene, GridSpec(32, 32, 2.0)))
    if data is not None:
        for parquet in sorted((data / "argoverse2" / "forecasting_scenarios").glob("*/scenario_*.parquet"))[:1]:
            panels.append(("Argoverse 2 (real)", load_av2(parquet), GridSpec(48, 32, 2.0)))
        for pkl in sorted((data / "nuscenes_scenarionet").glob("*/*.pkl"))[:1]:
            windows = nuscenes_windows(load_scenarionet(pkl))
            panels.append(("nuScenes via ScenarioNet (real, 2 Hz)", windows[len(windows) // 2], GridSpec(25, 25, 2.0)))
    return panels


def draw_panel(ax, title: str, scene: Scene, grid: GridSpec) -> int:  # noqa: ANN001 - a matplotlib Axes
    """Draw one scene and its focal agent's grid and demonstration path; returns the path's moves."""
    from matplotlib.patches import Polygon

    f, cur = scene.focal_index, scene.current_index
    origin, theta = scene.positions[f, cur], float(scene.headings[f, cur])
    extent = max(grid.extent[1], -grid.extent[2]) + 10.0
    plot_scene(scene, ax, radius=extent)
    x0, x1, y0, y1 = grid.extent
    corners = to_world(np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]]), origin, theta)
    ax.add_patch(Polygon(corners, closed=True, fill=False, edgecolor="tab:red", lw=0.8, ls=":", zorder=5))
    future = scene.positions[f, cur + 1 :][scene.valid[f, cur + 1 :]]
    cells, length = demo_path(grid, to_local(future, origin, theta), horizon=grid.height + grid.width)
    path = to_world(grid.cells_to_metres(cells[: length + 1]), origin, theta)
    half = grid.resolution / 2
    square = np.array([[-half, -half], [half, -half], [half, half], [-half, half]])
    for centre in grid.cells_to_metres(cells[: length + 1]):
        ax.add_patch(
            Polygon(to_world(centre + square, origin, theta), closed=True, facecolor="tab:red", alpha=0.18, zorder=4)
        )
    ax.plot(path[:, 0], path[:, 1], color="tab:red", lw=0.8, zorder=6)
    ax.set_title(f"{title}\n{scene.num_agents} agents, {len(scene.map.lanes)} lanes, demo {length} moves", fontsize=8)
    return length


def main(argv: list[str] | None = None) -> int:
    """Run the demo; returns the exit status."""
    args = make_parser().parse_args(argv)
    from matplotlib.figure import Figure

    start = time.perf_counter()
    data = find_data(args.data)
    try:
        panels = demo_scenes(args.seed, data)
    except FiMDataError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    cols = 3
    rows = (len(panels) + cols - 1) // cols
    fig = Figure(figsize=(5 * cols, 5 * rows), dpi=110)
    for k, (title, scene, grid) in enumerate(panels):
        length = draw_panel(fig.add_subplot(rows, cols, k + 1), title, scene, grid)
        print(f"{title:<40} {scene.scenario_id:<44} agents {scene.num_agents:>3}  lanes {len(scene.map.lanes):>4}"
              f"  demo moves {length}")  # fmt: skip
    fig.tight_layout()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    target = out / "scenes.png"
    tmp = out / ".scenes.png.tmp"
    fig.savefig(tmp, format="png")
    os.replace(tmp, target)
    if data is None:
        print("note: the shared real-data folder was not found; only highway-env scenes are shown (use --data)")
    print(f"wrote {target} ({len(panels)} scenes) in {time.perf_counter() - start:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
