"""The pieces of ``benchmarks/model_speed.py`` on a tiny config: well-formed figures (no timing assertions).

Also checks the exact optimisation the benchmark led to: the QIRL head's IRL NLL computed from the solve the
rollouts use (:func:`fim_predictor.model.qirl_head.solved_irl_nll`) equals ``fim_irl.maxent_irl_loss`` in value
and gradient, on the fast (linear) and the robust (log) solver path.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import json
import math
import sys
from pathlib import Path

import pytest
import torch
from scene_factory import straight_scene
from test_model_support import one_torch_thread, tiny_batch, tiny_config, tiny_decoder  # noqa: F401 (autouse)

from fim_irl import maxent_irl_loss, soft_value_iteration
from fim_predictor.data.presets import preset
from fim_predictor.model.fim import FiMModel
from fim_predictor.model.qirl_head import solved_irl_nll

ROOT = Path(__file__).resolve().parents[1]


def _load_bench():
    spec = importlib.util.spec_from_file_location("model_speed", ROOT / "benchmarks" / "model_speed.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules["model_speed"] = module
    spec.loader.exec_module(module)
    return module


ms = _load_bench()
CPU = torch.device("cpu")
SWEPT = ("agents", "lanes", "grid H*W", "plan horizon", "L eval rollouts", "K modes")


def _config():
    return tiny_config(decoder=tiny_decoder(head="bimamba", mamba_layers=1))


def _scenes(n: int = 3):
    return [straight_scene(num_agents=4, seed=s, speed=5.0 + s) for s in range(n)]


def _base():
    return dataclasses.replace(preset("highway"), max_agents=6, max_lanes=12)


def _check_split(split: dict, train: bool) -> None:
    assert set(split["stages"]) <= set(ms.STAGES)
    assert all(v >= 0 for v in split["stages"].values())
    spent = sum(split["stages"].values())
    if train:
        assert set(split["phases"]) == set(ms.TRAIN_PHASES)
        spent += sum(split["phases"][p] for p in ms.TRAIN_PHASES[1:])
        assert sum(split["stages"].values()) <= split["phases"]["forward"] * 1.001 + 1e-3
    assert spent <= split["total_ms"] * 1.001 + 1e-3
    assert split["other_ms"] == pytest.approx(split["total_ms"] - spent, abs=1e-6)


def test_stage_split_inference_and_training() -> None:
    config = _config()
    batch = tiny_batch(config)
    fim = ms.build_model(ms.variant(config, "fim"), None, CPU)
    vanilla = ms.build_model(ms.variant(config, "vanilla"), None, CPU)
    s_fim = ms.stage_split(ms.inference_fn(fim, batch), CPU, repeats=1)
    s_van = ms.stage_split(ms.inference_fn(vanilla, batch), CPU, repeats=1)
    for split in (s_fim, s_van):
        _check_split(split, train=False)
        assert {"encoders", "grid_cross_attention", "proposal_decoder", "mamba", "occupancy"} <= set(split["stages"])
    assert {"reward_head", "irl_solve", "rollouts"} <= set(s_fim["stages"])
    assert not {"reward_head", "irl_solve", "rollouts"} & set(s_van["stages"])
    s_train = ms.stage_split(ms.train_step_fn(fim, batch), CPU, repeats=1)
    _check_split(s_train, train=True)
    assert "irl_solve" in s_train["stages"]


@pytest.mark.parametrize("anchor", ["blend", "grt", "cv"])
def test_vanilla_of_a_grt_anchored_model_is_buildable(anchor: str) -> None:
    config = tiny_config(decoder=tiny_decoder(head="bimamba", mamba_layers=1, anchor=anchor))
    for name, ogm in (("vanilla", config.use_ogm), ("vanilla-no-ogm", False)):
        cfg = ms.variant(config, name)
        assert (cfg.reasoner, cfg.use_ogm) == ("none", ogm)
        assert cfg.decoder.anchor == "cv"
        assert dataclasses.replace(cfg.decoder, anchor=anchor) == config.decoder  # nothing else changed
        model = ms.build_model(cfg, None, CPU)
        ms.inference_fn(model, tiny_batch(cfg))()  # runs without GRTs
    assert ms.variant(config, "fim") is config
    with pytest.raises(ValueError, match="unknown variant"):
        ms.variant(config, "c.a.")


def test_vanilla_of_the_shipped_checkpoint() -> None:
    config, state = ms.shipped_config()
    vanilla = ms.variant(config, "vanilla")
    assert vanilla.reasoner == "none"
    model = ms.build_model(vanilla, None, CPU)
    assert ms.transfer_weights(model, state) > 0
    ms.inference_fn(model, tiny_batch(vanilla, scenes=1, targets=1))()


def test_interleaved_timing_summary() -> None:
    calls: list[str] = []
    fns = {"fim": lambda: calls.append("fim"), "vanilla": lambda: calls.append("vanilla")}
    times = ms.time_interleaved(fns, rounds=3, device=CPU, warmup=1)
    assert {k: len(v) for k, v in times.items()} == {"fim": 3, "vanilla": 3}
    assert calls[2:] == ["fim", "vanilla", "vanilla", "fim", "fim", "vanilla"]  # order alternates per round
    summary = ms.summarize(times, per=4, reference="vanilla")
    assert summary["fim"]["per_scene_ms"] == pytest.approx(summary["fim"]["median_ms"] / 4)
    assert "ratio" in summary["fim"] and "ratio" not in summary["vanilla"]


def test_padding_agents_and_lanes() -> None:
    config = _config()
    batch = tiny_batch(config)
    more = ms.pad_agents(batch, 9)
    assert more.agent_features.shape[1] == 9 and bool(more.agent_mask.any(-1).all())
    assert torch.equal(more.agent_features[:, 0], batch.agent_features[:, 0])  # the target stays agent 0
    lanes = ms.pad_lanes(batch, 20)
    assert lanes.lane_features.shape[1] == 20 and bool((lanes.lane_count == 20).all())
    model = ms.build_model(config, None, CPU)
    with torch.no_grad():
        assert model(more).trajectories.shape == model(lanes).trajectories.shape


def test_quick_study_is_well_formed(tmp_path: Path) -> None:
    config = _config()
    assert {p for p, *_ in ms.sweep_points(config, quick=True)} == set(SWEPT)
    opts = ms.StudyOptions(
        variants=("fim", "vanilla"),
        batch_sizes=(3,),
        train_batch=3,
        rounds=2,
        train_rounds=1,
        sweep_batch=2,
        sweep_rounds=1,
        sweep_params=("agents", "grid H*W", "L eval rollouts"),
        memory=False,
        quick=True,
    )
    results = ms.run_study(opts, scenes=_scenes(), configs={"tiny": (config, None, _base())})
    entry = results["models"]["tiny"]
    assert set(entry["inference"]) == {3}
    for inf in entry["inference"].values():
        assert set(inf["timing"]) == {"fim", "vanilla"}
        assert inf["timing"]["fim"]["ratio"] > 0
        for split in inf["stages"].values():
            _check_split(split, train=False)
    for split in entry["train"]["stages"].values():
        _check_split(split, train=True)
    assert [(r["parameter"], r["value"]) for r in entry["sweeps"]] == [
        ("agents", 8),
        ("agents", 32),
        ("grid H*W", 256),
        ("grid H*W", 1024),
        ("L eval rollouts", 16),
        ("L eval rollouts", 64),
    ]
    assert all(r["fim_ms_per_scene"] > 0 for r in entry["sweeps"])
    assert all(r["vanilla_ms_per_scene"] is None for r in entry["sweeps"] if r["parameter"] == "L eval rollouts")
    ab = entry["shared_solve_ab"]
    assert set(ab["inference"]) == set(ab["train"]) == {"shared", "two solves"}
    text = ms.to_markdown(results, "cmd")
    assert "| inference, batch 3 | fim |" in text and "Scaling" in text and "| irl_solve |" in text
    json.dumps(results, default=str)


def test_peak_memory_in_a_subprocess(tmp_path: Path) -> None:
    config, _ = ms.shipped_config()
    batch = ms.make_batch(_scenes(1), config, _base(), 1)
    path = tmp_path / "batch.pt"
    ms.save_batch(batch, path)
    assert ms.load_batch(path).agent_features.shape == batch.agent_features.shape
    spec = dict(
        model="shipped", variant="fim", mode="infer", batch_size=1, batch_file=str(path), device="cpu", threads=1
    )
    mem = ms.peak_memory(spec, timeout=120)
    assert "error" not in mem, mem
    assert mem["peak_rss_mb"] >= mem["rss_before_mb"] > 50
    assert math.isnan(mem["increase_mb"]) or mem["increase_mb"] >= 0


@pytest.mark.parametrize("scale", [1.0, 400.0])  # 400: rewards too wide for the linear path (log-space solver)
def test_solved_irl_nll_equals_maxent_irl_loss(scale: float) -> None:
    config = _config()
    batch = tiny_batch(config)
    torch.manual_seed(0)
    model = FiMModel(config)
    with torch.no_grad():
        grid_tokens = model.grid_queries(model.encode(batch)) * scale
    reward = model.qirl.reward(grid_tokens.requires_grad_(True))
    start = model.qirl.start_cells(len(batch), reward.device)
    horizon = config.grid.plan_horizon
    length = batch.demo_length.clamp(min=0) + 1
    ref = maxent_irl_loss(
        reward, demo_path=batch.demo_path, start=start, horizon=horizon, demo_length=length, reduction="none"
    )
    solved = soft_value_iteration(reward.detach(), horizon=horizon, start=start)
    ours = solved_irl_nll(reward, solved, demo_path=batch.demo_path, demo_length=length)
    assert torch.equal(ours, ref)
    (g_ours,) = torch.autograd.grad(ours.sum(), grid_tokens, retain_graph=True)
    (g_ref,) = torch.autograd.grad(ref.sum(), grid_tokens)
    assert torch.equal(g_ours, g_ref)
    with torch.no_grad():
        assert torch.equal(solved_irl_nll(reward, solved, demo_path=batch.demo_path, demo_length=length), ref)
