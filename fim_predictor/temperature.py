"""``python -m fim_predictor.temperature`` / ``fim calibrate``: fit the mode probabilities' temperature.

The model's probabilities are ``softmax(logits / T)`` with ``T = decoder.score_temperature`` (1 while training;
the loss reads the logits, so ``T`` changes no trajectory and no training step). After training, ``T`` is fitted
on held-out samples: the checkpoint runs over them as ``fim evaluate`` does (one rollout generator seeded once,
batches of 16), and ``T`` is the value of :data:`TEMPERATURES` that minimises

- ``"brier"`` (default): the mean of ``(1 - p_win)^2``, the brier part of brier-minFDE_K (``p_win`` the
  probability of the mode of smallest endpoint error), so the fit minimises the metric checkpoints are picked by;
- ``"nll"``: the mean of ``-log p_win`` (classic temperature scaling, Guo et al. 2017).

The brier objective is not a proper scoring rule for the winner's distribution: its optimum is sharper than the
calibrated probabilities, so it lowers brier_K and raises the calibration error (ECE_K); both are reported. On
trained highway-env models the fitted ``T`` was below 1 (the probabilities were too flat for this metric;
``benchmarks/history/RESULTS-2026-12-24.md``, "Fifth pass").

The fitted value is written into the checkpoint's model config (the file rewritten atomically, in place unless
``--out`` is given); fitting only reads the logits, so fitting again gives the same ``T``.

    fim calibrate --checkpoint runs/highway/best.pt --data runs/highway/data --split val
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from collections import Counter
from pathlib import Path
from typing import Literal

import torch

from fim_env.errors import FiMDataError
from fim_predictor.checkpoint import CheckpointError, load_checkpoint, model_from_checkpoint, save_checkpoint
from fim_predictor.inference import resolve_device, rollout_generator, run_model
from fim_predictor.losses.regression import endpoint_errors
from fim_predictor.model.fim import FiMModel

__all__ = ["TEMPERATURES", "TemperatureFit", "calibrate_checkpoint", "collect_scores", "fit_temperature", "main"]

Objective = Literal["brier", "nll"]

TEMPERATURES: tuple[float, ...] = tuple(sorted({round(0.05 * 1.08**i, 4) for i in range(52)} | {1.0}))
"""The candidate temperatures: 0.05 to about 2.7, 8% apart, and exactly 1 (a fit never makes things worse)."""


@dataclasses.dataclass(frozen=True)
class TemperatureFit:
    """A fitted temperature.

    Attributes:
        temperature: ``T``.
        objective: ``"brier"`` or ``"nll"``.
        before: The objective at ``T = 1``.
        after: The objective at ``T``.
        samples: Samples it was fitted on.
    """

    temperature: float
    objective: str
    before: float
    after: float
    samples: int


def _objective(logits: torch.Tensor, winner: torch.Tensor, temperature: float, objective: Objective) -> float:
    log_p = torch.log_softmax(logits / temperature, dim=-1).gather(1, winner[:, None])[:, 0]  # [N]
    if objective == "nll":
        return float(-log_p.mean())
    return float(((1.0 - log_p.exp()) ** 2).mean())


def fit_temperature(*, logits: torch.Tensor, errors: torch.Tensor, objective: Objective = "brier") -> TemperatureFit:
    """The temperature of :data:`TEMPERATURES` that minimises ``objective`` (ties: the one nearest 1).

    Args:
        logits: ``[N, K]`` mode logits.
        errors: ``[N, K]`` endpoint errors of the modes (the winner is the argmin of each row).
        objective: ``"brier"`` or ``"nll"`` (see the module docstring).

    Returns:
        :class:`TemperatureFit`.

    Raises:
        ValueError: For mismatched or empty inputs, non-finite values or an unknown objective.
    """
    if objective not in ("brier", "nll"):
        raise ValueError(f"objective must be 'brier' or 'nll', got {objective!r}")
    if logits.ndim != 2 or logits.shape != errors.shape or logits.shape[0] == 0:
        raise ValueError(f"logits and errors must both be [N, K] with N > 0, got {tuple(logits.shape)} and "
                         f"{tuple(errors.shape)}")  # fmt: skip
    if not (torch.isfinite(logits).all() and torch.isfinite(errors).all()):
        raise ValueError("logits and errors must be finite")
    logits = logits.double()
    winner = errors.argmin(dim=1)  # [N]
    scores = {t: _objective(logits, winner, t, objective) for t in TEMPERATURES}
    best = min(TEMPERATURES, key=lambda t: (scores[t], abs(t - 1.0)))
    return TemperatureFit(
        temperature=best, objective=objective, before=scores[1.0], after=scores[best], samples=int(logits.shape[0])
    )


@torch.no_grad()
def collect_scores(
    model: FiMModel, dataset: torch.utils.data.Dataset, *, batch_size: int = 16, seed: int | None = None
) -> tuple[torch.Tensor, torch.Tensor, dict[str, int]]:
    """Logits and endpoint errors of a model over a split, as :func:`fim_predictor.evaluate.evaluate_model` runs it.

    Args:
        model: The model (put in eval mode).
        dataset: Samples; unusable ones are left out and counted.
        batch_size: Samples per forward pass.
        seed: Rollout generator seed (None: ``qirl.eval_seed``).

    Returns:
        ``(logits [N, K], errors [N, K], skipped by reason)``.

    Raises:
        ValueError: When no sample is usable.
    """
    from fim_predictor.evaluate import usable_batches

    model.eval()
    generator = rollout_generator(model, seed)
    skipped: Counter[str] = Counter()
    logits, errors = [], []
    for batch in usable_batches(dataset, len(dataset), batch_size, skipped, []):  # type: ignore[arg-type]
        out = run_model(model, batch, generator=generator)
        future = batch.future.to(out.trajectories.device, out.trajectories.dtype)
        logits.append(out.logits.cpu())  # [B, K]
        errors.append(endpoint_errors(out.trajectories, future, batch.future_mask.to(future.device)).cpu())  # [B, K]
    if not logits:
        raise ValueError(f"no usable sample to calibrate on (skipped: {dict(skipped)})")
    return torch.cat(logits), torch.cat(errors), dict(skipped)


def calibrate_checkpoint(
    checkpoint: str | Path,
    dataset: torch.utils.data.Dataset,
    *,
    out: str | Path | None = None,
    objective: Objective = "brier",
    batch_size: int = 16,
    seed: int | None = None,
    device: str | torch.device = "cpu",
) -> TemperatureFit:
    """Fit ``decoder.score_temperature`` of a checkpoint on ``dataset`` and write it (in place, or to ``out``).

    Every other part of the checkpoint (weights, moving average, optimiser and data state, metrics) is kept.

    Args:
        checkpoint: The checkpoint file.
        dataset: Held-out samples to fit on (e.g. the run's validation split).
        out: Where to write the calibrated checkpoint; None: over ``checkpoint`` (atomically).
        objective: ``"brier"`` or ``"nll"`` (see the module docstring).
        batch_size: Samples per forward pass (the rollouts are drawn per pass, as in ``fim evaluate``).
        seed: Rollout generator seed (None: ``qirl.eval_seed``).
        device: Where the model runs.

    Returns:
        The :class:`TemperatureFit` written.

    Raises:
        CheckpointError: For an unreadable checkpoint or weights that do not fit.
        ValueError: As :func:`collect_scores` and :func:`fit_temperature`.
    """
    loaded = load_checkpoint(checkpoint, map_location="cpu")
    model = model_from_checkpoint(loaded, checkpoint)
    logits, errors, _ = collect_scores(model.to(resolve_device(device)), dataset, batch_size=batch_size, seed=seed)
    fit = fit_temperature(logits=logits, errors=errors, objective=objective)
    decoder = dataclasses.replace(loaded.config.decoder, score_temperature=fit.temperature)
    save_checkpoint(
        out or checkpoint, dataclasses.replace(loaded, config=dataclasses.replace(loaded.config, decoder=decoder))
    )
    return fit


def make_parser() -> argparse.ArgumentParser:
    """The argument parser."""
    p = argparse.ArgumentParser(
        prog="fim calibrate",
        description="Fit the temperature of a checkpoint's mode probabilities on held-out samples.",
        epilog="example: fim calibrate --checkpoint runs/highway/best.pt --data runs/highway/data --split val",
    )
    p.add_argument(
        "--checkpoint",
        required=True,
        help="the checkpoint to calibrate (rewritten unless --out), or a shipped name (with --out)",
    )
    p.add_argument("--data", required=True, help="dataset folder built by `fim data build` (holds index.json)")
    p.add_argument("--split", help="sub-folder of --data to fit on (e.g. val); default: --data itself")
    p.add_argument("--out", help="write the calibrated checkpoint here instead of in place")
    p.add_argument("--objective", choices=("brier", "nll"), default="brier", help="what T minimises (default brier)")
    p.add_argument("--batch-size", type=int, default=16)
    p.add_argument("--device", default="cpu", help="cpu (default), auto (CUDA if available), cuda, cuda:N")
    p.add_argument("--json", help="also write the fit as JSON here")
    p.add_argument("--threads", type=int, help="CPU threads for torch (default: one per core)")
    return p


def main(argv: list[str] | None = None) -> int:
    """Fit, write, print the fit; returns the exit status."""
    from fim_predictor.checkpoint import SHIPPED
    from fim_predictor.evaluate import open_split
    from fim_predictor.inference import resolve_checkpoint, set_threads
    from fim_predictor.submissions._io import atomic_write_json

    args = make_parser().parse_args(argv)
    try:
        set_threads(args.threads)
        path = resolve_checkpoint(args.checkpoint)
        if args.out is None and any(path.resolve() == p.resolve() for p in SHIPPED.values() if p.is_file()):
            raise ValueError(f"--checkpoint {args.checkpoint} is a shipped file ({path}): pass --out for the result")
        fit = calibrate_checkpoint(
            path,
            open_split(args.data, args.split),
            out=args.out,
            objective=args.objective,
            batch_size=args.batch_size,
            device=args.device,
        )
        if args.json:
            atomic_write_json(args.json, dataclasses.asdict(fit))
    except (CheckpointError, FiMDataError, ValueError, OSError) as error:
        print(f"fim calibrate: error: {error}", file=sys.stderr)
        return 1
    print(json.dumps({**dataclasses.asdict(fit), "checkpoint": str(args.out or path)}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
