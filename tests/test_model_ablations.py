"""Every ablation switch builds, runs forward and backward, reaches every parameter and trains a few steps."""

from __future__ import annotations

import pytest
import torch
from test_model_support import (  # noqa: F401 (one_torch_thread: autouse fixture)
    assert_gradients_reach_every_parameter,
    needs_mamba,
    one_torch_thread,
    tiny_batch,
    tiny_config,
    tiny_decoder,
    train_steps_stay_finite,
)

from fim_predictor.model.fim import FiMModel

ABLATIONS = {
    "qirl": dict(),
    "vanilla": dict(reasoner="none"),
    "vanilla-no-ogm": dict(reasoner="none", use_ogm=False),
    "cross-attention": dict(reasoner="cross_attention"),
    "cross-attention-no-ogm": dict(reasoner="cross_attention", use_ogm=False),
    "no-ogm": dict(use_ogm=False),
    "no-refinement": dict(decoder=tiny_decoder(refinement=False)),
    "no-refinement-no-ogm": dict(use_ogm=False, decoder=tiny_decoder(refinement=False)),
    "no-mode-self-attention": dict(decoder=tiny_decoder(mode_self_attention=False)),
    "no-context-in-proposals": dict(decoder=tiny_decoder(proposal_context_attention=False)),
    "grt-M": dict(grt_horizon="M"),
    "grt-L": dict(grt_horizon="L"),
    "bimamba-1": dict(decoder=tiny_decoder(head="bimamba", mamba_layers=1)),
    "bimamba-2": dict(decoder=tiny_decoder(head="bimamba", mamba_layers=2)),
    "mamba-1": dict(decoder=tiny_decoder(head="mamba", mamba_layers=1)),
    "mamba-2-no-mode-sa": dict(decoder=tiny_decoder(head="mamba", mamba_layers=2, mode_self_attention=False)),
}
MAMBA = {k for k in ABLATIONS if "mamba" in k}


@pytest.mark.parametrize("name", [pytest.param(k, marks=needs_mamba) if k in MAMBA else k for k in ABLATIONS])
def test_ablation_forward_backward_and_training(name: str) -> None:
    torch.manual_seed(0)
    config = tiny_config(**ABLATIONS[name])
    batch = tiny_batch(config, scenes=2, targets=1)
    model = FiMModel(config)
    out = model(batch, generator=torch.Generator().manual_seed(0))
    b, k, tf = 2, 3, 8
    assert out.trajectories.shape == (b, k, tf, 2) and out.proposals.shape == (b, k, tf, 2)
    assert out.all_proposals.shape == (b, config.num_proposals(True), tf, 2)
    torch.testing.assert_close(out.probabilities.sum(-1), torch.ones(b))
    assert (out.reward is not None) == (config.reasoner == "qirl")
    assert (out.irl_nll is not None) == (config.reasoner == "qirl")
    assert (out.grt_cells is not None) == (config.reasoner == "qirl")
    assert (out.occupancy_logits is not None) == config.use_ogm
    if not config.decoder.refinement:
        assert torch.equal(out.trajectories, out.proposals)

    losses = model.loss(batch, out)
    assert losses.irl.item() == 0.0 if config.reasoner != "qirl" else losses.irl.item() > 0.0
    assert losses.ogm.item() == 0.0 if not config.use_ogm else losses.ogm.item() > 0.0
    assert losses.reg_refined.item() == 0.0 if not config.decoder.refinement else losses.reg_refined.item() > 0.0
    losses.total.backward()
    assert_gradients_reach_every_parameter(model)  # every parameter the config builds
    train_steps_stay_finite(model, batch, steps=3)
    model.eval()
    with torch.no_grad():
        ev = model(batch)
    assert ev.all_proposals.shape[1] == config.num_proposals(False)


def test_grt_horizon_sets_demo_future_steps() -> None:
    assert [tiny_config(grt_horizon=h).demo_future_steps for h in "SML"] == [8, 12, 16]
    cfg = tiny_config(grt_horizon="L")
    sample = cfg.sample_config()
    assert sample.demo_future_steps == 16 and sample.long_future_steps >= 16 and sample.future_steps == 8
    # a longer demo horizon gives a longer (or equal) demo path on the same scene
    lengths = [tiny_batch(tiny_config(grt_horizon=h), scenes=1, targets=1).demo_length.item() for h in "SML"]
    assert lengths[0] <= lengths[1] <= lengths[2] and lengths[2] > lengths[0]
