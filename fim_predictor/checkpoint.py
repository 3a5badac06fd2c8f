r"""Checkpoints of the FiM predictor: one self-verifying file per checkpoint, written atomically.

File layout (``FORMAT``)::

    b"FIMCKPT1\\n" + <64 hex chars: sha256 of the payload> + b"\\n" + <payload: torch.save of a plain dict>

The payload holds only tensors and plain containers (the model config as a dict, see :func:`model_config_to_dict`,
in the layout ``CONFIG_LAYOUT``), so
it is read back with ``torch.load(weights_only=True)``: loading a checkpoint never runs pickled code. The hash
is checked before the payload is unpickled, so a truncated or corrupted file is reported as such.

Writing goes to a temporary file in the same folder, is flushed and fsynced, then ``os.replace``-d over the
target: a crash or a full disk at any moment leaves either the old or the new checkpoint, never a mix.

Usage::

    save_checkpoint("run/last.pt", Checkpoint(config=model.config, model_state=model.state_dict(), step=10, epoch=0))
    model = load_model("run/last.pt", device="cuda")
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import math
import os
import typing
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from fim_predictor.model.config import (
    DecoderConfig,
    EncoderConfig,
    FiMConfig,
    GridConfig,
    LossConfig,
    OGMConfig,
    QIRLConfig,
)
from fim_predictor.model.fim import FiMModel

__all__ = [
    "DEFAULT_CHECKPOINT",
    "FORMAT",
    "SHIPPED",
    "Checkpoint",
    "CheckpointError",
    "CheckpointWriteError",
    "CONFIG_LAYOUT",
    "config_diff",
    "load_checkpoint",
    "load_model",
    "migrate_config_dict",
    "model_config_from_dict",
    "model_from_checkpoint",
    "model_config_to_dict",
    "save_checkpoint",
]

FORMAT = "fim-checkpoint/1"
CONFIG_LAYOUT = 2
"""Layout of the stored model config dict (the payload's ``config_layout``; a checkpoint without one has layout 1).

1: ``decoder.num_proposal_queries`` holds the resolved number (the training rollouts where it was not set).
2: it holds the setting (None: the training rollouts, see ``FiMConfig.num_proposal_queries``).
"""
_MAGIC = b"FIMCKPT1\n"
_HEADER_LEN = len(_MAGIC) + 64 + 1
_SUB_CONFIGS: dict[str, type] = {
    "encoder": EncoderConfig,
    "grid": GridConfig,
    "qirl": QIRLConfig,
    "ogm": OGMConfig,
    "decoder": DecoderConfig,
    "loss": LossConfig,
}

_ASSETS = Path(__file__).resolve().parent / "assets"
SHIPPED: dict[str, Path] = {
    "highway": _ASSETS / "fim_highway.pt",
    "real": _ASSETS / "fim_real.pt",
    "nuscenes": _ASSETS / "fim_nuscenes.pt",
}
"""The shipped checkpoints by name (``--checkpoint highway``, ``load_predictor("real")``): ``highway`` trained on
highway-env scenes (``configs/highway_broad.yaml``), ``real`` fine-tuned from it on the pooled real 10 Hz datasets
(``configs/real.yaml``, ``benchmarks/accuracy_real.py --pooled``), ``nuscenes`` on nuScenes' 2 Hz windows (2 s of
history, 6 s of future, 10 modes; ``configs/real_nuscenes.yaml``, ``benchmarks/real_nuscenes.py``). A name whose
file the package lacks is refused."""
_ASSET = SHIPPED["highway"]
DEFAULT_CHECKPOINT: Path | None = _ASSET if _ASSET.is_file() else None
"""The shipped pretrained highway-env checkpoint (``SHIPPED["highway"]``), or None when the package carries none."""


class CheckpointError(ValueError):
    """A checkpoint cannot be used: missing, corrupt, of another format, or for another model config."""


class CheckpointWriteError(OSError):
    """Writing a checkpoint failed (e.g. disk full); the previous file at the target path is intact."""


@dataclass
class Checkpoint:
    """Everything a training run needs to continue exactly, and a model needs to predict.

    Attributes:
        config: The model config.
        model_state: ``model.state_dict()`` (unwrapped from DDP).
        step: Optimiser steps done.
        epoch: The epoch the next step belongs to.
        optimizer_state: ``optimizer.state_dict()``.
        scheduler_state: ``scheduler.state_dict()``.
        rng_state: Random states (torch, numpy, python, cuda) of the saving process.
        data_state: Data position: ``epoch``, ``batch`` (batches of that epoch done), ``seed``.
        train_config: The full resolved training config (the YAML as a dict).
        metrics: Validation metrics at save time.
        ema_state: The moving average of the weights (``optim.ema_decay``; see
            :mod:`fim_predictor.training.ema`), or None.
    """

    config: FiMConfig
    model_state: dict[str, torch.Tensor]
    step: int = 0
    epoch: int = 0
    optimizer_state: dict | None = None
    scheduler_state: dict | None = None
    rng_state: dict | None = None
    data_state: dict | None = None
    train_config: dict | None = None
    metrics: dict[str, float] | None = None
    ema_state: dict[str, torch.Tensor] | None = None

    @property
    def weights(self) -> dict[str, torch.Tensor]:
        """The weights to predict with: the moving average when the run kept one, else ``model_state``."""
        if self.ema_state:
            from fim_predictor.training.ema import averaged_weights

            return averaged_weights(self.ema_state)
        return self.model_state


# ------------------------------------------------------------------------------------------------ config dicts
def model_config_to_dict(config: FiMConfig) -> dict[str, Any]:
    """The fields of a :class:`FiMConfig` (and its sub-configs) as a plain, YAML/JSON-able dict.

    Settings only (derived values are properties); tuples become lists. The layout is :data:`CONFIG_LAYOUT`.
    """

    def plain(obj: Any) -> Any:
        if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
            return {f.name: plain(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
        if isinstance(obj, (tuple, list)):
            return [plain(v) for v in obj]
        return obj

    return plain(config)


# What the model was before each option below existed: a stored config without the key gets this value, so a
# checkpoint written before the option keeps its architecture and objective (a YAML config without the key gets
# the dataclass default instead). ``decoder.anchor`` is handled by ``_sub_from_dict`` (from ``cv_anchor``).
LEGACY_VALUES: dict[str, dict[str, Any]] = {
    "encoder": {"input_scale": 1.0, "kinematics": False},
    "qirl": {"demo_rollouts": 0},
    "decoder": {"anchor": "none", "query_inputs": False, "grt_query": False, "relative_scores": False},
    "loss": {"proposal_weight": 0.0, "refined_winner": "proposal", "cls_on": "probabilities", "cls_ce_weight": 0.0},
}


def migrate_config_dict(data: Any, layout: int = 1) -> Any:
    """A stored model config dict in the current layout, the keys it predates set to their :data:`LEGACY_VALUES`.

    Checkpoints store every field of their version's config, so a missing key means the checkpoint is older
    than the option; filling it with the behaviour it was trained with keeps its predictions unchanged. A dict
    of layout 1 (see :data:`CONFIG_LAYOUT`) stored ``decoder.num_proposal_queries`` resolved: where it equals
    the training rollouts (what an unset value resolved to) it becomes None, which builds the same model.

    Args:
        data: The stored dict (returned as it is when not a mapping; the caller's dict is not changed).
        layout: Its :data:`CONFIG_LAYOUT` (1 for a checkpoint that records none).

    Returns:
        A migrated copy.
    """
    if not isinstance(data, dict):
        return data
    out = dict(data)
    if layout < 2:
        out = _unresolve_proposal_queries(out)
    for name, legacy in LEGACY_VALUES.items():
        sub = out.get(name)
        if not isinstance(sub, dict):
            continue
        sub = dict(sub)
        for key, value in legacy.items():
            if key == "anchor" and "cv_anchor" in sub:
                continue  # read from cv_anchor below
            sub.setdefault(key, value)
        out[name] = sub
    return out


def _unresolve_proposal_queries(data: dict[str, Any]) -> dict[str, Any]:
    """Layout 1 -> 2: a ``decoder.num_proposal_queries`` equal to the training rollouts becomes None (unset)."""
    decoder, qirl = data.get("decoder"), data.get("qirl")
    if not isinstance(decoder, dict) or not isinstance(qirl, dict):
        return data
    rollouts = qirl.get("num_rollouts_train", QIRLConfig.num_rollouts_train)
    if decoder.get("num_proposal_queries") is not None and decoder["num_proposal_queries"] == rollouts:
        data["decoder"] = {**decoder, "num_proposal_queries": None}
    return data


# The largest value of each size field of a model config read from a file (a checkpoint or a training config),
# far above any FiM trained with this toolkit (the presets: hidden 128, a 48 x 32 grid, 256 rollouts). A file asking
# for more is refused before a model is built: a 2.9 KB checkpoint with hidden_size=32768 asked for a 444 GiB model.
SIZE_LIMITS: dict[str, int] = {
    "hidden_size": 2048,
    "history_steps": 1000,
    "future_steps": 1000,
    "ogm_steps": 1000,
    "encoder.agent_scales": 16,
    "encoder.agent_blocks": 32,
    "encoder.map_layers": 32,
    "encoder.context_layers": 32,
    "encoder.num_heads": 64,
    "encoder.rpe_hidden": 1024,
    "encoder.num_agent_types": 1024,
    "encoder.num_lane_types": 1024,
    "grid.height": 1024,
    "grid.width": 1024,
    "grid.plan_horizon": 1000,
    "grid.layers": 32,
    "qirl.num_rollouts_train": 10_000,
    "qirl.num_rollouts_eval": 10_000,
    "qirl.reward_layers": 32,
    "qirl.demo_rollouts": 10_000,
    "ogm.base_channels": 1024,
    "ogm.levels": 8,
    "decoder.num_modes": 256,
    "decoder.num_proposal_queries": 10_000,
    "decoder.mamba_layers": 32,
    "decoder.mamba_state": 1024,
    "decoder.refine_layers": 32,
    "decoder.kmeans_iterations": 10_000,
    "decoder.token_stride": 1000,
}


def check_config_values(config: FiMConfig) -> None:
    """Check the types and sizes of a model config's fields (see :data:`SIZE_LIMITS`); nothing is allocated.

    Raises:
        ValueError: Naming the first field that is not of its type (an integer where one is expected, a finite
            number for a float) or exceeds its limit.
    """

    def walk(obj: Any, prefix: str) -> None:
        hints = typing.get_type_hints(type(obj))
        for f in dataclasses.fields(obj):
            name, value, hint = f"{prefix}{f.name}", getattr(obj, f.name), hints.get(f.name)
            if dataclasses.is_dataclass(value):
                walk(value, f"{name}.")
                continue
            if hint in (int, int | None) and value is not None:
                if isinstance(value, bool) or not isinstance(value, int):
                    raise ValueError(f"model config {name} must be an integer, got {value!r}")
            elif hint is float and (isinstance(value, bool) or not isinstance(value, int | float)):
                raise ValueError(f"model config {name} must be a number, got {value!r}")
            elif hint is float and not math.isfinite(value):
                raise ValueError(f"model config {name} must be a finite number, got {value!r}")
            limit = SIZE_LIMITS.get(name)
            if limit is not None and value is not None and value > limit:
                raise ValueError(
                    f"model config {name}={value} exceeds this toolkit's limit of {limit} (checked before a model is "
                    "built, so that a corrupt file cannot ask for an oversized one)"
                )

    walk(config, "")


def model_config_from_dict(data: dict[str, Any]) -> FiMConfig:
    """Rebuild a :class:`FiMConfig` from :func:`model_config_to_dict` output (or a partial dict: missing = default).

    The dict must be in the current layout (a stored one goes through :func:`migrate_config_dict` first).

    Raises:
        ValueError: For an unknown key (naming it and the valid ones), an invalid value, or a size beyond
            :data:`SIZE_LIMITS` (checked before any model is built).
    """
    if not isinstance(data, dict):
        raise ValueError(f"a model config must be a mapping, got {type(data).__name__}")
    kwargs: dict[str, Any] = {}
    top = {f.name for f in dataclasses.fields(FiMConfig)}
    for key, value in data.items():
        if key not in top:
            raise ValueError(f"unknown model config key {key!r}; valid keys: {sorted(top)}")
        if key in _SUB_CONFIGS:
            kwargs[key] = _sub_from_dict(key, value)
        else:
            kwargs[key] = value
    config = FiMConfig(**kwargs)  # holds no tensors: checking its sizes afterwards allocates nothing big
    check_config_values(config)
    return config


def _sub_from_dict(name: str, value: Any) -> Any:
    cls = _SUB_CONFIGS[name]
    if isinstance(value, cls):
        return dataclasses.replace(value)
    if not isinstance(value, dict):
        raise ValueError(f"model config {name!r} must be a mapping, got {type(value).__name__}")
    values = dict(value)
    if name == "decoder" and "cv_anchor" in values:  # the boolean that ``anchor`` replaced
        cv = values.pop("cv_anchor")
        values.setdefault("anchor", "cv" if cv else "none")
    valid = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(values) - valid)
    if unknown:
        raise ValueError(f"unknown model config key(s) {[f'{name}.{k}' for k in unknown]}; valid: {sorted(valid)}")
    if name == "grid" and values.get("agent_cell") is not None:
        values["agent_cell"] = tuple(int(v) for v in values["agent_cell"])
    hints = typing.get_type_hints(cls)
    for key, v in values.items():
        if hints.get(key) is float and isinstance(v, int) and not isinstance(v, bool):
            values[key] = float(v)
    return cls(**values)


def config_diff(a: FiMConfig, b: FiMConfig) -> list[str]:
    """Dotted names of the fields where two model configs differ, e.g. ``["grid.height", "hidden_size"]``.

    ``decoder.num_proposal_queries`` is compared resolved (:attr:`FiMConfig.num_proposal_queries`): unset and set to
    the training rollouts build the same model.
    """

    def flat(d: dict[str, Any], prefix: str = "") -> dict[str, Any]:
        out: dict[str, Any] = {}
        for k, v in d.items():
            if isinstance(v, dict):
                out.update(flat(v, f"{prefix}{k}."))
            else:
                out[f"{prefix}{k}"] = v
        return out

    fa, fb = flat(_resolved_dict(a)), flat(_resolved_dict(b))
    return sorted(k for k in set(fa) | set(fb) if fa.get(k) != fb.get(k))


def _resolved_dict(config: FiMConfig) -> dict[str, Any]:
    """:func:`model_config_to_dict` with ``decoder.num_proposal_queries`` resolved (for comparisons)."""
    out = model_config_to_dict(config)
    out["decoder"]["num_proposal_queries"] = config.num_proposal_queries
    return out


# ---------------------------------------------------------------------------------------------------- saving
def _payload(checkpoint: Checkpoint) -> dict[str, Any]:
    return {
        "format": FORMAT,
        "config": model_config_to_dict(checkpoint.config),
        "config_layout": CONFIG_LAYOUT,
        "model_state": {k: v.detach().cpu() for k, v in checkpoint.model_state.items()},
        "step": int(checkpoint.step),
        "epoch": int(checkpoint.epoch),
        "optimizer_state": checkpoint.optimizer_state,
        "scheduler_state": checkpoint.scheduler_state,
        "rng_state": checkpoint.rng_state,
        "data_state": checkpoint.data_state,
        "train_config": checkpoint.train_config,
        "metrics": None if checkpoint.metrics is None else {k: float(v) for k, v in checkpoint.metrics.items()},
        "ema_state": None
        if checkpoint.ema_state is None
        else {k: v.detach().cpu() for k, v in checkpoint.ema_state.items()},
    }


def _write_bytes(handle: typing.BinaryIO, data: bytes) -> None:
    """Write all of ``data`` (a seam for tests that simulate a full disk)."""
    view = memoryview(data)
    chunk = 1 << 20
    for start in range(0, len(view), chunk):
        handle.write(view[start : start + chunk])


def save_checkpoint(path: str | os.PathLike[str], checkpoint: Checkpoint) -> Path:
    """Write a checkpoint atomically, with a content hash.

    Args:
        path: Target file; its folder is created if needed.
        checkpoint: What to save. Tensors are moved to the CPU.

    Returns:
        The path written.

    Raises:
        CheckpointWriteError: If writing fails (e.g. ``ENOSPC``); the temporary file is removed and a previous
            file at ``path`` is left as it was.
        CheckpointError: If the checkpoint holds something that is not a tensor or plain container.
    """
    target = Path(path)
    buffer = io.BytesIO()
    try:
        torch.save(_payload(checkpoint), buffer)
    except Exception as error:  # noqa: BLE001 - report what could not be serialised
        raise CheckpointError(f"{target}: cannot serialise the checkpoint: {error}") from error
    data = buffer.getvalue()
    digest = hashlib.sha256(data).hexdigest().encode()
    tmp = target.with_name(f".{target.name}.{os.getpid()}.tmp")
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
        with open(tmp, "wb") as handle:
            handle.write(_MAGIC + digest + b"\n")
            _write_bytes(handle, data)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, target)
        _fsync_dir(target.parent)
    except OSError as error:
        tmp.unlink(missing_ok=True)
        kept = "the previous checkpoint there is intact" if target.exists() else "nothing was written"
        raise CheckpointWriteError(
            error.errno, f"could not write checkpoint {target} ({error.strerror or error}); {kept}"
        ) from error
    return target


def _fsync_dir(folder: Path) -> None:
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


# --------------------------------------------------------------------------------------------------- loading
def load_checkpoint(path: str | os.PathLike[str], *, map_location: str | torch.device = "cpu") -> Checkpoint:
    """Read and verify a checkpoint written by :func:`save_checkpoint`.

    Args:
        path: The file.
        map_location: Where tensors are loaded (``torch.load``'s ``map_location``).

    Returns:
        The :class:`Checkpoint`.

    Raises:
        CheckpointError: If the file is missing or unreadable, not a FiM checkpoint, truncated or corrupt (hash
            mismatch), or its content is malformed; the message names the file and the problem.
    """
    p = Path(path)
    if not p.is_file():
        raise CheckpointError(f"checkpoint {p} does not exist" if not p.exists() else f"checkpoint {p} is not a file")
    try:
        raw = p.read_bytes()
    except OSError as error:
        raise CheckpointError(f"checkpoint {p} is unreadable: {error}") from error
    if not raw.startswith(_MAGIC):
        raise CheckpointError(f"{p} is not a FiM checkpoint (no {_MAGIC[:-1].decode()} header; wrong format)")
    if len(raw) < _HEADER_LEN or raw[_HEADER_LEN - 1 : _HEADER_LEN] != b"\n":
        raise CheckpointError(f"checkpoint {p} is truncated (incomplete header)")
    stored = raw[len(_MAGIC) : _HEADER_LEN - 1].decode("ascii", errors="replace")
    data = raw[_HEADER_LEN:]
    actual = hashlib.sha256(data).hexdigest()
    if actual != stored:
        raise CheckpointError(
            f"checkpoint {p} is corrupt or truncated: sha256 of its {len(data)} payload bytes is {actual[:12]}..., "
            f"the header says {stored[:12]}..."
        )
    try:
        payload = torch.load(io.BytesIO(data), map_location=map_location, weights_only=True)
    except Exception as error:  # noqa: BLE001 - any unpickling failure means a bad file
        raise CheckpointError(f"checkpoint {p} cannot be read: {error}") from error
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        found = payload.get("format") if isinstance(payload, dict) else type(payload).__name__
        raise CheckpointError(f"checkpoint {p} has format {found!r}, expected {FORMAT!r}")
    try:
        layout = int(payload.get("config_layout", 1))
        if layout > CONFIG_LAYOUT:
            raise ValueError(f"its model config has layout {layout}; this toolkit reads up to {CONFIG_LAYOUT}")
        config = model_config_from_dict(migrate_config_dict(payload["config"], layout))
        return Checkpoint(
            config=config,
            model_state=dict(payload["model_state"]),
            step=int(payload["step"]),
            epoch=int(payload["epoch"]),
            optimizer_state=payload.get("optimizer_state"),
            scheduler_state=payload.get("scheduler_state"),
            rng_state=payload.get("rng_state"),
            data_state=payload.get("data_state"),
            train_config=payload.get("train_config"),
            metrics=payload.get("metrics"),
            ema_state=payload.get("ema_state"),
        )
    except (KeyError, TypeError, ValueError) as error:
        raise CheckpointError(f"checkpoint {p} is malformed: {error}") from error


def load_model(
    path: str | os.PathLike[str], *, device: str | torch.device = "cpu", config: FiMConfig | None = None
) -> FiMModel:
    """A :class:`FiMModel` with the weights of a checkpoint, in eval mode, on ``device``.

    Args:
        path: The checkpoint.
        device: Where the model goes.
        config: If given, the model config the caller expects; it must equal the checkpoint's.

    Raises:
        CheckpointError: As :func:`load_checkpoint`; if ``config`` differs from the checkpoint's (naming the
            fields); if the weights do not fit the model.
    """
    checkpoint = load_checkpoint(path, map_location="cpu")
    if config is not None:
        diff = config_diff(config, checkpoint.config)
        if diff:
            a, b = _resolved_dict(config), _resolved_dict(checkpoint.config)
            shown = ", ".join(f"{k} (requested {_get(a, k)!r}, checkpoint {_get(b, k)!r})" for k in diff[:10])
            raise CheckpointError(f"checkpoint {path} was trained with another model config: {shown}")
    return model_from_checkpoint(checkpoint, path).to(device).eval()


def model_from_checkpoint(checkpoint: Checkpoint, path: str | os.PathLike[str]) -> FiMModel:
    """A :class:`FiMModel` of a loaded checkpoint's config holding its weights (the moving average if kept), on CPU.

    Raises:
        CheckpointError: If the weights do not fit the model (naming ``path``).
    """
    model = FiMModel(checkpoint.config)
    try:
        model.load_state_dict(checkpoint.weights)
    except RuntimeError as error:
        raise CheckpointError(f"checkpoint {path}: weights do not fit the model: {error}") from error
    return model


def _get(d: dict[str, Any], dotted: str) -> Any:
    for part in dotted.split("."):
        d = d.get(part) if isinstance(d, dict) else None  # type: ignore[assignment]
    return d
