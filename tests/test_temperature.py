"""Temperature of the mode probabilities (decoder.score_temperature, fim calibrate)."""

from __future__ import annotations

import json
import math

import pytest
import torch
from test_model_support import one_torch_thread, tiny_batch, tiny_config, tiny_decoder  # noqa: F401 (autouse)

from fim_predictor.checkpoint import Checkpoint, load_checkpoint, load_model, save_checkpoint
from fim_predictor.cli import main as fim_main
from fim_predictor.data.builder import build_dataset
from fim_predictor.data.sources import SourceOptions
from fim_predictor.model.fim import FiMModel
from fim_predictor.temperature import TEMPERATURES, calibrate_checkpoint, collect_scores, fit_temperature


def _grid_neighbours(value: float) -> tuple[float, float]:
    """The two grid temperatures around ``value``."""
    below = max(t for t in TEMPERATURES if t <= value)
    above = min(t for t in TEMPERATURES if t >= value)
    return below, above


def test_grid_holds_one_and_is_sorted() -> None:
    assert 1.0 in TEMPERATURES and list(TEMPERATURES) == sorted(TEMPERATURES) and TEMPERATURES[0] > 0


def test_nll_fit_matches_the_closed_form() -> None:
    # two modes, logits (1, 0) everywhere, mode 0 wins 3 of 4: the NLL optimum has sigmoid(1 / T) = 0.75
    logits = torch.tensor([[1.0, 0.0]]).repeat(400, 1)
    errors = torch.tensor([[0.0, 1.0]] * 300 + [[1.0, 0.0]] * 100)
    fit = fit_temperature(logits=logits, errors=errors, objective="nll")
    best = 1.0 / math.log(3.0)  # 0.910
    assert fit.temperature in _grid_neighbours(best)
    assert fit.after <= fit.before and fit.samples == 400 and fit.objective == "nll"


def test_brier_fit_sharpens_when_the_top_mode_always_wins_and_keeps_one_without_signal() -> None:
    logits = torch.randn(64, 6, generator=torch.Generator().manual_seed(0))
    errors = -logits  # the most probable mode is always the best: the sharpest temperature is best
    fit = fit_temperature(logits=logits, errors=errors)
    assert fit.temperature == TEMPERATURES[0] and fit.after < fit.before
    flat = fit_temperature(logits=torch.zeros(10, 6), errors=torch.rand(10, 6))
    assert flat.temperature == 1.0 and flat.after == pytest.approx(flat.before)  # every T ties: 1 is kept
    # the brier objective is the brier part of brier-minFDE: (1 - p_winner)^2 at T = 1
    p = torch.softmax(logits, dim=-1).gather(1, errors.argmin(1, keepdim=True))
    assert fit.before == pytest.approx(float(((1 - p) ** 2).mean()), rel=1e-9)


def test_brier_fit_is_sharper_than_the_nll_fit() -> None:
    # calibrated logits (winner drawn from softmax(logits)): NLL keeps T near 1, the brier term wants sharper
    g = torch.Generator().manual_seed(1)
    logits = 2.0 * torch.randn(4000, 6, generator=g)
    winner = torch.multinomial(torch.softmax(logits, dim=-1), 1, generator=g)[:, 0]
    errors = torch.ones(4000, 6).scatter(1, winner[:, None], 0.0)
    nll = fit_temperature(logits=logits, errors=errors, objective="nll")
    brier = fit_temperature(logits=logits, errors=errors, objective="brier")
    assert 0.9 <= nll.temperature <= 1.1 and brier.temperature < nll.temperature


def test_fit_rejects_bad_input() -> None:
    with pytest.raises(ValueError, match="objective"):
        fit_temperature(logits=torch.zeros(2, 3), errors=torch.zeros(2, 3), objective="ece")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"\[N, K\]"):
        fit_temperature(logits=torch.zeros(2, 3), errors=torch.zeros(2, 4))
    with pytest.raises(ValueError, match=r"\[N, K\]"):
        fit_temperature(logits=torch.zeros(0, 3), errors=torch.zeros(0, 3))
    with pytest.raises(ValueError, match="finite"):
        fit_temperature(logits=torch.tensor([[float("nan"), 0.0]]), errors=torch.zeros(1, 2))
    with pytest.raises(ValueError, match="score_temperature"):
        tiny_decoder(score_temperature=0.0)


def test_temperature_divides_the_logits_and_changes_nothing_else() -> None:
    torch.manual_seed(0)
    config = tiny_config()
    model = FiMModel(config).eval()
    batch = tiny_batch(config, scenes=2, targets=1)
    with torch.no_grad():
        plain = model(batch)
        model.config = tiny_config(decoder=tiny_decoder(score_temperature=0.5))
        sharp = model(batch)
    torch.testing.assert_close(sharp.trajectories, plain.trajectories)
    torch.testing.assert_close(sharp.logits, plain.logits)
    torch.testing.assert_close(sharp.probabilities, torch.softmax(plain.logits / 0.5, dim=-1))


@pytest.fixture(scope="module")
def built(tmp_path_factory, shared_data):
    """A tiny random checkpoint and a built nuScenes split it fits."""
    root = tmp_path_factory.mktemp("temperature")
    config = tiny_config(data_preset="nuscenes", history_steps=5, future_steps=12)
    options = SourceOptions(source="scenarionet", inputs=(str(shared_data / "nuscenes_scenarionet" / "nuscenes_1"),))
    build_dataset(options, config.sample_config(), root / "data" / "val", limit=1, progress=False)
    torch.manual_seed(0)
    state = FiMModel(config).state_dict()
    path = save_checkpoint(root / "tiny.pt", Checkpoint(config=config, model_state=state, step=7, metrics={"a": 1.0}))
    return root, path


def test_calibrate_checkpoint_writes_the_fit_and_keeps_the_rest(built, tmp_path) -> None:
    from fim_predictor.evaluate import open_split

    root, path = built
    val = open_split(root / "data", "val")
    out = tmp_path / "calibrated.pt"
    fit = calibrate_checkpoint(path, val, out=out)
    logits, errors, skipped = collect_scores(load_model(path), val)
    assert fit == fit_temperature(logits=logits, errors=errors) and skipped == {}
    assert fit.samples == len(val)
    new, old = load_checkpoint(out), load_checkpoint(path)
    assert new.config.decoder.score_temperature == fit.temperature and old.config.decoder.score_temperature == 1.0
    assert new.step == 7 and new.metrics == {"a": 1.0}
    assert all(torch.equal(new.model_state[k], v) for k, v in old.model_state.items())
    # fitting reads the logits only, so the calibrated file fits to the same temperature
    assert calibrate_checkpoint(out, val).temperature == fit.temperature


def test_fim_calibrate_command_in_place_and_bad_paths(built, tmp_path, capsys) -> None:
    root, path = built
    target = tmp_path / "inplace.pt"
    target.write_bytes(path.read_bytes())
    report = tmp_path / "fit.json"
    code = fim_main(["calibrate", "--checkpoint", str(target), "--data", str(root / "data"), "--split", "val",
                     "--objective", "nll", "--json", str(report)])  # fmt: skip
    assert code == 0, capsys.readouterr().err
    printed = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert printed["objective"] == "nll" and printed["checkpoint"] == str(target)
    assert json.loads(report.read_text())["temperature"] == printed["temperature"]
    assert load_checkpoint(target).config.decoder.score_temperature == printed["temperature"]
    data = ["--data", str(root / "data"), "--split", "val"]
    assert fim_main(["calibrate", "--checkpoint", str(tmp_path / "missing.pt"), *data]) == 1
    assert "missing.pt" in capsys.readouterr().err
    assert fim_main(["calibrate", "--checkpoint", str(target), "--data", str(root / "data")]) == 1
    assert "holds no built dataset" in capsys.readouterr().err  # the folder above the split


def test_fim_calibrate_threads(built, tmp_path, capsys) -> None:
    root, path = built
    data = ["--checkpoint", str(path), "--data", str(root / "data"), "--split", "val"]
    before = torch.get_num_threads()
    try:
        assert fim_main(["calibrate", *data, "--out", str(tmp_path / "a.pt")]) == 0
        default = json.loads(capsys.readouterr().out.strip().splitlines()[-1])["temperature"]
        assert fim_main(["calibrate", *data, "--out", str(tmp_path / "b.pt"), "--threads", "1"]) == 0
        assert torch.get_num_threads() == 1
        assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["temperature"] == default
        assert fim_main(["calibrate", *data, "--threads", "0"]) == 1
        assert "--threads must be >= 1, got 0" in capsys.readouterr().err
    finally:
        torch.set_num_threads(before)


def test_fim_calibrate_takes_shipped_names_but_never_rewrites_a_shipped_file(built, capsys) -> None:
    from fim_predictor.checkpoint import SHIPPED

    root, _ = built
    before = SHIPPED["highway"].read_bytes()
    data = ["--data", str(root / "data"), "--split", "val"]
    for name in ("highway", "default", str(SHIPPED["highway"])):
        assert fim_main(["calibrate", "--checkpoint", name, *data]) == 1
        err = capsys.readouterr().err
        assert "is a shipped file" in err and "pass --out" in err
    assert SHIPPED["highway"].read_bytes() == before
