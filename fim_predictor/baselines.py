"""Constant-velocity baselines in the target-centric frame of a :class:`~fim_predictor.data.dataset.Batch`.

Velocity. The target is agent 0; its velocity is ``(vx, vy)`` of ``agent_features`` at the last history step
(already in the target frame, m/s). When that speed is below ``min_speed`` (a source without velocities, or a
stopped agent) the baseline falls back to the finite difference of the target's last two *observed* history
positions, divided by the steps between them (so it needs no time step); with fewer than two observed steps the
agent stays where it is.

Time step. Samples carry no frame rate, so ``dt`` (seconds per step) defaults to the rate of each sample's
``source``: 0.5 s for ``scenarionet/nuscenes`` (the builder's 2 Hz keyframe windows) and 0.1 s for every other
known source (Argoverse 1/2, other ScenarioNet datasets, highway-env, synthetic test scenes). Pass ``dt`` to
override it.

Multi-mode variant (``num_modes > 1``): the constant-velocity direction rotated by ``num_modes`` headings spread
evenly over ``[-spread, +spread]``, mode 0 straight ahead, then alternating left/right by growing angle; the
probabilities are a Gaussian in the angle (``sigma = spread / 2``), normalised, so straight ahead is the most
probable mode. This is the "constant velocity and heading" family behind the nuScenes physics baselines.

Lane-following variant (:func:`lane_constant_velocity`, a map-aware heuristic): the target keeps its current speed
but moves along its current lane instead of a straight line. The lane and its continuations are matched
geometrically on the sample's lane pieces (:func:`fim_predictor.data.labels.current_lane_branches`: the nearest
piece within 3 m whose direction is within 45 deg of the target's motion, chained through pieces that start where
it ends). The target's lateral offset from the lane centre shrinks linearly to 0 over ``settle_seconds`` (IDM/MOBIL
vehicles and human drivers alike settle on the centre). Without a matching lane a sample falls back to
:func:`constant_velocity`. With ``num_modes > 1`` the modes are the lane's branches (straightest first: a fork
gives several), then the constant-velocity heading-spread modes; probabilities halve from one mode to the next
(``p_k`` proportional to ``2^-k``), a fixed prior rather than a fitted one.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
from collections.abc import MutableMapping, Sequence
from typing import TYPE_CHECKING

import numpy as np
import torch

from fim_predictor.data.labels import LaneGeometry, current_lane_branches

if TYPE_CHECKING:
    from fim_predictor.data.dataset import Batch

__all__ = [
    "DEFAULT_STEP_SECONDS",
    "constant_velocity",
    "lane_branch_paths",
    "lane_constant_velocity",
    "step_seconds",
]

DEFAULT_STEP_SECONDS = 0.1
"""Seconds per step for sources not listed in :data:`STEP_SECONDS` (10 Hz)."""

STEP_SECONDS: dict[str, float] = {"scenarionet/nuscenes": 0.5}
"""Seconds per step of the samples of a source, where it differs from :data:`DEFAULT_STEP_SECONDS`."""


def step_seconds(source: str) -> float:
    """Seconds per step of the samples of ``source`` (see the module docstring)."""
    return STEP_SECONDS.get(str(source), DEFAULT_STEP_SECONDS)


def _velocity(batch: Batch, dt: torch.Tensor, min_speed: float) -> torch.Tensor:
    """``[B, 2]`` displacement per step of agent 0 (target frame)."""
    feats = batch.agent_features[:, 0].to(torch.float64)  # [B, Th, 6]
    mask = batch.agent_mask[:, 0]  # [B, Th]
    th = feats.shape[1]
    step = feats[:, -1, 4:6] * dt[:, None]  # [B, 2] from the velocity features
    slow = step.norm(dim=-1) < min_speed * dt
    # finite difference of the last two observed steps
    index = torch.arange(th, device=feats.device).expand_as(mask)
    last = torch.where(mask, index, -1).amax(dim=1)  # [B]
    before = torch.where(mask & (index < last[:, None]), index, -1).amax(dim=1)  # [B]
    ok = before >= 0
    rows = torch.arange(len(feats), device=feats.device)
    p1 = feats[rows, last.clamp(min=0), :2]
    p0 = feats[rows, before.clamp(min=0), :2]
    gap = (last - before).clamp(min=1).to(feats.dtype)[:, None]
    diff = torch.where(ok[:, None], (p1 - p0) / gap, torch.zeros_like(p1))
    return torch.where(slow[:, None], diff, step)


def constant_velocity(
    batch: Batch,
    *,
    num_modes: int = 1,
    dt: float | Sequence[float] | torch.Tensor | None = None,
    spread: float = math.radians(20.0),
    min_speed: float = 0.05,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Constant-velocity predictions for the targets of a batch.

    Args:
        batch: The batch (agent 0 of each sample is the target; frame: the target at the origin facing +x).
        num_modes: ``K``; 1 gives the plain baseline, more the heading-spread variant.
        dt: Seconds per step: a number, one per sample, or None for the source's rate (:func:`step_seconds`).
        spread: Largest heading offset in radians of the multi-mode variant.
        min_speed: m/s below which the velocity features count as missing (finite-difference fallback).

    Returns:
        ``(trajectories [B, K, Tf, 2], probabilities [B, K])`` float32 on the batch's device, ``Tf`` the
        batch's future length; trajectories start one step after the current position.

    Raises:
        ValueError: If ``num_modes < 1`` or ``dt`` is not positive.
    """
    if num_modes < 1:
        raise ValueError(f"num_modes must be >= 1, got {num_modes}")
    device = batch.agent_features.device
    b, tf = batch.future.shape[:2]
    dt_t = _resolve_dt(batch, dt)
    if not bool((dt_t > 0).all()):
        raise ValueError(f"dt must be > 0 seconds, got {dt_t.tolist()}")
    velocity = _velocity(batch, dt_t, min_speed)  # [B, 2] metres per step
    start = batch.agent_features[:, 0, -1, :2].to(torch.float64)  # [B, 2], the origin for a well-formed sample
    angles = _mode_angles(num_modes, spread, device)  # [K]
    c, s = torch.cos(angles), torch.sin(angles)
    rotated = torch.stack(
        [c * velocity[:, None, 0] - s * velocity[:, None, 1], s * velocity[:, None, 0] + c * velocity[:, None, 1]],
        dim=-1,
    )  # [B, K, 2]
    steps = torch.arange(1, tf + 1, dtype=torch.float64, device=device)  # [Tf]
    traj = start[:, None, None] + steps[None, None, :, None] * rotated[:, :, None]  # [B, K, Tf, 2]
    if num_modes == 1:
        prob = torch.ones(b, 1, dtype=torch.float64, device=device)
    else:
        weight = torch.exp(-0.5 * (angles / max(spread / 2.0, 1e-9)) ** 2)
        prob = (weight / weight.sum()).expand(b, num_modes)
    return traj.float(), prob.float().contiguous()


def _resolve_dt(batch: Batch, dt: float | Sequence[float] | torch.Tensor | None) -> torch.Tensor:
    b = batch.future.shape[0]
    device = batch.agent_features.device
    if dt is None:
        return torch.tensor([step_seconds(s) for s in batch.source], dtype=torch.float64, device=device)
    return torch.as_tensor(dt, dtype=torch.float64, device=device).expand(b).clone()


def _along(line: np.ndarray, arc: np.ndarray, offset: np.ndarray) -> np.ndarray:
    """``[T, 2]`` points at arc lengths ``arc`` along ``line`` (straight on past its end), ``offset`` to the left."""
    seg = np.diff(line, axis=0)
    seg_len = np.linalg.norm(seg, axis=1)
    keep = seg_len > 1e-9
    if not keep.any():
        return np.repeat(line[:1], len(arc), axis=0)
    seg, seg_len = seg[keep], seg_len[keep]
    vertices = line[0] + np.concatenate([np.zeros((1, 2)), np.cumsum(seg, axis=0)])  # [S + 1, 2]
    cum = np.concatenate([[0.0], np.cumsum(seg_len)])
    index = np.clip(np.searchsorted(cum, arc, side="right") - 1, 0, len(seg) - 1)
    unit = seg[index] / seg_len[index, None]
    along = vertices[index] + (arc - cum[index])[:, None] * unit
    normal = np.stack([-unit[:, 1], unit[:, 0]], axis=1)
    return along + offset[:, None] * normal


def lane_constant_velocity(
    batch: Batch,
    *,
    num_modes: int = 1,
    dt: float | Sequence[float] | torch.Tensor | None = None,
    spread: float = math.radians(20.0),
    min_speed: float = 0.05,
    settle_seconds: float = 2.0,
    geometry: LaneGeometry | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Constant speed along the target's current lane (see the module docstring).

    The return convention is that of :func:`constant_velocity`.

    Args:
        batch: The batch (agent 0 of each sample is the target; frame: the target at the origin facing +x).
        num_modes: ``K``; 1 follows the straightest branch of the lane, more add the other branches and then the
            constant-velocity heading-spread modes.
        dt: Seconds per step: a number, one per sample, or None for the source's rate (:func:`step_seconds`).
        spread: Largest heading offset of the constant-velocity modes used to fill ``K``.
        min_speed: m/s below which the velocity features count as missing (finite-difference fallback).
        settle_seconds: Seconds over which the lateral offset from the lane centre decays to 0 (> 0).
        geometry: Lane matching tolerances (:class:`~fim_predictor.data.labels.LaneGeometry`).

    Returns:
        ``(trajectories [B, K, Tf, 2], probabilities [B, K])`` float32 on the batch's device.

    Raises:
        ValueError: If ``num_modes < 1``, ``dt`` is not positive or ``settle_seconds`` is not positive.
    """
    if num_modes < 1:
        raise ValueError(f"num_modes must be >= 1, got {num_modes}")
    if not (math.isfinite(settle_seconds) and settle_seconds > 0):
        raise ValueError(f"settle_seconds must be a positive number, got {settle_seconds!r}")
    dt_t = _resolve_dt(batch, dt)
    if not bool((dt_t > 0).all()):
        raise ValueError(f"dt must be > 0 seconds, got {dt_t.tolist()}")
    cv_traj, cv_prob = constant_velocity(batch, num_modes=num_modes, dt=dt_t, spread=spread, min_speed=min_speed)
    paths, branch_count = lane_branch_paths(
        batch, max_branches=num_modes, dt=dt_t, min_speed=min_speed, settle_seconds=settle_seconds, geometry=geometry
    )  # [B, K, Tf, 2], [B]
    # The heading-spread modes (straight ahead, mode 0, left out) fill K after the lane branches.
    fill = torch.cat([cv_traj[:, 1:], cv_traj[:, :1]], dim=1)  # [B, K, Tf, 2]
    slot = torch.arange(num_modes, device=paths.device)[None] - branch_count[:, None]  # [B, K] < 0: a branch
    filled = fill.gather(1, slot.clamp(min=0)[..., None, None].expand_as(fill))  # [B, K, Tf, 2]
    traj = torch.where((slot < 0)[..., None, None], paths, filled)  # [B, K, Tf, 2]
    traj = torch.where((branch_count == 0)[:, None, None, None], cv_traj, traj)  # no lane: constant velocity
    decay = 2.0 ** -torch.arange(num_modes, dtype=torch.float64, device=paths.device)  # [K]
    prob = torch.where((branch_count > 0)[:, None], (decay / decay.sum()).float()[None], cv_prob)  # [B, K]
    return traj.contiguous(), prob.contiguous()


def lane_branch_paths(
    batch: Batch,
    *,
    max_branches: int,
    dt: float | Sequence[float] | torch.Tensor | None = None,
    min_speed: float = 0.05,
    settle_seconds: float = 2.0,
    geometry: LaneGeometry | None = None,
    reach_margin: float | None = None,
    cache: MutableMapping[bytes, tuple[np.ndarray, int]] | None = None,
    lateral_per_metre: float | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The target's current speed along each branch of its current lane (the lane-following paths).

    Args:
        batch: The batch (agent 0 of each sample is the target).
        max_branches: ``M``, the branches kept (straightest first, see
            :func:`~fim_predictor.data.labels.current_lane_branches`).
        dt: Seconds per step, as in :func:`lane_constant_velocity`.
        min_speed: m/s below which the velocity features count as missing.
        settle_seconds: Seconds over which the lateral offset from the lane centre decays to 0.
        geometry: Lane matching tolerances (:class:`~fim_predictor.data.labels.LaneGeometry`).
        reach_margin: If set, each sample's lane chains stop this many metres past the distance it drives in
            ``Tf`` steps at its current speed (at most ``geometry.max_length``), instead of at
            ``geometry.max_length``: following the chains is most of the cost.
        cache: A mapping that keeps each sample's result under a digest of everything it depends on (its lane
            pieces, state, ``dt``, ``Tf`` and the arguments), so a sample seen again (the next epoch) costs a
            lookup. The results are the same with and without it.
        lateral_per_metre: If set, the lateral offset closes by at most this many metres per metre driven: a
            vehicle moves sideways only as it drives on (0.5 is a path about 27 degrees off the lane), so a
            stopped one stays where it is instead of sliding onto the lane centre. None: the time decay alone.

    Returns:
        ``(paths [B, M, Tf, 2], count [B])`` float32 / long on the batch's device: ``count`` branches were
        found; the slots past them repeat branch 0, and a sample without a matching lane (``count`` 0) holds its
        straight constant-velocity extrapolation in every slot. No gradient.

    Raises:
        ValueError: If ``max_branches < 1``.
    """
    if max_branches < 1:
        raise ValueError(f"max_branches must be >= 1, got {max_branches}")
    if lateral_per_metre is not None and not lateral_per_metre > 0:
        raise ValueError(f"lateral_per_metre must be > 0 or None, got {lateral_per_metre}")
    geo = geometry or LaneGeometry()
    dt_t = _resolve_dt(batch, dt)
    cv = constant_velocity(batch, num_modes=1, dt=dt_t, min_speed=min_speed)[0]  # [B, 1, Tf, 2]
    device = batch.agent_features.device
    b, tf = batch.future.shape[:2]
    velocity = _velocity(batch, dt_t, min_speed).cpu().numpy()  # [B, 2] metres per step
    starts = batch.agent_features[:, 0, -1, :2].double().cpu().numpy()
    headings = batch.agent_features[:, 0, -1, 2:4].double().cpu().numpy()
    lanes = batch.lane_features[..., :2].double().cpu().numpy()
    lane_counts = batch.lane_count.cpu().numpy()
    step_dt = dt_t.cpu().numpy()
    out = cv.double().cpu().numpy().repeat(max_branches, axis=1)  # [B, M, Tf, 2] fallback: constant velocity
    count = np.zeros(b, dtype=np.int64)
    steps = np.arange(1, tf + 1, dtype=np.float64)
    settings = repr((max_branches, settle_seconds, reach_margin, geo, tf, lateral_per_metre)).encode()
    for i in range(b):
        pieces = lanes[i, : int(lane_counts[i])]
        key = None
        if cache is not None:
            parts = (pieces, starts[i], velocity[i], headings[i], step_dt[i : i + 1])
            key = hashlib.blake2b(b"".join(np.ascontiguousarray(x).tobytes() for x in parts) + settings).digest()
            hit = cache.get(key)
            if hit is not None:
                if hit[1]:
                    out[i], count[i] = hit
                continue
        speed = float(np.linalg.norm(velocity[i]))
        direction = velocity[i] if speed > 1e-9 else headings[i]
        geo_i = geo
        if reach_margin is not None:
            geo_i = dataclasses.replace(geo, max_length=min(geo.max_length, speed * tf + reach_margin))
        branches, offset = current_lane_branches(pieces, starts[i], direction, geo_i)
        if branches:
            seconds = steps * float(step_dt[i])
            lateral = offset * np.clip(1.0 - seconds / settle_seconds, 0.0, None)  # [Tf]
            if lateral_per_metre is not None:  # no closer to the centre than the distance driven allows
                reach = np.maximum(abs(offset) - lateral_per_metre * speed * steps, 0.0)  # [Tf]
                lateral = np.sign(offset) * np.maximum(np.abs(lateral), reach)  # [Tf]
            paths = [_along(line, speed * steps, lateral) for line in branches[:max_branches]]
            count[i] = len(paths)
            out[i] = np.stack(paths + [paths[0]] * (max_branches - len(paths)))
        if key is not None:
            cache[key] = (out[i].copy(), int(count[i]))
    return torch.from_numpy(out).float().to(device), torch.from_numpy(count).to(device)


def _mode_angles(num_modes: int, spread: float, device: torch.device) -> torch.Tensor:
    """``[K]`` heading offsets: 0, then ``+a, -a`` for ``a = spread * j / m``, ``j = 1..m``, ``m = ceil((K-1)/2)``.

    Made on ``device`` from ``arange``: a tensor made from a list is copied from the host, and on a GPU that copy
    waits for every queued kernel. The float64 products and quotients are those Python computes.
    """
    m = math.ceil((num_modes - 1) / 2)
    j = torch.arange(1, m + 1, dtype=torch.float64, device=device)  # [m]
    pairs = torch.stack([spread * j / m, -spread * j / m], dim=-1).reshape(-1)  # [2m]: +a1, -a1, +a2, ...
    return torch.cat([torch.zeros(1, dtype=torch.float64, device=device), pairs])[:num_modes]
