"""The lane network of a highway-env road as :class:`LaneSegment` polylines, and its cropping to a window.

Every lane ``road.network.graph[a][b][i]`` (straight, sine and circular lanes alike) becomes a lane with id
``"a->b#i"``, sampled along ``lane.position(s, 0)``; its boundaries are ``lane.position(s, +-width/2)``.

- Successors of ``a->b#i`` are the lanes ``b->c#j`` whose start lies within 1.5 m of its end (highway-env's
  graph says which roads follow; the distance picks the lanes). Predecessors are the inverse.
- Left/right neighbours are ``a->b#(i-1)`` and ``a->b#(i+1)``, sided by geometry: the neighbour is on the left
  when its centre has a positive lateral coordinate in this lane's frame (counter-clockwise from the driving
  direction in the stored frame). In highway-env's straight roads index ``i + 1`` is at larger ``y``, which is
  the left in the stored (y-up) frame and what highway-env calls the right (it draws +y downwards).
- ``is_intersection``: the lane leaves a node where several roads branch and enters a node where several roads
  merge. That marks the 12 turning/crossing lanes of intersection-v0, the ring segments between an exit and the
  next entry of roundabout-v0, and nothing on highway-v0 or merge-v0.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from fim_env.scenes.scene import LaneSegment

_SUCCESSOR_TOL = 1.5


@dataclass(frozen=True)
class LaneNetwork:
    """All lanes of one road, with the sampling kept so windows can crop them.

    Attributes:
        lanes: The full lanes.
        widths: ``{lane_id: width}`` [m] at the lane start.
    """

    lanes: tuple[LaneSegment, ...]
    widths: dict[str, float]

    def lane_ids(self) -> tuple[str, ...]:
        """All lane ids, in graph order."""
        return tuple(lane.lane_id for lane in self.lanes)


def lane_id(index: tuple[str, str, int]) -> str:
    """``"a->b#i"`` for a highway-env lane index ``(a, b, i)``."""
    a, b, i = index
    return f"{a}->{b}#{i}"


def _sample(lane: Any, spacing: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Centerline, left and right boundary of a lane, ``[P, 2]`` each."""
    from highway_env.road.lane import StraightLane

    n = max(2, int(np.ceil(lane.length / spacing)) + 1)
    s = np.linspace(0.0, lane.length, n)
    half = float(lane.width_at(0.0)) / 2.0
    if type(lane) is StraightLane:  # exact and vectorised
        centre = lane.start[None, :] + s[:, None] * lane.direction[None, :]
        side = half * lane.direction_lateral[None, :]
        return centre, centre + side, centre - side
    centre = np.array([lane.position(x, 0.0) for x in s], dtype=np.float64)
    left = np.array([lane.position(x, half) for x in s], dtype=np.float64)
    right = np.array([lane.position(x, -half) for x in s], dtype=np.float64)
    return centre, left, right


def extract_lane_network(network: Any, *, spacing: float = 2.0, mirror_y: bool = False) -> LaneNetwork:
    """All lanes of a highway-env ``RoadNetwork``.

    Args:
        network: ``road.network``.
        spacing: Point spacing [m].
        mirror_y: Store ``y -> -y`` (boundaries and neighbour sides swap accordingly).
    """
    graph = network.graph
    indices = [(a, b, i) for a in graph for b in graph[a] for i in range(len(graph[a][b]))]
    out_roads = {a: len(graph[a]) for a in graph}
    in_roads: dict[str, int] = {}
    for a in graph:
        for b in graph[a]:
            in_roads[b] = in_roads.get(b, 0) + 1
    geometry = {idx: network.get_lane(idx) for idx in indices}
    successors: dict[tuple, list[str]] = {idx: [] for idx in indices}
    predecessors: dict[str, list[str]] = {lane_id(idx): [] for idx in indices}
    for idx in indices:
        a, b, _ = idx
        lane = geometry[idx]
        end = lane.position(lane.length, 0.0)
        for c in graph.get(b, {}):
            for j, nxt in enumerate(graph[b][c]):
                if np.linalg.norm(nxt.position(0.0, 0.0) - end) < _SUCCESSOR_TOL:
                    successors[idx].append(lane_id((b, c, j)))
                    predecessors[lane_id((b, c, j))].append(lane_id(idx))
    lanes = []
    widths = {}
    for idx in indices:
        a, b, i = idx
        lane = geometry[idx]
        centre, left, right = _sample(lane, spacing)
        sides: dict[str, str] = {}
        for j in (i - 1, i + 1):
            if 0 <= j < len(graph[a][b]):
                other = graph[a][b][j]
                _, lateral = lane.local_coordinates(other.position(other.length / 2, 0.0))
                sides["left" if lateral > 0 else "right"] = lane_id((a, b, j))
        if mirror_y:
            centre, left, right = (p * np.array([1.0, -1.0]) for p in (centre, right, left))
            sides = {"left": sides.get("right"), "right": sides.get("left")}
        lid = lane_id(idx)
        widths[lid] = float(lane.width_at(0.0))
        lanes.append(
            LaneSegment(
                lane_id=lid,
                centerline=centre,
                lane_type="VEHICLE",
                is_intersection=out_roads.get(a, 0) >= 2 and in_roads.get(b, 0) >= 2,
                left_neighbor=sides.get("left"),
                right_neighbor=sides.get("right"),
                predecessors=tuple(predecessors[lid]),
                successors=tuple(successors[idx]),
                left_boundary=left,
                right_boundary=right,
            )
        )
    return LaneNetwork(lanes=tuple(lanes), widths=widths)


def crop_lanes(network: LaneNetwork, low: np.ndarray, high: np.ndarray) -> tuple[LaneSegment, ...]:
    """The lanes with points inside the box ``[low, high]``, each cut to the run of points inside it.

    A lane that leaves and re-enters the box keeps the part in between. Links (successors, neighbours) to lanes
    that fall outside are dropped, so every remaining id names a kept lane.
    """
    kept: list[tuple[LaneSegment, slice]] = []
    for lane in network.lanes:
        inside = np.all((lane.centerline >= low) & (lane.centerline <= high), axis=1)
        hits = np.flatnonzero(inside)
        if hits.size == 0:
            continue
        first, last = max(0, hits[0] - 1), min(len(inside), hits[-1] + 2)
        if last - first < 2:
            last = min(len(inside), first + 2)
            first = last - 2
        kept.append((lane, slice(first, last)))
    ids = {lane.lane_id for lane, _ in kept}

    def _keep(name: str | None) -> str | None:
        return name if name in ids else None

    out = []
    for lane, cut in kept:
        out.append(
            replace(
                lane,
                centerline=lane.centerline[cut],
                left_boundary=None if lane.left_boundary is None else lane.left_boundary[cut],
                right_boundary=None if lane.right_boundary is None else lane.right_boundary[cut],
                left_neighbor=_keep(lane.left_neighbor),
                right_neighbor=_keep(lane.right_neighbor),
                successors=tuple(s for s in lane.successors if s in ids),
                predecessors=tuple(p for p in lane.predecessors if p in ids),
            )
        )
    return tuple(out)
