"""Proposal anchors: what each proposal is regressed as an offset from (``decoder.anchor``).

``"grt"`` (:func:`grt_anchor`): a GRT is a *spatial* plan (a cell path from the agent's cell, padded with stays
where the demonstration ended), not a timed trajectory. Its anchor drives along the (lightly smoothed) path of
cell centres with the target's current speed ``v`` (metres per step) and one constant acceleration ``a``
chosen so that the distance travelled at the last step equals the path's length ``P``::

    s(t) = v t + a t^2 / 2,  a = 2 (P - v Tf) / Tf^2,  t = 1 .. Tf  (steps)

clipped to ``[0, P]`` and made non-decreasing (a path much shorter than ``v Tf / 2`` would otherwise overshoot
and come back). The point at arc length ``s(t)`` is interpolated linearly between path points. So a proposal
starts at the agent's speed, follows its own GRT (lanes, turns, lane changes as the reward map plans them) and
ends on the GRT's last cell; the decoder regresses the residual. Proposals are then exactly as diverse as their
GRTs, which the MaxEnt policy keeps diverse.

``"cv"`` (:func:`cv_anchor`): the target's straight constant-velocity extrapolation, one anchor for all proposals.

Lane-following base (``decoder.lane_anchor``, :func:`lane_anchors`): the constant-velocity part of ``"cv"`` and
``"blend"`` keeps the target's current speed along its current lane instead of a straight line (the paths of
:func:`fim_predictor.baselines.lane_branch_paths`, i.e. the lane-following baseline's, straight where no lane
matches). A lane forks (roundabout exits, an intersection's turns), so there are up to :data:`LANE_BRANCHES`
branch paths; with GRTs each proposal takes the branch nearest its own GRT path (:func:`nearest_paths`, mean
distance over the future steps), so the plan picks the branch and the lane gives its geometry; without GRTs every
proposal takes the straightest branch.
"""

from __future__ import annotations

from collections import OrderedDict
from typing import TYPE_CHECKING, Any

import torch

if TYPE_CHECKING:
    from fim_predictor.data.dataset import Batch


def cv_anchor(batch: Batch) -> torch.Tensor:
    """``[B, Tf, 2]`` constant-velocity extrapolation of each target (no gradient)."""
    from fim_predictor.baselines import constant_velocity

    with torch.no_grad():
        return constant_velocity(batch, num_modes=1)[0][:, 0]  # [B, Tf, 2]


LANE_BRANCHES = 6
"""Lane branches a lane-following anchor chooses among (``decoder.lane_anchor``)."""

LANE_REACH_MARGIN = 20.0
"""Metres a lane anchor's chains reach past the distance driven at the current speed."""


class LruCache(OrderedDict):
    """A mapping that keeps at most ``maxsize`` entries, dropping the least recently used."""

    def __init__(self, maxsize: int) -> None:
        super().__init__()
        self.maxsize = maxsize

    def get(self, key: Any, default: Any = None) -> Any:
        """The value of ``key`` (now the most recently used), or ``default``."""
        if key not in self:
            return default
        self.move_to_end(key)
        return self[key]

    def __setitem__(self, key: Any, value: Any) -> None:
        super().__setitem__(key, value)
        self.move_to_end(key)
        while len(self) > self.maxsize:
            self.popitem(last=False)


LANE_CACHE = LruCache(32768)
"""Each sample's lane anchor paths by digest (:func:`lane_anchors`): about 3 KB an entry at 3 s (30 steps)."""


def lane_anchors(
    batch: Batch, *, branches: int = LANE_BRANCHES, lateral_per_metre: float | None = None
) -> torch.Tensor:
    """``[B, M, Tf, 2]`` the target's current speed along each branch of its current lane (no gradient).

    ``M = branches``; slots past a sample's branches repeat its first, and a sample without a matching lane has
    its straight constant-velocity extrapolation in every slot (:func:`~fim_predictor.baselines.lane_branch_paths`).
    A target's lane chains are followed only :data:`LANE_REACH_MARGIN` past the distance it drives in ``Tf`` steps
    (the lane-following baseline follows them 250 m), and each sample's paths are kept in :data:`LANE_CACHE`, so
    later epochs look them up (the same values). ``lateral_per_metre`` limits how fast the path closes on the lane
    centre (``decoder.lane_lateral_rate``, see :func:`~fim_predictor.baselines.lane_branch_paths`).
    """
    from fim_predictor.baselines import lane_branch_paths

    with torch.no_grad():
        paths, _ = lane_branch_paths(
            batch,
            max_branches=branches,
            reach_margin=LANE_REACH_MARGIN,
            cache=LANE_CACHE,
            lateral_per_metre=lateral_per_metre,
        )
        return paths  # [B, M, Tf, 2]


def nearest_paths(candidates: torch.Tensor, paths: torch.Tensor) -> torch.Tensor:
    """``[B, L, Tf, 2]`` for each path, the candidate nearest to it (mean point distance over the steps).

    Args:
        candidates: ``[B, M, Tf, 2]``.
        paths: ``[B, L, Tf, 2]``.
    """
    with torch.no_grad():
        gap = torch.linalg.vector_norm(paths[:, :, None] - candidates[:, None].to(paths.dtype), dim=-1)  # [B, L, M, Tf]
        choice = gap.mean(-1).argmin(-1)  # [B, L]
        index = choice[..., None, None].expand(-1, -1, *candidates.shape[2:])  # [B, L, Tf, 2]
        return candidates.gather(1, index).to(paths.dtype)  # [B, L, Tf, 2]


def step_speed(batch: Batch) -> torch.Tensor:
    """``[B]`` the target's current speed in metres per step (that of :func:`cv_anchor`; no gradient)."""
    first = cv_anchor(batch)[:, 0]  # [B, 2] one step ahead of the origin
    start = batch.agent_features[:, 0, -1, :2].to(first.dtype)  # [B, 2]
    return torch.linalg.vector_norm(first - start, dim=-1)  # [B]


def smooth_path(points: torch.Tensor) -> torch.Tensor:
    """``[..., S, 2]`` path with a (1, 2, 1) / 4 moving average, its first and last points kept.

    Takes the corners off an 8-connected staircase of cell centres without moving where it starts or ends.
    """
    if points.shape[-2] < 3:
        return points
    inner = (points[..., :-2, :] + 2.0 * points[..., 1:-1, :] + points[..., 2:, :]) * 0.25  # [..., S-2, 2]
    return torch.cat([points[..., :1, :], inner, points[..., -1:, :]], dim=-2)  # [..., S, 2]


def along_path(points: torch.Tensor, distance: torch.Tensor) -> torch.Tensor:
    """Points at arc lengths ``distance`` along polylines.

    Args:
        points: ``[..., S, 2]`` polylines (repeated points allowed).
        distance: ``[..., T]`` arc lengths in ``[0, path length]``.

    Returns:
        ``[..., T, 2]``; a zero-length path returns its first point.
    """
    seg = torch.linalg.vector_norm(points[..., 1:, :] - points[..., :-1, :], dim=-1)  # [..., S-1]
    arc = torch.cat([torch.zeros_like(seg[..., :1]), torch.cumsum(seg, dim=-1)], dim=-1)  # [..., S]
    s = points.shape[-2]
    hi = torch.searchsorted(arc.contiguous(), distance.contiguous()).clamp(1, max(1, s - 1))  # [..., T]
    lo = hi - 1  # [..., T]
    a0, a1 = arc.gather(-1, lo), arc.gather(-1, hi)  # [..., T]
    frac = ((distance - a0) / (a1 - a0).clamp(min=1e-6)).clamp(0.0, 1.0)[..., None]  # [..., T, 1]
    p0 = points.gather(-2, lo[..., None].expand(*lo.shape, 2))  # [..., T, 2]
    p1 = points.gather(-2, hi[..., None].expand(*hi.shape, 2))  # [..., T, 2]
    return p0 + frac * (p1 - p0)  # [..., T, 2]


def grt_anchor(positions: torch.Tensor, speed: torch.Tensor, *, future_steps: int) -> torch.Tensor:
    """``[B, L, Tf, 2]`` each GRT driven from the current speed to its last cell (see the module docstring).

    Args:
        positions: ``[B, L, S, 2]`` GRT cell centres in metres (target frame, the first at the origin).
        speed: ``[B]`` the target's current speed, metres per step.
        future_steps: ``Tf``.

    Returns:
        ``[B, L, Tf, 2]`` metres, no gradient.
    """
    with torch.no_grad():
        path = smooth_path(positions.to(torch.float32))  # [B, L, S, 2]
        seg = torch.linalg.vector_norm(path[..., 1:, :] - path[..., :-1, :], dim=-1)  # [B, L, S-1]
        length = seg.sum(-1, keepdim=True)  # [B, L, 1]
        t = torch.arange(1, future_steps + 1, dtype=path.dtype, device=path.device)  # [Tf]
        v = speed.to(path.dtype)[:, None, None]  # [B, 1, 1]
        accel = 2.0 * (length - v * future_steps) / future_steps**2  # [B, L, 1]
        s = (v * t + 0.5 * accel * t * t).clamp(min=0.0)  # [B, L, Tf]
        s = torch.minimum(torch.cummax(s, dim=-1).values, length)  # [B, L, Tf]
        return along_path(path, s).to(positions.dtype)  # [B, L, Tf, 2]
