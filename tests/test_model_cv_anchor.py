"""decoder.cv_anchor, decoder.output_scale, loss.cls_ce_weight: build, forward/backward, gradients reach all."""

from __future__ import annotations

import pytest
import torch
from test_model_support import needs_mamba, one_torch_thread, tiny_batch, tiny_config, tiny_decoder  # noqa: F401 (autouse fixture)

from fim_predictor.baselines import constant_velocity
from fim_predictor.model.config import LossConfig
from fim_predictor.model.fim import FiMModel, cv_anchor

VARIANTS = {
    "cv-anchor": dict(decoder=tiny_decoder(cv_anchor=True)),
    "cv-anchor-vanilla": dict(reasoner="none", decoder=tiny_decoder(cv_anchor=True)),
    "cv-anchor-no-refinement": dict(decoder=tiny_decoder(cv_anchor=True, refinement=False)),
    "cv-anchor-bimamba": dict(decoder=tiny_decoder(cv_anchor=True, head="bimamba", mamba_layers=1)),
    "output-scale": dict(decoder=tiny_decoder(output_scale=10.0)),
    "cls-ce": dict(loss=LossConfig(cls_ce_weight=1.0)),
    "cv-anchor-cls-ce": dict(decoder=tiny_decoder(cv_anchor=True), loss=LossConfig(cls_ce_weight=0.5)),
}


@pytest.mark.parametrize("name", [pytest.param(k, marks=needs_mamba) if "mamba" in k else k for k in VARIANTS])
def test_variant_forward_backward_and_training(name: str) -> None:
    torch.manual_seed(0)
    config = tiny_config(**VARIANTS[name])
    batch = tiny_batch(config, scenes=2, targets=1)
    model = FiMModel(config)
    out = model(batch, generator=torch.Generator().manual_seed(0))
    assert out.trajectories.shape == (2, 3, 8, 2)
    losses = model.loss(batch, out)
    if config.loss.cls_ce_weight > 0:
        assert losses.cls.item() > 0.0  # the cross-entropy always has a gradient
    losses.total.backward()
    missing = [n for n, p in model.named_parameters() if p.requires_grad and p.grad is None]
    assert not missing, missing
    bad = [n for n, p in model.named_parameters() if p.grad is not None and not torch.isfinite(p.grad).all()]
    assert not bad, bad
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    for step in range(2):
        opt.zero_grad()
        losses = model.loss(batch, model(batch, generator=torch.Generator().manual_seed(step)))
        assert all(torch.isfinite(torch.tensor(v)) for v in losses.as_dict().values())
        losses.total.backward()
        opt.step()


def test_cv_anchor_offsets_proposals_by_constant_velocity() -> None:
    torch.manual_seed(0)
    plain = FiMModel(tiny_config())
    anchored = FiMModel(tiny_config(decoder=tiny_decoder(cv_anchor=True)))
    anchored.load_state_dict(plain.state_dict())  # the switch adds no parameters
    batch = tiny_batch(plain.config, scenes=2, targets=1, speed=8.0)
    anchor = cv_anchor(batch)
    torch.testing.assert_close(anchor, constant_velocity(batch)[0][:, 0])
    assert float(anchor[:, -1, 0].min()) > 1.0  # moving forward
    plain.eval(), anchored.eval()
    with torch.no_grad():
        a, b = plain(batch), anchored(batch)
    torch.testing.assert_close(b.all_proposals, a.all_proposals + anchor[:, None])


def test_output_scale_multiplies_the_proposal_head() -> None:
    torch.manual_seed(0)
    plain = FiMModel(tiny_config())
    scaled = FiMModel(tiny_config(decoder=tiny_decoder(output_scale=10.0)))
    scaled.load_state_dict(plain.state_dict())
    batch = tiny_batch(plain.config, scenes=2, targets=1)
    plain.eval(), scaled.eval()
    with torch.no_grad():
        a, b = plain(batch), scaled(batch)
    torch.testing.assert_close(b.all_proposals, a.all_proposals * 10.0)


def test_defaults_keep_the_paper_design() -> None:
    config = tiny_config()
    assert config.decoder.cv_anchor is False and config.decoder.output_scale == 1.0
    assert config.loss.cls_ce_weight == 0.0
    with pytest.raises(ValueError):
        LossConfig(cls_ce_weight=-1.0)
    with pytest.raises(ValueError):
        tiny_decoder(output_scale=0.0)
