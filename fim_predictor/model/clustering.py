"""Batched, deterministic K-means from ``L`` proposals to ``K`` (differentiable through the cluster means)."""

from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass
class Clusters:
    """K-means result.

    Attributes:
        means: ``[B, K, D]`` cluster means of the (non-detached) points; an empty cluster's mean is its seed
            point. Differentiable w.r.t. the points (assignments are detached).
        sizes: ``[B, K]`` long number of members (0 for an empty cluster).
        assignment: ``[B, L]`` long cluster of each point.
        weights: ``[B, K, L]`` averaging weights (``means = weights @ points``), detached.
    """

    means: torch.Tensor
    sizes: torch.Tensor
    assignment: torch.Tensor
    weights: torch.Tensor

    def average(self, values: torch.Tensor) -> torch.Tensor:
        """Cluster averages of per-point values ``[B, L, ...] -> [B, K, ...]`` with the same weights."""
        b, n = values.shape[:2]
        flat = values.reshape(b, n, -1)  # [B, L, F]
        return torch.bmm(self.weights.to(flat.dtype), flat).view(b, self.weights.shape[1], *values.shape[2:])


def farthest_point_seeds(points: torch.Tensor, k: int) -> torch.Tensor:
    """Deterministic farthest-point seeds.

    First the point nearest the mean of all points, then repeatedly the point farthest from the chosen seeds
    (ties: the lowest index). With ``L < K`` (or duplicate points) seeds repeat.

    Args:
        points: ``[B, L, D]``.
        k: ``K``.

    Returns:
        ``[B, K]`` long point indices.
    """
    b, n, _ = points.shape
    centre = points.mean(dim=1, keepdim=True)  # [B, 1, D]
    first = ((points - centre) ** 2).sum(-1).argmin(dim=1)  # [B]
    seeds = [first]
    rows = torch.arange(b, device=points.device)
    min_d = ((points - points[rows, first][:, None]) ** 2).sum(-1)  # [B, L]
    for _ in range(1, k):
        nxt = min_d.argmax(dim=1)  # [B], first maximum = lowest index on ties
        seeds.append(nxt)
        min_d = torch.minimum(min_d, ((points - points[rows, nxt][:, None]) ** 2).sum(-1))  # [B, L]
    return torch.stack(seeds, dim=1)  # [B, K]


def kmeans(points: torch.Tensor, k: int, *, iterations: int = 10) -> Clusters:
    """Lloyd's K-means on ``points [B, L, D]`` with farthest-point seeds and a fixed number of iterations.

    Deterministic: seeds as in :func:`farthest_point_seeds`, ties in assignment go to the lowest cluster index,
    an empty cluster keeps its previous centre. The iterations run on detached points; the returned means are
    recomputed from the non-detached points with the final (detached) assignment, so gradients reach every point
    through its cluster's mean. An empty cluster (possible with ``L < K`` or duplicates) returns its seed point
    (with gradient) and size 0. Clusters are ordered by size, largest first (stable).

    Args:
        points: ``[B, L, D]``.
        k: ``K >= 1``.
        iterations: Lloyd iterations (``>= 0``).

    Returns:
        :class:`Clusters`.
    """
    if k < 1:
        raise ValueError(f"k must be >= 1, got {k}")
    b, n, _ = points.shape
    x = points.detach()  # [B, L, D]
    seeds = farthest_point_seeds(x, k)  # [B, K]
    rows = torch.arange(b, device=x.device)
    centres = x[rows[:, None], seeds]  # [B, K, D]
    for _ in range(iterations + 1):
        assign = torch.cdist(x, centres).argmin(dim=2)  # [B, L]
        onehot = torch.nn.functional.one_hot(assign, k).to(x.dtype)  # [B, L, K]
        counts = onehot.sum(dim=1)  # [B, K]
        summed = torch.bmm(onehot.transpose(1, 2), x)  # [B, K, D]
        centres = torch.where(counts[..., None] > 0, summed / counts.clamp(min=1)[..., None], centres)  # [B, K, D]
    return _clusters(points, assign, seeds, k)


def _clusters(points: torch.Tensor, assign: torch.Tensor, seeds: torch.Tensor, k: int) -> Clusters:
    """The :class:`Clusters` of an assignment ``[B, L]`` to ``k`` clusters with seed points ``[B, K]``.

    Means from the non-detached points (an empty cluster's is its seed point), clusters ordered by size, largest
    first (stable), the assignment renumbered to that order.
    """
    n = points.shape[1]
    onehot = torch.nn.functional.one_hot(assign, k).to(points.dtype)  # [B, L, K]
    counts = onehot.sum(dim=1)  # [B, K]
    sizes = counts.long()  # [B, K]
    weights = onehot.transpose(1, 2) / counts.clamp(min=1)[..., None]  # [B, K, L]
    seed_onehot = torch.nn.functional.one_hot(seeds, n).to(points.dtype)  # [B, K, L]
    weights = torch.where(counts[..., None] > 0, weights, seed_onehot)  # [B, K, L]
    order = torch.sort(sizes, dim=1, descending=True, stable=True).indices  # [B, K]
    weights = weights.gather(1, order[..., None].expand(-1, -1, n))  # [B, K, L]
    sizes = sizes.gather(1, order)  # [B, K]
    rank = torch.argsort(order, dim=1)  # [B, K]: old cluster -> new position
    assign = rank.gather(1, assign)  # [B, L]
    means = torch.bmm(weights, points)  # [B, K, D]
    return Clusters(means=means, sizes=sizes, assignment=assign, weights=weights)


def nms_clusters(points: torch.Tensor, k: int, *, radius: float) -> Clusters:
    """Greedy density-based selection of ``K`` modes (as MTR's NMS over its intention predictions), then clusters.

    K-means splits a unimodal cloud of proposals into ``K`` near-duplicate clusters of similar size, so the mass
    of the one likely future is spread over several modes. Here the modes are picked by endpoint density instead:

    1. every point's density is the number of points whose endpoint (the last two coordinates) lies within
       ``radius`` metres of its own;
    2. repeatedly the densest point not yet picked or suppressed becomes a seed and every point within ``radius`` of
       it is suppressed; once every point is picked or suppressed, the remaining seeds are the points farthest
       (endpoint) from the seeds so far;
    3. every point joins its nearest seed of step 2's density picks (whole trajectories, as K-means); a mode is the
       mean of its members. The farthest-point seeds keep no members (size 0): they are the alternatives furthest
       from everything else, with the smallest share, and do not split the dense modes.

    So a dominant future gets one mode with most of the points (a large share, the size prior of the score head),
    and the other modes are the distinct alternatives. Deterministic (ties: the lowest index); differentiable
    through the means as :func:`kmeans`; clusters ordered by size, largest first (stable).

    Args:
        points: ``[B, L, D]``, ``D = 2 Tf`` (the endpoint is ``points[..., -2:]``).
        k: ``K >= 1``.
        radius: Metres between endpoints within which a seed suppresses a point (> 0).

    Returns:
        :class:`Clusters`.
    """
    if k < 1:
        raise ValueError(f"k must be >= 1, got {k}")
    if not radius > 0:
        raise ValueError(f"radius must be > 0, got {radius}")
    b, n, _ = points.shape
    x = points.detach()  # [B, L, D]
    ends = x[..., -2:]  # [B, L, 2]
    gap = torch.cdist(ends, ends)  # [B, L, L]
    near = gap <= radius  # [B, L, L]
    density = near.sum(-1).to(x.dtype)  # [B, L]
    # the lowest index wins ties: a tiny decreasing bonus below one count
    density = density - torch.arange(n, device=x.device, dtype=x.dtype) / (2.0 * n)  # [B, L]
    rows = torch.arange(b, device=x.device)
    free = torch.ones(b, n, dtype=torch.bool, device=x.device)  # [B, L] neither picked nor suppressed
    picked = torch.zeros(b, n, dtype=torch.bool, device=x.device)  # [B, L]
    nearest = torch.full((b, n), float("inf"), dtype=x.dtype, device=x.device)  # [B, L] endpoint gap to seeds
    seeds, primary = [], []
    for _ in range(k):
        dense = torch.where(free, density, torch.full_like(density, -1.0)).argmax(dim=1)  # [B]
        far = torch.where(picked, torch.full_like(nearest, -1.0), nearest).argmax(dim=1)  # [B]
        left = free.any(dim=1)  # [B]
        seed = torch.where(left, dense, far)  # [B]
        seeds.append(seed)
        primary.append(left)
        picked[rows, seed] = True
        free &= ~near[rows, seed]  # [B, L]
        free[rows, seed] = False
        nearest = torch.minimum(nearest, gap[rows, seed])  # [B, L]
    seeds_t = torch.stack(seeds, dim=1)  # [B, K]
    centres = x[rows[:, None], seeds_t]  # [B, K, D]
    own = torch.stack(primary, dim=1)  # [B, K] picked by density (the first always is)
    dist = torch.cdist(x, centres).masked_fill(~own[:, None], float("inf"))  # [B, L, K]
    assign = dist.argmin(dim=2)  # [B, L]
    return _clusters(points, assign, seeds_t, k)
