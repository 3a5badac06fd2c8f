"""decoder.fixed_mode: the last of the K modes is the exact extrapolation, scored like the others."""

from __future__ import annotations

import pytest
import torch
from test_model_support import (  # noqa: F401 (one_torch_thread: autouse fixture)
    assert_gradients_reach_every_parameter,
    one_torch_thread,
    tiny_batch,
    tiny_config,
    tiny_decoder,
)

from fim_predictor.losses.regression import endpoint_errors
from fim_predictor.model.anchors import cv_anchor, lane_anchors
from fim_predictor.model.config import DecoderConfig
from fim_predictor.model.fim import FiMModel
from fim_predictor.model.fixed_mode import FixedModeMotionScore, observed_motion, shares_with_candidate


@pytest.mark.parametrize("kind", ["cv", "lane"])
@pytest.mark.parametrize("refinement", [True, False])
def test_the_last_mode_is_the_candidate_exactly(kind: str, refinement: bool) -> None:
    config = tiny_config(decoder=tiny_decoder(fixed_mode=kind, refinement=refinement, member_weights=refinement))
    torch.manual_seed(0)
    model = FiMModel(config)
    batch = tiny_batch(config, speed=7.0)
    for mode in (True, False):  # training and evaluation alike
        model.train(mode)
        out = model(batch, generator=torch.Generator().manual_seed(1))
        want = cv_anchor(batch) if kind == "cv" else lane_anchors(batch)[:, 0]  # [B, Tf, 2]
        assert out.trajectories.shape[1] == config.decoder.num_modes
        torch.testing.assert_close(out.trajectories[:, -1], want.to(out.trajectories.dtype), rtol=0, atol=0)
        torch.testing.assert_close(out.proposals[:, -1], want.to(out.proposals.dtype), rtol=0, atol=0)
        torch.testing.assert_close(out.probabilities.sum(-1), torch.ones(len(batch)))
        assert bool((out.cluster_sizes.sum(-1) == out.all_proposals.shape[1]).all())
    model.train()
    out = model(batch, generator=torch.Generator().manual_seed(2))
    model.loss(batch, out).total.backward()
    assert model.fixed_mode_token.embedding.grad is not None  # its probability is learned
    if refinement:
        assert_gradients_reach_every_parameter(model)


def test_best_mode_is_never_farther_than_constant_velocity() -> None:
    config = tiny_config(decoder=tiny_decoder(fixed_mode="cv"))
    torch.manual_seed(3)
    model = FiMModel(config).eval()  # untrained: the guarantee does not depend on the weights
    batch = tiny_batch(config, scenes=3, speed=9.0)
    out = model(batch)
    best = endpoint_errors(out.trajectories, batch.future, batch.future_mask).min(dim=-1).values  # [B]
    cv = endpoint_errors(cv_anchor(batch)[:, None], batch.future, batch.future_mask)[:, 0]  # [B]
    assert bool((best <= cv + 1e-6).all())


def test_shares_count_every_proposal_once() -> None:
    points = torch.tensor([[[0.0, 0.0], [1.0, 0.0], [10.0, 0.0], [10.5, 0.0], [5.1, 0.0]]])  # [1, 5, 2]
    means = torch.tensor([[[0.5, 0.0], [10.2, 0.0]]])  # [1, 2, 2]
    candidate = torch.tensor([[[5.0, 0.0]]])  # [1, 1, 2]
    assert shares_with_candidate(points, means, candidate).tolist() == [[2, 2, 1]]


def test_bad_fixed_mode_is_rejected() -> None:
    with pytest.raises(ValueError, match="fixed_mode must be"):
        DecoderConfig(fixed_mode="straight")
    with pytest.raises(ValueError, match="num_modes >= 2"):
        DecoderConfig(num_modes=1, fixed_mode="cv")
    with pytest.raises(ValueError, match="fixed_mode_motion needs a fixed_mode"):
        DecoderConfig(fixed_mode_motion=True)


def test_observed_motion_reads_speed_reach_and_history() -> None:
    features = torch.zeros(2, 3, 4, 6)  # [B, Na, Th, 6]
    mask = torch.ones(2, 3, 4, dtype=torch.bool)  # [B, Na, Th]
    features[0, 0, :, 0] = torch.tensor([-6.0, -4.0, -2.0, 0.0])  # moving at 2 m per step along +x
    features[0, 0, -1, 4] = 3.0  # vx 3 m/s now
    mask[1, 0, :2] = False  # parked, half its history observed
    features[1, 0, 0, 0] = -50.0  # an unobserved step does not count
    features[0, 1, :, :2] = 99.0  # other agents do not count
    motion = observed_motion(features, mask)  # [B, 3]
    want = torch.tensor([[torch.log1p(torch.tensor(3.0)), torch.log1p(torch.tensor(6.0)), 1.0], [0.0, 0.0, 0.5]])
    torch.testing.assert_close(motion, want)


@pytest.mark.parametrize("refinement", [True, False])
def test_motion_term_starts_at_zero_and_learns(refinement: bool) -> None:
    plain = tiny_config(decoder=tiny_decoder(fixed_mode="lane", refinement=refinement, member_weights=refinement))
    gated = tiny_config(
        decoder=tiny_decoder(
            fixed_mode="lane", fixed_mode_motion=True, refinement=refinement, member_weights=refinement
        )
    )
    torch.manual_seed(0)
    before = FiMModel(plain).eval()
    after = FiMModel(gated).eval()
    missing = after.load_state_dict(before.state_dict(), strict=False).missing_keys  # a warm start from the old
    assert missing and all(k.startswith("fixed_mode_motion.") for k in missing)
    batch = tiny_batch(gated, speed=6.0)
    old = before(batch, generator=torch.Generator().manual_seed(1))
    new = after(batch, generator=torch.Generator().manual_seed(1))
    torch.testing.assert_close(new.logits, old.logits, rtol=0, atol=0)  # zero at the start: the same model
    after.train()
    out = after(batch, generator=torch.Generator().manual_seed(2))
    after.loss(batch, out).total.backward()
    grad = after.fixed_mode_motion.net[2].weight.grad
    assert grad is not None and float(grad.abs().sum()) > 0  # and training moves it
    if refinement:
        assert_gradients_reach_every_parameter(after)


def test_motion_term_moves_only_the_fixed_logit() -> None:
    config = tiny_config(decoder=tiny_decoder(fixed_mode="cv", fixed_mode_motion=True))
    torch.manual_seed(4)
    model = FiMModel(config).eval()
    batch = tiny_batch(config, speed=4.0)
    base = model(batch, generator=torch.Generator().manual_seed(1))
    assert isinstance(model.fixed_mode_motion, FixedModeMotionScore)
    with torch.no_grad():
        model.fixed_mode_motion.net[2].bias.fill_(2.5)
    out = model(batch, generator=torch.Generator().manual_seed(1))
    torch.testing.assert_close(out.logits[:, :-1], base.logits[:, :-1], rtol=0, atol=0)
    torch.testing.assert_close(out.logits[:, -1], base.logits[:, -1] + 2.5)


def test_lane_lateral_rate_reaches_the_fixed_mode() -> None:
    config = tiny_config(decoder=tiny_decoder(fixed_mode="lane", lane_lateral_rate=0.5))
    torch.manual_seed(5)
    model = FiMModel(config).eval()
    batch = tiny_batch(config, speed=3.0)
    out = model(batch, generator=torch.Generator().manual_seed(1))
    want = lane_anchors(batch, lateral_per_metre=0.5)[:, 0]  # [B, Tf, 2]
    torch.testing.assert_close(out.trajectories[:, -1], want.to(out.trajectories.dtype), rtol=0, atol=0)
    with pytest.raises(ValueError, match="lane_lateral_rate"):
        DecoderConfig(lane_lateral_rate=-1.0)
