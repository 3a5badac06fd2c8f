"""Does the refinement refine? Proposals against refined trajectories of a trained checkpoint, sample by sample.

For a checkpoint and a built split (for example a quickstart run: ``runs/quickstart/best.pt`` and
``runs/quickstart/data/val``), in eval mode with the model's own seeded rollouts, batch by batch:

* ``minFDE_K`` of the K proposals (the cluster means, ``FiMOutput.proposals``), of the refined trajectories
  (``FiMOutput.trajectories``), and of all ``L`` proposals before clustering (the best one could pick);
* ``minADE_K`` of the same;
* the share of samples whose refined minFDE_K is below the proposals' (ties count as not below);
* the mean distance between a refined trajectory and its proposal (metres, over modes and steps).

Rollouts are drawn per forward pass, so the figures depend on ``--batch-size``; ``fim evaluate`` batches by 16.

    .venv/bin/python benchmarks/refinement_gain.py runs/quickstart/best.pt runs/quickstart/data/val
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

from benchmarks._common import machine_line
from fim_predictor.checkpoint import load_model
from fim_predictor.data.dataset import collate_samples
from fim_predictor.evaluate import open_split
from fim_predictor.losses.regression import endpoint_errors


def average_errors(trajectories: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """``[B, M]`` mean displacement over the valid future steps of each of ``M`` trajectories ``[B, M, Tf, 2]``."""
    d = (trajectories - target[:, None]).norm(dim=-1)  # [B, M, Tf]
    m = mask[:, None].to(d.dtype)  # [B, 1, Tf]
    return (d * m).sum(-1) / m.sum(-1).clamp(min=1)  # [B, M]


def refinement_gain(checkpoint: str | Path, data: str | Path, *, batch_size: int = 16) -> dict[str, float]:
    """The figures of the module docstring for one checkpoint on one split."""
    model = load_model(checkpoint).eval()
    dataset = open_split(data)
    rows: dict[str, list[torch.Tensor]] = {k: [] for k in ("prop", "ref", "all", "prop_ade", "ref_ade", "offset")}
    with torch.no_grad():
        for lo in range(0, len(dataset), batch_size):
            batch = collate_samples([dataset[i] for i in range(lo, min(len(dataset), lo + batch_size))])
            out = model(batch)
            target, mask = batch.future, batch.future_mask  # [B, Tf, 2], [B, Tf]
            rows["prop"].append(endpoint_errors(out.proposals, target, mask).min(dim=1).values)  # [B]
            rows["ref"].append(endpoint_errors(out.trajectories, target, mask).min(dim=1).values)  # [B]
            rows["all"].append(endpoint_errors(out.all_proposals, target, mask).min(dim=1).values)  # [B]
            rows["prop_ade"].append(average_errors(out.proposals, target, mask).min(dim=1).values)  # [B]
            rows["ref_ade"].append(average_errors(out.trajectories, target, mask).min(dim=1).values)  # [B]
            rows["offset"].append((out.trajectories - out.proposals).norm(dim=-1).mean(dim=(1, 2)))  # [B]
    v = {k: torch.cat(x) for k, x in rows.items()}
    k = model.config.decoder.num_modes
    return {
        "samples": float(v["prop"].numel()),
        f"proposals minFDE_{k}": float(v["prop"].mean()),
        f"refined minFDE_{k}": float(v["ref"].mean()),
        "all proposals minFDE": float(v["all"].mean()),
        f"proposals minADE_{k}": float(v["prop_ade"].mean()),
        f"refined minADE_{k}": float(v["ref_ade"].mean()),
        "share refined better": float((v["ref"] < v["prop"]).float().mean()),
        "mean offset (m)": float(v["offset"].mean()),
    }


def main(argv: list[str] | None = None) -> int:
    """Print the figures (and ``--json`` them)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint", help="a FiM checkpoint (best.pt / last.pt)")
    parser.add_argument("data", help="a built split folder (holding index.json)")
    parser.add_argument("--batch-size", type=int, default=16)
    parser.add_argument("--json", type=Path, default=None, help="also write the figures here")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    figures = refinement_gain(args.checkpoint, args.data, batch_size=args.batch_size)
    print(machine_line())
    for name, value in figures.items():
        print(f"{name:28s} {value:.4f}")
    if args.json is not None:
        args.json.write_text(json.dumps(figures, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
