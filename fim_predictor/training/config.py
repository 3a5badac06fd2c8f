"""Training configs: YAML files over built-in defaults, ``--set key=value`` overrides, validation.

A config has the sections ``model``, ``data``, ``optim``, ``train`` and ``log`` plus the top-level ``out`` (see
:data:`DEFAULTS` for every key and its default). ``model`` holds ``preset`` (a
:func:`~fim_predictor.model.config.preset_config` name) and any :class:`~fim_predictor.model.config.FiMConfig`
field to override, nested like the dataclasses (``model.grid.height``, ``model.decoder.head``). Every other
section accepts exactly the keys of :data:`DEFAULTS`; an unknown key is an error listing the valid ones.

Override values are parsed with YAML semantics: ``--set train.epochs=3 log.tensorboard=false
optim.lr=3e-4 data.highway.env_ids=[highway-v0]``. Only plain YAML is read (a ``!!python/...`` tag is an error).

Every float setting must be finite, and each numeric setting lies in its range of :data:`_RANGES` (e.g.
``optim.min_lr_ratio`` in ``[0, 1]``, ``train.val_batch_size >= 1``); a value outside is an error naming the key
and the range.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from fim_predictor.checkpoint import model_config_from_dict, model_config_to_dict
from fim_predictor.model.config import FiMConfig, preset_config

__all__ = ["DEFAULTS", "ConfigError", "apply_overrides", "load_config", "model_config", "parse_value", "resolve"]


class ConfigError(ValueError):
    """A training config is invalid (unknown key, wrong type, bad value)."""


ANY = object()  # marks a key whose default is None but that takes any value

DEFAULTS: dict[str, Any] = {
    "out": "runs/fim",
    "model": {"preset": "highway"},
    "data": {
        "source": "highway",  # highway | shards
        "train": None,  # shards: folder made by `python -m fim_predictor.data build` (train split), or a list of them
        "val": None,  # shards: the validation split's folder
        "cache_shards": 64,  # shards kept in memory per process (samples are shuffled within such blocks)
        "sample": {},  # SampleConfig overrides the model does not fix (max_agents, max_lanes, radii, ...)
        # training samples whose history is cut to a random length (training/augment.py), and the fewest steps kept
        "history_truncation": 0.0,
        "min_history": 1,
        "highway": {
            "env_ids": ["highway-v0", "merge-v0", "roundabout-v0", "intersection-v0"],
            "train_scenes": 300,
            "val_scenes": 100,
            "seed": 0,
            "episode_seconds": 8.0,
            "workers": 1,
            "cache": None,  # default <out>/data
        },
    },
    "optim": {
        "lr": 1.0e-3,
        "weight_decay": 1.0e-2,
        "betas": [0.9, 0.999],
        "schedule": "cosine",  # cosine | piecewise | constant
        "warmup_steps": 50,
        "min_lr_ratio": 0.01,
        "piecewise_epochs": [0.0, 1.0, 8.0, 10.0],  # SIMPL-style knots (fractional epochs allowed) ...
        "piecewise_factors": [0.1, 1.0, 1.0, 0.1],  # ... and the lr factor at each knot, linear in between
        "grad_clip": 5.0,  # max global grad norm; 0 = off
        "ema_decay": 0.0,  # validate and ship a moving average of the weights (training/ema.py); 0 = off
        "new_param_lr_scale": 1.0,  # warm starts: lr multiple of the tensors train.init_from left at initialisation
    },
    "train": {
        "epochs": 10,
        "max_steps": None,  # stop after this many steps (also shortens the schedule)
        "time_budget": None,  # "2h" / "90m" / "850k samples": the run's length, its schedule spread over it
        "batch_size": 16,  # per rank
        "val_batch_size": None,  # default batch_size
        "eval_every": None,  # steps; None = at the end of every epoch
        "checkpoint_every": 200,  # steps (last.pt); also at every epoch end and at the end
        "best_metric": "brier-minFDE_6",
        "best_mode": "min",  # min | max
        "metrics_k": [6],  # ArgoverseAccumulator k values reported
        "seed": 0,
        "device": "auto",  # auto | cpu | cuda | cuda:N
        "num_workers": 0,
        "drop_last": False,
        "nan_policy": "error",  # error | skip
        "max_skipped": 10,  # with nan_policy=skip: stop after this many skipped steps
        "threads": None,  # torch intra-op threads (None = torch's default)
        "precision": "fp32",  # fp32 | bf16 | auto (bf16 autocast where the CPU/GPU has it; training/precision.py)
        "init_from": None,  # checkpoint to initialise the weights from (name + shape match; fine-tuning)
        "patience": None,  # early stopping: validations without a new best after which the run ends (None = off)
    },
    "log": {"tensorboard": True, "csv": True, "progress": True, "every": 1},
}

_NULLABLE_ANY = {"data.train", "data.val", "data.highway.cache", "train.time_budget"}
_NULLABLE_STR = {"train.init_from"}
_NULLABLE_INT = {"train.eval_every", "train.threads", "train.max_steps", "train.val_batch_size", "train.patience"}
_CHOICES = {
    "data.source": ("highway", "shards"),
    "optim.schedule": ("cosine", "piecewise", "constant"),
    "train.best_mode": ("min", "max"),
    "train.nan_policy": ("error", "skip"),
    "train.precision": ("fp32", "bf16", "auto"),
}


@dataclass(frozen=True)
class _Range:
    """The values ``low <= v <= high`` (``<`` on an open side); ``high=None``: no upper bound."""

    low: float
    high: float | None = None
    open_low: bool = False
    open_high: bool = False

    def holds(self, value: float) -> bool:
        above = value > self.low if self.open_low else value >= self.low
        below = self.high is None or (value < self.high if self.open_high else value <= self.high)
        return above and below

    def describe(self) -> str:
        if self.high is None:
            return f"{'>' if self.open_low else '>='} {self.low:g}"
        return f"in {'(' if self.open_low else '['}{self.low:g}, {self.high:g}{')' if self.open_high else ']'}"


# The range of every numeric setting (lists: of each element; null, where allowed, is not checked). Counts of steps,
# samples and workers start at 1 where 0 would silently do nothing (log.every=0 divided by zero, a negative
# train.val_batch_size validated nothing); optimiser values where NaN or a negative value would not be caught
# later (grad_clip=NaN turned clipping off, min_lr_ratio=NaN gave lr=NaN).
_RANGES: dict[str, _Range] = {
    "data.cache_shards": _Range(1),
    "data.history_truncation": _Range(0, 1),
    "data.min_history": _Range(1),
    "data.highway.seed": _Range(0),
    "data.highway.episode_seconds": _Range(0, open_low=True),
    "data.highway.workers": _Range(1),
    "optim.lr": _Range(0, open_low=True),
    "optim.weight_decay": _Range(0),
    "optim.betas": _Range(0, 1, open_high=True),
    "optim.warmup_steps": _Range(0),
    "optim.min_lr_ratio": _Range(0, 1),
    "optim.piecewise_epochs": _Range(0),
    "optim.piecewise_factors": _Range(0),
    "optim.grad_clip": _Range(0),
    "optim.ema_decay": _Range(0, 1, open_high=True),  # 0 = off
    "optim.new_param_lr_scale": _Range(0, open_low=True),
    "train.epochs": _Range(0),
    "train.max_steps": _Range(1),
    "train.batch_size": _Range(1),
    "train.val_batch_size": _Range(1),
    "train.eval_every": _Range(1),
    "train.checkpoint_every": _Range(1),
    "train.metrics_k": _Range(1),
    "train.seed": _Range(0),
    "train.num_workers": _Range(0),
    "train.max_skipped": _Range(0),
    "train.threads": _Range(1),
    "train.patience": _Range(1),
    "log.every": _Range(1),
}


def parse_value(text: str) -> Any:
    """A ``--set`` value with YAML semantics (``true``, ``3``, ``1e-3``, ``[a, b]``, ``null``)."""
    value = yaml.safe_load(text) if text.strip() else ""
    if isinstance(value, str):
        try:
            return float(value) if _looks_numeric(value) else value
        except ValueError:
            return value
    return value


def _looks_numeric(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return text.strip().lower() not in ("nan", "inf", "-inf", "+inf", "infinity")


def load_config(path: str | Path | None, overrides: list[str] | None = None) -> dict[str, Any]:
    """Defaults, updated by a YAML file and then by ``key=value`` overrides; validated.

    Raises:
        ConfigError: For a missing/unreadable file, an unknown key (listing the valid ones), or a bad value.
    """
    config = copy.deepcopy(DEFAULTS)
    if path is not None:
        p = Path(path)
        if not p.is_file():
            raise ConfigError(f"config file {p} does not exist")
        try:
            data = yaml.safe_load(p.read_text(encoding="utf-8")) or {}
        except UnicodeDecodeError as error:
            raise ConfigError(f"config file {p} is not UTF-8 text ({error})") from error
        except OSError as error:
            raise ConfigError(f"config file {p} cannot be read ({error})") from error
        except (yaml.YAMLError, RecursionError) as error:
            raise ConfigError(f"config file {p} is not valid YAML: {error}") from error
        if not isinstance(data, dict):
            raise ConfigError(f"config file {p} must hold a mapping, got {type(data).__name__}")
        _merge(config, data, "")
    apply_overrides(config, overrides or [])
    return resolve(config)


def apply_overrides(config: dict[str, Any], overrides: list[str]) -> dict[str, Any]:
    """Apply ``section.key=value`` strings in place (values parsed by :func:`parse_value`)."""
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"override {item!r} must look like key=value (e.g. train.epochs=3)")
        key, text = item.split("=", 1)
        parts = key.strip().split(".")
        if not all(parts):
            raise ConfigError(f"override {item!r}: bad key {key!r}")
        try:
            nested: Any = parse_value(text)
        except (yaml.YAMLError, RecursionError) as error:
            first = str(error).splitlines()[0] if str(error) else type(error).__name__
            raise ConfigError(f"override {item!r}: the value is not plain YAML ({first})") from error
        for part in reversed(parts):
            nested = {part: nested}
        _merge(config, nested, "")
    return config


def _merge(base: dict[str, Any], update: dict[str, Any], prefix: str) -> None:
    for key, value in update.items():
        name = f"{prefix}{key}"
        free = name == "model" or name.startswith("model.") or name.startswith("data.sample")
        if key not in base and not free:
            valid = ", ".join(sorted(f"{prefix}{k}" for k in base))
            raise ConfigError(f"unknown config key {name!r}; valid keys here: {valid}")
        if isinstance(value, dict) and isinstance(base.get(key), dict):
            _merge(base[key], value, f"{name}.")
        elif isinstance(base.get(key), dict) and value is not None and not free:
            raise ConfigError(f"config key {name!r} is a section; set its keys ({name}.KEY=...)")
        else:
            base[key] = copy.deepcopy(value)


def resolve(config: dict[str, Any]) -> dict[str, Any]:
    """Check a merged config and complete its ``model`` section (every FiMConfig field); returns it.

    Types and values are checked against :data:`DEFAULTS` (ints are coerced to floats where a float is expected).

    Raises:
        ConfigError: Naming the key.
    """
    _check(config, DEFAULTS, "")
    for name, choices in _CHOICES.items():
        section, key = name.split(".")
        if config[section][key] not in choices:
            raise ConfigError(f"{name} must be one of {choices}, got {config[section][key]!r}")
    _check_ranges(config)
    t, o = config["train"], config["optim"]
    if t["time_budget"] is not None:
        from fim_predictor.training.budget import parse_budget

        try:
            parse_budget(t["time_budget"])
        except ValueError as error:
            raise ConfigError(str(error)) from error
        if t["max_steps"] is not None:
            raise ConfigError("set train.time_budget or train.max_steps, not both (the budget fixes the run's length)")
    elif t["epochs"] < 1 and t["max_steps"] is None:
        raise ConfigError("train.epochs must be >= 1 (or set train.max_steps or train.time_budget)")
    if len(o["piecewise_epochs"]) != len(o["piecewise_factors"]) or len(o["piecewise_epochs"]) < 2:
        raise ConfigError("optim.piecewise_epochs and optim.piecewise_factors need the same length (>= 2)")
    if sorted(o["piecewise_epochs"]) != list(o["piecewise_epochs"]):
        raise ConfigError("optim.piecewise_epochs must be increasing")
    model = model_config(config)
    config["model"] = {"preset": config["model"].get("preset", "highway"), **model_config_to_dict(model)}
    if config["data"]["source"] == "shards":
        for split in ("train", "val"):
            if not config["data"][split]:
                raise ConfigError(f"data.source=shards needs data.{split} (a folder built by fim_predictor.data)")
        from fim_predictor.training.data import train_roots

        try:
            train_roots(config["data"]["train"])
        except ValueError as error:
            raise ConfigError(str(error)) from error
    return config


def _check_ranges(config: dict[str, Any]) -> None:
    for name, allowed in _RANGES.items():
        value: Any = config
        for part in name.split("."):
            value = value[part]
        for item in value if isinstance(value, list) else [value]:
            if item is not None and not allowed.holds(item):
                what = f"every value of {name}" if isinstance(value, list) else name
                null = " (or null)" if name in _NULLABLE_INT else ""
                raise ConfigError(f"{what} must be {allowed.describe()}{null}, got {value!r}")


def _check(config: dict[str, Any], defaults: dict[str, Any], prefix: str) -> None:
    for key, default in defaults.items():
        name = f"{prefix}{key}"
        value = config.get(key, default)
        if name in ("model", "data.sample"):
            if not isinstance(value, dict):
                raise ConfigError(f"{name} must be a mapping, got {value!r}")
            continue
        if isinstance(default, dict):
            _check(value, default, f"{name}.")
            continue
        if name in _NULLABLE_ANY or (value is None and name in _NULLABLE_INT | _NULLABLE_STR):
            continue
        if name in _NULLABLE_STR:
            if not isinstance(value, str) or not value.strip():
                raise ConfigError(f"{name} must be a file path (a string) or null, got {value!r}")
            continue
        config[key] = _coerce(name, value, default)


def _coerce(name: str, value: Any, default: Any) -> Any:
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise ConfigError(f"{name} must be true or false, got {value!r}")
        return value
    if isinstance(default, float):
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{name} must be a number, got {value!r}")
        if not math.isfinite(value):
            raise ConfigError(f"{name} must be a finite number, got {value!r}")
        return float(value)
    if isinstance(default, int) or name in _NULLABLE_INT:
        if isinstance(value, float) and value.is_integer():
            value = int(value)
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{name} must be an integer, got {value!r}")
        return value
    if isinstance(default, str):
        if not isinstance(value, str):
            raise ConfigError(f"{name} must be a string, got {value!r}")
        return value
    if isinstance(default, list):
        if not isinstance(value, list):
            raise ConfigError(f"{name} must be a list, got {value!r}")
        if default and isinstance(default[0], float):
            return [_coerce(f"{name}[]", v, 0.0) for v in value]
        if default and isinstance(default[0], int):
            return [_coerce(f"{name}[]", v, 0) for v in value]
        return list(value)
    return value


def model_config(config: dict[str, Any]) -> FiMConfig:
    """The :class:`FiMConfig` of a config's ``model`` section: ``preset_config(preset)`` updated by the rest.

    Raises:
        ConfigError: For an unknown preset or model key (listing the valid keys), or an invalid value.
    """
    section = dict(config["model"])
    name = section.pop("preset", "highway")
    decoder = section.get("decoder")
    if isinstance(decoder, dict) and "cv_anchor" in decoder:  # the boolean that decoder.anchor replaced
        decoder = dict(decoder)
        cv = decoder.pop("cv_anchor")
        decoder.setdefault("anchor", "cv" if cv else "none")
        section["decoder"] = decoder
    try:
        base = model_config_to_dict(preset_config(name))
        grid = section.get("grid") or {}
        if ("height" in grid or "width" in grid) and "agent_cell" not in grid:
            base["grid"]["agent_cell"] = None  # GridSpec places the agent cell of the new grid size
        _deep_update(base, section, "model.")
        return model_config_from_dict(base)
    except (ValueError, TypeError) as error:
        if isinstance(error, ConfigError):
            raise
        text = str(error)
        # FiMConfig's own checks name the key already ("model config grid.height must be ...")
        raise ConfigError(text if text.startswith("model config ") else f"model section: {text}") from error


def _deep_update(base: dict[str, Any], update: dict[str, Any], prefix: str) -> None:
    for key, value in update.items():
        if key not in base:
            raise ConfigError(f"unknown config key '{prefix}{key}'; valid keys here: {sorted(base)}")
        if isinstance(base[key], dict):
            if not isinstance(value, dict):
                raise ConfigError(f"{prefix}{key} is a section; set its keys ({prefix}{key}.KEY=...)")
            _deep_update(base[key], value, f"{prefix}{key}.")
        else:
            base[key] = _model_value(f"{prefix}{key}", value, base[key])


def _model_value(name: str, value: Any, default: Any) -> Any:
    """A model key's value checked against its default's type, so that the error names the key and the value.

    Only the clear mismatches are refused here (text for a number, a number for a flag, ...); ranges and the finer
    rules stay with :class:`~fim_predictor.model.config.FiMConfig`'s own checks.
    """
    if default is None or value is None:
        return value
    if isinstance(default, bool) or isinstance(value, bool):
        if isinstance(default, bool) != isinstance(value, bool):
            want = "true or false" if isinstance(default, bool) else f"a {type(default).__name__}"
            raise ConfigError(f"{name} must be {want}, got {value!r}")
        return value
    if isinstance(default, int | float) and not isinstance(value, int | float):
        want = "an integer" if isinstance(default, int) else "a number"
        raise ConfigError(f"{name} must be {want}, got {value!r}")
    if isinstance(default, str) and not isinstance(value, str):
        raise ConfigError(f"{name} must be a string (one of the documented choices), got {value!r}")
    return value


def dump(config: dict[str, Any]) -> str:
    """The config as YAML text."""
    return yaml.safe_dump(config, sort_keys=False, default_flow_style=None)
