"""Smoke result: the shipped highway-env FiM model on the shared Argoverse 2 scenario, beside constant velocity.

The shared AV2 data (``../shared/data/argoverse2`` or ``$FIM_SHARED_DATA/argoverse2``) holds one motion-forecasting
scenario: far too little to train or to measure accuracy on, so this is a *smoke* result - it shows the model
runs on real AV2 input end to end and gives figures of the right order, nothing more.

The shipped model (``fim_predictor.inference.load_predictor("default")``) was trained on highway-env at 10 Hz with
2 s of history and 3 s of future, K = 6. AV2 is 10 Hz with 5 s of history and 6 s of future, so each sample uses
the last 2 s (20 steps, up to the current step 49) of the history and is scored on the first 3 s (30 steps) of
the 6 s future. Samples are built with the model's own sample settings (its training config's ``data.sample``).

Targets: ``focal+scored`` = the scenario's focal track and its SCORED_TRACK agents (what the AV2 challenge scores);
``all vehicles`` = every vehicle or bus observed at the current step and at all 30 scored future steps (a
larger, still tiny, set). Rows: FiM (K = 6), constant velocity (1 mode and 6 headings) and lane constant velocity
(1 mode and 6 modes), all on the same samples. Metrics: Argoverse convention at K = 6 (minADE_6, minFDE_6, MR_6 =
minFDE > 2 m, brier-minFDE_6; top-6 renormalised).

Usage::

    .venv/bin/python benchmarks/av2_smoke.py [--out runs/av2_smoke]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from benchmarks._common import (
    ROOT,
    Predictor,
    baseline_predictors,
    describe_machine,
    machine_info,
    model_predictor,
    shared_data_root,
)
from fim_env.scenes import AgentType, load_av2
from fim_predictor.checkpoint import load_checkpoint
from fim_predictor.data.dataset import collate_samples
from fim_predictor.inference import load_predictor, scene_sample
from fim_predictor.metrics import ArgoverseAccumulator
from fim_predictor.training.data import sample_config_for

__all__ = ["find_scenario", "main", "targets"]

K = 6
VEHICLE_TYPES = (AgentType.VEHICLE, AgentType.BUS)
METRICS = ("minADE_6", "minFDE_6", "MR_6", "brier-minFDE_6")


def find_scenario(root: Path) -> Path:
    """The single ``scenario_*.parquet`` under ``root/forecasting_scenarios``.

    Raises:
        FileNotFoundError: If there is none (naming the folder).
    """
    found = sorted((root / "forecasting_scenarios").rglob("scenario_*.parquet"))
    if not found:
        raise FileNotFoundError(f"no scenario_*.parquet under {root / 'forecasting_scenarios'} (set --data)")
    return found[0]


def targets(scene: Any, future_steps: int) -> dict[str, list[int]]:
    """Target agent indices: ``focal+scored`` and ``all vehicles`` (observed now and over the scored future)."""
    cur = scene.current_index
    ok = np.isin(scene.agent_types, [int(t) for t in VEHICLE_TYPES]) & scene.valid[:, cur]
    ok &= scene.valid[:, cur + 1 : cur + 1 + future_steps].all(axis=1)
    return {"focal+scored": [int(i) for i in scene.target_indices], "all vehicles": np.flatnonzero(ok).tolist()}


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """Run the smoke evaluation; returns the results (also written to ``<out>/av2_smoke.{json,md}``)."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", type=Path, help="the shared argoverse2 folder (default: shared data)")
    parser.add_argument("--checkpoint", default="default", help="model (default: the shipped highway-env one)")
    parser.add_argument("--out", type=Path, default=ROOT / "runs" / "av2_smoke")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    start = time.perf_counter()
    path = find_scenario(args.data or shared_data_root() / "argoverse2")
    scene = load_av2(path)
    model, ckpt = load_predictor(args.checkpoint, "cpu")
    train_config = load_checkpoint(ckpt).train_config or {}
    config = sample_config_for(model.config, train_config.get("data", {}))
    modes = model.config.decoder.num_modes
    predictors: dict[str, Predictor] = {
        f"FiM (shipped highway-env model, K={modes})": model_predictor(model),
        **baseline_predictors(K),
    }
    sets = targets(scene, config.future_steps)
    tables: dict[str, dict[str, dict[str, float]]] = {}
    for set_name, indices in sets.items():
        samples = [scene_sample(scene, i, config)[0] for i in indices]
        batch = collate_samples(samples)
        rows = {}
        for name, predict in predictors.items():
            acc = ArgoverseAccumulator(k=K)
            traj, prob = predict(batch)
            acc.update(traj.double().cpu(), prob.double().cpu(), batch.future.double(), batch.future_mask)
            result = acc.compute().as_dict()
            rows[name] = {m: float(result[m]) for m in METRICS} | {"count": float(result["count"])}
        tables[set_name] = rows
    results = {
        "benchmark": "benchmarks/av2_smoke.py (smoke result, one scenario)",
        "machine": machine_info(),
        "scenario": str(path),
        "scenario_id": str(scene.scenario_id),
        "checkpoint": str(ckpt),
        "history_steps_used": config.history_steps,
        "future_steps_scored": config.future_steps,
        "targets": {k: [str(scene.track_ids[i]) for i in v] for k, v in sets.items()},
        "tables": tables,
        "seconds": time.perf_counter() - start,
    }
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "av2_smoke.json").write_text(json.dumps(results, indent=1))
    md = render(results)
    (args.out / "av2_smoke.md").write_text(md)
    print(md)
    return results


def render(results: dict[str, Any]) -> str:
    """The smoke tables as markdown."""
    m = results["machine"]
    lines = [
        f"SMOKE RESULT (one AV2 scenario, {results['scenario_id']}; not an accuracy measurement). {m['date']}, "
        f"{describe_machine(m)}, {results['seconds']:.1f} s. Shipped model "
        f"({Path(results['checkpoint']).name}); last {results['history_steps_used']} history steps (2 s), scored "
        f"on the first {results['future_steps_scored']} of the 60 future steps (3 s of 6 s).",
    ]
    for set_name, rows in results["tables"].items():
        count = int(next(iter(rows.values()))["count"])
        lines += ["", f"Targets: {set_name} ({count} agents)", ""]
        lines += ["| row | " + " | ".join(METRICS) + " |", "|---|" + "---:|" * len(METRICS)]
        for name, row in rows.items():
            lines.append(f"| {name} | " + " | ".join(f"{row[k]:.3f}" for k in METRICS) + " |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
