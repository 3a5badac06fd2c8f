"""Choose, calibrate, gate and ship the highway-env checkpoint by the broad recipe's selection rule (issue 27).

The rule is written in ``configs/highway_broad.yaml`` (before any test score of the recipe was read); this script
carries it out, so that no step of it is done by hand:

1. **Candidates**: finished run folders of the recipe (a ``summary.json``; a run still training is listed but not
   tried). Each has the samples it will have seen (a warm start counts its parent's, see
   :func:`benchmarks.learning_curve.read_curve`) and its ``best.pt``'s validation figure (``summary.json``'s
   ``best``: ``brier-minFDE_6`` on the corpus's val split).
2. **Order** (:func:`ship_order`): budgets (samples seen) from the most down, only those whose best seed validates
   lower than *every* run with fewer samples; within a budget, seeds by validation (ties: the lower seed).
3. **Calibrate** the first candidate's ``best.pt`` on the same val split (``fim calibrate``) and export its weights.
4. **Gate** (:func:`gate`): ``benchmarks/closed_loop.py`` parts 1 and 2 (the default scenarios and seeds) and part
   2 on roundabout-v0 over traffic seeds 10-39, for the candidate and for the file it would replace, the same seeds;
   the candidate passes if the vehicles it drives leave the road no more often, counted in vehicles (a tie
   passes). A failing candidate ships not and the next one is tried; a candidate whose weights are the current
   file's ends the search (nothing changes).
5. With ``--ship`` the winner replaces ``fim_predictor/assets/fim_highway.pt`` (written then renamed). Every step's
   figures go to ``<out>/ship.json``; the closed-loop runs are kept per file (``<out>/gate/<sha>/``) and reused.

No test split is read. Then regenerate the README and RESULTS figures with the commands they name.

    .venv/bin/python benchmarks/ship_highway.py runs/broad_1x_s0 runs/broad_1x_s1_full runs/broad_3x_s0 \\
        runs/broad_10x_s0 runs/broad_850k_s0 --out runs/ship_highway            # decide, ship nothing
    .venv/bin/python benchmarks/ship_highway.py ... --ship                       # and replace the shipped file
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import shutil
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import yaml

from benchmarks._common import machine_line, utc_stamp
from benchmarks.learning_curve import read_curve
from fim_predictor.checkpoint import CheckpointError

METRIC = "brier-minFDE_6"
GATE_RUNS = (  # (name, closed_loop.py arguments): the rule's closed-loop study
    ("parts 1 and 2", ["--parts", "1,2"]),
    ("roundabout seeds 10-39", ["--parts", "2", "--envs", "roundabout-v0", "--traffic-seeds", "10-39"]),
)
QUICK_GATE_RUNS = (("quick", ["--quick", "--parts", "2"]),)  # --quick: a smoke test of the pipeline, not the rule
DRIVEN = "fim (chosen)"  # benchmarks.closed_loop.TRAFFIC_GROUPS[0]: the vehicles the checkpoint drives

__all__ = ["Candidate", "read_candidate", "ship_order", "offroad_vehicles", "gate", "main"]


@dataclass(frozen=True)
class Candidate:
    """One training run of the recipe.

    Attributes:
        run: The run folder.
        samples: Samples it has seen when finished (warm starts include their parent's).
        best: Its ``best.pt``'s validation figure (None while it trains).
        seed: ``train.seed``.
        finished: It has a ``summary.json``.
    """

    run: Path
    samples: int
    best: float | None
    seed: int
    finished: bool


def read_candidate(run: str | Path) -> Candidate:
    """A run folder as a :class:`Candidate`.

    Raises:
        ValueError: If it is not a training run folder or its planned samples are unknown.
    """
    run = Path(run)
    curve = read_curve(run, METRIC)
    if curve.planned_samples is None:
        raise ValueError(f"{run}: its planned samples are unknown (no train.time_budget and no summary.json)")
    config = yaml.safe_load((run / "config.yaml").read_text())
    summary = run / "summary.json"
    best = None
    if summary.is_file():
        value = json.loads(summary.read_text()).get("best")
        best = None if value is None else float(value)
    return Candidate(run, curve.planned_samples, best, int(config["train"]["seed"]), summary.is_file())


def ship_order(candidates: Sequence[Candidate]) -> list[Candidate]:
    """The candidates in the order the rule tries them (unfinished runs and runs that lost are left out).

    A budget (a number of samples seen) is eligible when its best finished seed validates lower than every finished
    run with fewer samples; eligible budgets are tried from the most samples down, each budget's seeds by
    validation (ties: the lower seed).
    """
    done = [c for c in candidates if c.finished and c.best is not None]
    budgets = sorted({c.samples for c in done})
    order: list[Candidate] = []
    for samples in reversed(budgets):
        seeds = sorted((c for c in done if c.samples == samples), key=lambda c: (c.best, c.seed))
        fewer = [c.best for c in done if c.samples < samples]
        if not fewer or seeds[0].best < min(fewer):
            order += seeds
    return order


def offroad_vehicles(results: dict[str, Any]) -> tuple[int, int]:
    """``(off-road, vehicles)`` of the checkpoint-driven vehicles over every scenario of part 2 of a closed-loop run.

    Args:
        results: The ``results`` of ``benchmarks/closed_loop.py``'s JSON.

    Raises:
        ValueError: If the run has no part 2.
    """
    traffic = results.get("traffic")
    if not traffic:
        raise ValueError("the closed-loop run has no part 2 (traffic)")
    off = total = 0
    for env in traffic.values():
        driven = env[DRIVEN]
        off += round(driven["offroad_rate"] * driven["vehicles"])
        total += int(driven["vehicles"])
    return off, total


def sha256(path: Path) -> str:
    """Hex digest of a file."""
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def weights_digest(path: Path) -> str:
    """A digest of a checkpoint's inference weights (equal for a file and its re-export)."""
    import torch

    from fim_predictor.checkpoint import load_checkpoint

    digest = hashlib.sha256()
    weights = load_checkpoint(path).weights
    for name in sorted(weights):
        digest.update(name.encode())
        digest.update(weights[name].detach().to(torch.float64).contiguous().numpy().tobytes())
    return digest.hexdigest()


def closed_loop_runs(
    checkpoint: Path, folder: Path, run: Callable[[list[str]], int], runs: Sequence[tuple[str, list[str]]] = GATE_RUNS
) -> dict[str, Any]:
    """The closed-loop ``runs`` of ``checkpoint`` (kept in ``folder/<sha>/``, reused when there)."""
    where = folder / sha256(checkpoint)[:16]
    out: dict[str, Any] = {}
    for name, argv in runs:
        path = where / (name.replace(" ", "_") + ".json")
        if not path.is_file():
            code = run(["--checkpoint", str(checkpoint), *argv, "--out", str(path)])
            if code:
                raise SystemExit(f"ship_highway: closed_loop.py {' '.join(argv)} on {checkpoint} failed ({code})")
        out[name] = json.loads(path.read_text())["results"]
    return out


def gate(candidate: dict[str, Any], current: dict[str, Any]) -> dict[str, Any]:
    """The closed-loop gate: off-road vehicles of the candidate against the current file, run by run and in all."""
    rows = {}
    for name in candidate:
        rows[name] = {"candidate": offroad_vehicles(candidate[name]), "current": offroad_vehicles(current[name])}
    cand = sum(r["candidate"][0] for r in rows.values())
    cur = sum(r["current"][0] for r in rows.values())
    return {"runs": rows, "candidate_offroad": cand, "current_offroad": cur, "passes": cand <= cur}


def _calibrate_and_export(candidate: Candidate, folder: Path, threads: int) -> tuple[Path, dict[str, Any]]:
    """Calibrate the candidate's ``best.pt`` and export it into ``folder`` (reused when there).

    Raises:
        CheckpointError: If its ``best.pt`` cannot be read or calibrated.
    """
    from fim_predictor.export import export_weights
    from fim_predictor.temperature import main as calibrate

    config = yaml.safe_load((candidate.run / "config.yaml").read_text())
    val = config["data"]["val"]
    folder.mkdir(parents=True, exist_ok=True)
    calibrated, fit = folder / "calibrated.pt", folder / "calibration.json"
    if not calibrated.is_file():
        argv = ["--checkpoint", str(candidate.run / "best.pt"), "--data", str(val), "--out", str(calibrated)]
        code = calibrate([*argv, "--json", str(fit), "--threads", str(threads)])
        if code:
            raise CheckpointError(f"calibrating {candidate.run / 'best.pt'} failed (fim calibrate exit status {code})")
    exported = folder / "fim_highway.pt"
    if not exported.is_file():
        export_weights(calibrated, exported)
    return exported, json.loads(fit.read_text()) if fit.is_file() else {}


def main(argv: list[str] | None = None) -> int:
    """The CLI; returns the exit status (0 also when nothing ships)."""
    from benchmarks import closed_loop
    from fim_predictor.checkpoint import SHIPPED

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("runs", nargs="+", type=Path, help="run folders of the recipe (every budget and seed)")
    p.add_argument("--current", type=Path, default=SHIPPED["highway"], help="the file a winner would replace")
    p.add_argument("--out", type=Path, default=Path("runs/ship_highway"), help="where every step's files go")
    p.add_argument("--ship", action="store_true", help="replace --current with the winner")
    p.add_argument("--threads", type=int, default=1, help="torch threads of the calibration")
    p.add_argument("--quick", action="store_true", help="one short closed-loop run per file (a smoke test)")
    args = p.parse_args(argv)
    os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
    try:
        candidates = [read_candidate(run) for run in args.runs]
    except ValueError as error:
        p.error(str(error))
    order = ship_order(candidates)
    gate_runs = QUICK_GATE_RUNS if args.quick else GATE_RUNS
    record: dict[str, Any] = {
        "date": utc_stamp(),
        "machine": machine_line(),
        "rule": "configs/highway_broad.yaml (selection rule); benchmarks/ship_highway.py carries it out",
        "gate_runs": [list(r) for r in gate_runs],
        "candidates": [asdict(c) | {"run": str(c.run)} for c in candidates],
        "order": [str(c.run) for c in order],
        "current": str(args.current),
        "tried": [],
        "winner": None,
    }
    try:
        current_digest = weights_digest(args.current)
    except CheckpointError as error:
        p.error(f"--current: {error}")
    current_runs = None
    for candidate in order:
        tried: dict[str, Any] = {"run": str(candidate.run)}
        record["tried"].append(tried)
        try:
            if weights_digest(candidate.run / "best.pt") == current_digest:  # calibration leaves the weights alone
                tried["verdict"] = "the current file: it stays"
                break
            exported, fit = _calibrate_and_export(candidate, args.out / candidate.run.name, args.threads)
        except CheckpointError as error:  # one unreadable run is skipped and named, the next one is tried
            tried["verdict"] = f"skipped: {error}"
            print(f"{candidate.run}: skipped: {error}", flush=True)
            continue
        tried |= {"exported": str(exported), "calibration": fit}
        if current_runs is None:
            current_runs = closed_loop_runs(args.current, args.out / "gate", closed_loop.main, gate_runs)
        verdict = gate(closed_loop_runs(exported, args.out / "gate", closed_loop.main, gate_runs), current_runs)
        tried["gate"] = verdict
        print(
            f"{candidate.run}: validation {candidate.best:.4f}; off-road {verdict['candidate_offroad']} against "
            f"{verdict['current_offroad']}: {'passes' if verdict['passes'] else 'fails'}",
            flush=True,
        )
        if verdict["passes"]:
            tried["verdict"] = "ships"
            record["winner"] = str(exported)
            break
        tried["verdict"] = "fails the closed-loop gate"
    if record["winner"] and args.ship:
        tmp = args.current.with_name(f".{args.current.name}.tmp")
        shutil.copyfile(record["winner"], tmp)
        tmp.replace(args.current)
        record["shipped"] = str(args.current)
    args.out.mkdir(parents=True, exist_ok=True)
    tmp = args.out / ".ship.json.tmp"
    tmp.write_text(json.dumps(record, indent=1, default=str))
    tmp.replace(args.out / "ship.json")
    print(json.dumps({k: record[k] for k in ("order", "winner")}, indent=1))
    print(f"every step's figures: {args.out / 'ship.json'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
