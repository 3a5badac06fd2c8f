"""The lane term of the mode logits (decoder.lane_scores): its features, its head, the model around it."""

from __future__ import annotations

import math

import pytest
import torch
from test_model_support import (  # noqa: F401 (one_torch_thread: autouse fixture)
    assert_gradients_reach_every_parameter,
    one_torch_thread,
    tiny_batch,
    tiny_config,
    tiny_decoder,
    train_steps_stay_finite,
)

from fim_predictor.checkpoint import model_config_from_dict, model_config_to_dict
from fim_predictor.model.anchors import lane_anchors
from fim_predictor.model.fim import FiMModel
from fim_predictor.model.lane_scores import LANE_SCORE_FEATURES, lane_relation, signed_log1p
from fim_predictor.model.mode_decoder import ScoreHead


def _straight(end_x: float, end_y: float = 0.0, steps: int = 4) -> torch.Tensor:
    """``[Tf, 2]`` a straight path from the origin to ``(end_x, end_y)``."""
    t = torch.linspace(1.0 / steps, 1.0, steps)[:, None]  # [Tf, 1]
    return t * torch.tensor([end_x, end_y])  # [Tf, 2]


def test_lane_relation_measures_each_mode_end_against_the_lane_paths() -> None:
    lanes = torch.stack([_straight(20.0), _straight(15.0, 5.0)])[None]  # [1, M=2, Tf, 2] straightest first
    modes = torch.stack([_straight(20.0), _straight(17.0, 4.0), _straight(23.0), _straight(10.0)])[None]  # [1, 4, ..]
    got = lane_relation(modes, lanes)  # [1, K, G]
    assert got.shape == (1, 4, LANE_SCORE_FEATURES)
    e0 = torch.tensor([0.0, 5.0, 3.0, 10.0])
    eb = torch.tensor([0.0, math.hypot(2.0, 1.0), 3.0, math.hypot(5.0, 5.0)])
    torch.testing.assert_close(got[0, :, 0], torch.log1p(e0))
    torch.testing.assert_close(got[0, :, 1], torch.log1p(e0 - e0.min()))
    torch.testing.assert_close(got[0, :, 2], torch.log1p(eb))
    torch.testing.assert_close(got[0, :, 3], torch.log1p(eb - eb.min()))
    offset = torch.tensor([[0.0, 0.0], [-3.0, 4.0], [3.0, 0.0], [-10.0, 0.0]])
    torch.testing.assert_close(got[0, :, 4:], signed_log1p(offset))
    assert bool((got[0, 3, 4] < 0) & (got[0, 2, 4] > 0))  # behind the lane path vs ahead of it
    # the relative distances are 0 for the nearest mode whatever the shift of every mode
    shifted = lane_relation(modes + torch.tensor([0.0, 30.0]), lanes)
    assert float(shifted[0, :, 1].min()) == 0.0 and float(shifted[0, :, 3].min()) == 0.0


def test_lane_relation_carries_no_gradient() -> None:
    modes = torch.randn(2, 3, 4, 2, requires_grad=True)
    assert not lane_relation(modes, torch.randn(2, 2, 4, 2)).requires_grad


def test_score_head_lane_term_adds_its_mlp_and_checks_its_input() -> None:
    torch.manual_seed(0)
    head = ScoreHead(8, relative=True, lane_features=LANE_SCORE_FEATURES)
    features, fraction = torch.randn(2, 3, 8), torch.full((2, 3), 1.0 / 3.0)
    lane = torch.randn(2, 3, LANE_SCORE_FEATURES)
    plain = ScoreHead(8, relative=True)
    plain.load_state_dict({k: v for k, v in head.state_dict().items() if not k.startswith("lane_net")})
    torch.testing.assert_close(head(features, fraction, lane), plain(features, fraction) + head.lane_net(lane)[..., 0])
    with pytest.raises(ValueError, match="lane_scores"):
        head(features, fraction)
    with pytest.raises(ValueError, match="lane_scores"):
        plain(features, fraction, lane)


@pytest.mark.parametrize(
    "variant",
    [
        dict(decoder=tiny_decoder(anchor="blend", lane_anchor=True, grt_query=True, lane_scores=True)),
        dict(decoder=tiny_decoder(lane_scores=True)),  # straight cv anchor: the lane paths come from the cache too
        dict(decoder=tiny_decoder(lane_scores=True, refinement=False)),
        dict(reasoner="none", decoder=tiny_decoder(lane_anchor=True, lane_scores=True)),
    ],
    ids=["qirl-blend-lane", "qirl-cv", "no-refinement", "vanilla"],
)
def test_models_with_lane_scores_train(variant: dict) -> None:
    torch.manual_seed(0)
    config = tiny_config(**variant)
    model = FiMModel(config)
    batch = tiny_batch(config, scenes=2, targets=1, speed=6.0)
    out = model(batch, generator=torch.Generator().manual_seed(0))
    model.loss(batch, out).total.backward()
    assert_gradients_reach_every_parameter(model)  # the lane MLP learns from the classification loss
    train_steps_stay_finite(model, batch, steps=2)


def test_lane_scores_change_the_logits_by_the_lane_term_only() -> None:
    torch.manual_seed(0)
    config = tiny_config(decoder=tiny_decoder(lane_scores=True))
    model = FiMModel(config).eval()
    batch = tiny_batch(config, scenes=2, targets=1, speed=6.0)
    with torch.no_grad():
        out = model(batch)
        lane = lane_relation(out.proposals, lane_anchors(batch))  # [B, K, G] of the refinement's base
        term = model.mode_decoder.score_head.lane_net(lane)[..., 0]  # [B, K]
        torch.nn.init.zeros_(model.mode_decoder.score_head.lane_net[-1].weight)
        torch.nn.init.zeros_(model.mode_decoder.score_head.lane_net[-1].bias)
        without = model(batch)
    torch.testing.assert_close(out.trajectories, without.trajectories)
    torch.testing.assert_close(out.logits, without.logits + term)


def test_checkpoints_from_before_lane_scores_have_none() -> None:
    legacy = model_config_to_dict(tiny_config())
    legacy["decoder"].pop("lane_scores")
    old = model_config_from_dict(legacy)
    assert old.decoder.lane_scores is False
    assert FiMModel(old).mode_decoder.score_head.lane_net is None
