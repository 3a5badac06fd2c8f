"""Small planar geometry helpers shared by readers, samples and the grid (numpy, metres)."""

from __future__ import annotations

import numpy as np


def wrap_angle(angle: np.ndarray | float) -> np.ndarray:
    """Wrap radians into ``[-pi, pi)``."""
    return (np.asarray(angle) + np.pi) % (2.0 * np.pi) - np.pi


def rotation_matrix(theta: float) -> np.ndarray:
    """``[2, 2]`` matrix rotating a vector by ``theta`` radians counter-clockwise."""
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s], [s, c]])


def to_local(points: np.ndarray, origin: np.ndarray, theta: float) -> np.ndarray:
    """Express world points ``[..., 2]`` in the frame at ``origin`` whose +x points along ``theta``."""
    rot = rotation_matrix(theta)  # local -> world
    return (np.asarray(points) - origin) @ rot  # (R^T (p - o))^T = (p - o)^T R


def to_world(points: np.ndarray, origin: np.ndarray, theta: float) -> np.ndarray:
    """Inverse of :func:`to_local`."""
    return np.asarray(points) @ rotation_matrix(theta).T + origin


def polyline_length(points: np.ndarray) -> float:
    """Arc length of a ``[P, 2]`` polyline."""
    return float(np.linalg.norm(np.diff(points, axis=0), axis=1).sum()) if len(points) > 1 else 0.0


def resample_polyline(points: np.ndarray, num_points: int) -> np.ndarray:
    """``num_points`` points equally spaced in arc length along a ``[P, 2]`` polyline (ends kept).

    Repeated points are dropped first; a polyline of zero length gives ``num_points`` copies of its point.
    """
    pts = np.asarray(points, dtype=np.float64)
    if num_points < 2:
        raise ValueError(f"num_points must be >= 2, got {num_points}")
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    keep = np.concatenate([[True], seg > 1e-9])
    pts = pts[keep]
    if len(pts) == 1:
        return np.repeat(pts, num_points, axis=0)
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
    target = np.linspace(0.0, s[-1], num_points)
    return np.stack([np.interp(target, s, pts[:, 0]), np.interp(target, s, pts[:, 1])], axis=1)


def resample_by_spacing(points: np.ndarray, spacing: float) -> np.ndarray:
    """Points every ``spacing`` metres along a polyline (at least two, ends kept)."""
    n = max(2, int(np.ceil(polyline_length(points) / spacing)) + 1)
    return resample_polyline(points, n)
