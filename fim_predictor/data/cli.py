"""``python -m fim_predictor.data``: build datasets into shards and inspect them."""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import asdict, replace
from pathlib import Path

from fim_env.grid import GridSpec
from fim_predictor.data.builder import build_dataset
from fim_predictor.data.presets import PRESETS, preset
from fim_predictor.data.sources import SOURCES, SourceOptions

_DEFAULT_PRESET = {"av2": "av2", "scenarionet": "nuscenes", "highway": "highway"}


def make_parser() -> argparse.ArgumentParser:
    """The argument parser (also used to render ``--help``)."""
    parser = argparse.ArgumentParser(prog="python -m fim_predictor.data", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)

    build = sub.add_parser("build", help="build a dataset into shards (resumable)")
    build.add_argument("--source", choices=SOURCES, required=True)
    build.add_argument("--input", nargs="*", default=[], help="files or folders (av2, scenarionet)")
    build.add_argument("--out", required=True, help="output folder; an unfinished build there is resumed")
    build.add_argument("--preset", choices=sorted(PRESETS), help="sample settings (default: by source)")
    build.add_argument("--targets", choices=("focal", "all"), default="focal")
    build.add_argument("--env-ids", nargs="*", default=list(SourceOptions.env_ids), help="highway-env ids (highway)")
    build.add_argument("--episodes", type=int, default=10, help="episodes per env id (highway)")
    build.add_argument("--episode-seconds", type=float, default=30.0, help="seconds per episode (highway)")
    build.add_argument("--seed", type=int, default=0)
    build.add_argument("--history-steps", type=int)
    build.add_argument("--future-steps", type=int)
    build.add_argument("--long-future-steps", type=int)
    build.add_argument("--demo-future-steps", type=int, help="future steps the demo path uses (GRT-S/M/L)")
    build.add_argument("--grid", nargs=3, type=float, metavar=("H", "W", "RES"), help="grid cells and metres/cell")
    build.add_argument("--plan-horizon", type=int)
    build.add_argument("--units-per-shard", type=int, default=16)
    build.add_argument("--workers", type=int, default=1)
    build.add_argument("--limit", type=int, help="use only the first N units")
    build.add_argument("--no-progress", action="store_true", help="hide the progress bar")

    info = sub.add_parser("info", help="summarise a built dataset")
    info.add_argument("root")
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run the CLI; returns the exit status."""
    args = make_parser().parse_args(argv)
    if args.command == "info":
        return _info(Path(args.root))
    config = preset(args.preset or _DEFAULT_PRESET[args.source])
    overrides = {
        key: getattr(args, key)
        for key in ("history_steps", "future_steps", "long_future_steps", "demo_future_steps", "plan_horizon")
        if getattr(args, key) is not None
    }
    if args.future_steps is not None and args.long_future_steps is None:
        overrides["long_future_steps"] = max(args.future_steps, config.long_future_steps)
    if args.grid is not None:
        h, w, res = args.grid
        overrides["grid"] = GridSpec(height=int(h), width=int(w), resolution=res)
    try:
        config = replace(config, **overrides)
        options = SourceOptions(
            source=args.source,
            inputs=tuple(args.input),
            targets=args.targets,
            env_ids=tuple(args.env_ids),
            episodes=args.episodes,
            seed=args.seed,
            episode_seconds=args.episode_seconds,
        )
        summary = build_dataset(
            options,
            config,
            args.out,
            units_per_shard=args.units_per_shard,
            workers=args.workers,
            limit=args.limit,
            progress=not args.no_progress,
        )
    except ValueError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    print(json.dumps(asdict(summary), indent=1))
    return 0


def _info(root: Path) -> int:
    index_path = root / "index.json"
    if not index_path.exists():
        print(f"error: {index_path} does not exist (not a built dataset)", file=sys.stderr)
        return 2
    index = json.loads(index_path.read_text())
    keys = ("complete", "units", "shards_done", "shards_planned", "samples", "skipped")
    print(json.dumps({k: index.get(k) for k in keys} | {"source": index["options"]["source"]}, indent=1))
    return 0
