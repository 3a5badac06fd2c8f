"""Per-sample labels that break metrics down: scenario type and manoeuvre (lane change / turn).

The lane geometry here is shared with the lane-following baseline
(:func:`fim_predictor.baselines.lane_constant_velocity`).

Everything here reads only what a :class:`~fim_predictor.data.dataset.Batch` already carries (``source``, the
target's history, its future and the lane pieces in the target frame), so it works on shards built before the
labels existed and on every source, not only highway-env.

Lane paths. A sample's lanes are pieces (at most ``lane_piece_length`` metres, resampled to ``Ns`` points) with no
ids. The *current lane* is the piece segment nearest to the target's current position among segments whose
direction is within ``max_heading`` of the target's direction of motion and that lie within ``max_distance``.
Its continuations are found geometrically: a piece continues another when its first point lies within
``join_tol`` metres of the other (pieces cut from one lane share their end point exactly; highway-env's successor
lanes start within 1.5 m of their predecessor's end, and roundabout exits ~2 m beside the ring) and its direction
turns by less than ``max_turn``. Every chain of continuations from the current lane is one *branch* (a
polyline); a fork (a roundabout exit, an intersection's left / straight / right lanes) gives several. Branches
are ordered: fewest side branches first (a piece that starts beside the lane rather than at its end is a side
branch, so the lane followed through its own successors comes first), then least total turning.

Manoeuvre definition (documented in benchmarks/sections/accuracy_highway.md):

- **lane change**: the target's future leaves every branch of its current lane: the largest distance of an
  observed future point from the nearest branch (the branch that fits best) exceeds half a lane width
  (``lane_width / 2``, 2 m for highway-env's 4 m lanes). Following a lane through a fork is not a lane change.
- **turn**: the direction of motion at the end of the future differs from the current heading (+x in the target
  frame) by more than ``turn_degrees`` (30 deg). The end direction is the chord of the last ``chord_steps``
  observed future steps; a target that moves less than ``min_chord`` metres over them has no defined direction and
  counts as not turning.
- **manoeuvre**: lane change or turn. A sample whose current lane cannot be found (no heading-compatible lane
  within ``max_distance``) has ``lane_known`` False and never counts as a lane change.

Scenario type: the sample's ``source`` with a ``highway-env/`` prefix removed (``"highway-env/merge-v0"`` ->
``"merge-v0"``); other sources are kept as they are.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from fim_predictor.data.dataset import Batch

__all__ = [
    "LaneGeometry",
    "ManeuverLabels",
    "current_lane_branches",
    "maneuver_labels",
    "polyline_distance",
    "scenario_type",
]


@dataclass(frozen=True)
class LaneGeometry:
    """Tolerances of the geometric lane matching (see the module docstring).

    Attributes:
        max_distance: Metres; the current lane must pass this close to the target.
        max_heading: Radians; largest angle between the lane and the target's direction of motion.
        join_tol: Metres; a piece continues another when its start is this close to the other (its end, or
            beside it: roundabout exits start ~2 m beside the ring).
        max_turn: Radians; largest direction change from one piece to its continuation.
        max_branches: Cap on the branches kept (forks multiply them).
        max_length: Metres; chains stop once this long.
    """

    max_distance: float = 3.0
    max_heading: float = math.radians(45.0)
    join_tol: float = 2.5
    max_turn: float = math.radians(60.0)
    max_branches: int = 16
    max_length: float = 250.0

    def __post_init__(self) -> None:
        for name in ("max_distance", "max_heading", "join_tol", "max_turn", "max_length"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"LaneGeometry.{name} must be a positive number, got {value!r}")
        if self.max_branches < 1:
            raise ValueError(f"LaneGeometry.max_branches must be >= 1, got {self.max_branches!r}")


def scenario_type(source: str) -> str:
    """The scenario type of a sample's source (``"highway-env/roundabout-v0"`` -> ``"roundabout-v0"``)."""
    text = str(source)
    return text.split("/", 1)[1] if text.startswith("highway-env/") else text


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-9)


def current_lane_branches(
    pieces: np.ndarray, position: np.ndarray, direction: np.ndarray, geometry: LaneGeometry | None = None
) -> tuple[list[np.ndarray], float]:
    """The branches of the target's current lane, each starting at its projection point.

    Args:
        pieces: ``[P, Ns, 2]`` lane piece points (the real pieces only, no padding).
        position: ``[2]`` the target's position.
        direction: ``[2]`` the target's direction of motion (any length > 0).
        geometry: Tolerances (defaults of :class:`LaneGeometry`).

    Returns:
        ``(branches, offset)``: polylines ``[Pi, 2]`` in the order of the module docstring, the first
        point of each the projection of ``position`` on the current lane; ``offset`` is the signed lateral
        offset of ``position`` from that lane (positive to the left of its direction). No branches (and
        offset 0) when no lane matches.
    """
    geo = geometry or LaneGeometry()
    pieces = np.asarray(pieces, np.float64)
    position = np.asarray(position, np.float64)
    heading = _unit(np.asarray(direction, np.float64))
    if pieces.ndim != 3 or pieces.shape[0] == 0:
        return [], 0.0
    a, b = pieces[:, :-1], pieces[:, 1:]  # [P, S, 2]
    seg = b - a
    length2 = np.maximum((seg**2).sum(-1), 1e-12)
    t = np.clip(((position - a) * seg).sum(-1) / length2, 0.0, 1.0)
    proj = a + t[..., None] * seg
    dist = np.linalg.norm(position - proj, axis=-1)
    aligned = (_unit(seg) * heading).sum(-1) >= math.cos(geo.max_heading)
    real = length2 > 1e-10
    dist = np.where(aligned & real & (dist <= geo.max_distance), dist, np.inf)
    if not np.isfinite(dist).any():
        return [], 0.0
    p, s = np.unravel_index(int(np.argmin(dist)), dist.shape)
    d = _unit(seg[p, s])
    rel = position - proj[p, s]
    offset = float(d[0] * rel[1] - d[1] * rel[0])
    rest = pieces[p, s + 1 :]
    rest = rest[np.linalg.norm(rest - proj[p, s], axis=1) > 1e-6]
    # At a piece's very end the head would be a single point; a 1 mm stub keeps the lane's direction for the
    # continuation test.
    head = np.concatenate([proj[p, s][None], rest if len(rest) else proj[p, s][None] + 1e-3 * d[None]], axis=0)
    first_dir = _unit(pieces[:, 1] - pieces[:, 0])

    branches: list[tuple[int, float, np.ndarray]] = []
    # Depth-first over continuations; a stack entry is (piece chain, polyline so far, side branches taken,
    # how many trailing points of the polyline belong to the chain's last piece).
    stack = [([int(p)], head, 0, len(head))]
    while stack and len(branches) < geo.max_branches:
        chain, line, sides, tail = stack.pop()
        nxt: list[tuple[int, int, np.ndarray, bool]] = []
        if _length(line) < geo.max_length:
            nxt = _continuations(pieces, line[-tail:], chain, first_dir, geo)
        if not nxt:
            branches.append((sides, _turning(line, geo.max_length), line))
            continue
        # Push the lane's own continuation (at its end) last, so it is explored first and survives the cap.
        for k, cut, join, side in sorted(nxt, key=lambda item: -int(item[3])):
            kept = line[: len(line) - tail + cut + 1]
            joined = np.concatenate([kept, join[None], pieces[k]], axis=0)
            stack.append(([*chain, k], joined, sides + int(side), len(pieces[k])))
    # The current lane followed through its own successors first, then fewer side branches, then straighter.
    branches.sort(key=lambda item: (item[0], item[1]))
    return [line for _, _, line in branches], offset


def _length(line: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(line, axis=0), axis=1).sum())


def _turning(line: np.ndarray, max_length: float) -> float:
    """Total absolute heading change [rad] of a polyline over its first ``max_length`` metres."""
    seg = np.diff(line, axis=0)
    seg_len = np.linalg.norm(seg, axis=1)
    seg = seg[(seg_len > 1e-6) & (np.cumsum(seg_len) <= max_length)]
    if len(seg) < 2:
        return 0.0
    angle = np.arctan2(seg[:, 1], seg[:, 0])
    change = np.diff(angle)
    return float(np.abs((change + np.pi) % (2 * np.pi) - np.pi).sum())


def _continuations(
    pieces: np.ndarray, last: np.ndarray, chain: list[int], first_dir: np.ndarray, geo: LaneGeometry
) -> list[tuple[int, int, np.ndarray, bool]]:
    """Pieces that continue the polyline ``last`` (the chain's last piece from where the chain enters it).

    A piece continues it when its first point lies within ``join_tol`` of the polyline's segments (its end
    included: pieces of one lane and highway-env successor lanes start at the end; roundabout exits branch off
    ~2 m beside the ring, shortly after a ring node) and its first direction is within ``max_turn`` of the
    direction of the segment it starts beside. Returns ``(piece, segment index, join point, side)``, ``side``
    when the piece starts beside the polyline rather than at its end (a branch off the lane).
    """
    a, b = last[:-1], last[1:]
    seg = b - a
    if len(seg) == 0:
        return []
    length2 = np.maximum((seg**2).sum(-1), 1e-12)
    starts = pieces[:, 0]
    raw = ((starts[:, None] - a[None]) * seg[None]).sum(-1) / length2[None]  # [P, S]
    t = np.clip(raw, 0.0, 1.0)
    proj = a[None] + t[..., None] * seg[None]
    dist = np.linalg.norm(starts[:, None] - proj, axis=-1)
    index = dist.argmin(axis=1)
    rows = np.arange(len(pieces))
    # A piece that starts behind the polyline's first point is no continuation (it leads into where we are).
    ahead = (index > 0) | (raw[rows, 0] >= 0.0)
    near = (dist[rows, index] <= geo.join_tol) & ahead
    seg_dir = _unit(seg[index])
    cos_turn = (first_dir * seg_dir).sum(-1)
    ok = near & (cos_turn >= math.cos(geo.max_turn))
    ok[chain] = False
    at_end = np.linalg.norm(starts - last[-1], axis=1) <= 0.5
    return [(int(k), int(index[k]), proj[k, index[k]], not bool(at_end[k])) for k in np.flatnonzero(ok)]


def polyline_distance(points: np.ndarray, line: np.ndarray) -> np.ndarray:
    """``[T]`` distance of each point from a polyline ``[P, 2]`` extended straight past its last point.

    The extension makes a short branch (cut by the sample's lane radius) still usable for points beyond its end.
    """
    points = np.asarray(points, np.float64)
    line = np.asarray(line, np.float64)
    if len(line) < 2:
        return np.linalg.norm(points - line[:1], axis=-1)
    a, b = line[:-1], line[1:]
    seg = b - a
    length2 = np.maximum((seg**2).sum(-1), 1e-12)
    t = ((points[:, None] - a[None]) * seg[None]).sum(-1) / length2[None]  # [T, S]
    upper = np.ones_like(t)
    upper[:, -1] = np.inf  # the last segment extends past the line's end
    t = np.clip(t, 0.0, upper)
    proj = a[None] + t[..., None] * seg[None]
    return np.linalg.norm(points[:, None] - proj, axis=-1).min(axis=1)


@dataclass(frozen=True)
class ManeuverLabels:
    """Labels of the samples of a batch (numpy ``[B]`` arrays).

    Attributes:
        scenario: Scenario type of each sample (:func:`scenario_type`).
        lane_change: The future leaves every branch of the current lane by more than half a lane width.
        turn: The end direction of motion differs from the current heading by more than the turn threshold.
        lane_known: A current lane was found.
        lateral_deviation: Metres, the largest distance of the future from the best-fitting branch (NaN without
            a lane).
        heading_change: Degrees, signed end direction of motion (NaN when undefined).
    """

    scenario: np.ndarray
    lane_change: np.ndarray
    turn: np.ndarray
    lane_known: np.ndarray
    lateral_deviation: np.ndarray
    heading_change: np.ndarray

    @property
    def maneuver(self) -> np.ndarray:
        """Lane change or turn."""
        return self.lane_change | self.turn


def _target_direction(batch: Batch, b: int) -> np.ndarray:
    """The target's direction of motion at the current step (velocity, else its heading features)."""
    last = batch.agent_features[b, 0, -1].double().numpy()
    velocity = last[4:6]
    return velocity if np.linalg.norm(velocity) > 0.5 else last[2:4]


def maneuver_labels(
    batch: Batch,
    *,
    lane_width: float = 4.0,
    turn_degrees: float = 30.0,
    chord_steps: int = 5,
    min_chord: float = 0.5,
    geometry: LaneGeometry | None = None,
) -> ManeuverLabels:
    """Scenario type and manoeuvre labels of every sample of a batch (see the module docstring).

    Args:
        batch: The batch (target frame; agent 0 is the target).
        lane_width: Metres; a lane change is a deviation of more than half of it (highway-env lanes are 4 m).
        turn_degrees: A turn is an end direction change of more than this.
        chord_steps: Future steps of the chord that gives the end direction of motion.
        min_chord: Metres; a shorter chord has no direction (no turn).
        geometry: Lane matching tolerances.

    Returns:
        The labels.

    Raises:
        ValueError: If ``lane_width``, ``turn_degrees`` or ``min_chord`` is not positive, or ``chord_steps < 1``.
    """
    for name, value in (("lane_width", lane_width), ("turn_degrees", turn_degrees), ("min_chord", min_chord)):
        if not (math.isfinite(value) and value > 0):
            raise ValueError(f"{name} must be a positive number, got {value!r}")
    if chord_steps < 1:
        raise ValueError(f"chord_steps must be >= 1, got {chord_steps!r}")
    n = len(batch)
    lane_change = np.zeros(n, bool)
    turn = np.zeros(n, bool)
    known = np.zeros(n, bool)
    deviation = np.full(n, np.nan)
    heading = np.full(n, np.nan)
    future = batch.future.double().numpy()
    mask = batch.future_mask.numpy()
    lanes = batch.lane_features[..., :2].double().numpy()
    counts = batch.lane_count.numpy()
    for b in range(n):
        obs = future[b][mask[b]]
        if len(obs) == 0:
            continue
        tail = obs[-(chord_steps + 1) :]
        chord = tail[-1] - tail[0]
        if len(tail) >= 2 and np.linalg.norm(chord) >= min_chord:
            heading[b] = math.degrees(math.atan2(chord[1], chord[0]))
            turn[b] = abs(heading[b]) > turn_degrees
        start = batch.agent_features[b, 0, -1, :2].double().numpy()
        branches, offset = current_lane_branches(
            lanes[b, : int(counts[b])], start, _target_direction(batch, b), geometry
        )
        if not branches:
            continue
        known[b] = True
        deviation[b] = min(float(np.max(polyline_distance(obs, line))) for line in branches)
        # Relative to where the target is now: one off its lane's centre (mid-manoeuvre) that settles back on
        # the centre has not changed lane.
        lane_change[b] = deviation[b] - abs(offset) > lane_width / 2.0
    scenario = np.asarray([scenario_type(s) for s in batch.source])
    return ManeuverLabels(scenario, lane_change, turn, known, deviation, heading)
