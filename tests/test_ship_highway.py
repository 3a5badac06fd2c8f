"""benchmarks/ship_highway.py: the broad recipe's selection rule (order, gate) and its pipeline on tiny files."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
import yaml
from test_model_support import tiny_config

from benchmarks import ship_highway as ship
from fim_predictor.checkpoint import Checkpoint, load_checkpoint, save_checkpoint
from fim_predictor.model.fim import FiMModel

pytestmark = pytest.mark.usefixtures("single_torch_thread")


def cand(name: str, samples: int, best: float | None, seed: int = 0, finished: bool = True) -> ship.Candidate:
    return ship.Candidate(Path(name), samples, best, seed, finished)


def names(order: list[ship.Candidate]) -> list[str]:
    return [str(c.run) for c in order]


def test_order_tries_budgets_from_the_most_samples_and_seeds_by_validation():
    runs = [
        cand("1x_s0", 85_000, 1.5013),
        cand("1x_s1", 85_000, 1.5019, seed=1),
        cand("3x", 256_000, 1.289),
        cand("456k", 456_000, 1.157),
        cand("850k", 850_000, None, finished=False),  # still training: not tried
    ]
    assert names(ship.ship_order(runs)) == ["456k", "3x", "1x_s0", "1x_s1"]


def test_order_leaves_out_a_budget_that_validates_no_better_than_a_smaller_one():
    runs = [cand("1x", 85_000, 1.50), cand("3x", 256_000, 1.29), cand("10x", 850_000, 1.29), cand("5x", 456_000, 1.4)]
    assert names(ship.ship_order(runs)) == ["3x", "1x"]  # 10x ties 3x, 5x is worse than 3x: neither replaces it


def test_order_compares_with_every_seed_of_a_smaller_budget_and_breaks_ties_by_seed():
    runs = [cand("1x_a", 85_000, 1.50, seed=3), cand("1x_b", 85_000, 1.20, seed=4), cand("3x", 256_000, 1.30)]
    assert names(ship.ship_order(runs)) == ["1x_b", "1x_a"]  # 3x is not below every smaller run (1.20)
    tied = [cand("s2", 85_000, 1.5, seed=2), cand("s1", 85_000, 1.5, seed=1)]
    assert names(ship.ship_order(tied)) == ["s1", "s2"]
    assert ship.ship_order([cand("a", 1, None, finished=False)]) == []


def traffic(*rows: tuple[int, int]) -> dict:
    return {
        "traffic": {
            f"env{k}": {ship.DRIVEN: {"vehicles": n, "offroad_rate": off / n}, "idm (others, fim run)": {}}
            for k, (off, n) in enumerate(rows)
        }
    }


def test_offroad_counts_vehicles_over_every_scenario():
    assert ship.offroad_vehicles(traffic((1, 30), (0, 30), (2, 28))) == (3, 88)
    assert ship.offroad_vehicles(traffic((1, 3))) == (1, 3)  # 1/3 as a rate still counts one vehicle
    with pytest.raises(ValueError, match="no part 2"):
        ship.offroad_vehicles({"online": {}})


def test_gate_passes_ties_and_fails_on_more_offroad_vehicles():
    current = {"a": traffic((2, 90)), "b": traffic((2, 90))}
    assert ship.gate({"a": traffic((1, 90)), "b": traffic((3, 90))}, current)["passes"]  # 4 against 4: a tie
    worse = ship.gate({"a": traffic((2, 90)), "b": traffic((3, 90))}, current)
    assert not worse["passes"] and (worse["candidate_offroad"], worse["current_offroad"]) == (5, 4)
    assert worse["runs"]["b"] == {"candidate": (3, 90), "current": (2, 90)}


def write_run(folder: Path, *, val: Path, best: float, seed: int, steps: int, weights_seed: int) -> Path:
    """A finished training run folder as the trainer leaves it: config, logs, summary and best.pt."""
    folder.mkdir(parents=True)
    config = {
        "train": {"seed": seed, "batch_size": 4, "time_budget": f"{steps * 4} samples"},
        "data": {"val": str(val)},
    }
    (folder / "config.yaml").write_text(yaml.safe_dump(config))
    (folder / "val_log.csv").write_text(f"step,epoch,brier-minFDE_6\n{steps},0,{best}\n")
    (folder / "summary.json").write_text(json.dumps({"step": steps, "best": best, "planned_steps": steps}))
    torch.manual_seed(weights_seed)
    model = FiMModel(tiny_config())
    save_checkpoint(folder / "best.pt", Checkpoint(config=model.config, model_state=model.state_dict(), step=steps))
    return folder


def test_read_candidate_reads_samples_best_and_seed(tmp_path):
    run = write_run(tmp_path / "r", val=tmp_path / "val", best=1.25, seed=3, steps=10, weights_seed=0)
    assert ship.read_candidate(run) == ship.Candidate(run, 40, 1.25, 3, True)
    (run / "summary.json").unlink()
    assert ship.read_candidate(run) == ship.Candidate(run, 40, None, 3, False)  # time_budget gives the plan
    with pytest.raises(ValueError, match="config.yaml"):
        ship.read_candidate(tmp_path / "nothing")


@pytest.fixture(scope="module")
def val_split(tmp_path_factory) -> Path:
    pytest.importorskip("highway_env")
    from fim_predictor.data.builder import build_dataset
    from fim_predictor.data.sources import SourceOptions

    out = tmp_path_factory.mktemp("ship_val") / "val"
    options = SourceOptions(source="highway", env_ids=("merge-v0",), episodes=1, episode_seconds=8.0, seed=3)
    build_dataset(options, tiny_config().sample_config(), out, progress=False)
    return out


def test_pipeline_calibrates_gates_and_ships_only_a_file_that_passes(val_split, tmp_path):
    current = tmp_path / "assets" / "fim_highway.pt"
    current.parent.mkdir()
    old = write_run(tmp_path / "old", val=val_split, best=1.4, seed=0, steps=10, weights_seed=0)
    new = write_run(tmp_path / "new", val=val_split, best=1.3, seed=0, steps=20, weights_seed=1)
    from fim_predictor.export import export_weights

    export_weights(old / "best.pt", current)
    before = current.read_bytes()
    out = tmp_path / "ship"
    argv = [str(old), str(new), "--current", str(current), "--out", str(out), "--quick"]
    assert ship.main([*argv, "--ship"]) == 0
    record = json.loads((out / "ship.json").read_text())
    assert record["order"] == [str(new), str(old)]
    first = record["tried"][0]
    assert first["run"] == str(new) and 0 < first["calibration"]["temperature"]
    verdict = first["gate"]
    assert verdict["passes"] == (verdict["candidate_offroad"] <= verdict["current_offroad"])
    exported = out / "new" / "fim_highway.pt"
    assert load_checkpoint(exported).config.decoder.score_temperature == first["calibration"]["temperature"]
    if verdict["passes"]:
        assert record["winner"] == str(exported) and current.read_bytes() == exported.read_bytes()
    else:  # the next candidate is the current file's own run: nothing changes
        assert record["tried"][1]["verdict"] == "the current file: it stays" and record["winner"] is None
        assert current.read_bytes() == before
    # a second call (the old file as the current one again) reuses the calibration and the closed-loop runs
    again = tmp_path / "again" / "fim_highway.pt"
    again.parent.mkdir()
    again.write_bytes(before)
    stamp = {p: p.stat().st_mtime_ns for p in out.rglob("*") if p.is_file() and p.name != "ship.json"}
    assert ship.main([str(old), str(new), "--current", str(again), "--out", str(out), "--quick"]) == 0
    assert {p: p.stat().st_mtime_ns for p in out.rglob("*") if p.is_file() and p.name != "ship.json"} == stamp
    assert json.loads((out / "ship.json").read_text())["tried"][0]["gate"] == verdict
    assert again.read_bytes() == before  # without --ship nothing is replaced


def test_a_candidate_with_the_current_files_weights_ends_the_search(val_split, tmp_path):
    from fim_predictor.export import export_weights

    old = write_run(tmp_path / "old", val=val_split, best=1.2, seed=0, steps=10, weights_seed=0)
    current = export_weights(old / "best.pt", tmp_path / "current.pt")  # uncalibrated: the weights are the same
    before = current.read_bytes()
    out = tmp_path / "ship"
    assert ship.main([str(old), "--current", str(current), "--out", str(out), "--quick", "--ship"]) == 0
    record = json.loads((out / "ship.json").read_text())
    assert record["tried"][0]["verdict"] == "the current file: it stays" and record["winner"] is None
    assert current.read_bytes() == before and not (out / "gate").exists()  # no closed-loop run was needed


def test_an_unreadable_candidate_is_skipped_and_named_and_a_missing_current_file_is_refused(val_split, tmp_path):
    from fim_predictor.export import export_weights

    old = write_run(tmp_path / "old", val=val_split, best=1.2, seed=0, steps=10, weights_seed=0)
    broken = write_run(tmp_path / "broken", val=val_split, best=1.1, seed=0, steps=20, weights_seed=1)
    (broken / "best.pt").write_bytes(b"not a checkpoint")
    current = export_weights(old / "best.pt", tmp_path / "current.pt")
    out = tmp_path / "ship"
    assert ship.main([str(old), str(broken), "--current", str(current), "--out", str(out), "--quick"]) == 0
    record = json.loads((out / "ship.json").read_text())
    assert record["order"] == [str(broken), str(old)]
    assert record["tried"][0]["verdict"].startswith("skipped: ") and "broken" in record["tried"][0]["verdict"]
    assert record["tried"][1]["verdict"] == "the current file: it stays"
    with pytest.raises(SystemExit) as stop:
        ship.main([str(old), "--current", str(tmp_path / "missing.pt"), "--out", str(out)])
    assert stop.value.code == 2
