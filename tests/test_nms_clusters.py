"""Density-based mode selection (decoder.clustering = "nms") against K-means, and in the model."""

from __future__ import annotations

import pytest
import torch
from test_model_support import one_torch_thread, tiny_batch, tiny_config, tiny_decoder  # noqa: F401

from fim_predictor.model.clustering import kmeans, nms_clusters
from fim_predictor.model.fim import FiMModel


def cloud(seed: int = 0) -> torch.Tensor:
    """``[1, 40, 4]`` two-step trajectories: 37 endpoints within about 1 m of (30, 0), 3 far to the left."""
    g = torch.Generator().manual_seed(seed)
    main = torch.tensor([30.0, 0.0]) + 0.3 * torch.randn(37, 2, generator=g)
    side = torch.tensor([[20.0, 10.0 + 8.0 * i] for i in range(3)])
    ends = torch.cat([main, side])  # [40, 2]
    return torch.cat([ends / 2, ends], dim=-1)[None]  # [1, 40, 4]


def test_a_dominant_future_keeps_one_mode_where_kmeans_splits_it() -> None:
    points = cloud()
    nms = nms_clusters(points, 6, radius=2.0)
    km = kmeans(points, 6)
    assert int(nms.sizes.sum()) == 40 and int(nms.sizes[0, 0]) == 37  # every member of the cloud in one mode
    assert int(km.sizes[0, 0]) < 37  # K-means spends several modes on the cloud
    torch.testing.assert_close(nms.means[0, 0, -2:], points[0, :37, -2:].mean(0))
    assert bool((nms.sizes[:, :-1] >= nms.sizes[:, 1:]).all())  # largest first
    torch.testing.assert_close(nms.average(points), nms.means)


def test_nms_clusters_is_deterministic_differentiable_and_checks_its_arguments() -> None:
    points = cloud(1).requires_grad_(True)
    a, b = nms_clusters(points, 6, radius=2.0), nms_clusters(points, 6, radius=2.0)
    assert torch.equal(a.means, b.means) and torch.equal(a.assignment, b.assignment)
    a.means.sum().backward()
    assert points.grad is not None and bool((points.grad != 0).any())
    few = nms_clusters(cloud()[:, :3], 6, radius=2.0)  # L < K: seeds repeat, sizes still sum to L
    assert few.means.shape == (1, 6, 4) and int(few.sizes.sum()) == 3
    with pytest.raises(ValueError, match="radius"):
        nms_clusters(points, 6, radius=0.0)
    with pytest.raises(ValueError, match="k must be"):
        nms_clusters(points, 0, radius=1.0)
    with pytest.raises(ValueError, match="clustering must be"):
        tiny_decoder(clustering="dbscan")


def test_the_model_trains_with_nms_modes() -> None:
    torch.manual_seed(0)
    config = tiny_config(decoder=tiny_decoder(clustering="nms", nms_radius=1.0))
    model = FiMModel(config)
    batch = tiny_batch(config, scenes=2, targets=1)
    out = model(batch, generator=torch.Generator().manual_seed(0))
    assert out.trajectories.shape[:2] == (2, 3) and int(out.cluster_sizes.sum()) == 2 * out.all_proposals.shape[1]
    model.loss(batch, out).total.backward()
    assert torch.isfinite(model.loss(batch, model(batch, generator=torch.Generator().manual_seed(0))).total)
