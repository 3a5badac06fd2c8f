"""The FiM network's building blocks."""

from .config import (
    DecoderConfig,
    EncoderConfig,
    FiMConfig,
    GridConfig,
    LossConfig,
    OGMConfig,
    QIRLConfig,
    preset_config,
)
from .contract import check_compatible
from .fim import FiMModel, check_batch
from .mamba import Mamba, MambaBlock, MambaConfig, MambaMixer, RMSNorm, load_mambapy_state_dict
from .output import FiMOutput
from .selective_scan import SCAN_METHODS, selective_scan, selective_scan_reference

__all__ = [
    "DecoderConfig",
    "EncoderConfig",
    "FiMConfig",
    "FiMModel",
    "FiMOutput",
    "GridConfig",
    "LossConfig",
    "OGMConfig",
    "QIRLConfig",
    "check_batch",
    "check_compatible",
    "preset_config",
    "SCAN_METHODS",
    "Mamba",
    "MambaBlock",
    "MambaConfig",
    "MambaMixer",
    "RMSNorm",
    "load_mambapy_state_dict",
    "selective_scan",
    "selective_scan_reference",
]
