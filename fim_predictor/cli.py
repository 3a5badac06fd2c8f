"""The ``fim`` console script: one front for the toolkit's commands.

``fim demo`` renders scenes and their grid demonstrations; ``fim data ...`` is ``python -m fim_predictor.data``.
"""

from __future__ import annotations

import argparse
import sys

_COMMANDS = {
    "quickstart": ("fim_predictor.quickstart", "train a small FiM on highway-env, evaluate vs constant velocity, draw"),
    "demo": ("fim_predictor.demo", "generate highway-env scenes, read the real samples, save a picture"),
    "data": ("fim_predictor.data.cli", "build datasets into shards / inspect them"),
    "train": ("fim_predictor.train", "train FiM from a YAML config (configs/*.yaml); torchrun for DDP"),
    "evaluate": ("fim_predictor.evaluate", "metrics of a checkpoint on a dataset split vs constant velocity"),
    "predict": ("fim_predictor.predict", "predict one agent of a scene file: JSON + picture"),
    "calibrate": ("fim_predictor.temperature", "fit the temperature of a checkpoint's probabilities on held-out data"),
}


def main(argv: list[str] | None = None) -> int:
    """Dispatch ``fim COMMAND ...`` to the command's own ``main``; returns the exit status."""
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = argparse.ArgumentParser(
        prog="fim",
        description="FiM toolkit commands.",
        epilog="\n".join(f"  {name:<12}{help_}" for name, (_, help_) in _COMMANDS.items()),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("command", choices=sorted(_COMMANDS), help="run `fim COMMAND --help` for its options")
    if not argv or argv[0] in ("-h", "--help"):
        parser.print_help()
        return 0 if argv else 2
    args, rest = parser.parse_known_args(argv[:1])
    module = __import__(_COMMANDS[args.command][0], fromlist=["main"])
    return int(module.main(argv[1:] + rest) or 0)


if __name__ == "__main__":
    sys.exit(main())
