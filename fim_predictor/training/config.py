"""Training configs: YAML files over built-in defaults, ``--set key=value`` overrides, validation.

A config has the sections ``model``, ``data``, ``optim``, ``train`` and ``log`` plus the top-level ``out`` (see
:data:`DEFAULTS` for every key and its default). ``model`` holds ``preset`` (a
:func:`~fim_predictor.model.config.preset_config` name) and any :class:`~fim_predictor.model.config.FiMConfig`
field to override, nested like the dataclasses (``model.grid.height``, ``model.decoder.head``). Every other
section accepts exactly the keys of :data:`DEFAULTS`; an unknown key is an error listing the valid ones.

Override values are parsed with YAML semantics: ``--set train.epochs=3 log.tensorboard=false
optim.lr=3e-4 data.highway.env_ids=[highway-v0]``.
"""

from __future__ import annotations

import copy
import math
from pathlib import Path
from typing import Any

import yaml

from fim_predictor.checkpoint import config_from_dict, config_to_dict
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
        "train": None,  # shards: folder made by `python -m fim_predictor.data build` (train split)
        "val": None,  # shards: the validation split's folder
        "cache_shards": 64,  # shards kept in memory per process (samples are shuffled within such blocks)
        "sample": {},  # SampleConfig overrides the model does not fix (max_agents, max_lanes, radii, ...)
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
    },
    "train": {
        "epochs": 10,
        "max_steps": None,  # stop after this many steps (also shortens the schedule)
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
        "init_from": None,  # checkpoint to initialise the weights from (name + shape match; fine-tuning)
    },
    "log": {"tensorboard": True, "csv": True, "progress": True, "every": 1},
}

_NULLABLE_ANY = {"data.train", "data.val", "data.highway.cache", "train.max_steps", "train.val_batch_size"}
_NULLABLE_STR = {"train.init_from"}
_NULLABLE_INT = {"train.eval_every", "train.threads"}
_CHOICES = {
    "data.source": ("highway", "shards"),
    "optim.schedule": ("cosine", "piecewise", "constant"),
    "train.best_mode": ("min", "max"),
    "train.nan_policy": ("error", "skip"),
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
            data = yaml.safe_load(p.read_text()) or {}
        except yaml.YAMLError as error:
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
        nested: Any = parse_value(text)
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
    t, o = config["train"], config["optim"]
    if t["epochs"] < 1 and t["max_steps"] is None:
        raise ConfigError("train.epochs must be >= 1 (or set train.max_steps)")
    for key in ("batch_size", "checkpoint_every"):
        if t[key] < 1:
            raise ConfigError(f"train.{key} must be >= 1, got {t[key]}")
    if t["max_steps"] is not None and (not isinstance(t["max_steps"], int) or t["max_steps"] < 1):
        raise ConfigError(f"train.max_steps must be a positive integer or null, got {t['max_steps']!r}")
    if len(o["piecewise_epochs"]) != len(o["piecewise_factors"]) or len(o["piecewise_epochs"]) < 2:
        raise ConfigError("optim.piecewise_epochs and optim.piecewise_factors need the same length (>= 2)")
    if sorted(o["piecewise_epochs"]) != list(o["piecewise_epochs"]):
        raise ConfigError("optim.piecewise_epochs must be increasing")
    if not (o["lr"] > 0 and math.isfinite(o["lr"])):
        raise ConfigError(f"optim.lr must be > 0, got {o['lr']}")
    model = model_config(config)
    config["model"] = {"preset": config["model"].get("preset", "highway"), **config_to_dict(model)}
    if config["data"]["source"] == "shards":
        for split in ("train", "val"):
            if not config["data"][split]:
                raise ConfigError(f"data.source=shards needs data.{split} (a folder built by fim_predictor.data)")
    return config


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
        base = config_to_dict(preset_config(name))
        grid = section.get("grid") or {}
        if ("height" in grid or "width" in grid) and "agent_cell" not in grid:
            base["grid"]["agent_cell"] = None  # re-derive the agent cell for the new grid size
        base["decoder"]["num_proposal_queries"] = None  # derived (= training rollouts) unless set
        _deep_update(base, section, "model.")
        return config_from_dict(base)
    except (ValueError, TypeError) as error:
        if isinstance(error, ConfigError):
            raise
        raise ConfigError(f"model section: {error}") from error


def _deep_update(base: dict[str, Any], update: dict[str, Any], prefix: str) -> None:
    for key, value in update.items():
        if key not in base:
            raise ConfigError(f"unknown config key '{prefix}{key}'; valid keys here: {sorted(base)}")
        if isinstance(base[key], dict):
            if not isinstance(value, dict):
                raise ConfigError(f"{prefix}{key} is a section; set its keys ({prefix}{key}.KEY=...)")
            _deep_update(base[key], value, f"{prefix}{key}.")
        else:
            base[key] = value


def dump(config: dict[str, Any]) -> str:
    """The config as YAML text."""
    return yaml.safe_dump(config, sort_keys=False, default_flow_style=None)
