"""The training loop: AdamW + schedule, gradient clipping, validation, logs, atomic checkpoints, exact resume, DDP.

Determinism. Step ``s`` (0-based) of rank ``r`` seeds torch's global generator and the GRT rollout generator
with :func:`~fim_predictor.training.state.step_seed` ``(seed, s, r)``; the batch order of epoch ``e`` is a
function of ``(seed, e)``; checkpoints hold the model, optimiser, scheduler, random states and the position in
the epoch. So a run resumed from ``last.pt`` (even after ``kill -9``) computes the same losses as an
uninterrupted one (bit-for-bit on the same machine and thread count).

Non-finite losses or gradients (``train.nan_policy``): ``error`` (default) stops with
:class:`NonFiniteLossError` naming the step and the loss terms; ``skip`` skips the update, counts it (CSV column
``skipped``) and stops once more than ``train.max_skipped`` steps were skipped. Under DDP every rank takes the
same decision (the check is reduced over ranks before the backward pass).

Warm start (``train.init_from``, ``--init-from PATH``): a new run copies every weight of another checkpoint whose
name and shape match (:func:`~fim_predictor.training.state.init_from_checkpoint`), logs what it loaded and what
it left at initialisation, and writes the full list to ``init_from.json``; it then trains from step 0 with its
own optimiser and seed. A resumed run ignores ``init_from`` (its checkpoint already holds the weights).

Budget (``train.time_budget``, :mod:`~fim_predictor.training.budget`): ``"2h"`` or ``"850k samples"`` sets the run's
length instead of ``train.epochs``; the learning-rate schedule is spread over it. A time budget is planned into a
step count after the first few steps (measured step and validation costs) and that count is kept in every
checkpoint, so a resumed run follows the same schedule. The progress bar (and, without it, the line printed at
each validation) shows the time elapsed and the time left.

Early stopping (``train.patience``): a run ends once that many validations in a row brought no new best of
``train.best_metric``; the count is kept in every checkpoint, so a resumed run stops where an uninterrupted one does.
History truncation (``data.history_truncation``, ``data.min_history``; :mod:`~fim_predictor.training.augment`) cuts
the history of some training samples to a random length, drawn from the step's seed.

Files in the run folder (rank 0 only): ``config.yaml`` (the resolved config), ``last.pt``, ``best.pt``,
``train_log.csv``, ``val_log.csv``, ``tensorboard/``, ``summary.json``, ``init_from.json`` (warm starts), and for
highway-env ``data/``.
"""

from __future__ import annotations

import copy
import hashlib
import json
import math
import sys
import time
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import nn
from tqdm import tqdm

from fim_predictor.checkpoint import Checkpoint, CheckpointError, config_diff, load_checkpoint, save_checkpoint
from fim_predictor.metrics import ArgoverseAccumulator, mode_diversity
from fim_predictor.model.fim import FiMModel
from fim_predictor.submissions._io import atomic_write
from fim_predictor.training import distributed as dist_utils
from fim_predictor.training.augment import truncate_history
from fim_predictor.training.budget import Budget, calibration_steps, format_duration, parse_budget, plan_steps
from fim_predictor.training.config import ConfigError, dump, model_config
from fim_predictor.training.data import EpochBatches, build_loader, prepare_splits, val_batches
from fim_predictor.training.ema import WeightAverage
from fim_predictor.training.evaluation import validate
from fim_predictor.training.logs import RunLogger
from fim_predictor.training.precision import autocast, resolve_precision
from fim_predictor.training.schedule import lr_factor
from fim_predictor.training.state import InitReport, capture_rng, init_from_checkpoint, restore_rng, step_seed

__all__ = ["LOSS_TERMS", "NonFiniteLossError", "TrainResult", "parameter_hash", "resolve_resume", "train"]

LOSS_TERMS = ("total", "irl", "ogm", "reg_proposal", "reg_all", "reg_refined", "cls")
_UNPLANNED = 2**62  # total_steps of a time-budget run before it has measured its step cost
_TRUNCATION_SEED = 0x5EED_C07  # mixed into a step's seed for the history-truncation generator
_PROBE_BATCHES = 2  # validation batches a time-budget run times to estimate a validation's cost
_RESUME_SAFE_KEYS = {"out", "log", "train.epochs", "train.max_steps", "train.eval_every", "train.checkpoint_every"}


class NonFiniteLossError(RuntimeError):
    """The loss or the gradient norm became NaN/inf (see ``train.nan_policy``)."""


@dataclass
class TrainResult:
    """What a finished run reports (also written to ``summary.json``)."""

    out: str
    step: int
    epoch: int
    seconds: float
    metrics: dict[str, float] = field(default_factory=dict)
    best: float | None = None
    skipped: int = 0
    train_samples: int = 0
    val_samples: int = 0
    param_hash: str = ""
    init_from: dict[str, Any] | None = None
    time_budget: str | None = None
    planned_steps: int = 0
    stopped_early: bool = False


def resolve_resume(resume: str | None, out: Path) -> Path | None:
    """``None`` -> None; ``"auto"`` -> ``out/last.pt`` if it exists, else None; else the path given.

    Raises:
        CheckpointError: If an explicit path does not exist.
    """
    if resume is None:
        return None
    if resume == "auto":
        last = out / "last.pt"
        return last if last.exists() else None
    path = Path(resume)
    if not path.exists():
        raise CheckpointError(f"--resume {path}: checkpoint does not exist")
    return path


def _flat(d: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in d.items():
        if isinstance(value, dict) and value:
            out.update(_flat(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out


def _warn_config_changes(old: dict[str, Any] | None, new: dict[str, Any], path: Path) -> None:
    if not old:
        return
    a, b = _flat(old), _flat(new)
    changed = [
        k
        for k in sorted(set(a) | set(b))
        if a.get(k) != b.get(k) and not any(k.startswith(s) for s in _RESUME_SAFE_KEYS)
    ]
    if changed:
        warnings.warn(
            f"resuming {path} with a changed config ({', '.join(changed)}): the run will not be an exact continuation",
            stacklevel=3,
        )


def parameter_hash(model: nn.Module) -> str:
    """sha256 over every parameter's bytes (in ``named_parameters`` order): equal on all DDP ranks."""
    digest = hashlib.sha256()
    for name, p in model.named_parameters():
        digest.update(name.encode())
        digest.update(p.detach().cpu().contiguous().numpy().tobytes())
    return digest.hexdigest()


def _optimizer(model: nn.Module, optim: dict[str, Any], fresh: Sequence[str] = ()) -> torch.optim.AdamW:
    """AdamW with weight decay on matrices only; ``fresh`` parameters (by name) get ``optim.new_param_lr_scale``.

    Two groups (decayed, plain) without fresh parameters or at scale 1, four otherwise (the fresh ones last), so a
    run's group layout, kept in its checkpoints, is the same on every resume.
    """
    scale = float(optim.get("new_param_lr_scale", 1.0))
    fresh_set = set(fresh) if scale != 1.0 else set()
    named = [(n, p) for n, p in model.named_parameters() if p.requires_grad]
    groups = []
    for is_fresh, lr in ((False, optim["lr"]), (True, optim["lr"] * scale)):
        chosen = [(n, p) for n, p in named if (n in fresh_set) == is_fresh]
        if is_fresh and not chosen:
            continue
        decay = [p for _, p in chosen if p.ndim >= 2]
        plain = [p for _, p in chosen if p.ndim < 2]
        groups += [
            {"params": decay, "weight_decay": optim["weight_decay"], "lr": lr},
            {"params": plain, "weight_decay": 0.0, "lr": lr},
        ]
    # fused: one kernel over all ~365 tensors, about 4x faster than foreach's multi-tensor ops on CPU (19 -> 5 ms per
    # step for the highway model, benchmarks/RESULTS.md); foreach where torch has no fused kernel for the device
    fused = all(p.device.type in ("cpu", "cuda") for p in decay + plain)
    kind = {"fused": True} if fused else {"foreach": True}
    return torch.optim.AdamW(groups, lr=optim["lr"], betas=tuple(optim["betas"]), **kind)


class _Run:
    """State of one training run (one per process)."""

    def __init__(self, config: dict[str, Any], resume: str | None) -> None:
        self.config = config = copy.deepcopy(config)  # the run resolves names in it (train.init_from); not the caller's
        t = config["train"]
        if t["threads"]:
            torch.set_num_threads(int(t["threads"]))
        self.info, self.device = dist_utils.setup(t["device"])
        # batches are collated into page-locked memory on CUDA, so their copy to the GPU is queued, not waited for
        self.pin = self.device.type == "cuda"
        try:
            self.precision = resolve_precision(t["precision"], self.device)
        except ValueError as error:
            raise ConfigError(str(error)) from error
        if self.info.is_main and t["precision"] != self.precision:
            print(f"train.precision={t['precision']}: training in {self.precision}", file=sys.stderr)
        self.out = Path(config["out"])
        self.model_config = model_config(config)
        self.ks = [int(k) for k in t["metrics_k"]]
        names = {n for k in self.ks for n in ArgoverseAccumulator(k=k).compute().as_dict()}
        names |= {f"cv/{n}" for n in names}
        if t["best_metric"] not in names:
            raise ConfigError(f"train.best_metric={t['best_metric']!r} is not reported; choose one of {sorted(names)}")
        path = resolve_resume(resume, self.out)
        if resume == "auto" and path is None and self.info.is_main:
            print(f"--resume auto: no {self.out / 'last.pt'} yet, starting a new run", file=sys.stderr)
        self.checkpoint = load_checkpoint(path) if path is not None else None
        if self.checkpoint is not None:
            diff = config_diff(self.model_config, self.checkpoint.config)
            if diff:
                raise CheckpointError(f"cannot resume {path}: its model config differs in {', '.join(diff)}")
            _warn_config_changes(self.checkpoint.train_config, config, path)
        self.resume_path = path
        init = t["init_from"]
        if init and self.checkpoint is None and not Path(init).is_file():  # fail before building any data
            from fim_predictor.checkpoint import SHIPPED

            if init not in SHIPPED or not SHIPPED[init].is_file():
                raise CheckpointError(
                    f"train.init_from: {init} does not exist (expected a FiM checkpoint file or a shipped name: "
                    f"{', '.join(n for n, p in SHIPPED.items() if p.is_file())})"
                )
            t["init_from"] = str(SHIPPED[init])  # the file, in config.yaml and init_from.json

    # ----------------------------------------------------------------------------------------------- setup
    def prepare(self) -> None:
        cfg, info = self.config, self.info
        progress = cfg["log"]["progress"] and info.is_main
        if info.is_main:
            self.out.mkdir(parents=True, exist_ok=True)
            _write_text(self.out / "config.yaml", dump(cfg))
            self.splits = prepare_splits(cfg["data"], self.model_config, self.out, is_main=True, progress=progress)
        dist_utils.barrier()
        if not info.is_main:
            self.splits = prepare_splits(cfg["data"], self.model_config, self.out, is_main=False, progress=False)
        t = cfg["train"]
        self.sampler = EpochBatches(
            len(self.splits.train),
            t["batch_size"],
            seed=t["seed"],
            rank=info.rank,
            world_size=info.world_size,
            drop_last=t["drop_last"],
            groups=self.splits.train_groups,
            window=cfg["data"]["cache_shards"],
        )
        self.val = val_batches(len(self.splits.val), t["val_batch_size"] or t["batch_size"], info.rank, info.world_size)
        per_epoch = self.sampler.num_batches
        self.budget: Budget | None = None if t["time_budget"] is None else parse_budget(t["time_budget"])
        self.planned = True  # whether total_steps is final (a time budget plans it after calibration_steps)
        if self.budget is None:
            total = per_epoch * t["epochs"]
            self.total_steps = min(total, t["max_steps"]) if t["max_steps"] else total
        elif self.budget.samples is not None:
            self.total_steps = self.budget.steps_for_samples(t["batch_size"] * info.world_size)
        else:
            self.total_steps, self.planned = _UNPLANNED, False
        self.elapsed = 0.0  # seconds of fit() over all sessions of this run (kept in checkpoints)
        torch.manual_seed(t["seed"])
        self.model = FiMModel(self.model_config).to(self.device)
        self.init_report: InitReport | None = None
        # the parameters a warm start left at initialisation (optim.new_param_lr_scale); kept in every checkpoint
        self.fresh: list[str] = []
        if t["init_from"] and self.checkpoint is None:
            self.init_report = init_from_checkpoint(self.model, t["init_from"])
            left = set(self.init_report.missing) | set(self.init_report.shape_mismatch)
            self.fresh = [n for n, _ in self.model.named_parameters() if n in left]
            if info.is_main:
                print(self.init_report.summary(), file=sys.stderr)
                _write_text(self.out / "init_from.json", json.dumps(self.init_report.as_dict(), indent=1))
        elif t["init_from"] and info.is_main:
            print(f"train.init_from={t['init_from']} ignored: resuming from {self.resume_path}", file=sys.stderr)
        if self.checkpoint is not None:
            self.fresh = list((self.checkpoint.data_state or {}).get("fresh_params") or [])
        if self.fresh and cfg["optim"]["new_param_lr_scale"] != 1.0 and info.is_main:
            scale = cfg["optim"]["new_param_lr_scale"]
            count = len(self.fresh)
            print(f"optim.new_param_lr_scale={scale}: lr x {scale} for {count} fresh tensors", file=sys.stderr)
        self.optimizer = _optimizer(self.model, cfg["optim"], self.fresh)
        decay = cfg["optim"]["ema_decay"]
        self.ema = WeightAverage(self.model, decay) if decay > 0 else None
        optim = cfg["optim"]

        def factor(step: int) -> float:  # reads total_steps when called: a time budget plans it after a few steps
            return lr_factor(optim, total_steps=self.total_steps, steps_per_epoch=per_epoch)(step)

        self.scheduler = torch.optim.lr_scheduler.LambdaLR(self.optimizer, factor)
        self.step, self.epoch, self.batch_in_epoch, self.skipped = 0, 0, 0, 0
        self.best: float | None = None
        self.stale = 0  # validations since the last new best (train.patience)
        self.metrics: dict[str, float] = {}
        if self.checkpoint is not None:
            self._restore(self.checkpoint)
        self.ddp: nn.Module = self.model
        if info.distributed:
            ids = [self.device.index] if self.device.type == "cuda" else None
            self.ddp = nn.parallel.DistributedDataParallel(self.model, device_ids=ids)
        self.logger = RunLogger(
            self.out,
            csv_on=cfg["log"]["csv"],
            tensorboard=cfg["log"]["tensorboard"],
            enabled=info.is_main,
            resume_step=None if self.checkpoint is None else self.step,
        )

    def _restore(self, ck: Checkpoint) -> None:
        self.model.load_state_dict(ck.model_state)
        if self.ema is not None:
            if ck.ema_state is None:
                raise CheckpointError(
                    f"cannot resume {self.resume_path}: optim.ema_decay={self.ema.decay} but the checkpoint holds no "
                    "weight average (it was trained without one)"
                )
            self.ema.load_state_dict(ck.ema_state)
        if ck.optimizer_state is not None:
            saved, now = len(ck.optimizer_state["param_groups"]), len(self.optimizer.param_groups)
            if saved != now:  # optim.new_param_lr_scale splits the warm start's fresh tensors into groups of their own
                raise CheckpointError(
                    f"cannot resume {self.resume_path}: its optimiser has {saved} parameter groups, this config "
                    f"makes {now} (optim.new_param_lr_scale must stay what the run started with)"
                )
            self.optimizer.load_state_dict(ck.optimizer_state)
        if ck.scheduler_state is not None:
            self.scheduler.load_state_dict(ck.scheduler_state)
        restore_rng(ck.rng_state)
        data = ck.data_state or {}
        self.step, self.epoch = ck.step, int(data.get("epoch", ck.epoch))
        self.batch_in_epoch = int(data.get("batch", 0))
        self.skipped = int(data.get("skipped", 0))
        self.best = data.get("best")
        self.stale = int(data.get("stale", 0))
        self.metrics = dict(ck.metrics or {})
        self.elapsed = float(data.get("elapsed", 0.0))
        if self.budget is not None and self.budget.seconds is not None and data.get("planned_steps"):
            self.total_steps, self.planned = int(data["planned_steps"]), True
        if data.get("world_size", self.info.world_size) != self.info.world_size:
            warnings.warn(
                "resuming with another number of ranks: the data order is not an exact continuation", stacklevel=2
            )

    def _patience_spent(self) -> bool:
        """Early stopping: ``train.patience`` validations in a row brought no new best."""
        patience = self.config["train"]["patience"]
        return patience is not None and self.stale >= patience

    # ----------------------------------------------------------------------------------------- checkpoints
    def _save(self, name: str) -> None:
        if not self.info.is_main:
            return
        epoch, batch = self.epoch, self.batch_in_epoch
        if batch >= self.sampler.num_batches:
            epoch, batch = epoch + 1, 0
        t = self.config["train"]
        ck = Checkpoint(
            config=self.model_config,
            model_state=self.model.state_dict(),
            step=self.step,
            epoch=epoch,
            optimizer_state=self.optimizer.state_dict(),
            scheduler_state=self.scheduler.state_dict(),
            rng_state=capture_rng(),
            data_state={
                "epoch": epoch,
                "batch": batch,
                "seed": t["seed"],
                "batch_size": t["batch_size"],
                "world_size": self.info.world_size,
                "steps_per_epoch": self.sampler.num_batches,
                "best": self.best,
                "stale": self.stale,
                "skipped": self.skipped,
                "elapsed": self.elapsed,
                "planned_steps": self.total_steps if self.planned else None,
                "fresh_params": list(self.fresh),
            },
            train_config=self.config,
            metrics=self.metrics or None,
            ema_state=None if self.ema is None else self.ema.state_dict(),
        )
        save_checkpoint(self.out / name, ck)

    # ------------------------------------------------------------------------------------------ validation
    def _validate(self) -> None:
        loader = build_loader(
            self.splits.val, self.val, num_workers=self.config["train"]["num_workers"], pin_memory=self.pin
        )
        if self.ema is None:
            self.metrics = validate(self.model, loader, self.device, self.ks)
        else:  # the averaged weights are the model this run validates, keeps as best and ships
            with self.ema.applied(self.model):
                self.metrics = validate(self.model, loader, self.device, self.ks)
        self.logger.validation(self.step, self.epoch, self.metrics)
        t = self.config["train"]
        value = self.metrics[t["best_metric"]]
        sign = 1.0 if t["best_mode"] == "min" else -1.0
        if math.isfinite(value) and (self.best is None or sign * value < sign * self.best):
            self.best = value
            self.stale = 0
            self._save("best.pt")
        else:
            self.stale += 1
        if self.info.is_main:
            shown = {k: round(v, 4) for k, v in self.metrics.items() if not k.endswith(("count", "excluded"))}
            tqdm.write(f"step {self.step} validation: {shown}", file=sys.stderr)

    # ------------------------------------------------------------------------------------------------ steps
    def _train_step(self, batch: Any) -> dict[str, Any]:
        t = self.config["train"]
        seed = step_seed(t["seed"], self.step, self.info.rank)
        torch.manual_seed(seed)
        generator = torch.Generator(device=self.device).manual_seed(seed)
        data = self.config["data"]
        if data["history_truncation"] > 0:  # its own CPU generator: the model's random draws stay as without it
            batch = truncate_history(
                batch,
                probability=data["history_truncation"],
                min_steps=data["min_history"],
                generator=torch.Generator().manual_seed(seed ^ _TRUNCATION_SEED),
            )
        batch = batch.to(self.device, non_blocking=self.pin)  # from page-locked memory: queued, not waited for
        self.optimizer.zero_grad(set_to_none=True)
        with autocast(self.precision, self.device):  # train.precision; the IRL solve stays in float32
            out = self.ddp(batch, generator=generator)
            losses = self.model.loss(batch, out)
        terms = torch.stack([getattr(losses, n).detach().float() for n in LOSS_TERMS])
        bad = (~torch.isfinite(terms)).any().float()[None]
        reduced = dist_utils.sum_across(torch.cat([torch.nan_to_num(terms, nan=0.0, posinf=0.0), bad]))
        # one read of the device for the decision and the logged terms (each float() of a GPU tensor is a wait)
        *means, flagged = torch.cat([reduced[:-1] / self.info.world_size, reduced[-1:]]).tolist()
        values = dict(zip(LOSS_TERMS, means, strict=True))
        if flagged > 0:
            raw = dict(zip(LOSS_TERMS, terms.tolist(), strict=True))
            return self._non_finite(f"loss is not finite ({raw})", values)
        losses.total.backward()
        clip = self.config["optim"]["grad_clip"]
        params = [p for p in self.model.parameters() if p.grad is not None]
        norm = torch.nn.utils.clip_grad_norm_(params, clip if clip > 0 else float("inf"))
        # mode diversity of this rank's batch (top max(metrics_k) modes), to see a collapse while it happens; read
        # with the gradient norm in one wait for the device (it depends on the outputs only, not on the update)
        div = mode_diversity(
            out.trajectories.detach(), out.probabilities.detach(), batch.future, batch.future_mask, k=max(self.ks)
        )
        parts = [norm.detach().reshape(1), div.spread.mean()[None], div.far_share.mean()[None]]  # cat promotes dtypes
        grad_norm, spread, far_share = torch.cat(parts).tolist()
        if not math.isfinite(grad_norm):
            return self._non_finite(f"gradient norm is {grad_norm}", values)
        self.optimizer.step()
        if self.ema is not None:
            self.ema.update(self.model)
        return {**values, "grad_norm": grad_norm, "spread": spread, "far_share": far_share}

    def _non_finite(self, what: str, values: dict[str, Any]) -> dict[str, Any]:
        t = self.config["train"]
        self.optimizer.zero_grad(set_to_none=True)
        if t["nan_policy"] == "error":
            raise NonFiniteLossError(
                f"step {self.step}: {what}; stopping (the last checkpoint is {self.out / 'last.pt'}; set "
                "train.nan_policy=skip to skip such steps)"
            )
        self.skipped += 1
        if self.skipped > t["max_skipped"]:
            raise NonFiniteLossError(f"step {self.step}: {what}; {self.skipped} steps skipped > train.max_skipped")
        return {**values, "grad_norm": ""}

    # ------------------------------------------------------------------------------------------------ budget
    def _validation_seconds(self) -> float:
        """Seconds of one validation pass, from a few validation batches scaled to the split (every rank runs it)."""
        probe = self.val[:_PROBE_BATCHES]
        if not probe:
            return 0.0
        tick = time.perf_counter()
        loader = build_loader(
            self.splits.val, probe, num_workers=self.config["train"]["num_workers"], pin_memory=self.pin
        )
        validate(self.model, loader, self.device, self.ks)
        seconds = (time.perf_counter() - tick) * len(self.val) / len(probe)
        return float(dist_utils.sum_across(torch.tensor([seconds], dtype=torch.float64))[0]) / self.info.world_size

    def _plan(self, step_seconds: list[float]) -> None:
        """Fix total_steps of a time budget from the measured costs (rank 0 decides, every rank follows)."""
        assert self.budget is not None and self.budget.seconds is not None
        val_seconds = self._validation_seconds()
        per_step = sorted(step_seconds)[len(step_seconds) // 2]  # the median: robust to a slow step
        total = plan_steps(
            budget_seconds=self.budget.seconds,
            elapsed_seconds=self.elapsed + val_seconds * len(self.val[:_PROBE_BATCHES]) / max(1, len(self.val)),
            steps_done=self.step + 1,
            seconds_per_step=per_step,
            seconds_per_validation=val_seconds,
            steps_per_epoch=self.sampler.num_batches,
            eval_every=self.config["train"]["eval_every"],
        )
        mine = torch.tensor([total if self.info.is_main else 0], dtype=torch.float64)
        self.total_steps, self.planned = int(dist_utils.sum_across(mine)[0]), True
        self._val_seconds = val_seconds
        if self.info.is_main:
            tqdm.write(
                f"time budget {self.budget.text}: {per_step:.3f} s per step, {val_seconds:.1f} s per validation "
                f"-> {self.total_steps} steps ({self.total_steps * self.config['train']['batch_size']} samples)",
                file=sys.stderr,
            )

    def _time_left(self, step_seconds: float) -> float:
        """Seconds the run still needs: its steps left and the validations among them."""
        steps_left = max(0, self.total_steps - self.step)
        every = self.config["train"]["eval_every"] or self.sampler.num_batches
        validations = steps_left // max(1, every) + 1
        return steps_left * step_seconds + validations * self._val_seconds

    def _progress_line(self, step_seconds: float) -> str:
        total = self.total_steps if self.planned else "?"
        left = format_duration(self._time_left(step_seconds)) if self.planned else "?"
        return f"step {self.step}/{total}, {format_duration(self.elapsed)} elapsed, about {left} left"

    def fit(self) -> TrainResult:
        cfg, t = self.config, self.config["train"]
        start = time.perf_counter()
        base_elapsed = self.elapsed
        bar = tqdm(
            total=self.total_steps if self.planned else None,
            initial=self.step,
            desc="train",
            unit="step",
            disable=not (cfg["log"]["progress"] and self.info.is_main),
            dynamic_ncols=True,
        )
        last_eval = self.step if self.metrics else -1
        calibrate = calibration_steps(cfg["optim"]["warmup_steps"])
        measured: list[float] = []  # seconds of this session's training steps, the first left out (one-off costs)
        self._val_seconds = 0.0
        step_avg, session_steps = 0.0, 0
        while self.step < self.total_steps and not self._patience_spent():
            batches = self.sampler.batches(self.epoch, self.batch_in_epoch)
            loader = build_loader(self.splits.train, batches, num_workers=t["num_workers"], pin_memory=self.pin)
            tick = time.perf_counter()
            for batch in loader:
                size = len(batch) * self.info.world_size
                lr = self.optimizer.param_groups[0]["lr"]
                row = self._train_step(batch)
                now = time.perf_counter()
                seconds, tick = now - tick, now
                self.elapsed = base_elapsed + (now - start)
                session_steps += 1
                if session_steps > 1:
                    measured.append(seconds)
                step_avg = seconds if session_steps == 1 else 0.9 * step_avg + 0.1 * seconds
                if not self.planned and self.step + 1 >= calibrate and len(measured) >= 3:
                    self._plan(measured)  # before the scheduler computes the next step's rate
                    bar.total = self.total_steps
                    bar.refresh()
                with warnings.catch_warnings():  # a skipped (non-finite) step leaves optimizer.step() out
                    warnings.simplefilter("ignore", UserWarning)
                    self.scheduler.step()
                self.step += 1
                self.batch_in_epoch += 1
                rate = size / max(seconds, 1e-9)
                if self.step % cfg["log"]["every"] == 0 or self.step == self.total_steps:
                    full = {"step": self.step, "epoch": self.epoch, "lr": lr, **row, "samples_per_s": rate}
                    self.logger.train_step({**full, "skipped": self.skipped})
                bar.update()
                left = {"left": format_duration(self._time_left(step_avg))} if self.planned else {}
                bar.set_postfix(
                    {k: f"{row[k]:.3f}" for k in ("total", "irl", "reg_refined", "cls", "spread") if k in row}
                    | {"samples/s": f"{rate:.1f}"}
                    | left
                )
                end_of_epoch = self.batch_in_epoch >= self.sampler.num_batches
                done = self.step >= self.total_steps
                due = t["eval_every"] and self.step % t["eval_every"] == 0
                if due or (end_of_epoch and not t["eval_every"]) or done:
                    tock = time.perf_counter()
                    self._validate()
                    self._val_seconds = time.perf_counter() - tock
                    last_eval = self.step
                    done = done or self._patience_spent()
                    if self.info.is_main:
                        tqdm.write(self._progress_line(step_avg), file=sys.stderr)
                self.elapsed = base_elapsed + (time.perf_counter() - start)
                if self.step % t["checkpoint_every"] == 0 or end_of_epoch or done:
                    self._save("last.pt")
                if done:
                    break
                tick = time.perf_counter()
            if self.batch_in_epoch >= self.sampler.num_batches:
                self.epoch, self.batch_in_epoch = self.epoch + 1, 0
        bar.close()
        if last_eval != self.step:
            self._validate()
            self._save("last.pt")
        self.logger.close()
        result = TrainResult(
            out=str(self.out),
            step=self.step,
            epoch=self.epoch,
            seconds=time.perf_counter() - start,
            metrics=self.metrics,
            best=self.best,
            skipped=self.skipped,
            train_samples=len(self.splits.train),
            val_samples=len(self.splits.val),
            param_hash=parameter_hash(self.model),
            init_from=None if self.init_report is None else _init_summary(self.init_report),
            time_budget=None if self.budget is None else self.budget.text,
            planned_steps=self.total_steps,
            stopped_early=self._patience_spent(),
        )
        if self.info.is_main:
            _write_text(self.out / "summary.json", json.dumps(result.__dict__, indent=1))
        return result


def _write_text(path: Path, text: str) -> None:
    """Write a run file atomically (a crash or a full disk leaves the old file or none, never half of one)."""
    atomic_write(path, lambda tmp: tmp.write_text(text))


def _init_summary(report: InitReport) -> dict[str, Any]:
    """The short form of a warm start for ``summary.json`` (the full list is in ``init_from.json``)."""
    full = report.as_dict()
    return {k: full[k] for k in ("path", "loaded", "loaded_elements", "total_elements")} | {
        "skipped": sorted(report.shape_mismatch) + list(report.missing)
    }


def train(config: dict[str, Any], *, resume: str | None = None) -> TrainResult:
    """Train FiM with a resolved config (see :func:`fim_predictor.training.config.load_config`).

    Args:
        config: The resolved training config.
        resume: None (a new run; an existing ``last.pt`` in the run folder is overwritten), ``"auto"`` (continue
            from ``<out>/last.pt`` if it exists) or a checkpoint path.

    Returns:
        The :class:`TrainResult` (on every rank; only rank 0 writes files).

    Raises:
        ConfigError, CheckpointError, EmptySplitError, NonFiniteLossError, ValueError: With a clear message.
    """
    try:
        run = _Run(config, resume)
        run.prepare()
        result = run.fit()
        # gloo can abort a rank that destroys the group while a peer still uses it (rank 0 writes files last)
        dist_utils.barrier()
        return result
    finally:
        dist_utils.cleanup()
