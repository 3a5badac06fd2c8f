"""decoder.member_weights: each mode as a learned weighting of its cluster's proposals, and its cross-entropy."""

from __future__ import annotations

import pytest
import torch
from test_model_support import one_torch_thread, tiny_batch, tiny_config, tiny_decoder  # noqa: F401

from fim_predictor.model.clustering import kmeans
from fim_predictor.model.config import LossConfig
from fim_predictor.model.fim import FiMModel
from fim_predictor.model.member_weights import MemberWeights


def _clusters(b: int = 3, n: int = 20, tf: int = 8, k: int = 4):
    g = torch.Generator().manual_seed(0)
    proposals = torch.randn(b, n, tf, 2, generator=g) * 5.0  # [B, L, Tf, 2]
    return proposals, kmeans(proposals.reshape(b, n, tf * 2), k)


def test_equal_scores_give_the_kmeans_means_exactly() -> None:
    proposals, clusters = _clusters()
    head = MemberWeights(16)
    features = torch.randn(3, 20, 16)
    out = head(proposals, head.scores(features), clusters.weights)  # [B, K, Tf, 2]
    assert torch.equal(head.scores(features), torch.zeros(3, 20))  # zero-initialised last layer
    torch.testing.assert_close(out, clusters.means.view(3, 4, 8, 2), rtol=0, atol=1e-5)


def test_a_dominant_member_becomes_its_mode_and_other_clusters_ignore_it() -> None:
    proposals, clusters = _clusters()
    score = torch.zeros(3, 20)
    score[:, 5] = 50.0  # proposal 5 dominates its own cluster
    out = MemberWeights(16)(proposals, score, clusters.weights)  # [B, K, Tf, 2]
    for b in range(3):
        k = int(clusters.assignment[b, 5])
        torch.testing.assert_close(out[b, k], proposals[b, 5], rtol=0, atol=1e-4)
        for other in range(4):  # clusters without proposal 5 keep their plain mean (equal scores inside them)
            if other != k and int(clusters.sizes[b, other]) > 0:
                torch.testing.assert_close(out[b, other], clusters.means[b, other].view(8, 2), rtol=0, atol=1e-4)


def test_modes_stay_inside_their_cluster_and_do_not_move_the_proposals() -> None:
    proposals, clusters = _clusters()
    proposals.requires_grad_(True)
    score = torch.randn(3, 20, requires_grad=True)
    out = MemberWeights(16)(proposals, score, clusters.weights)  # [B, K, Tf, 2]
    member = clusters.weights > 0  # [B, K, L]
    flat = proposals.detach().reshape(3, 20, -1)
    for b in range(3):
        for k in range(4):
            lo = flat[b][member[b, k]].min(dim=0).values
            hi = flat[b][member[b, k]].max(dim=0).values
            assert bool((out[b, k].reshape(-1) >= lo - 1e-4).all() and (out[b, k].reshape(-1) <= hi + 1e-4).all())
    out.sum().backward()
    assert proposals.grad is None  # detached: the refinement does not move the proposals through their positions
    assert score.grad is not None and float(score.grad.abs().sum()) > 0


def test_model_with_member_weights_trains_the_scores_on_every_sample() -> None:
    torch.manual_seed(0)
    config = tiny_config(decoder=tiny_decoder(member_weights=True))
    batch = tiny_batch(config, scenes=2, targets=1)
    model = FiMModel(config)
    out = model(batch, generator=torch.Generator().manual_seed(0))
    assert out.member_logits is not None and out.member_logits.shape == out.all_proposals.shape[:2]
    with_ce = model.loss(batch, out)
    off = tiny_config(decoder=tiny_decoder(member_weights=True), loss=LossConfig(member_ce_weight=0.0))
    without = FiMModel(off).loss(batch, out)
    # with equal initial scores the cross-entropy is log L on every sample
    assert with_ce.cls.item() - without.cls.item() == pytest.approx(
        float(torch.log(torch.tensor(out.member_logits.shape[1]))), abs=1e-4
    )
    with_ce.total.backward()
    last = model.member_weights.score[-1].weight
    assert last.grad is not None and float(last.grad.abs().sum()) > 0


def test_without_the_switch_there_is_no_member_head() -> None:
    config = tiny_config()
    model = FiMModel(config)
    assert model.member_weights is None
    batch = tiny_batch(config, scenes=1, targets=1)
    assert model(batch, generator=torch.Generator().manual_seed(0)).member_logits is None


def test_negative_member_weight_is_refused() -> None:
    with pytest.raises(ValueError, match="loss weights"):
        LossConfig(member_ce_weight=-1.0)
