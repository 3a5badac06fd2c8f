"""The dataset builder's Waymo, INTERACTION and CommonRoad sources: which files are units, and real builds."""

from __future__ import annotations

import json

import pytest

from fim_predictor.data.cli import main as data_cli
from fim_predictor.data.sources import SourceOptions, plan_units

_HEADER = "track_id,frame_id,timestamp_ms,agent_type,x,y,vx,vy,psi_rad,length,width\n"


def test_units_of_each_source(tmp_path):
    (tmp_path / "w").mkdir()
    for name in ("training.tfrecord-00000-of-00002", "training.tfrecord-00001-of-00002", "one.tfrecord", "a.txt"):
        (tmp_path / "w" / name).write_bytes(b"")
    rec = tmp_path / "i" / "recorded_trackfiles" / "LOC"
    rec.mkdir(parents=True)
    for name in ("vehicle_tracks_000.csv", "pedestrian_tracks_000.csv", "pedestrian_tracks_001.csv"):
        (rec / name).write_text(_HEADER)
    (rec / "av1.csv").write_text("TIMESTAMP,TRACK_ID,OBJECT_TYPE,X,Y,CITY_NAME\n")
    (tmp_path / "c").mkdir()
    (tmp_path / "c" / "s.xml").write_text("<commonRoad/>")

    def names(source: str, folder: str) -> list[str]:
        units = plan_units(SourceOptions(source=source, inputs=(str(tmp_path / folder),)))
        return [u["path"].rsplit("/", 1)[1] for u in units]

    assert names("waymo", "w") == [
        "one.tfrecord",
        "training.tfrecord-00000-of-00002",
        "training.tfrecord-00001-of-00002",
    ]
    # a pedestrian file with a vehicle file of the same recording is read with it; an AV1 CSV is no unit
    assert names("interaction", "i") == ["pedestrian_tracks_001.csv", "vehicle_tracks_000.csv"]
    assert names("commonroad", "c") == ["s.xml"]


@pytest.mark.parametrize(
    ("source", "folder", "units", "min_samples"),
    [
        ("waymo", "waymo_open_motion", 1, 3),
        ("interaction", "interaction", 1, 150),
        ("commonroad", "commonroad_ngsim", 2, 20),
    ],
)
def test_build_from_shared_data_and_resume(shared_data, tmp_path, capsys, source, folder, units, min_samples):
    src = shared_data / folder
    if not src.is_dir():
        pytest.skip(f"{src} not found")
    out = tmp_path / "out"
    args = ["build", "--source", source, "--input", str(src), "--out", str(out), "--targets", "all", "--no-progress"]
    assert data_cli(args) == 0
    first = json.loads(capsys.readouterr().out)
    assert first["units"] == units and first["samples"] >= min_samples and first["skipped"] == {}
    assert data_cli(args) == 0
    again = json.loads(capsys.readouterr().out)
    assert again["resumed"] == first["shards"] and again["built_now"] == 0 and again["samples"] == first["samples"]
