"""What the benchmark scripts share: the repository's paths, the machine a figure was measured on, RESULTS.md.

Import it as ``benchmarks._common``. ``benchmarks`` is a package of the install (``scripts/install.sh`` installs the
checkout in editable mode), so every script runs as a module, ``python -m benchmarks.<name>``, or as a file,
``python benchmarks/<name>.py``, from anywhere, and none edits ``sys.path``. An explicit ``PYTHONPATH`` still wins
over the install (``train_speed.py`` runs a worker on an earlier commit's packages that way).

This module imports no ``fim_*`` package at import time (the predictor helpers import theirs when called), so a
script that runs another checkout's packages can use it too.
"""

from __future__ import annotations

import datetime
import json
import os
import platform
import subprocess
import sys
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch

if TYPE_CHECKING:
    from fim_predictor.data.dataset import Batch

__all__ = [
    "BENCHMARKS",
    "HIGHWAY_ENVS",
    "RESULTS",
    "ROOT",
    "Predictor",
    "append_results",
    "baseline_predictors",
    "command_line",
    "cpu_name",
    "describe_machine",
    "git_state",
    "load_average",
    "machine_info",
    "machine_line",
    "model_predictor",
    "shared_data_root",
    "utc_stamp",
    "write_report",
]

ROOT = Path(__file__).resolve().parents[1]
"""The repository root (the folder holding ``benchmarks/``, ``configs/`` and the packages)."""
BENCHMARKS = ROOT / "benchmarks"
"""This folder."""
RESULTS = Path(os.environ.get("FIM_RESULTS") or BENCHMARKS / "RESULTS.md")
"""The results file every benchmark appends its own section to (``$FIM_RESULTS`` names another, as the docs tests
do so that the commands they run leave the repository's file alone)."""
HIGHWAY_ENVS = ("highway-v0", "merge-v0", "roundabout-v0", "intersection-v0")
"""The four highway-env scenario types the benchmarks generate scenes from, in the order they cycle through."""

Predictor = Callable[["Batch"], tuple[torch.Tensor, torch.Tensor]]
"""A batch -> ``(trajectories [B, K, Tf, 2], probabilities [B, K])`` in the batch's target frames."""


# ------------------------------------------------------------------------------------------------------ paths
def shared_data_root() -> Path:
    """The shared real-data folder: ``$FIM_SHARED_DATA`` if set, else ``<repo>/../shared/data``."""
    env = os.environ.get("FIM_SHARED_DATA")
    return Path(env) if env else ROOT.parent / "shared" / "data"


def command_line(script: str | os.PathLike[str], argv: Sequence[str] | None = None) -> str:
    """How a run was started, for the results: ``python benchmarks/<script> <arguments>``.

    Args:
        script: The script's path (its ``__file__``) or name.
        argv: The arguments its ``main`` was given; ``None``: those of this process (``sys.argv[1:]``).
    """
    args = sys.argv[1:] if argv is None else list(argv)
    return " ".join(["python", f"benchmarks/{Path(script).name}", *args])


# ---------------------------------------------------------------------------------------------------- machine
def cpu_name() -> str:
    """The CPU model name (``/proc/cpuinfo``), or what :mod:`platform` knows."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def cpu_isa() -> str:
    """The widest vector instruction set PyTorch's CPU kernels use here (``"AVX512"``, ``"AVX2"``, ...).

    Two machines that report the same model name (``AMD EPYC``) may differ in it, and with it in speed and in which
    kernels compute a float result (the broad highway-env corpus built on two such machines differed in 10 of 12,020
    test samples; the docs' building guide says what was checked).
    """
    return str(torch.backends.cpu.get_cpu_capability())


def load_average() -> float:
    """The 1-minute load average (``nan`` where the OS does not tell)."""
    return os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")


def utc_stamp() -> str:
    """The time now, ``"YYYY-MM-DD HH:MM UTC"``."""
    return datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC")


def git_state(root: Path = ROOT) -> dict[str, Any]:
    """``{"git_commit": short hash of HEAD, "git_dirty": tracked files changed}`` ("" and False without git)."""

    def git(*args: str) -> str:
        try:
            return subprocess.run(["git", *args], cwd=root, capture_output=True, text=True, timeout=10).stdout.strip()
        except (OSError, subprocess.SubprocessError):
            return ""

    return {
        "git_commit": git("rev-parse", "--short", "HEAD"),
        "git_dirty": bool(git("status", "--porcelain", "--untracked-files=no")),
    }


def machine_info(device: torch.device | str | None = None, *, git: bool = False) -> dict[str, Any]:
    """Where and when a figure is measured, as a JSON-able record (see :func:`describe_machine`).

    Args:
        device: The device the benchmark runs on; adds ``device`` (and ``gpu``, the CUDA device's name).
        git: Add :func:`git_state` (the commit measured and whether the tree had changes).

    Returns:
        ``date`` (:func:`utc_stamp`), ``cpu``, ``cpu_isa`` (:func:`cpu_isa`), ``cpu_count``, ``python``,
        ``torch``, ``threads`` (torch's intra-op threads now) and ``load_average``, plus the optional keys above. A
        benchmark may add ``load_average_end`` when it finishes.
    """
    info: dict[str, Any] = {
        "date": utc_stamp(),
        "cpu": cpu_name(),
        "cpu_isa": cpu_isa(),
        "cpu_count": os.cpu_count(),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "load_average": load_average(),
    }
    if device is not None:
        device = torch.device(device)
        info["device"] = str(device)
        if device.type == "cuda":
            info["gpu"] = torch.cuda.get_device_name(device)
    if git:
        info.update(git_state())
    return info


def describe_machine(info: Mapping[str, Any]) -> str:
    """One line from a :func:`machine_info` record (its date left out).

    ``"<cpu> (<n> CPUs[, <isa>])[, <gpu>], torch <version> with <t> thread(s), load average <a>[ at start, <b> at the
    end][; git <commit>[ (with local changes)]]"``.
    """
    gpu = f", {info['gpu']}" if "gpu" in info else ""
    isa = f", {info['cpu_isa']}" if info.get("cpu_isa") else ""  # records from before it was kept have none
    text = (
        f"{info['cpu']} ({info['cpu_count']} CPUs{isa}){gpu}, torch {info['torch']} with {info['threads']} thread(s), "
        f"load average {info['load_average']:.1f}"
    )
    if "load_average_end" in info:
        text += f" at start, {info['load_average_end']:.1f} at the end"
    if info.get("git_commit"):
        text += f"; git {info['git_commit']}" + (" (with local changes)" if info.get("git_dirty") else "")
    return text


def machine_line() -> str:
    """:func:`describe_machine` of the machine now (CPU, torch threads, load average), for a report's header."""
    return describe_machine(machine_info())


# ---------------------------------------------------------------------------------------------------- results
def append_results(text: str, *, title: str | None = None, path: Path = RESULTS) -> Path:
    """Append a section to ``benchmarks/RESULTS.md``; never rewrite it (other benchmarks own the other sections).

    Args:
        text: Markdown to append; a blank line goes before it when the file already has content.
        title: A heading written before ``text`` unless the file holds it already.
        path: The results file.

    Returns:
        ``path``.
    """
    previous = path.read_text() if path.exists() else ""
    if title is not None and title not in previous:
        text = f"{title}\n\n{text}"
    with path.open("a") as handle:
        handle.write(("\n" if previous.strip() else "") + text.rstrip("\n") + "\n")
    return path


def write_report(out: Path, results: Mapping[str, Any], markdown: str) -> None:
    """Write ``out/results.json`` and ``out/results.md`` (each written whole, then renamed) and print the markdown."""
    from fim_predictor.submissions._io import atomic_write

    out.mkdir(parents=True, exist_ok=True)
    for name, text in (("results.json", json.dumps(results, indent=1)), ("results.md", markdown)):
        atomic_write(out / name, lambda tmp, text=text: tmp.write_text(text))
    print(markdown)


# ------------------------------------------------------------------------------------------------- predictors
def model_predictor(model: torch.nn.Module, seed: int | None = None) -> Predictor:
    """A predictor running a FiM model in eval mode, its GRT rollouts drawn from one generator seeded once.

    Args:
        model: A :class:`~fim_predictor.model.fim.FiMModel`.
        seed: The generator's seed (default: the model's ``qirl.eval_seed``), so a run is reproducible.
    """
    from fim_predictor.inference import rollout_generator, run_model

    generator = rollout_generator(model, seed)  # type: ignore[arg-type]
    model.eval()

    def predict(batch: Batch) -> tuple[torch.Tensor, torch.Tensor]:
        out = run_model(model, batch, generator=generator)  # type: ignore[arg-type]
        return out.trajectories, out.probabilities

    return predict


def baseline_predictors(num_modes: int) -> dict[str, Predictor]:
    """The deterministic baselines of the accuracy tables, by row name.

    Constant velocity and constant velocity along the nearest lane (:mod:`fim_predictor.baselines`), each with
    one mode and with ``num_modes`` (headings spread around the current one; lane branches, then that spread).
    """
    from fim_predictor.baselines import constant_velocity, lane_constant_velocity

    return {
        "constant velocity": lambda b: constant_velocity(b, num_modes=1),
        f"constant velocity, {num_modes} headings": lambda b: constant_velocity(b, num_modes=num_modes),
        "lane constant velocity": lambda b: lane_constant_velocity(b, num_modes=1),
        f"lane constant velocity, {num_modes} modes": lambda b: lane_constant_velocity(b, num_modes=num_modes),
    }
