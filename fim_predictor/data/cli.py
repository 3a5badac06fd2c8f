"""``python -m fim_predictor.data``: build datasets into shards, inspect them, write demonstrations as Minari data."""

from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import asdict, replace
from functools import partial
from pathlib import Path

from fim_env.grid import GridSpec
from fim_env.sample import SampleConfig
from fim_predictor.data.builder import build_dataset
from fim_predictor.data.presets import PRESETS, preset
from fim_predictor.data.sources import SOURCES, SourceOptions, plan_units, unit_scenes

# The new real-data sources take the preset of the same rate and nearest horizons (Waymo: 10 Hz, 1.1 s + 8 s;
# INTERACTION and CommonRoad/NGSIM: 10 Hz, 1 s + 3 s or more); --preset and the step options override it.
# ScenarioNet holds datasets of both rates: its default follows the dataset of the first scenario found
# (:func:`default_preset`), nuScenes (2 Hz keyframes) or any 10 Hz one (Waymo, Argoverse 2, ...).
_DEFAULT_PRESET = {
    "av2": "av2",
    "scenarionet": "nuscenes",
    "highway": "highway",
    "waymo": "av2",
    "interaction": "highway",
    "commonroad": "highway",
}


def default_preset(source: str, inputs: list[str]) -> str:
    """The preset a build of ``source`` takes without ``--preset``.

    For ``scenarionet`` it is read from the first scenario file of ``inputs`` (sorted paths): ``"nuscenes"`` for a
    nuScenes scenario, ``"av2"`` (10 Hz, 2 s of history) for any other dataset; the table's ``"nuscenes"`` where no
    file can be read (the build then counts that file as bad).
    """
    if source != "scenarionet":
        return _DEFAULT_PRESET[source]
    units = plan_units(SourceOptions(source=source, inputs=tuple(inputs)))
    if units:
        from fim_env.scenes.scenarionet import load_scenarionet

        try:
            scene = load_scenarionet(units[0]["path"])
        except Exception:  # noqa: BLE001 (a bad first file is the build's to report, by name)
            return _DEFAULT_PRESET[source]
        return "nuscenes" if scene.source == "scenarionet/nuscenes" else "av2"
    return _DEFAULT_PRESET[source]


def _checkpoint_samples(value: str) -> SampleConfig:
    """The sample settings of a checkpoint file or shipped name: its preset's, with the model's steps and grid."""
    from fim_predictor.checkpoint import load_checkpoint
    from fim_predictor.inference import resolve_checkpoint

    return load_checkpoint(resolve_checkpoint(value)).config.sample_config()


def _positive_int(text: str) -> int:
    """An argparse type: an integer >= 1."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {value}")
    return value


def _grid(values: list[float]) -> GridSpec:
    """The ``--grid H W RES`` grid: whole cell counts >= 1 and a finite resolution > 0."""
    h, w, res = values
    for name, value in (("H", h), ("W", w)):
        if not (math.isfinite(value) and value == int(value) and value >= 1):
            raise ValueError(f"--grid {name} must be a whole number of cells >= 1, got {value:g}")
    if not (math.isfinite(res) and res > 0):
        raise ValueError(f"--grid RES must be a finite number of metres per cell > 0, got {res:g}")
    return GridSpec(height=int(h), width=int(w), resolution=res)


def _source_options(args: argparse.Namespace) -> SourceOptions:
    """The source of ``fim data build`` / ``fim data minari`` from their shared arguments."""
    return SourceOptions(
        source=args.source,
        inputs=tuple(args.input),
        targets=args.targets,
        env_ids=tuple(args.env_ids),
        episodes=args.episodes,
        seed=args.seed,
        episode_seconds=args.episode_seconds,
    )


def make_parser() -> argparse.ArgumentParser:
    """The argument parser (also used to render ``--help``)."""
    parser = argparse.ArgumentParser(prog="python -m fim_predictor.data", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)

    build = sub.add_parser("build", help="build a dataset into shards (resumable)")
    build.add_argument("--source", choices=SOURCES, required=True)
    build.add_argument("--input", nargs="*", default=[], help="files or folders (all sources but highway)")
    build.add_argument("--out", required=True, help="output folder; an unfinished build there is resumed")
    build.add_argument(
        "--preset",
        choices=sorted(PRESETS),
        help="sample settings (default: by source; ScenarioNet: by the dataset of its first scenario, nuscenes or av2)",
    )
    build.add_argument(
        "--checkpoint",
        help="take the sample settings a checkpoint expects (a path, or a shipped name: highway, real, nuscenes); "
        "the step and grid options still override them",
    )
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
    build.add_argument("--units-per-shard", type=_positive_int, default=16)
    build.add_argument("--workers", type=_positive_int, default=1)
    build.add_argument("--limit", type=_positive_int, help="use only the first N units")
    build.add_argument("--no-progress", action="store_true", help="hide the progress bar")

    info = sub.add_parser("info", help="summarise a built dataset")
    info.add_argument("root")

    mnr = sub.add_parser(
        "minari",
        help="write every target's demonstration as FiM-Grid-v0 episodes: Minari datasets NAME/{train,val,test}-v0",
        description="Write the demonstration path of every target of every scene as an episode of FiM-Grid-v0, "
        "in Minari datasets NAME/train-v0, NAME/val-v0 and NAME/test-v0 (split by file / generated episode); "
        "minari.load_dataset(id).recover_environment() rebuilds the env of the episodes (docs/guides/minari.md).",
    )
    mnr.add_argument("--source", choices=(*SOURCES, "files"), required=True, help="'files': any scene file format")
    mnr.add_argument("--input", nargs="*", default=[], help="files or folders (all sources but highway)")
    mnr.add_argument("--out", required=True, metavar="NAME", help="Minari namespace of the datasets")
    mnr.add_argument("--root", help="Minari datasets folder (default: $MINARI_DATASETS_PATH or ~/.minari/datasets)")
    mnr.add_argument("--split", default="0.8,0.1,0.1", help="train,val,test fractions of the files/episodes")
    mnr.add_argument("--seed", type=int, default=0, help="seed of the split draw (and of highway generation)")
    mnr.add_argument("--targets", choices=("focal", "all"), default="all")
    mnr.add_argument("--env-ids", nargs="*", default=list(SourceOptions.env_ids), help="highway-env ids (highway)")
    mnr.add_argument("--episodes", type=int, default=10, help="episodes per env id (highway)")
    mnr.add_argument("--episode-seconds", type=float, default=30.0, help="seconds per episode (highway)")
    mnr.add_argument("--preset", choices=sorted(PRESETS), help="grid, horizon and demo steps of a training preset")
    mnr.add_argument("--grid", nargs=3, type=float, metavar=("H", "W", "RES"), help="grid cells and metres/cell")
    mnr.add_argument("--horizon", type=_positive_int, help="moves per episode (env default 30)")
    mnr.add_argument("--demo-future-steps", type=_positive_int, help="future steps the demo uses (default: all)")
    mnr.add_argument("--observation", choices=("dict", "window", "cell"), default="dict")
    mnr.add_argument("--window-size", type=_positive_int, default=11, help="odd side of the egocentric window")
    mnr.add_argument("--block-offroad", action="store_true", help="off-road cells cannot be entered")
    mnr.add_argument("--terminate-at-goal", action="store_true", help="episodes end at the demonstration's end")
    mnr.add_argument("--overwrite", action="store_true", help="replace the namespace's datasets if they exist")
    mnr.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run the CLI; returns the exit status (0 ok, 2 bad input, 1 a build that failed or holds no samples)."""
    args = make_parser().parse_args(argv)
    if args.command == "info":
        return _info(Path(args.root))
    if args.command == "minari":
        return _minari(args)
    if args.checkpoint is not None:
        if args.preset is not None:
            print("error: --checkpoint and --preset both set the sample settings; give one", file=sys.stderr)
            return 2
        try:
            config = _checkpoint_samples(args.checkpoint)
        except (OSError, ValueError) as error:  # FileNotFoundError, CheckpointError
            print(f"error: --checkpoint {args.checkpoint}: {error}", file=sys.stderr)
            return 2
    else:
        if args.preset is None:
            args.preset = default_preset(args.source, list(args.input))
            if args.source == "scenarionet":
                print(
                    f"scenarionet: sample settings of preset {args.preset!r} (by the first scenario's dataset; "
                    "--preset sets another)",
                    file=sys.stderr,
                )
        config = preset(args.preset)
    overrides = {
        key: getattr(args, key)
        for key in ("history_steps", "future_steps", "long_future_steps", "demo_future_steps", "plan_horizon")
        if getattr(args, key) is not None
    }
    if args.future_steps is not None and args.long_future_steps is None:
        overrides["long_future_steps"] = max(args.future_steps, config.long_future_steps)
    try:
        if args.grid is not None:
            overrides["grid"] = _grid(args.grid)
        config = replace(config, **overrides)
        options = _source_options(args)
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
    except (OSError, RuntimeError) as error:  # disk full, read-only output, a worker killed
        print(f"error: {error}", file=sys.stderr)
        return 1
    print(json.dumps(asdict(summary), indent=1))
    if summary.samples == 0:
        print(
            f"error: the build in {summary.out} holds no samples (skipped: {summary.skipped or 'nothing'}; the "
            "shards/*.json records give examples)",
            file=sys.stderr,
        )
        return 1
    return 0


def _info(root: Path) -> int:
    index_path = root / "index.json"
    if not index_path.is_file():
        print(f"error: {index_path} does not exist (not a built dataset)", file=sys.stderr)
        return 2
    try:
        index = json.loads(index_path.read_text(encoding="utf-8"))
        source = index["options"]["source"]
    except (OSError, ValueError, KeyError, TypeError, RecursionError) as error:  # ValueError: bad JSON or UTF-8
        reason = f"missing key {error}" if isinstance(error, KeyError) else str(error)
        print(f"error: {index_path} is not a readable build index ({reason}); rebuild the folder", file=sys.stderr)
        return 2
    keys = ("complete", "units", "shards_done", "shards_planned", "samples", "skipped")
    print(json.dumps({k: index.get(k) for k in keys} | {"source": source}, indent=1))
    return 0


def _minari(args: argparse.Namespace) -> int:
    """``minari``: every target's demonstration as FiM-Grid-v0 episodes (:func:`fim_env.offline.export_minari`)."""
    from fim_env.offline import SceneUnit, export_minari, file_units, parse_fractions

    try:
        fractions = parse_fractions(args.split)
        missing = [p for p in args.input if not Path(p).exists()]
        if missing:
            raise ValueError(f"--input {missing[0]} does not exist (expected scene files or folders)")
        if args.source != "highway" and not args.input:
            raise ValueError(f"--source {args.source} needs --input files or folders")
        env_kwargs: dict = {"observation": args.observation, "window_size": args.window_size}
        if args.preset is not None:
            config = preset(args.preset)
            env_kwargs |= {"grid": config.grid, "horizon": config.plan_horizon}
            env_kwargs["demo_future_steps"] = config.demo_future_steps
        if args.grid is not None:
            env_kwargs["grid"] = _grid(args.grid)
        for key in ("horizon", "demo_future_steps"):
            if getattr(args, key) is not None:
                env_kwargs[key] = getattr(args, key)
        if args.block_offroad:
            env_kwargs["block_offroad"] = True
        if args.terminate_at_goal:
            env_kwargs["terminate_at_goal"] = True
        if args.source == "files":
            units = file_units(args.input, targets=args.targets)
            source = f"files {args.input}"
        else:
            options = _source_options(args)
            units = [SceneUnit(_unit_name(unit), partial(_unit_pairs, options, unit)) for unit in plan_units(options)]
            source = json.dumps(options.as_dict())
            if not units:
                raise ValueError(f"no {args.source} files found in {args.input}")
        summary = export_minari(
            units,
            name=args.out,
            root=args.root,
            fractions=fractions,
            seed=args.seed,
            env_kwargs=env_kwargs,
            overwrite=args.overwrite,
            source=source,
            progress=not args.no_progress,
        )
    except ValueError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    except (OSError, RuntimeError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    print(json.dumps(asdict(summary), indent=1))
    if not summary.datasets:
        print(
            f"error: no episodes written (skipped units: {summary.skipped_units or 'none'}, targets: "
            f"{summary.skipped_targets or 'none'})",
            file=sys.stderr,
        )
        return 1
    return 0


def _unit_name(unit: dict) -> str:
    """A unit of :func:`plan_units` in words: its path, or ``"<env id> episode <e> seed <s>"``."""
    return unit["path"] if "path" in unit else f"{unit['env_id']} episode {unit['episode']} seed {unit['seed']}"


def _unit_pairs(options: SourceOptions, unit: dict) -> list:
    """The ``(scene, target indices)`` pairs of one unit (:func:`unit_scenes`), read at once."""
    return list(unit_scenes(options, unit))
