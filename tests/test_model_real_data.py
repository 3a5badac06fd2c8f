"""The full FiM model on real shared data: one Argoverse 2 scenario and one nuScenes window."""

from __future__ import annotations

import torch
from test_model_support import HAS_MAMBA, one_torch_thread  # noqa: F401 (autouse fixture)

from fim_env.sample import build_sample
from fim_env.scenes import load_av2, load_scenarionet, nuscenes_prediction_targets, nuscenes_windows
from fim_predictor.data.dataset import collate_samples
from fim_predictor.data.presets import preset
from fim_predictor.model.config import DecoderConfig, QIRLConfig, preset_config
from fim_predictor.model.fim import FiMModel


def _small(name: str, modes: int):
    head = "bimamba" if HAS_MAMBA else "mlp"
    return preset_config(
        name,
        hidden_size=32,
        qirl=QIRLConfig(num_rollouts_train=16, num_rollouts_eval=32),
        decoder=DecoderConfig(num_modes=modes, head=head, mamba_layers=1, mamba_state=4),
    )


def _run(config, batch) -> None:
    torch.manual_seed(0)
    model = FiMModel(config)
    out = model(batch, generator=torch.Generator().manual_seed(0))
    b = len(batch)
    assert out.trajectories.shape == (b, config.decoder.num_modes, config.future_steps, 2)
    assert out.reward.shape == (b, config.grid.height, config.grid.width)
    assert out.occupancy_logits.shape == (b, config.ogm_steps, config.grid.height, config.grid.width)
    losses = model.loss(batch, out)
    assert all(torch.isfinite(torch.tensor(v)) for v in losses.as_dict().values()), losses.as_dict()
    losses.total.backward()
    assert all(p.grad is not None for p in model.parameters())


def test_full_model_on_av2_scenario(shared_data) -> None:
    parquet = sorted((shared_data / "argoverse2" / "forecasting_scenarios").glob("*/scenario_*.parquet"))[0]
    scene = load_av2(parquet)
    targets = list(scene.target_indices[:2])
    batch = collate_samples([build_sample(scene, int(t), preset("av2")) for t in targets])
    config = _small("av2", 6)
    assert config.sample_config() == preset("av2")
    _run(config, batch)


def test_full_model_on_nuscenes_window(shared_data) -> None:
    pkl = sorted((shared_data / "nuscenes_scenarionet").glob("*/*.pkl"))
    pkl = [p for p in pkl if p.name not in ("dataset_summary.pkl", "dataset_mapping.pkl")][0]
    windows = nuscenes_windows(load_scenarionet(pkl))
    window = next(w for w in windows if len(nuscenes_prediction_targets(w)) > 0)
    targets = nuscenes_prediction_targets(window)[:2]
    batch = collate_samples([build_sample(window, int(t), preset("nuscenes")) for t in targets])
    config = _small("nuscenes", 10)
    assert config.sample_config() == preset("nuscenes")
    _run(config, batch)
