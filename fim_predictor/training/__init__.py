"""Training of the FiM predictor: configs, data, loop, checkpoints, logs, DDP (``python -m fim_predictor.train``)."""

from .config import DEFAULTS, ConfigError, apply_overrides, load_config, model_config, parse_value
from .data import EmptySplitError, EpochBatches
from .state import InitReport, init_from_checkpoint
from .trainer import LOSS_TERMS, NonFiniteLossError, TrainResult, train

__all__ = [
    "DEFAULTS",
    "LOSS_TERMS",
    "ConfigError",
    "EmptySplitError",
    "EpochBatches",
    "InitReport",
    "NonFiniteLossError",
    "TrainResult",
    "apply_overrides",
    "init_from_checkpoint",
    "load_config",
    "model_config",
    "parse_value",
    "train",
]
