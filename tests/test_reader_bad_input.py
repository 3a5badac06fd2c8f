"""Every scene reader on each class of bad input: a clean FiMDataError naming the file and field, fast and small.

Classes: physically impossible values, small files that ask for much memory, a map of another log, and
malformed structure (wrong types, truncation, deep nesting, bad text).
"""

from __future__ import annotations

import json
import pickle
import re
import resource
import time
import zipfile
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import reader_seeds as seeds

from fim_env.errors import FiMDataError
from fim_env.scenes import load_av1, load_av2, load_av2_map, load_scenarionet, load_scene, load_scene_npz
from fim_env.scenes.safe_pickle import safe_load_pickle
from fim_env.scenes.scene_io import FORMAT


# ------------------------------------------------------------------------------------------------ writers
def _av2(tmp_path: Path, edit_table=None, edit_map=None) -> Path:
    table, doc = seeds.av2_table(), seeds.av2_map()
    if edit_map is not None:
        edit_map(doc)
    return seeds.write_av2(tmp_path / "av2", edit_table(table) if edit_table else table, doc)


def _column(table: pa.Table, name: str, edit) -> pa.Table:
    values = np.asarray(table.column(name).to_pylist(), dtype=object)
    edit(values)
    return table.set_column(table.column_names.index(name), name, pa.array(values.tolist()))


def _at(row: int, value):
    def edit(values):
        values[row] = value

    return edit


def _av1(tmp_path: Path, edit=lambda lines: None) -> Path:
    lines = seeds.av1_csv_text().splitlines()
    edit(lines)
    path = tmp_path / "seq.csv"
    path.write_text("\n".join(lines) + "\n")
    return path


def _cell(row: int, col: int, value: str):
    def edit(lines):
        cells = lines[row].split(",")
        cells[col] = value
        lines[row] = ",".join(cells)

    return edit


def _scenarionet(tmp_path: Path, edit=lambda raw: None) -> Path:
    raw = seeds.scenarionet_dict()
    edit(raw)
    return seeds.write_scenarionet(tmp_path / "scene.pkl", raw)


def _set(*keys, value):
    def edit(raw):
        for key in keys[:-1]:
            raw = raw[key]
        raw[keys[-1]] = value

    return edit


def _npz(tmp_path: Path, header=lambda h: None, arrays=lambda a: None) -> Path:
    src = seeds.write_npz(tmp_path / "seed.npz")
    with np.load(src) as data:
        content = {k: data[k] for k in data.files}
    doc = json.loads(str(content["header"]))
    header(doc)
    content["header"] = np.asarray(json.dumps(doc))
    arrays(content)
    path = tmp_path / "scene.npz"
    np.savez(path, **content)
    return path


def _scaled(name: str, factor: float):
    def edit(content):
        content[name] = content[name] * factor

    return edit


def _files_of(path: Path) -> tuple[str, ...]:
    """The files an error about ``path`` may name: itself, and for an AV2 scenario its map."""
    return str(path), str(path.parent / f"log_map_archive_{seeds.AV2_ID}.json")


# ------------------------------------------------------------------------------------------------ physics
_FOCAL_HISTORY_ROW = seeds.AV2_STEPS + 10  # track "1" (the focal one) at step 10
ABSURD = {
    "av2 position 1e300": (
        lambda p: _av2(p, lambda t: _column(t, "position_x", _at(_FOCAL_HISTORY_ROW, 1e300))),
        r"'positions'.*1e\+07 m.*1e\+300 for track 1 at valid step 10",
    ),
    "av2 speed 500 m/s": (lambda p: _av2(p, lambda t: _column(t, "velocity_x", _at(5, 500.0))), "'velocities'.*200"),
    "av2 heading 1e6 rad": (lambda p: _av2(p, lambda t: _column(t, "heading", _at(5, 1e6))), "'headings'"),
    "av2 scene of 1e12 s": (
        lambda p: _av2(p, lambda t: _column(t, "end_timestamp", lambda v: v.fill(3.15e17 + 1e21))),
        "'frame_rate'|'timestamps'",
    ),
    "av2 map x 1e300": (
        lambda p: _av2(p, edit_map=lambda d: d["lane_segments"]["11"]["centerline"][0].update(x=1e300)),
        r"'lane_segments\[11\]\.centerline'.*within",
    ),
    "av1 X 1e300": (lambda p: _av1(p, _cell(5, 3, "1e300")), "'X'.*within"),
    "av1 TIMESTAMP 1e300": (lambda p: _av1(p, _cell(1, 0, "1e300")), "'TIMESTAMP'"),
    "av1 a 300 m jump": (lambda p: _av1(p, _cell(30, 3, "400.0")), "'velocities'.*200"),
    "scenarionet position 1e300": (
        lambda p: _scenarionet(p, lambda r: r["tracks"]["9"]["state"]["position"].__setitem__((3, 0), 1e300)),
        r"'positions'.*for track 9 at valid step 3",
    ),
    "scenarionet sample rate 1e-9 s": (
        lambda p: _scenarionet(p, _set("metadata", "sample_rate", value=1e-9)),
        "'metadata.ts'|'frame_rate'",
    ),
    "scenarionet size 1e300": (
        lambda p: _scenarionet(p, lambda r: r["tracks"]["9"]["state"]["length"].fill(1e300)),
        r"'sizes'.*track 9",
    ),
    "scenarionet polyline 1e300": (
        lambda p: _scenarionet(p, lambda r: r["map_features"]["100"]["polyline"].__setitem__((1, 1), 1e300)),
        r"map_features\[100\]\.polyline'.*within",
    ),
    "npz position 1e300": (lambda p: _npz(p, arrays=_scaled("positions", 1e297)), "'positions'"),
    "npz two-day scene": (lambda p: _npz(p, arrays=_scaled("timestamps", 1e5)), "'timestamps'.*86400"),
    "npz frame rate 1e9": (lambda p: _npz(p, header=lambda h: h.update(frame_rate=1e9)), "'frame_rate'"),
    "npz centerline 1e300": (lambda p: _npz(p, arrays=_scaled("lane0_centerline", 1e297)), "lane 0.centerline"),
}


@pytest.mark.parametrize("case", ABSURD)
def test_physically_impossible_values_are_refused(tmp_path, case):
    write, match = ABSURD[case]
    path = write(tmp_path)
    with pytest.raises(FiMDataError, match=match) as info:
        load_scene(path)
    assert info.value.file in _files_of(path)


def test_seeds_are_valid(tmp_path):
    """The unedited inputs above load: the refusals are the edits' doing."""
    for write in (_av2, _av1, _scenarionet, _npz):
        scene = load_scene(write(tmp_path))
        assert scene.num_agents == 3 and np.isfinite(scene.positions).all()


def test_impossible_values_at_invalid_steps_become_zero(tmp_path):
    def edit(raw):
        state = raw["tracks"]["9"]["state"]
        state["valid"][20:] = False
        state["position"][20:] = 1e300
        state["velocity"][25:] = np.inf

    scene = load_scenarionet(_scenarionet(tmp_path, edit))
    k = scene.agent_index("9")
    assert (scene.positions[k, 20:] == 0).all() and (scene.velocities[k, 25:] == 0).all()
    assert scene.positions[k, 19, 0] == pytest.approx(5.0 + 1.9)  # valid steps as in the file


# ------------------------------------------------------------------------------------------------ memory
def _pickle_file(tmp_path: Path, data: bytes) -> Path:
    path = tmp_path / "bomb.pkl"
    path.write_bytes(data)
    return path


def _patched(obj, old: bytes, new: bytes) -> bytes:
    raw = pickle.dumps(obj, protocol=2)
    assert old in raw
    return raw.replace(old, new, 1)


class _DtypeState:
    """Pickles as ``numpy.dtype(spec)`` with a hand-made ``state``."""

    def __init__(self, spec: str, state: tuple) -> None:
        self.spec, self.state = spec, state

    def __reduce__(self):
        return np.dtype, (self.spec, False, True), self.state


def _shared_nested(depth: int) -> list:
    node = [0.0, 0.0]
    for _ in range(depth):
        node = [node, node]
    return node


def _npz_claiming(tmp_path: Path, shape: tuple[int, ...]) -> Path:
    src = seeds.write_npz(tmp_path / "seed.npz")
    path = tmp_path / "bomb.npz"
    with zipfile.ZipFile(src) as old, zipfile.ZipFile(path, "w") as new:
        for item in old.infolist():
            if item.filename != "positions.npy":
                new.writestr(item, old.read(item))
        with new.open("positions.npy", "w") as handle:
            header = {"descr": "<f8", "fortran_order": False, "shape": shape}
            np.lib.format.write_array_header_1_0(handle, header)
            handle.write(b"\0" * 64)
    return path


BOMBS = {
    "pickle bytearray(2.5e9)": (lambda p: _pickle_file(p, b"c__builtin__\nbytearray\n(I2500000000\ntR."), "bytearray"),
    "pickle bytes(2.5e9)": (lambda p: _pickle_file(p, b"c__builtin__\nbytes\n(I2500000000\ntR."), "bytes"),
    "pickle set(range(1e12))": (
        lambda p: _pickle_file(p, b"c__builtin__\nset\n(c__builtin__\nrange\n(I1000000000000\ntRtR."),
        "range",
    ),
    "pickle memo index 2**28": (lambda p: _pickle_file(p, b"\x80\x02]r\xff\xff\xff\x0f."), None),
    "pickle 1 TB bytes8": (
        lambda p: _pickle_file(p, b"\x80\x05\x8e" + (10**12).to_bytes(8, "little") + b"a."),
        "pickle",
    ),
    "pickle numpy.ndarray(1e11)": (lambda p: _pickle_file(p, b"cnumpy\nndarray\n(I100000000000\ntR."), "ndarray"),
    "pickle object array of 2**29": (
        lambda p: _pickle_file(
            p, _patched(np.array([1, "a"], dtype=object), b"K\x01K\x02\x85", b"K\x01J\x00\x00\x00\x20\x85")
        ),
        "shape",
    ),
    "pickle void dtype claiming objects": (
        lambda p: _pickle_file(p, _patched(np.dtype("V8"), b"K\x08K\x01K\x00t", b"K\x08K\x01K?t")),
        "numpy would not write",
    ),
    "pickle string dtype of 8 GiB items holding objects": (  # numpy takes it, then crashes the process
        lambda p: _pickle_file(p, pickle.dumps(_DtypeState("U5", (3, "|", None, None, None, 2**33, 1, 63)))),
        "numpy would not write",
    ),
    "scenarionet shared nested position": (
        lambda p: _scenarionet(p, _set("tracks", "9", "state", "position", value=_shared_nested(32))),
        r"tracks\[9\]\.state\.position",
    ),
    "scenarionet 1e9 steps": (lambda p: _scenarionet(p, _set("length", value=10**9)), "'tracks'.*time steps"),
    "av2 num_timestamps 2e9": (
        lambda p: _av2(p, lambda t: _column(t, "num_timestamps", lambda v: v.fill(2_000_000_000))),
        "'num_timestamps'.*100,000 time steps",
    ),
    "npz array claiming 1e9 x 2 float64": (lambda p: _npz_claiming(p, (10**9, 2)), "'positions'.*within its"),
}


def _peak_rss_bytes() -> int:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024  # KiB on Linux


@pytest.mark.parametrize("case", BOMBS)
def test_small_files_cannot_ask_for_much_memory(tmp_path, case):
    write, match = BOMBS[case]
    path = write(tmp_path)
    assert path.stat().st_size < 64 * 1024
    peak, start = _peak_rss_bytes(), time.perf_counter()
    reader = safe_load_pickle if path.name == "bomb.pkl" else load_scene
    try:
        reader(path)
    except FiMDataError as error:
        assert error.file == str(path)
        assert match is not None and re.search(match, str(error)), str(error)
    else:
        assert match is None  # only the memo index is harmless data once its memo is a dict
    assert time.perf_counter() - start < 2.0
    assert _peak_rss_bytes() - peak < 256 * 2**20


def test_size_limits_are_checked_before_reading(tmp_path, monkeypatch):
    """The row and map-point limits refuse before the rows or points are converted (limits lowered to test)."""
    monkeypatch.setattr("fim_env.scenes.av2.MAX_ROWS", 100)
    with pytest.raises(FiMDataError, match="'rows'.*at most 100"):
        load_av2(_av2(tmp_path))
    monkeypatch.setattr("fim_env.scenes.scenarionet.MAX_MAP_POINTS", 1_000)
    line = [(1.0, 2.0)] * 400  # one list, referenced by every feature below: a small file
    features = {str(k): {"type": "ROAD_LINE_SOLID_SINGLE_WHITE", "polyline": line} for k in range(10)}
    with pytest.raises(FiMDataError, match="'map_features'.*1,000 map points"):
        load_scenarionet(_scenarionet(tmp_path, _set("map_features", value=features)))


# ------------------------------------------------------------------------------------------------ wrong map
def test_another_logs_map_is_refused_unless_passed_explicitly(tmp_path):
    parquet = _av2(tmp_path)
    own = parquet.parent / f"log_map_archive_{seeds.AV2_ID}.json"
    other = own.rename(own.with_name("log_map_archive_11111111-2222-3333-4444-555555555555____MIA_city_1.json"))
    with pytest.raises(FiMDataError, match="'map_json'.*of this scenario.*only maps of other logs") as info:
        load_av2(parquet)
    assert info.value.file == str(parquet)
    assert len(load_av2(parquet, map_json=other).map.lanes) == 2  # explicit: used as given
    # named for this log but for another city (AV2 city codes): refused too
    other.rename(own.with_name(f"log_map_archive_{seeds.AV2_ID}____MIA_city_1.json"))
    with pytest.raises(FiMDataError, match="'map_json'.*city austin"):
        load_av2(parquet)
    own.with_name(f"log_map_archive_{seeds.AV2_ID}____MIA_city_1.json").rename(
        own.with_name(f"log_map_archive_{seeds.AV2_ID}____ATX_city_1.json")
    )
    assert load_av2(parquet).metadata["map_file"].endswith("____ATX_city_1.json")


# ------------------------------------------------------------------------------------------------ structure
def _truncated_npz(tmp_path: Path) -> Path:
    path = seeds.write_npz(tmp_path / "scene.npz")
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    return path


def _deep_json_map(tmp_path: Path) -> Path:
    parquet = _av2(tmp_path)
    (parquet.parent / f"log_map_archive_{seeds.AV2_ID}.json").write_text("[" * 100_000 + "]" * 100_000)
    return parquet


def _invalid_utf8(table: pa.Table) -> pa.Table:
    ids = [s.encode() for s in table.column("track_id").to_pylist()]
    ids[4] = b"\xff\xfe"
    bad = pa.array(ids, pa.binary()).view(pa.string())
    return table.set_column(table.column_names.index("track_id"), "track_id", bad)


MALFORMED = {
    "npz truncated": (_truncated_npz, "'header'.*BadZipFile"),
    "npz header without lanes": (lambda p: _npz(p, header=lambda h: h.pop("lanes")), "'header.lanes'.*missing"),
    "npz header not an object": (
        lambda p: _npz(p, arrays=lambda a: a.update(header=np.asarray(json.dumps([FORMAT])))),
        "'header'.*a JSON object",
    ),
    "npz string positions": (
        lambda p: _npz(p, arrays=lambda a: a.update(positions=a["positions"].astype(str))),
        "'positions'.*numeric",
    ),
    "npz string frame_rate": (lambda p: _npz(p, header=lambda h: h.update(frame_rate="10")), "'header.frame_rate'"),
    "npz lane ids not strings": (
        lambda p: _npz(p, header=lambda h: h["lanes"][0].update(successors=7)),
        r"'header\.lanes\[0\]\.successors'",
    ),
    "npz deeply nested header": (
        lambda p: _npz(p, arrays=lambda a: a.update(header=np.asarray("[" * 100_000 + "]" * 100_000))),
        "'header'.*RecursionError",
    ),
    "av2 map nested 100,000 deep": (_deep_json_map, "'json'.*nested"),
    "av2 map x: true": (
        lambda p: _av2(p, edit_map=lambda d: d["lane_segments"]["11"]["centerline"][0].update(x=True)),
        r"centerline'.*True is not a number",
    ),
    "av2 map x: '7.5'": (
        lambda p: _av2(p, edit_map=lambda d: d["lane_segments"]["12"]["left_lane_boundary"][1].update(y="7.5")),
        r"left_lane_boundary'.*'7\.5' is not a number",
    ),
    "av2 invalid utf-8": (lambda p: _av2(p, _invalid_utf8), "'track_id'.*UTF-8"),
    "scenarionet sample_rate 'fast'": (
        lambda p: _scenarionet(p, _set("metadata", "sample_rate", value="fast")),
        "'metadata.sample_rate'.*'fast'",
    ),
    "scenarionet sample_rate [0.1]": (
        lambda p: _scenarionet(p, _set("metadata", "sample_rate", value=[0.1])),
        "'metadata.sample_rate'.*list",
    ),
    "scenarionet string ts": (lambda p: _scenarionet(p, _set("metadata", "ts", value="0.1")), "'metadata.ts'"),
    "scenarionet integer tracks_to_predict": (
        lambda p: _scenarionet(p, _set("metadata", "tracks_to_predict", value=3)),
        "'metadata.tracks_to_predict'",
    ),
    "scenarionet integer polygon": (
        lambda p: _scenarionet(p, _set("map_features", "101", "polygon", value=5)),
        r"'map_features\[101\]\.polygon'",
    ),
    "scenarionet string positions": (
        lambda p: _scenarionet(p, _set("tracks", "9", "state", "position", value=[["1", "2", "0"]] * 30)),
        r"'tracks\[9\]\.state\.position'.*'1'",
    ),
    "scenarionet tuple as a track id": (
        lambda p: _scenarionet(p, lambda r: r["tracks"].__setitem__(_deep_tuple(100), r["tracks"]["9"])),
        r"'tracks \(a key\)'.*a string or an integer",
    ),
    "scenarionet deeply nested pickle": (
        lambda p: _pickle_file(p, b"\x80\x02" + b"(" * 100_000 + b"l" * 100_000 + b"."),
        "'<root>'.*scenario dict",
    ),
}


def _deep_tuple(depth: int) -> tuple:
    node: tuple = ()
    for _ in range(depth):
        node = (node,)
    return node


@pytest.mark.parametrize("case", MALFORMED)
def test_malformed_input_is_a_clean_error(tmp_path, case):
    write, match = MALFORMED[case]
    path = write(tmp_path)
    reader = load_scenarionet if path.suffix == ".pkl" else load_scene
    with pytest.raises(FiMDataError, match=match) as info:
        reader(path)
    assert info.value.file in _files_of(path)


def test_map_reader_alone_refuses_the_same(tmp_path):
    doc = seeds.av2_map()
    doc["lane_segments"]["11"]["left_lane_boundary"][0]["x"] = True
    path = tmp_path / "log_map_archive_x.json"
    path.write_text(json.dumps(doc))
    with pytest.raises(FiMDataError, match="True is not a number"):
        load_av2_map(path)
    path.write_text('{"lane_segments": {"1": ' + "1" * 5000 + "}}")  # an int beyond Python's 4300 digits
    with pytest.raises(FiMDataError, match="'json'"):
        load_av2_map(path)


def test_npz_round_trip_still_exact(tmp_path):
    scene = seeds.npz_scene()
    back = load_scene_npz(seeds.write_npz(tmp_path / "s.npz"))
    assert np.array_equal(back.positions, scene.positions) and back.metadata == scene.metadata
    assert [lane.lane_id for lane in back.map.lanes] == [lane.lane_id for lane in scene.map.lanes]
    assert np.array_equal(back.map.lanes[0].left_boundary, scene.map.lanes[0].left_boundary)
    assert back.city == "testville" and back.map.crosswalks[0].shape == (4, 2)


def test_av1_and_av2_reject_instead_of_allocating_huge_track_tables(tmp_path):
    lines = seeds.av1_csv_text(steps=2).splitlines()
    wide = [lines[0]] + [f"{315969629.0 + 0.1 * k!r},t{k},OTHERS,1.0,1.0,PIT" for k in range(2100)]
    wide.append(lines[2])  # the AGENT
    path = tmp_path / "wide.csv"
    path.write_text("\n".join(wide) + "\n")  # 2,101 tracks x 2,100 steps > MAX_AGENT_STEPS
    with pytest.raises(FiMDataError, match="'TRACK_ID'.*track steps"):
        load_av1(path)
    table = seeds.av2_table()
    many = _column(table, "num_timestamps", lambda v: v.fill(99_000))
    many = _column(many, "track_id", lambda v: v.__setitem__(slice(None), [f"t{k}" for k in range(len(v))]))
    pq.write_table(many, tmp_path / "many.parquet")
    with pytest.raises(FiMDataError, match="'num_timestamps'.*track steps"):
        load_av2(tmp_path / "many.parquet")
