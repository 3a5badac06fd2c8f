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
from fim_predictor.model.fixed_mode import shares_with_candidate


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
