"""Checkpoints: round trip, content hash, corrupt/missing/wrong-format files, config mismatch, full disk."""

from __future__ import annotations

import copy
import errno

import pytest
import torch
from test_model_support import one_torch_thread, tiny_batch, tiny_config  # noqa: F401 (autouse fixture)

import fim_predictor.checkpoint as ckpt
from fim_predictor.checkpoint import (
    Checkpoint,
    CheckpointError,
    CheckpointWriteError,
    config_diff,
    load_checkpoint,
    load_model,
    model_config_from_dict,
    model_config_to_dict,
    save_checkpoint,
)
from fim_predictor.model import FiMModel, preset_config


def _checkpoint(step: int = 3) -> tuple[Checkpoint, FiMModel]:
    torch.manual_seed(0)
    config = tiny_config()
    model = FiMModel(config)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    batch = tiny_batch(config)
    model.loss(batch, model(batch, generator=torch.Generator().manual_seed(0))).total.backward()
    opt.step()
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: 0.5)
    ck = Checkpoint(
        config=config,
        model_state=model.state_dict(),
        step=step,
        epoch=1,
        optimizer_state=opt.state_dict(),
        scheduler_state=sched.state_dict(),
        rng_state={"torch": torch.get_rng_state(), "python": [3, [1, 2, 3], None]},
        data_state={"epoch": 1, "batch": 2, "seed": 0},
        train_config={"train": {"epochs": 2}, "out": "x"},
        metrics={"brier-minFDE_6": 1.5},
    )
    return ck, model


@pytest.mark.parametrize("name", ["highway", "av2", "nuscenes"])
def test_config_dict_round_trip(name: str) -> None:
    config = preset_config(name)
    assert model_config_from_dict(model_config_to_dict(config)) == config
    assert config_diff(config, config) == []


def test_model_config_from_dict_rejects_unknown_keys() -> None:
    with pytest.raises(ValueError, match="hidden"):
        model_config_from_dict({"hiden_size": 3})
    with pytest.raises(ValueError, match="grid.heigth"):
        model_config_from_dict({"grid": {"heigth": 3}})


def test_round_trip_and_load_model(tmp_path) -> None:
    ck, model = _checkpoint()
    path = save_checkpoint(tmp_path / "sub" / "a.pt", ck)
    back = load_checkpoint(path)
    assert back.config == ck.config and back.step == 3 and back.epoch == 1
    assert back.data_state == ck.data_state and back.train_config == ck.train_config and back.metrics == ck.metrics
    assert all(torch.equal(back.model_state[k], v) for k, v in ck.model_state.items())
    assert torch.equal(back.rng_state["torch"], ck.rng_state["torch"])
    opt = torch.optim.AdamW(FiMModel(ck.config).parameters(), lr=1e-3)
    opt.load_state_dict(back.optimizer_state)  # a usable optimizer state
    loaded = load_model(path, config=tiny_config())
    assert not loaded.training
    batch = tiny_batch(ck.config)
    model.eval()
    with torch.no_grad():
        assert torch.equal(loaded(batch).trajectories, model(batch).trajectories)
    assert not list(tmp_path.glob("sub/.*.tmp"))


def test_missing_file(tmp_path) -> None:
    with pytest.raises(CheckpointError, match="nope.pt.*does not exist"):
        load_checkpoint(tmp_path / "nope.pt")
    with pytest.raises(CheckpointError, match="does not exist"):
        load_model(tmp_path / "nope.pt")


def test_hash_mismatch_and_truncation(tmp_path) -> None:
    ck, _ = _checkpoint()
    path = save_checkpoint(tmp_path / "a.pt", ck)
    raw = bytearray(path.read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    bad = tmp_path / "flipped.pt"
    bad.write_bytes(bytes(raw))
    with pytest.raises(CheckpointError, match="flipped.pt is corrupt"):
        load_checkpoint(bad)
    cut = tmp_path / "cut.pt"
    cut.write_bytes(path.read_bytes()[:1000])
    with pytest.raises(CheckpointError, match="cut.pt is corrupt or truncated"):
        load_checkpoint(cut)
    head = tmp_path / "head.pt"
    head.write_bytes(path.read_bytes()[:20])
    with pytest.raises(CheckpointError, match="truncated"):
        load_checkpoint(head)


def test_wrong_format(tmp_path) -> None:
    plain = tmp_path / "plain.pt"
    torch.save({"a": torch.zeros(2)}, plain)
    with pytest.raises(CheckpointError, match="plain.pt is not a FiM checkpoint"):
        load_checkpoint(plain)
    (tmp_path / "dir.pt").mkdir()
    with pytest.raises(CheckpointError, match="not a file"):
        load_checkpoint(tmp_path / "dir.pt")


def test_config_mismatch_names_fields(tmp_path) -> None:
    ck, _ = _checkpoint()
    path = save_checkpoint(tmp_path / "a.pt", ck)
    other = tiny_config(hidden_size=64).replace(future_steps=12)
    with pytest.raises(CheckpointError, match=r"future_steps \(requested 12, checkpoint 8\).*hidden_size"):
        load_model(path, config=other)


def test_full_disk_keeps_previous_checkpoint(tmp_path, monkeypatch) -> None:
    ck, _ = _checkpoint(step=3)
    path = save_checkpoint(tmp_path / "last.pt", ck)
    before = path.read_bytes()

    def half_then_enospc(handle, data: bytes) -> None:
        handle.write(data[: len(data) // 2])
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(ckpt, "_write_bytes", half_then_enospc)
    ck.step = 4
    with pytest.raises(
        CheckpointWriteError, match="last.pt.*No space left.*previous checkpoint there is intact"
    ) as info:
        save_checkpoint(path, ck)
    assert info.value.errno == errno.ENOSPC
    assert path.read_bytes() == before
    assert load_checkpoint(path).step == 3
    assert [p.name for p in tmp_path.iterdir()] == ["last.pt"]  # the temp file is gone


def test_default_checkpoint_is_a_file_or_none() -> None:
    assert ckpt.DEFAULT_CHECKPOINT is None or ckpt.DEFAULT_CHECKPOINT.is_file()


def test_export_keeps_only_what_inference_needs(tmp_path):
    import torch
    from test_model_support import tiny_config

    from fim_predictor.checkpoint import Checkpoint, load_checkpoint, load_model, save_checkpoint
    from fim_predictor.export import main as export_main
    from fim_predictor.model import FiMModel

    model = FiMModel(tiny_config())
    optimizer = torch.optim.AdamW(model.parameters())
    src = save_checkpoint(
        tmp_path / "full.pt",
        Checkpoint(config=model.config, model_state=model.state_dict(), step=7, optimizer_state=optimizer.state_dict(),
                   rng_state={"torch": torch.get_rng_state()}, metrics={"brier-minFDE_6": 1.0}),
    )  # fmt: skip
    assert export_main([str(src), str(tmp_path / "slim.pt")]) == 0
    slim = load_checkpoint(tmp_path / "slim.pt")
    assert slim.optimizer_state is None and slim.rng_state is None and slim.step == 7 and slim.metrics
    loaded = load_model(tmp_path / "slim.pt")
    for name, value in model.state_dict().items():
        assert torch.equal(loaded.state_dict()[name], value), name
    assert export_main([str(tmp_path / "missing.pt"), str(tmp_path / "x.pt")]) == 1


def _checkpoint_with_config(path, change) -> None:
    """A checkpoint file with a valid hash whose stored model config has been edited by ``change``."""
    import hashlib
    import io

    ck, _ = _checkpoint()
    payload = ckpt._payload(ck)
    change(payload["config"])
    buffer = io.BytesIO()
    torch.save(payload, buffer)
    data = buffer.getvalue()
    path.write_bytes(ckpt._MAGIC + hashlib.sha256(data).hexdigest().encode() + b"\n" + data)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda c: c.update(hidden_size=32768), "hidden_size=32768 exceeds"),
        (lambda c: c["grid"].update(height=1000, width=1000), "a 1000 x 1000 grid has more than 262144 cells"),
        (lambda c: c["encoder"].update(context_layers=10_000), "encoder.context_layers=10000 exceeds"),
        (lambda c: c["qirl"].update(num_rollouts_eval=10**7), "qirl.num_rollouts_eval=10000000 exceeds"),
        (lambda c: c["decoder"].update(num_modes=5000), "decoder.num_modes=5000 exceeds"),
        (lambda c: c.update(hidden_size=32.0), "hidden_size must be an integer"),
        (lambda c: c["loss"].update(cls_weight=float("nan")), "loss.cls_weight must be a finite number"),
    ],
)
def test_config_sizes_are_bounded_before_a_model_is_built(tmp_path, monkeypatch, change, message) -> None:
    path = tmp_path / "big.pt"
    _checkpoint_with_config(path, change)

    def no_model(*args, **kwargs):
        raise AssertionError("a model was built from the oversized config")

    monkeypatch.setattr(ckpt, "FiMModel", no_model)
    with pytest.raises(CheckpointError, match=f"big.pt is malformed: (model config )?{message}"):
        load_model(path)


def _stored_payload(path) -> dict:
    """The payload of a checkpoint file (as :func:`load_checkpoint` reads it, without the checks)."""
    import io

    raw = path.read_bytes()
    return torch.load(io.BytesIO(raw[ckpt._HEADER_LEN :]), weights_only=True)


def _write_payload(path, payload: dict) -> None:
    import hashlib
    import io

    buffer = io.BytesIO()
    torch.save(payload, buffer)
    data = buffer.getvalue()
    path.write_bytes(ckpt._MAGIC + hashlib.sha256(data).hexdigest().encode() + b"\n" + data)


def test_new_checkpoints_store_settings_in_the_current_layout(tmp_path) -> None:
    ck, _ = _checkpoint()
    payload = _stored_payload(save_checkpoint(tmp_path / "a.pt", ck))
    assert payload["config_layout"] == ckpt.CONFIG_LAYOUT == 2
    assert payload["config"] == model_config_to_dict(ck.config)
    assert payload["config"]["decoder"]["num_proposal_queries"] is None  # unset: derived, not written back
    assert "future_steps" not in payload["config"]["decoder"] and "horizon" not in payload["config"]["qirl"]


def test_a_checkpoint_in_the_old_layout_loads_to_the_same_config_and_predictions(tmp_path) -> None:
    ck, model = _checkpoint()
    new = save_checkpoint(tmp_path / "new.pt", ck)
    payload = _stored_payload(new)
    # layout 1 (no config_layout): FiMConfig wrote the resolved proposal queries back into the decoder
    del payload["config_layout"]
    payload["config"]["decoder"]["num_proposal_queries"] = ck.config.qirl.num_rollouts_train
    old = tmp_path / "old.pt"
    _write_payload(old, payload)
    assert load_checkpoint(old).config == ck.config == load_checkpoint(new).config
    batch = tiny_batch(ck.config, scenes=1, targets=2)
    a, b = load_model(old), load_model(new)
    assert a.state_dict().keys() == b.state_dict().keys()
    for x, y in ((a, b), (a, model.eval())):
        ox = x(batch, generator=torch.Generator().manual_seed(1))
        oy = y(batch, generator=torch.Generator().manual_seed(1))
        assert torch.equal(ox.trajectories, oy.trajectories) and torch.equal(ox.probabilities, oy.probabilities)
    # a layout-1 value other than the rollouts was set by hand: it stays
    payload["config"]["decoder"]["num_proposal_queries"] = 5
    _write_payload(old, payload)
    assert load_checkpoint(old).config.decoder.num_proposal_queries == 5
    payload["config_layout"] = ckpt.CONFIG_LAYOUT + 1
    _write_payload(old, payload)
    with pytest.raises(CheckpointError, match="layout 3"):
        load_checkpoint(old)


def test_the_shipped_checkpoint_dict_migrates_to_the_same_model() -> None:
    if ckpt.DEFAULT_CHECKPOINT is None:
        pytest.skip("no shipped checkpoint")
    payload = _stored_payload(ckpt.DEFAULT_CHECKPOINT)
    stored = payload["config"]
    layout = int(payload.get("config_layout", 1))
    before = copy.deepcopy(stored)
    migrated = ckpt.migrate_config_dict(stored, layout)
    assert stored == before  # the stored dict is not changed
    config = model_config_from_dict(migrated)
    assert config == load_checkpoint(ckpt.DEFAULT_CHECKPOINT).config
    assert config.grid.spec == config.sample_config().grid and config.data_preset == "highway"
    # ... and the same predictions as a model built from it by hand
    from fim_env.envs.sources import load_default_scene
    from fim_predictor.data.dataset import collate_samples
    from fim_predictor.inference import scene_sample

    scene = load_default_scene()
    batch = collate_samples([scene_sample(scene, int(t), config.sample_config())[0] for t in scene.target_indices[:2]])
    model = FiMModel(config).eval()
    model.load_state_dict(payload["model_state"])
    by_hand = model(batch, generator=torch.Generator().manual_seed(0))
    shipped = load_model(ckpt.DEFAULT_CHECKPOINT)(batch, generator=torch.Generator().manual_seed(0))
    assert torch.equal(shipped.trajectories, by_hand.trajectories)
    assert torch.equal(shipped.probabilities, by_hand.probabilities)
