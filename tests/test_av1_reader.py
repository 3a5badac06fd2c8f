"""Argoverse 1 reader on fixtures written to the published schema (no real AV1 sample is available)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from fim_env.errors import FiMDataError
from fim_env.scenes.agent_types import AgentType
from fim_env.scenes.av1 import load_av1, load_av1_map

AV_ID = "00000000-0000-0000-0000-000000000000"
AGENT_ID = "00000000-0000-0000-0000-000000000001"
T0 = 315969629.0


def _tracks(num_steps: int = 50) -> dict[str, tuple[str, np.ndarray, np.ndarray]]:
    """track id -> (OBJECT_TYPE, steps [k], positions [k, 2])."""
    k = np.arange(num_steps)
    agent = np.stack([100.0 + 1.0 * k, 200.0 + 0.02 * k**2], axis=1)  # 10 m/s along +x, curving left
    av = np.stack([90.0 + 0.8 * k, np.full(num_steps, 196.0)], axis=1)
    stop = np.stack([120.0 + 0.5 * np.minimum(k, 10), np.full(num_steps, 204.0)], axis=1)  # stops after step 10
    part = np.arange(10, min(num_steps, 36))
    partial = np.stack([130.0 - 0.3 * part, np.full(part.size, 190.0)], axis=1)
    return {
        AV_ID: ("AV", k, av),
        AGENT_ID: ("AGENT", k, agent),
        "00000000-0000-0000-0000-0000000000aa": ("OTHERS", k, stop),
        "00000000-0000-0000-0000-0000000000bb": ("OTHERS", part, partial),
    }


def write_csv(path: Path, tracks=None, city: str = "PIT", num_steps: int = 50, jitter: float = 0.004) -> Path:
    """A sequence CSV as AV1 ships it: rows grouped by timestamp, 10 Hz with a little jitter."""
    tracks = _tracks(num_steps) if tracks is None else tracks
    rng = np.random.default_rng(0)
    stamps = T0 + 0.1 * np.arange(num_steps) + rng.uniform(-jitter, jitter, num_steps)
    rows = []
    for step in range(num_steps):
        for tid, (kind, steps, pos) in tracks.items():
            hit = np.flatnonzero(steps == step)
            if hit.size:
                x, y = pos[hit[0]]
                rows.append(f"{float(stamps[step])!r},{tid},{kind},{float(x)!r},{float(y)!r},{city}")
    path.write_text("TIMESTAMP,TRACK_ID,OBJECT_TYPE,X,Y,CITY_NAME\n" + "\n".join(rows) + "\n")
    return path


LANES = {  # lane id -> (node coordinates, tags)
    "9604854": (
        [(95.0, 198.0), (120.0, 199.0), (145.0, 205.0)],
        [("has_traffic_control", "False"), ("turn_direction", "NONE"), ("is_intersection", "False")]
        + [("l_neighbor_id", "9604855"), ("r_neighbor_id", "None"), ("successor", "9604856")],
    ),
    "9604855": (
        [(95.0, 202.0), (145.0, 209.0)],
        [("has_traffic_control", "False"), ("turn_direction", "NONE"), ("is_intersection", "False")]
        + [("l_neighbor_id", "None"), ("r_neighbor_id", "9604854")],
    ),
    "9604856": (
        [(145.0, 205.0), (160.0, 215.0), (165.0, 230.0)],
        [("has_traffic_control", "True"), ("turn_direction", "LEFT"), ("is_intersection", "True")]
        + [("l_neighbor_id", "None"), ("r_neighbor_id", "None"), ("predecessor", "9604854")]
        + [("predecessor", "9604855"), ("successor", "9604900"), ("successor", "9604901")],
    ),
    "9609999": (  # 2 km away: pruned by the 150 m radius
        [(2100.0, 200.0), (2150.0, 200.0)],
        [("has_traffic_control", "False"), ("turn_direction", "RIGHT"), ("is_intersection", "False")]
        + [("l_neighbor_id", "None"), ("r_neighbor_id", "None")],
    ),
}


def write_map(folder: Path, lanes=None, name: str = "pruned_argoverse_PIT_10314_vector_map.xml") -> Path:
    """A tiny vector map in the AV1 XML layout (nodes first, then one way per lane)."""
    lanes = LANES if lanes is None else lanes
    nodes, ways, nid = [], [], 0
    for lane_id, (points, tags) in lanes.items():
        refs = []
        for x, y in points:
            nodes.append(f'<node id="{nid}" x="{x}" y="{y}" height="0.0" />')
            refs.append(nid)
            nid += 1
        head = [f'<tag k="{k}" v="{v}" />' for k, v in tags if k not in ("predecessor", "successor")]
        links = [f'<tag k="{k}" v="{v}" />' for k, v in tags if k in ("predecessor", "successor")]
        nds = [f'<nd ref="{r}" />' for r in refs]
        ways.append(f'<way lane_id="{lane_id}">\n' + "\n".join(head + nds + links) + "\n</way>")
    folder.mkdir(parents=True, exist_ok=True)
    out = folder / name
    text = '<?xml version="1.0" ?>\n<ArgoverseVectorMap>\n' + "\n".join(nodes + ways) + "\n</ArgoverseVectorMap>\n"
    out.write_text(text)
    return out


@pytest.fixture
def csv(tmp_path: Path) -> Path:
    return write_csv(tmp_path / "1234.csv")


# ------------------------------------------------------------------------------------------------ good input
def test_scene_from_csv(csv: Path) -> None:
    s = load_av1(csv)
    assert s.source == "av1" and s.scenario_id == "1234" and s.city == "PIT"
    assert s.num_steps == 50 and s.current_index == 19 and s.frame_rate == 10.0
    np.testing.assert_allclose(s.timestamps, 0.1 * np.arange(50), atol=0.01)
    assert s.track_ids.tolist() == [AV_ID, AGENT_ID, *list(_tracks())[2:]]
    assert s.focal_track_id == AGENT_ID and s.target_indices.tolist() == [s.focal_index]
    assert s.ego_index == 0 and s.track_ids[s.ego_index] == AV_ID
    assert (s.agent_types == AgentType.VEHICLE).all() and np.isnan(s.sizes).all()
    assert "no object classes" in s.metadata["agent_types_note"]
    assert s.metadata["object_type"].tolist() == ["AV", "AGENT", "OTHERS", "OTHERS"]
    assert s.map.lanes == () and s.metadata["av1_lane_attributes"] == {}
    partial = s.agent_index(list(_tracks())[3])
    assert s.valid[partial].tolist() == [10 <= k < 36 for k in range(50)]
    for tid, (_, steps, pos) in _tracks().items():
        np.testing.assert_array_equal(s.positions[s.agent_index(tid), steps], pos)


def test_headings_and_velocities(csv: Path) -> None:
    s = load_av1(csv)
    a = s.focal_index
    k = np.arange(49)
    expect = np.arctan2(0.02 * (2 * k + 1), 1.0)  # forward differences of the agent's path
    np.testing.assert_allclose(s.headings[a, :19], expect[:19])
    assert s.headings[a, 19] == s.headings[a, 18]  # last observed one repeated: no look into the future
    np.testing.assert_allclose(s.headings[a, 20:49], expect[20:49])
    assert s.headings[a, 49] == s.headings[a, 48]
    np.testing.assert_allclose(s.velocities[a, :, 0], 10.0, rtol=0.1)
    stop = s.agent_index(list(_tracks())[2])
    np.testing.assert_allclose(s.headings[stop], 0.0, atol=1e-12)  # moved along +x, then kept it
    np.testing.assert_allclose(s.velocities[stop, 12:], 0.0, atol=0.1)
    partial = s.agent_index(list(_tracks())[3])
    np.testing.assert_allclose(s.headings[partial, 10:36], np.pi)
    np.testing.assert_allclose(s.velocities[partial, 10:36, 0], -3.0, rtol=0.1)
    assert (s.velocities[partial, :10] == 0).all()


def test_observed_kinematics_ignore_the_future(tmp_path: Path) -> None:
    tracks = _tracks()
    moved = {tid: (kind, steps, pos.copy()) for tid, (kind, steps, pos) in tracks.items()}
    moved[AGENT_ID][2][20:] += [0.0, 30.0]
    a = load_av1(write_csv(tmp_path / "a.csv", tracks))
    b = load_av1(write_csv(tmp_path / "b.csv", moved))
    np.testing.assert_array_equal(a.headings[:, :20], b.headings[:, :20])
    np.testing.assert_array_equal(a.velocities[:, :20], b.velocities[:, :20])


def test_standing_start_takes_the_first_moving_heading(tmp_path: Path) -> None:
    k = np.arange(50)
    y = 200.0 + np.maximum(k - 5, 0) * 1.0  # still for 5 steps, then north
    tracks = {AGENT_ID: ("AGENT", k, np.stack([np.full(50, 100.0), y], axis=1))}
    s = load_av1(write_csv(tmp_path / "s.csv", tracks))
    np.testing.assert_allclose(s.headings[0], np.pi / 2)
    assert s.ego_index is None


@pytest.mark.parametrize(("num_steps", "current"), [(20, 19), (10, 9)])
def test_short_sequences(tmp_path: Path, num_steps: int, current: int) -> None:
    s = load_av1(write_csv(tmp_path / "t.csv", num_steps=num_steps))
    assert s.num_steps == num_steps and s.current_index == current and s.future_steps == 0


def test_map_pruned_to_radius(csv: Path, tmp_path: Path) -> None:
    maps = tmp_path / "maps"
    write_map(maps)
    s = load_av1(csv, maps, city="PIT")
    lanes = s.map.lane_by_id()
    assert sorted(lanes) == ["9604854", "9604855", "9604856"]
    np.testing.assert_array_equal(lanes["9604854"].centerline, LANES["9604854"][0])
    assert lanes["9604854"].left_neighbor == "9604855" and lanes["9604854"].right_neighbor is None
    assert lanes["9604854"].successors == ("9604856",) and lanes["9604854"].predecessors == ()
    turn = lanes["9604856"]
    assert turn.is_intersection and turn.predecessors == ("9604854", "9604855")
    assert turn.successors == ("9604900", "9604901") and turn.lane_type == "VEHICLE"
    attrs = s.metadata["av1_lane_attributes"]
    assert set(attrs) == set(lanes)
    assert attrs["9604856"] == {"turn_direction": "LEFT", "has_traffic_control": True}
    assert attrs["9604854"] == {"turn_direction": "NONE", "has_traffic_control": False}
    assert s.metadata["map_file"].endswith("pruned_argoverse_PIT_10314_vector_map.xml")
    assert len(load_av1(csv, maps, radius=5000.0).map.lanes) == 4
    assert len(load_av1(csv, maps, radius=1.0).map.lanes) == 0


def test_map_by_glob_and_without_pruning(csv: Path, tmp_path: Path) -> None:
    maps = tmp_path / "maps"
    path = write_map(maps, name="argoverse_PIT_custom_vector_map.xml")
    assert len(load_av1(csv, maps).map.lanes) == 3
    scene_map, attrs = load_av1_map(path)
    assert len(scene_map.lanes) == 4 and attrs["9609999"]["turn_direction"] == "RIGHT"


# ------------------------------------------------------------------------------------------------ bad input
def _edit_csv(csv: Path, old: str, new: str, count: int = 1) -> Path:
    csv.write_text(csv.read_text().replace(old, new, count))
    return csv


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(FiMDataError, match="'csv'.*existing"):
        load_av1(tmp_path / "none.csv")


def test_missing_columns(csv: Path) -> None:
    lines = [",".join(line.split(",")[:4]) for line in csv.read_text().splitlines()]  # drops Y, CITY_NAME
    csv.write_text("\n".join(lines) + "\n")
    with pytest.raises(FiMDataError, match="'Y, CITY_NAME'.*missing"):
        load_av1(csv)


def test_nan_position(csv: Path) -> None:
    first = csv.read_text().splitlines()[3].split(",")
    _edit_csv(csv, f",{first[3]},", ",nan,")
    with pytest.raises(FiMDataError, match="'X'.*finite"):
        load_av1(csv)


def test_non_numeric_position(csv: Path) -> None:
    lines = csv.read_text().splitlines()
    cells = lines[2].split(",")
    cells[4] = ""
    lines[2] = ",".join(cells)
    csv.write_text("\n".join(lines) + "\n")
    with pytest.raises(FiMDataError, match="'Y'.*numbers"):
        load_av1(csv)


def test_no_agent(csv: Path) -> None:
    _edit_csv(csv, ",AGENT,", ",OTHERS,", count=-1)
    with pytest.raises(FiMDataError, match="'OBJECT_TYPE'.*exactly one AGENT.*found 0"):
        load_av1(csv)


def test_two_agents(csv: Path) -> None:
    _edit_csv(csv, "bb,OTHERS,", "bb,AGENT,", count=-1)
    with pytest.raises(FiMDataError, match="'OBJECT_TYPE'.*exactly one AGENT.*found 2"):
        load_av1(csv)


def test_unknown_object_type(csv: Path) -> None:
    _edit_csv(csv, "aa,OTHERS,", "aa,TRUCK,")
    with pytest.raises(FiMDataError, match="'OBJECT_TYPE'.*AGENT, AV, OTHERS.*'TRUCK'"):
        load_av1(csv)


def test_unknown_city(tmp_path: Path) -> None:
    with pytest.raises(FiMDataError, match="'CITY_NAME'.*PIT, MIA.*NYC"):
        load_av1(write_csv(tmp_path / "c.csv", city="NYC"))
    with pytest.raises(FiMDataError, match="'city'.*'SF'"):
        load_av1(write_csv(tmp_path / "d.csv"), city="SF")
    with pytest.raises(FiMDataError, match="'CITY_NAME'.*'MIA'.*found PIT"):
        load_av1(write_csv(tmp_path / "e.csv"), city="MIA")


def test_timestamps_not_10hz(tmp_path: Path) -> None:
    tracks = {tid: (kind, steps[steps != 7], pos[steps != 7]) for tid, (kind, steps, pos) in _tracks().items()}
    with pytest.raises(FiMDataError, match=r"'TIMESTAMP'.*0.1 s apart.*step of 0\.(19|20)"):
        load_av1(write_csv(tmp_path / "gap.csv", tracks))
    with pytest.raises(FiMDataError, match="'TIMESTAMP'"):
        load_av1(write_csv(tmp_path / "jitter.csv", jitter=0.04))


def test_duplicate_rows(csv: Path) -> None:
    lines = csv.read_text().splitlines()
    csv.write_text("\n".join([*lines, lines[1]]) + "\n")
    with pytest.raises(FiMDataError, match=r"'\(TRACK_ID, TIMESTAMP\)'"):
        load_av1(csv)


def test_map_dir_problems(csv: Path, tmp_path: Path) -> None:
    with pytest.raises(FiMDataError, match="'map_dir'.*existing folder"):
        load_av1(csv, tmp_path / "nowhere")
    write_map(tmp_path / "maps", name="pruned_argoverse_MIA_10316_vector_map.xml")
    with pytest.raises(FiMDataError, match="'map_dir'.*pruned_argoverse_PIT_10314"):
        load_av1(csv, tmp_path / "maps")


def test_malformed_xml(csv: Path, tmp_path: Path) -> None:
    path = write_map(tmp_path / "maps")
    path.write_text(path.read_text().replace("</way>", "", 1))
    with pytest.raises(FiMDataError, match="'xml'.*well-formed"):
        load_av1(csv, tmp_path / "maps")


def test_way_with_missing_node(csv: Path, tmp_path: Path) -> None:
    path = write_map(tmp_path / "maps")
    path.write_text(path.read_text().replace('<nd ref="1" />', '<nd ref="777" />'))
    with pytest.raises(FiMDataError, match=r"'way\[9604854\]\.nd'.*missing '777'"):
        load_av1(csv, tmp_path / "maps")


def test_bad_node_and_tag(tmp_path: Path) -> None:
    path = write_map(tmp_path / "a")
    path.write_text(path.read_text().replace('x="95.0"', 'x="west"', 1))
    with pytest.raises(FiMDataError, match="'node'.*numbers"):
        load_av1_map(path)
    path = write_map(tmp_path / "b")
    path.write_text(path.read_text().replace('k="is_intersection" v="False"', 'k="is_intersection" v="maybe"', 1))
    with pytest.raises(FiMDataError, match=r"is_intersection'.*\"True\" or \"False\""):
        load_av1_map(path)
    with pytest.raises(FiMDataError, match="'map_xml'"):
        load_av1_map(tmp_path / "none.xml")


def test_nodes_after_ways_and_short_way(tmp_path: Path) -> None:
    path = write_map(tmp_path / "a")
    lines = path.read_text().splitlines()
    nodes = [line for line in lines if line.startswith("<node")]
    rest = [line for line in lines if not line.startswith("<node")]
    path.write_text("\n".join(rest[:2] + rest[2:-1] + nodes + rest[-1:]) + "\n")
    assert len(load_av1_map(path)[0].lanes) == 4
    path = write_map(tmp_path / "b", lanes={"1": ([(0.0, 0.0)], [("is_intersection", "False")])})
    with pytest.raises(FiMDataError, match=r"'way\[1\]\.nd'.*at least 2 nodes"):
        load_av1_map(path)


def test_agent_absent_at_current_step(tmp_path: Path) -> None:
    tracks = _tracks()
    kind, steps, pos = tracks[AGENT_ID]
    tracks[AGENT_ID] = (kind, steps[steps != 19], pos[steps != 19])
    with pytest.raises(FiMDataError, match="'OBJECT_TYPE'.*AGENT track observed at the current step 19"):
        load_av1(write_csv(tmp_path / "a.csv", tracks))
