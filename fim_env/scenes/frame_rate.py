"""Frame rates from recorded timestamps."""

from __future__ import annotations

import numpy as np

NOMINAL_RATE_TOLERANCE = 1e-3
"""Relative distance from a whole number of Hz within which a measured rate is snapped to it."""


def nominal_frame_rate(timestamps: np.ndarray) -> float:
    """Steps per second of a recording, snapped to the whole number of Hz it was recorded at.

    Logged timestamps jitter (Waymo's 10 Hz steps are 0.09995 to 0.10003 s apart), so the measured rate is a
    hair off the nominal one; models and ``Scene.subsample`` compare rates exactly, so a rate within
    :data:`NOMINAL_RATE_TOLERANCE` of a whole number becomes that number. Other rates are returned as measured.

    Args:
        timestamps: ``[T]`` strictly increasing seconds, ``T >= 2``.

    Returns:
        ``(T - 1) / (t[-1] - t[0])``, snapped as above.

    Raises:
        ValueError: For fewer than two timestamps or a non-positive span.
    """
    ts = np.asarray(timestamps, dtype=np.float64).reshape(-1)
    if ts.size < 2 or not ts[-1] > ts[0]:
        raise ValueError(f"need at least two increasing timestamps, got {ts[:3].tolist()}...")
    rate = (ts.size - 1) / (ts[-1] - ts[0])
    whole = round(rate)
    if whole >= 1 and abs(rate - whole) <= NOMINAL_RATE_TOLERANCE * rate:
        return float(whole)
    return float(rate)
