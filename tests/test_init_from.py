"""Warm starts (``train.init_from`` / ``--init-from``): name + shape matching, reports, errors, the trainer path."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
import yaml
from test_model_support import one_torch_thread, tiny_config  # noqa: F401 (autouse fixture)

from fim_predictor.checkpoint import SHIPPED, Checkpoint, CheckpointError, load_checkpoint, save_checkpoint
from fim_predictor.data.builder import build_dataset
from fim_predictor.data.sources import SourceOptions
from fim_predictor.model.fim import FiMModel
from fim_predictor.train import main as train_main
from fim_predictor.training import init_from_checkpoint, load_config, model_config, train
from fim_predictor.training.config import ConfigError
from fim_predictor.training.data import sample_config_for


def _save(path: Path, config, seed: int = 1) -> dict[str, torch.Tensor]:
    torch.manual_seed(seed)
    state = FiMModel(config).state_dict()
    save_checkpoint(path, Checkpoint(config=config, model_state=state))
    return state


def test_matching_tensors_are_copied_exactly_and_mismatches_listed(tmp_path) -> None:
    source_config = tiny_config(future_steps=8)
    source = _save(tmp_path / "src.pt", source_config)
    target_config = tiny_config(future_steps=6)  # another horizon: the step embeddings and the head differ
    torch.manual_seed(0)
    model = FiMModel(target_config)
    fresh = {k: v.clone() for k, v in model.state_dict().items()}
    report = init_from_checkpoint(model, tmp_path / "src.pt")
    after = model.state_dict()
    assert report.shape_mismatch and not report.missing and not report.unexpected
    assert "proposal_decoder.head.3.weight" in report.shape_mismatch
    assert report.shape_mismatch["proposal_decoder.head.3.weight"][0] == list(
        source["proposal_decoder.head.3.weight"].shape
    )
    assert set(report.loaded) | set(report.shape_mismatch) == set(after)
    for name in report.loaded:
        assert torch.equal(after[name], source[name]), name  # copied exactly
    changed = [n for n in report.loaded if not torch.equal(fresh[n], source[n])]
    assert len(changed) > len(report.loaded) // 2  # the copy is visible (another seed made the source)
    for name in report.shape_mismatch:
        assert torch.equal(after[name], fresh[name]), name  # left at init
    assert report.loaded_elements == sum(after[n].numel() for n in report.loaded)
    text = report.summary()
    assert "skipped proposal_decoder.head.3.weight" in text and f"loaded {len(report.loaded)} of" in text
    # the copy reached the parameters themselves, not only a state_dict view
    params = dict(model.named_parameters())
    assert torch.equal(params["proposal_decoder.head.0.weight"], source["proposal_decoder.head.0.weight"])


def test_missing_and_unexpected_names_are_reported(tmp_path) -> None:
    config = tiny_config()
    state = _save(tmp_path / "a.pt", config)
    renamed = {("extra." + k if i == 0 else k): v for i, (k, v) in enumerate(state.items())}
    save_checkpoint(tmp_path / "b.pt", Checkpoint(config=config, model_state=renamed))
    report = init_from_checkpoint(FiMModel(config), tmp_path / "b.pt")
    first = next(iter(state))
    assert report.missing == [first] and report.unexpected == [f"extra.{first}"]
    assert len(report.loaded) == len(state) - 1


def test_errors_name_the_file_and_what_was_expected(tmp_path) -> None:
    model = FiMModel(tiny_config())
    with pytest.raises(CheckpointError, match=r"nope\.pt does not exist \(expected a FiM checkpoint"):
        init_from_checkpoint(model, tmp_path / "nope.pt")
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint at all")
    with pytest.raises(CheckpointError, match=r"junk\.pt is not a usable FiM checkpoint \(expected a file written"):
        init_from_checkpoint(model, junk)
    save_checkpoint(tmp_path / "other.pt", Checkpoint(config=tiny_config(), model_state={"w": torch.zeros(2)}))
    with pytest.raises(CheckpointError, match=r"no tensor of .*other\.pt matches the model by name and shape"):
        init_from_checkpoint(model, tmp_path / "other.pt")


def test_config_key_and_cli_flag() -> None:
    assert load_config(None)["train"]["init_from"] is None
    assert load_config(None, ["train.init_from=a/b.pt"])["train"]["init_from"] == "a/b.pt"
    with pytest.raises(ConfigError, match="train.init_from must be a file path"):
        load_config(None, ["train.init_from=5"])


@pytest.fixture(scope="module")
def shards(tmp_path_factory, shared_data) -> tuple[Path, dict]:
    """Tiny nuScenes shards (the smallest shared scene) and a tiny nuScenes-model config section."""
    root = tmp_path_factory.mktemp("init")
    model = {
        "preset": "nuscenes",
        "hidden_size": 32,
        "encoder": {"agent_scales": 2, "agent_blocks": 1, "context_layers": 1, "dropout": 0.0},
        "grid": {"height": 12, "width": 12, "plan_horizon": 8},
        "qirl": {"num_rollouts_train": 8, "num_rollouts_eval": 8, "reward_layers": 2},
        "ogm": {"base_channels": 8},
        "decoder": {"num_modes": 3, "head": "mlp", "mamba_layers": 1, "mamba_state": 4},
    }
    config = load_config(None, [f"model={json.dumps(model)}", "data.source=shards", "data.train=x", "data.val=x"])
    sample = sample_config_for(model_config(config), {"sample": {"max_agents": 6, "max_lanes": 12}})
    scene = shared_data / "nuscenes_scenarionet" / "nuscenes_2" / "1.pkl"
    build_dataset(SourceOptions(source="scenarionet", inputs=(str(scene),)), sample, root / "data", progress=False)
    return root, model


def _yaml(root: Path, model: dict, out: Path, **train: object) -> Path:
    config = {
        "out": str(out),
        "model": model,
        "data": {
            "source": "shards",
            "train": str(root / "data"),
            "val": str(root / "data"),
            "sample": {"max_agents": 6, "max_lanes": 12},
        },
        "optim": {"lr": 1.0e-12, "weight_decay": 0.0, "warmup_steps": 0, "schedule": "constant"},
        "train": {"max_steps": 1, "batch_size": 4, "metrics_k": [3], "best_metric": "brier-minFDE_3", **train},
        "log": {"progress": False, "tensorboard": False},
    }
    path = out.with_suffix(".yaml")
    path.write_text(yaml.safe_dump(config))
    return path


def test_trainer_starts_from_the_checkpoint_and_logs_what_it_skipped(shards, tmp_path, capsys) -> None:
    root, model = shards
    source_cfg = model_config(load_config(None, [f"model={json.dumps(model | {'future_steps': 6})}"]))
    source = _save(tmp_path / "src.pt", source_cfg, seed=3)
    out = tmp_path / "run"
    config = load_config(_yaml(root, model, out), [f"train.init_from={json.dumps(str(tmp_path / 'src.pt'))}"])
    result = train(config)
    err = capsys.readouterr().err
    assert "init_from" in err and "skipped proposal_decoder.head.3.weight" in err
    report = json.loads((out / "init_from.json").read_text())
    assert report["loaded"] > 0 and "proposal_decoder.head.3.weight" in report["shape_mismatch"]
    assert result.init_from is not None and "proposal_decoder.head.3.weight" in result.init_from["skipped"]
    assert json.loads((out / "summary.json").read_text())["init_from"]["loaded"] == report["loaded"]
    weights = load_checkpoint(out / "last.pt").model_state
    for name in report["loaded_names"]:  # lr 1e-12: one step leaves the source's weights
        assert torch.allclose(weights[name].float(), source[name].float(), atol=1e-6), name


def test_cli_init_from_missing_file_fails_before_building(shards, tmp_path, capsys) -> None:
    root, model = shards
    code = train_main(["--config", str(_yaml(root, model, tmp_path / "run")), "--init-from", str(tmp_path / "x.pt")])
    err = capsys.readouterr().err
    assert code == 2 and "x.pt does not exist (expected a FiM checkpoint file or a shipped name: highway" in err
    assert not (tmp_path / "run" / "last.pt").exists()
    code = train_main(["--config", str(_yaml(root, model, tmp_path / "r2")), "--init-from", "a.pt", "--print-config"])
    assert code == 0 and "init_from: a.pt" in capsys.readouterr().out


def test_init_from_a_shipped_name(shards, tmp_path) -> None:
    root, model = shards
    config = load_config(_yaml(root, model, tmp_path / "named"), ["train.init_from=highway", "train.max_steps=1"])
    result = train(config)
    assert result.init_from is not None and result.init_from["path"] == str(SHIPPED["highway"])
    assert f"init_from: {SHIPPED['highway']}" in (tmp_path / "named" / "config.yaml").read_text()


def test_optimizer_groups_of_fresh_parameters() -> None:
    from fim_predictor.training.trainer import _optimizer

    model = torch.nn.Sequential(torch.nn.Linear(3, 4), torch.nn.Linear(4, 2))
    optim = {"lr": 1e-3, "weight_decay": 0.1, "betas": [0.9, 0.999]}
    plain = _optimizer(model, optim, fresh=["1.weight", "1.bias"])  # default scale 1: the two usual groups
    assert [len(g["params"]) for g in plain.param_groups] == [2, 2]
    scaled = _optimizer(model, optim | {"new_param_lr_scale": 10.0}, fresh=["1.weight", "1.bias"])
    groups = scaled.param_groups
    assert [len(g["params"]) for g in groups] == [1, 1, 1, 1]
    assert [g["lr"] for g in groups] == pytest.approx([1e-3, 1e-3, 1e-2, 1e-2])
    assert [g["weight_decay"] for g in groups] == [0.1, 0.0, 0.1, 0.0]  # matrices decay, vectors do not
    assert groups[2]["params"][0] is model[1].weight and groups[3]["params"][0] is model[1].bias
    assert len(_optimizer(model, optim | {"new_param_lr_scale": 10.0}).param_groups) == 2  # nothing fresh


def test_new_param_lr_scale_in_a_warm_started_run_and_its_resume(shards, tmp_path, capsys) -> None:
    root, model = shards
    source_cfg = model_config(load_config(None, [f"model={json.dumps(model | {'future_steps': 6})}"]))
    _save(tmp_path / "src.pt", source_cfg, seed=3)
    out = tmp_path / "run"
    sets = [f"train.init_from={json.dumps(str(tmp_path / 'src.pt'))}", "optim.lr=1e-3", "optim.new_param_lr_scale=8"]
    train(load_config(_yaml(root, model, out), sets))
    assert "optim.new_param_lr_scale=8.0: lr x 8.0 for" in capsys.readouterr().err
    ck = load_checkpoint(out / "last.pt")
    fresh = ck.data_state["fresh_params"]
    assert "proposal_decoder.head.3.weight" in fresh and "proposal_decoder.head.0.weight" not in fresh
    lrs = [g["lr"] for g in ck.optimizer_state["param_groups"]]
    assert lrs == pytest.approx([1e-3, 1e-3, 8e-3, 8e-3])
    # a resume keeps the four groups (init_from is not read again) and continues
    result = train(load_config(_yaml(root, model, out), [*sets, "train.max_steps=2"]), resume="auto")
    assert result.step == 2
    again = load_checkpoint(out / "last.pt")
    assert again.data_state["fresh_params"] == fresh
    assert [g["lr"] for g in again.optimizer_state["param_groups"]] == pytest.approx(lrs)
    # another scale on resume would regroup the optimiser: refused with the option named
    with pytest.raises(CheckpointError, match="new_param_lr_scale must stay"):
        train(load_config(_yaml(root, model, out), [*sets[:-1], "optim.new_param_lr_scale=1", "train.max_steps=3"]),
              resume="auto")  # fmt: skip
