import importlib.util
import json

import numpy as np
import pyarrow.parquet as pq
import pytest

from fim_env.geometry import to_local
from fim_predictor.inference import Predictions
from fim_predictor.submissions import (
    AV2_COLUMNS,
    read_av1_submission,
    read_av2_submission,
    read_nuscenes_submission,
    write_av1_submission,
    write_av2_submission,
    write_nuscenes_submission,
)

HAS_H5PY = importlib.util.find_spec("h5py") is not None


def make_predictions(n=3, k=6, steps=60, seed=0):
    rng = np.random.default_rng(seed)
    return Predictions(
        scenario_id=[f"scen{i // 2}" for i in range(n)],
        track_id=[f"track{i}" for i in range(n)],
        source=["av2"] * n,
        origin=rng.uniform(-500, 500, (n, 2)),
        theta=rng.uniform(-np.pi, np.pi, n),
        trajectories=np.cumsum(rng.normal(1.0, 0.3, (n, k, steps, 2)), axis=2).astype(np.float32),
        probabilities=rng.uniform(0.1, 2.0, (n, k)).astype(np.float32),  # not normalised on purpose
    )


def test_av2_parquet_schema_rows_probabilities_and_global_frame(tmp_path):
    pred = make_predictions()
    path = write_av2_submission(
        tmp_path / "sub.parquet", pred.scenario_id, pred.track_id, pred.world_trajectories(), pred.probabilities
    )
    table = pq.read_table(path)
    assert tuple(table.column_names) == AV2_COLUMNS
    assert table.num_rows == 3 * 6
    assert str(table.schema.field("predicted_trajectory_x").type) == "list<element: double>"
    back = read_av2_submission(path)
    assert set(back) == {(s, t) for s, t in zip(pred.scenario_id, pred.track_id, strict=True)}
    for i, key in enumerate(zip(pred.scenario_id, pred.track_id, strict=True)):
        traj, prob = back[key]
        assert traj.shape == (6, 60, 2) and np.isclose(prob.sum(), 1.0)
        assert np.allclose(prob, pred.probabilities[i] / pred.probabilities[i].sum(), atol=1e-6)
        local = to_local(traj, pred.origin[i], pred.theta[i])  # the inverse transform gives the model's output
        assert np.allclose(local, pred.trajectories[i], atol=1e-4)
        assert not np.allclose(traj, pred.trajectories[i], atol=1.0)  # it really is another frame
    assert not list(tmp_path.glob(".*.tmp"))


def test_av2_rejects_bad_input_and_keeps_the_previous_file(tmp_path):
    pred = make_predictions()
    path = tmp_path / "sub.parquet"
    write_av2_submission(path, pred.scenario_id, pred.track_id, pred.world_trajectories(), pred.probabilities)
    before = path.read_bytes()
    short = make_predictions(steps=30)
    with pytest.raises(ValueError, match="60 future steps"):
        write_av2_submission(path, short.scenario_id, short.track_id, short.trajectories, short.probabilities)
    with pytest.raises(ValueError, match="duplicate"):
        write_av2_submission(path, ["a", "a", "b"], ["1", "1", "2"], pred.trajectories, pred.probabilities)
    bad = pred.probabilities.copy()
    bad[0, 0] = -1
    with pytest.raises(ValueError, match=">= 0"):
        write_av2_submission(path, pred.scenario_id, pred.track_id, pred.trajectories, bad)
    assert path.read_bytes() == before


@pytest.mark.skipif(not HAS_H5PY, reason="h5py not installed")
def test_av1_h5_round_trip(tmp_path):
    import h5py

    pred = make_predictions(n=2, k=6, steps=30)
    world = pred.world_trajectories()
    path = write_av1_submission(tmp_path / "av1.h5", ["1234", 99], world, pred.probabilities)
    with h5py.File(path, "r") as handle:
        data = handle["argoverse_forecasting"]
        assert data.shape == (2 * 6 * 30, 4) and data.compression == "gzip"
    back = read_av1_submission(path)
    assert set(back) == {1234, 99}
    traj, prob = back[1234]
    assert np.allclose(traj, world[0], atol=1e-3) and np.isclose(prob.sum(), 1.0)
    with pytest.raises(ValueError, match="integers"):
        write_av1_submission(tmp_path / "x.h5", ["abc", "2"], world, pred.probabilities)


def test_av1_without_h5py_is_a_clear_error(tmp_path, monkeypatch):
    import fim_predictor.submissions.av1 as av1

    monkeypatch.setattr(av1.importlib.util, "find_spec", lambda name: None)
    pred = make_predictions(n=1, steps=30)
    with pytest.raises(RuntimeError, match="h5py"):
        av1.write_av1_submission(tmp_path / "a.h5", ["1"], pred.trajectories, pred.probabilities)


def test_nuscenes_json_schema(tmp_path):
    pred = make_predictions(n=2, k=30, steps=12)
    path = write_nuscenes_submission(
        tmp_path / "nus.json", ["inst0", "inst1"], ["s0", "s1"], pred.trajectories, pred.probabilities
    )
    records = json.loads(path.read_text())
    assert isinstance(records, list) and len(records) == 2
    assert set(records[0]) == {"instance", "sample", "prediction", "probabilities"}
    assert np.asarray(records[0]["prediction"]).shape == (25, 12, 2)  # cut to the 25 most probable
    assert np.isclose(sum(records[0]["probabilities"]), 1.0)
    top = np.argsort(-pred.probabilities[0], kind="stable")[:25]
    assert np.allclose(records[0]["prediction"], pred.trajectories[0, top], atol=1e-5)
    assert read_nuscenes_submission(path) == records
    with pytest.raises(ValueError, match="12 future steps"):
        write_nuscenes_submission(
            tmp_path / "x.json", ["i"], ["s"], pred.trajectories[:1, :, :6], pred.probabilities[:1]
        )
