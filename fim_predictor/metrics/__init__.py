"""Trajectory-prediction metrics: Argoverse and nuScenes conventions, off-road rate, calibration; DDP-aware.

Per-sample functions take ``pred [B, K, T, 2]``, ``prob [B, K]`` (finite, ``>= 0``, need not sum to 1),
``target [B, T, 2]`` and an optional ``target_mask [B, T]`` and return typed NamedTuples; the accumulators sum
them over batches, merge, ``all_reduce`` over torch.distributed ranks and ``compute()`` typed results whose
``as_dict()`` feeds logging and :func:`format_table`.
"""

from .accumulator import MetricAccumulator
from .argoverse import (
    ARGOVERSE_MISS_THRESHOLD,
    P_MIN_FLOOR,
    ArgoverseAccumulator,
    ArgoverseResult,
    ArgoverseSampleMetrics,
    argoverse_metrics,
    renormalise,
)
from .calibration import (
    BIN_TOLERANCE,
    CalibrationAccumulator,
    CalibrationEvent,
    CalibrationResult,
    CalibrationSamples,
    ReliabilityBin,
    calibration_bins,
    calibration_samples,
    expected_calibration_error,
)
from .diversity import DiversityAccumulator, DiversityResult, DiversitySample, mode_diversity
from .errors import ModeErrors, mode_errors, rank_modes
from .nuscenes import (
    NUSCENES_MISS_THRESHOLD,
    NuScenesAccumulator,
    NuScenesResult,
    NuScenesSampleMetrics,
    nuscenes_metrics,
)
from .offroad import (
    DrivableArea,
    DrivableLike,
    OffroadAccumulator,
    OffroadResult,
    OffroadSampleMetrics,
    offroad_metrics,
)
from .table import SupportsAsDict, format_table

__all__ = [
    "DiversityAccumulator",
    "DiversityResult",
    "DiversitySample",
    "mode_diversity",
    "ARGOVERSE_MISS_THRESHOLD",
    "BIN_TOLERANCE",
    "NUSCENES_MISS_THRESHOLD",
    "P_MIN_FLOOR",
    "ArgoverseAccumulator",
    "ArgoverseResult",
    "ArgoverseSampleMetrics",
    "CalibrationAccumulator",
    "CalibrationEvent",
    "CalibrationResult",
    "CalibrationSamples",
    "DrivableArea",
    "DrivableLike",
    "MetricAccumulator",
    "ModeErrors",
    "NuScenesAccumulator",
    "NuScenesResult",
    "NuScenesSampleMetrics",
    "OffroadAccumulator",
    "OffroadResult",
    "OffroadSampleMetrics",
    "ReliabilityBin",
    "SupportsAsDict",
    "argoverse_metrics",
    "calibration_bins",
    "calibration_samples",
    "expected_calibration_error",
    "format_table",
    "mode_errors",
    "nuscenes_metrics",
    "offroad_metrics",
    "rank_modes",
    "renormalise",
]
