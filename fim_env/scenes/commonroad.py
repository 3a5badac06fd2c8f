"""CommonRoad scenario reader: a CommonRoad XML file -> :class:`Scene`.

A plain XML reader (``xml.etree``), not the ``commonroad-io`` package: every commonroad-io release up to 2026.1
pins ``protobuf==3.20.2``, which conflicts with the ``protobuf`` that TensorBoard and the Waymo reader need
(pinned in ``constraints.txt``), so it cannot be installed with this toolkit. The XML format is small and
public (the XSD ships with commonroad-io).

Read: the formats 2018b (``<obstacle>`` elements with ``<role>dynamic|static</role>``) and 2020a
(``<dynamicObstacle>``, ``<staticObstacle>``), i.e. the CommonRoad benchmark scenarios, among them those
recorded from NGSIM, highD and INTERACTION. Time is the integer ``time`` step of each state times the root's
``timeStepSize``; the scene covers steps 0 to the last recorded one.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from os import PathLike
from pathlib import Path
from typing import Any

import numpy as np

from fim_env.errors import FiMDataError
from fim_env.geometry import resample_polyline
from fim_env.scenes.agent_types import AgentType
from fim_env.scenes.checks import check_file_size, check_scene_size, xml_root
from fim_env.scenes.scene import LaneSegment, Scene, SceneMap

__all__ = ["COMMONROAD_OBSTACLE_TYPES", "load_commonroad"]

COMMONROAD_OBSTACLE_TYPES: dict[str, AgentType] = {
    "car": AgentType.VEHICLE,
    "truck": AgentType.VEHICLE,
    "taxi": AgentType.VEHICLE,
    "priorityVehicle": AgentType.VEHICLE,
    "vehicle": AgentType.VEHICLE,
    "bus": AgentType.BUS,
    "motorcycle": AgentType.MOTORCYCLIST,
    "bicycle": AgentType.CYCLIST,
    "pedestrian": AgentType.PEDESTRIAN,
    "train": AgentType.UNKNOWN,
    "unknown": AgentType.UNKNOWN,
    "parkedVehicle": AgentType.STATIC,
    "roadBoundary": AgentType.STATIC,
    "building": AgentType.STATIC,
    "pillar": AgentType.STATIC,
    "median_strip": AgentType.STATIC,
    "constructionZone": AgentType.CONSTRUCTION,
}
"""Obstacle ``type`` values and the :class:`AgentType` each maps to."""

HISTORY_SECONDS = 1.0
"""Default history including the current step: CommonRoad scenarios have no history/future split."""

_TARGET_TYPES = (AgentType.VEHICLE, AgentType.BUS, AgentType.MOTORCYCLIST, AgentType.CYCLIST)
_PAINTED = frozenset({"dashed", "solid", "broad_dashed", "broad_solid"})
_LANE_TYPES = {"busLane": "BUS", "bicycleLane": "BIKE"}
_MIN_CENTERLINE_POINTS = 2


def load_commonroad(
    xml: str | PathLike[str], *, current_index: int | None = None, history_seconds: float = HISTORY_SECONDS
) -> Scene:
    """Read one CommonRoad scenario: its recorded obstacles and its lanelet network.

    Agents: every dynamic obstacle (file order), then every static obstacle, ids as in the file. A dynamic
    obstacle is valid at the time steps of its initial state and trajectory states; a static one at every
    step, at its initial state. Positions are the states' ``position/point``, headings ``orientation``;
    velocities are ``velocity`` (the speed along the heading) as a vector, or, where a state also has
    ``velocityY``, ``(velocity, velocityY)`` in the vehicle frame rotated to the map frame (without an
    orientation, as point-mass states, they are map-frame components and the heading is their direction);
    states without ``velocity`` take the finite difference of the positions. Sizes are the rectangle's
    (length, width), a circle's diameter, or NaN for a polygon.

    Current step and targets: ``current_index`` if given, else the last of ``history_seconds`` of steps from
    step 0 (``round(history_seconds / timeStepSize) - 1``: step 9 at 0.1 s), clipped to the scene. The targets
    are the road users (vehicles, buses, motorcycles, bicycles) observed at the current step and at every later
    one, or if there is none, every dynamic obstacle observed at the current step; the first is focal. The
    planning problem's ego vehicle is not a recorded obstacle and is not read (``ego_index`` is None).

    Map: each lanelet is a :class:`LaneSegment` (id, the mean of its left and right bounds as centerline,
    resampled by arc length where their point counts differ, both bounds, predecessors, successors, and the
    ``adjacentLeft``/``adjacentRight`` lanelets with ``drivingDir="same"`` as neighbours; ``busLane`` lanes are
    ``"BUS"``, ``bicycleLane`` ``"BIKE"``, the rest ``"VEHICLE"``; lanelets leaving an intersection's incoming
    lanes are ``is_intersection``). ``crosswalk`` lanelets become crosswalk polygons, ``sidewalk`` ones are left
    out; drivable areas are the lanes' polygons and road lines the bounds with a painted ``lineMarking``.

    Args:
        xml: The scenario file.
        current_index: The current (last observed) step.
        history_seconds: History length used when ``current_index`` is None.

    Returns:
        The scene, ``frame_rate = 1 / timeStepSize``, ``metadata`` with ``benchmark_id``, ``version``,
        ``source``, ``tags``, ``location`` and ``planning_problems`` (their count).

    Raises:
        FiMDataError: For a missing or malformed file, a missing ``timeStepSize``, an element without its
            required child or attribute (naming the element and id), a non-numeric value, an interval where a
            recorded value must be exact, an unknown obstacle type, duplicate ids or time steps, or a scenario
            without dynamic obstacles.

    """
    path = Path(xml)
    where = str(path)
    check_file_size(path, "xml", "CommonRoad XML file")
    root = xml_root(path, "commonRoad", "CommonRoad XML file")
    dt = _number(root.get("timeStepSize"), where, "commonRoad@timeStepSize")
    if not dt > 0:
        raise FiMDataError(path, "commonRoad@timeStepSize", "a positive step in seconds", str(dt))

    dynamic, static = _obstacle_elements(root, where)
    if not dynamic:
        raise FiMDataError(path, "dynamicObstacle", "at least one dynamic obstacle", "none")
    tracks = [_dynamic_track(elem, where, dt) for elem in dynamic]
    statics = [_static_track(elem, where) for elem in static]
    ids = [tr["id"] for tr in tracks + statics]
    if len(set(ids)) != len(ids):
        dup = next(i for i in ids if ids.count(i) > 1)
        raise FiMDataError(path, f"obstacle {dup}", "unique obstacle ids", "repeated")
    t = max(int(tr["steps"].max()) for tr in tracks) + 1
    n = len(ids)
    check_scene_size(path, "time", n, t)
    pos, head, vel = np.zeros((n, t, 2)), np.zeros((n, t)), np.zeros((n, t, 2))
    valid = np.zeros((n, t), dtype=bool)
    for i, tr in enumerate(tracks):
        steps = tr["steps"]
        pos[i, steps], head[i, steps], vel[i, steps], valid[i, steps] = tr["pos"], tr["head"], tr["vel"], True
    for k, tr in enumerate(statics):
        i = len(tracks) + k
        pos[i], head[i], valid[i] = tr["pos"], tr["head"], True
    types = np.asarray([int(tr["type"]) for tr in tracks + statics], dtype=np.int8)
    sizes = np.asarray([tr["size"] for tr in tracks + statics], dtype=np.float64).reshape(n, 2)

    if current_index is None:
        current_index = max(round(history_seconds / dt), 1) - 1
        current_index = min(current_index, t - 1)
    if isinstance(current_index, bool) or not isinstance(current_index, int | np.integer) or not 0 <= current_index < t:
        raise FiMDataError(path, "current_index", f"a step in [0, {t})", str(current_index))
    cur = int(current_index)
    road_user = np.isin(types, [int(x) for x in _TARGET_TYPES])
    road_user[len(tracks) :] = False
    targets = np.flatnonzero(road_user & valid[:, cur:].all(axis=1))
    if targets.size == 0:
        targets = np.flatnonzero(valid[: len(tracks), cur])
    if targets.size == 0:
        raise FiMDataError(path, "dynamicObstacle", f"an obstacle observed at the current step {cur}", "none")

    scene_map = _lanelet_network(root, where)
    location = root.find("location")
    tags = root.find("scenarioTags")
    return Scene(
        scenario_id=root.get("benchmarkID") or path.stem,
        source="commonroad",
        frame_rate=1.0 / dt,
        timestamps=np.arange(t) * dt,
        current_index=cur,
        track_ids=np.asarray(ids, dtype=str),
        agent_types=types,
        positions=pos,
        headings=head,
        velocities=vel,
        valid=valid,
        sizes=sizes,
        focal_index=int(targets[0]),
        target_indices=targets.astype(np.int64),
        map=scene_map,
        source_file=where,
        metadata={
            "dataset": "commonroad",
            "benchmark_id": root.get("benchmarkID"),
            "version": root.get("commonRoadVersion"),
            "source": root.get("source"),
            "tags": sorted(child.tag for child in tags) if tags is not None else (root.get("tags") or "").split(),
            "location": None
            if location is None
            else {child.tag: (child.text or "").strip() for child in location if len(child) == 0},
            "planning_problems": len(root.findall("planningProblem")),
        },
    )


# ---------------------------------------------------------------------------------------------------- values
def _number(text: str | None, where: str, field: str) -> float:
    try:
        value = float(text.strip()) if text is not None else math.nan
    except ValueError:
        value = math.nan
    if not math.isfinite(value):
        raise FiMDataError(where, field, "a finite number", repr(text))
    return value


def _child(elem: ET.Element, tag: str, where: str, field: str) -> ET.Element:
    found = elem.find(tag)
    if found is None:
        raise FiMDataError(where, f"{field}.{tag}", f"a <{tag}> element", "missing")
    return found


def _exact(elem: ET.Element, tag: str, where: str, field: str, *, optional: bool = False) -> float | None:
    """The ``<tag><exact>v</exact></tag>`` value (None if ``optional`` and absent)."""
    node = elem.find(tag)
    if node is None:
        if optional:
            return None
        raise FiMDataError(where, f"{field}.{tag}", f"a <{tag}> element", "missing")
    exact = node.find("exact")
    if exact is None:
        found = "an interval" if node.find("intervalStart") is not None else "no <exact> child"
        raise FiMDataError(where, f"{field}.{tag}", "an <exact> value (a recorded state)", found)
    return _number(exact.text, where, f"{field}.{tag}.exact")


def _point(elem: ET.Element, where: str, field: str) -> tuple[float, float]:
    return _number(_child(elem, "x", where, field).text, where, f"{field}.x"), _number(
        _child(elem, "y", where, field).text, where, f"{field}.y"
    )


# ---------------------------------------------------------------------------------------------------- obstacles
def _obstacle_elements(root: ET.Element, where: str) -> tuple[list[ET.Element], list[ET.Element]]:
    dynamic, static = list(root.findall("dynamicObstacle")), list(root.findall("staticObstacle"))
    for elem in root.findall("obstacle"):  # format 2018b
        role = (_child(elem, "role", where, f"obstacle {elem.get('id')}").text or "").strip()
        if role == "dynamic":
            dynamic.append(elem)
        elif role == "static":
            static.append(elem)
        else:
            raise FiMDataError(where, f"obstacle {elem.get('id')}.role", "'dynamic' or 'static'", repr(role))
    return dynamic, static


def _header(elem: ET.Element, where: str) -> tuple[str, str, AgentType, tuple[float, float]]:
    oid = elem.get("id")
    if not oid:
        raise FiMDataError(where, f"<{elem.tag}>@id", "an obstacle id", "missing")
    field = f"{elem.tag} {oid}"
    kind = (_child(elem, "type", where, field).text or "").strip()
    if kind not in COMMONROAD_OBSTACLE_TYPES:
        raise FiMDataError(where, f"{field}.type", "one of " + ", ".join(COMMONROAD_OBSTACLE_TYPES), repr(kind))
    shape = elem.find("shape")
    size = (math.nan, math.nan)
    if shape is not None and len(shape):
        first = shape[0]
        if first.tag == "rectangle":
            size = (
                _number(_child(first, "length", where, field + ".shape.rectangle").text, where, field + ".length"),
                _number(_child(first, "width", where, field + ".shape.rectangle").text, where, field + ".width"),
            )
        elif first.tag == "circle":
            radius = _number(_child(first, "radius", where, field + ".shape.circle").text, where, field + ".radius")
            size = (2 * radius, 2 * radius)
    size = tuple(v if v > 0 else math.nan for v in size)
    return oid, field, COMMONROAD_OBSTACLE_TYPES[kind], size


def _state(
    elem: ET.Element, where: str, field: str
) -> tuple[int, float, float, float | None, float | None, float | None]:
    """(time step, x, y, orientation, velocity, velocityY) of one state."""
    position = _child(elem, "position", where, field)
    point = position.find("point")
    if point is None:
        found = position[0].tag if len(position) else "nothing"
        raise FiMDataError(where, f"{field}.position", "an exact <point> (a recorded state)", f"<{found}>")
    x, y = _point(point, where, f"{field}.position.point")
    time = _exact(elem, "time", where, field)
    if time != round(time) or time < 0:
        raise FiMDataError(where, f"{field}.time", "a time step >= 0 (integer)", str(time))
    orientation = _exact(elem, "orientation", where, field, optional=True)
    velocity = _exact(elem, "velocity", where, field, optional=True)
    velocity_y = _exact(elem, "velocityY", where, field, optional=True)
    return int(time), x, y, orientation, velocity, velocity_y


def _dynamic_track(elem: ET.Element, where: str, dt: float) -> dict[str, Any]:
    oid, field, kind, size = _header(elem, where)
    states = [_state(_child(elem, "initialState", where, field), where, field + ".initialState")]
    trajectory = elem.find("trajectory")
    if trajectory is not None:
        states += [
            _state(s, where, f"{field}.trajectory.state[{k}]") for k, s in enumerate(trajectory.findall("state"))
        ]
    states.sort(key=lambda s: s[0])
    steps = np.asarray([s[0] for s in states], dtype=np.int64)
    if np.any(np.diff(steps) == 0):
        dup = int(steps[np.flatnonzero(np.diff(steps) == 0)[0]])
        raise FiMDataError(where, f"{field}.trajectory", "one state per time step", f"two at time {dup}")
    pos = np.asarray([(s[1], s[2]) for s in states], dtype=np.float64)
    head = np.empty(len(states))
    vel = np.empty((len(states), 2))
    diff_vel = np.gradient(pos, steps * dt, axis=0) if len(states) > 1 else np.zeros((1, 2))
    for k, (_, _, _, theta, speed, lateral) in enumerate(states):
        if theta is None:
            if speed is None or lateral is None:
                raise FiMDataError(
                    where, f"{field} state at time {steps[k]}.orientation", "an orientation (or velocity and velocityY)"
                )
            vel[k] = (speed, lateral)
            head[k] = math.atan2(lateral, speed)
            continue
        head[k] = theta
        if speed is None:
            vel[k] = diff_vel[k]
        else:
            c, s = math.cos(theta), math.sin(theta)
            v_lat = 0.0 if lateral is None else lateral
            vel[k] = (speed * c - v_lat * s, speed * s + v_lat * c)
    return {"id": oid, "type": kind, "size": size, "steps": steps, "pos": pos, "head": head, "vel": vel}


def _static_track(elem: ET.Element, where: str) -> dict[str, Any]:
    oid, field, kind, size = _header(elem, where)
    _, x, y, theta, _, _ = _state(_child(elem, "initialState", where, field), where, field + ".initialState")
    # Static obstacles of "unknown" type are still obstacles, not road users of unknown kind.
    kind = AgentType.STATIC if kind == AgentType.UNKNOWN else kind
    return {"id": oid, "type": kind, "size": size, "pos": (x, y), "head": 0.0 if theta is None else theta}


# ---------------------------------------------------------------------------------------------------- map
def _bound(lanelet: ET.Element, tag: str, where: str, field: str) -> tuple[np.ndarray, str | None]:
    bound = _child(lanelet, tag, where, field)
    points = np.asarray(
        [_point(p, where, f"{field}.{tag}.point[{k}]") for k, p in enumerate(bound.findall("point"))], dtype=np.float64
    ).reshape(-1, 2)
    if len(points) < 2:
        raise FiMDataError(where, f"{field}.{tag}", "at least two points", f"{len(points)}")
    marking = bound.find("lineMarking")
    return points, None if marking is None else (marking.text or "").strip()


def _refs(elem: ET.Element, tag: str, where: str, field: str) -> tuple[str, ...]:
    out = []
    for ref in elem.findall(tag):
        value = ref.get("ref")
        if not value:
            raise FiMDataError(where, f"{field}.{tag}@ref", "a lanelet id", "missing")
        out.append(value)
    return tuple(out)


def _neighbour(elem: ET.Element, tag: str) -> str | None:
    adj = elem.find(tag)
    return adj.get("ref") if adj is not None and adj.get("drivingDir") == "same" else None


def _lanelet_network(root: ET.Element, where: str) -> SceneMap:
    in_intersection = {
        ref.get("ref")
        for inter in root.findall("intersection")
        for incoming in inter.findall("incoming")
        for tag in ("successorsRight", "successorsStraight", "successorsLeft")
        for ref in incoming.findall(tag)
    }
    lanes, crosswalks, lines = [], [], []
    seen: set[str] = set()
    for elem in root.findall("lanelet"):
        lid = elem.get("id")
        if not lid:
            raise FiMDataError(where, "lanelet@id", "a lanelet id", "missing")
        if lid in seen:
            raise FiMDataError(where, f"lanelet {lid}", "unique lanelet ids", "repeated")
        seen.add(lid)
        field = f"lanelet {lid}"
        left, left_mark = _bound(elem, "leftBound", where, field)
        right, right_mark = _bound(elem, "rightBound", where, field)
        kinds = {(t.text or "").strip() for t in elem.findall("laneletType")}
        if "crosswalk" in kinds:
            crosswalks.append(np.concatenate([left, right[::-1]]))
            continue
        if "sidewalk" in kinds:
            continue
        if len(left) == len(right):
            center = 0.5 * (left + right)
        else:
            num = max(len(left), len(right), _MIN_CENTERLINE_POINTS)
            center = 0.5 * (resample_polyline(left, num) + resample_polyline(right, num))
        lane_type = next((_LANE_TYPES[k] for k in sorted(kinds) if k in _LANE_TYPES), "VEHICLE")
        lanes.append(
            LaneSegment(
                lane_id=lid,
                centerline=center,
                lane_type=lane_type,
                is_intersection=lid in in_intersection,
                left_neighbor=_neighbour(elem, "adjacentLeft"),
                right_neighbor=_neighbour(elem, "adjacentRight"),
                predecessors=_refs(elem, "predecessor", where, field),
                successors=_refs(elem, "successor", where, field),
                left_boundary=left,
                right_boundary=right,
            )
        )
        lines += [b for b, mark in ((left, left_mark), (right, right_mark)) if mark in _PAINTED]
    drivable = tuple(np.concatenate([lane.left_boundary, lane.right_boundary[::-1]]) for lane in lanes)
    return SceneMap(lanes=tuple(lanes), drivable_areas=drivable, crosswalks=tuple(crosswalks), road_lines=tuple(lines))
