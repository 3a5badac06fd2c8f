"""``python -m fim_predictor.train``: train FiM from a YAML config (also ``fim train``; ``torchrun`` for DDP).

Examples::

    python -m fim_predictor.train --config configs/highway.yaml --out runs/highway
    python -m fim_predictor.train --config configs/highway.yaml --set train.epochs=2 log.tensorboard=false
    python -m fim_predictor.train --config configs/highway.yaml --out runs/highway --resume auto
    python -m fim_predictor.train --config configs/bench_nuscenes.yaml --init-from fim_predictor/assets/fim_highway.pt \
        --set data.train=data/ns_train data.val=data/ns_val
    torchrun --nproc_per_node 2 -m fim_predictor.train --config configs/av2.yaml --out runs/av2
"""

from __future__ import annotations

import argparse
import json
import sys

from fim_predictor.checkpoint import CheckpointError
from fim_predictor.training.config import ConfigError, dump, load_config

__all__ = ["main", "make_parser"]


def make_parser() -> argparse.ArgumentParser:
    """The argument parser (also renders ``--help``)."""
    parser = argparse.ArgumentParser(
        prog="python -m fim_predictor.train",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--config", help="YAML config (see configs/); default: the built-in highway defaults")
    parser.add_argument(
        "--set",
        nargs="*",
        default=[],
        metavar="KEY=VALUE",
        help="override config keys, values parsed as YAML (train.epochs=3 log.tensorboard=false model.grid.height=48)",
    )
    parser.add_argument("--resume", metavar="PATH|auto", help="continue from a checkpoint, or auto: <out>/last.pt")
    parser.add_argument(
        "--init-from",
        metavar="PATH",
        help="initialise the weights from another checkpoint (every tensor whose name and shape match; the rest "
        "stay at init and are listed); sets train.init_from. Training starts at step 0 (unlike --resume)",
    )
    parser.add_argument("--out", help="run folder (overrides the config's `out`)")
    parser.add_argument("--print-config", action="store_true", help="print the resolved config and exit")
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run the CLI; returns the exit status (0 ok, 2 bad input, 1 training failure)."""
    args = make_parser().parse_args(argv)
    overrides = list(args.set)
    if args.out:
        overrides.append(f"out={json.dumps(args.out)}")
    if args.init_from:
        overrides.append(f"train.init_from={json.dumps(args.init_from)}")
    try:
        config = load_config(args.config, overrides)
    except ConfigError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    if args.print_config:
        print(dump(config), end="")
        return 0
    from fim_predictor.training.data import EmptySplitError
    from fim_predictor.training.trainer import NonFiniteLossError, train

    try:
        result = train(config, resume=args.resume)
    except (ConfigError, CheckpointError, EmptySplitError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    except NonFiniteLossError as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    except ValueError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    except OSError as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    summary = {k: v for k, v in result.__dict__.items() if k != "metrics"}
    print(json.dumps(summary | {"metrics": {k: round(v, 4) for k, v in result.metrics.items()}}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
