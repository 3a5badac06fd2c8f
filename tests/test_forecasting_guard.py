"""Guard of the main job's outcome: a small FiM trained on generated scenes forecasts, with modes that differ.

Trains the quickstart pipeline (``configs/highway.yaml``, ``fim quickstart``) for 4 of its 15 epochs, then
checks on its held-out validation scenes that FiM beats constant velocity on brier-minFDE_6 and minFDE_6, that
the modes did not collapse (endpoint spread and the share of modes farther than 2 m from the winner,
:mod:`fim_predictor.metrics.diversity`) and that the probabilities pick the winner (brier_6 below the issue's
0.55, after the quickstart's temperature fit; uniform probabilities over 6 modes give (5/6)^2 = 0.694).
Measured figures are in ``benchmarks/RESULTS.md`` ("CI guard"). Accuracy assertions only, no timing; about
5 minutes on 2 cores (much of it generating the 600 training scenes); its timeout allows a loaded machine.
Training is deterministic for a seed.
"""

from __future__ import annotations

import json

import pytest

from fim_predictor.checkpoint import load_checkpoint
from fim_predictor.quickstart import main as quickstart

SMALL = [
    "train.epochs=4",
    "log.progress=false",
    "log.tensorboard=false",
]


@pytest.fixture(autouse=True)
def _mpl(tmp_path, monkeypatch):
    monkeypatch.setenv("MPLCONFIGDIR", str(tmp_path / "mpl"))


@pytest.mark.timeout(2400)
def test_small_fim_beats_constant_velocity_with_diverse_modes(tmp_path) -> None:
    out = tmp_path / "guard"
    assert quickstart(["--out", str(out), "--pictures", "0", "--set", *SMALL]) == 0
    report = json.loads((out / "eval.json").read_text())
    rows = report["rows"]
    fit = report["temperature"]  # fitted on the same held-out scenes and written into best.pt
    assert fit["samples"] == report["samples"] and fit["after"] <= fit["before"]
    assert load_checkpoint(out / "best.pt").config.decoder.score_temperature == fit["temperature"]
    fim, cv = rows["FiM"]["argoverse"], rows["constant velocity"]["argoverse"]
    assert fim["brier-minFDE_6"] < 0.95 * cv["brier-minFDE_6"], (fim, cv)
    assert fim["minFDE_6"] < 0.9 * cv["minFDE_6"], (fim, cv)
    assert fim["brier_6"] < 0.55, fim  # uniform probabilities over 6 modes: (5/6)^2 = 0.694
    summary = json.loads((out / "summary.json").read_text())
    last = summary["metrics"]  # the trainer's last validation, on the same held-out scenes
    assert last["spread_6"] > 1.0, last  # metres between two modes' endpoints; collapsed modes: ~0
    assert last["far-share_6"] > 0.1, last
