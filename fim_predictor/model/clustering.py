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
    sizes = counts.long()  # [B, K]
    weights = onehot.transpose(1, 2) / counts.clamp(min=1)[..., None]  # [B, K, L]
    seed_onehot = torch.nn.functional.one_hot(seeds, n).to(x.dtype)  # [B, K, L]
    weights = torch.where(counts[..., None] > 0, weights, seed_onehot)  # [B, K, L]
    order = torch.sort(sizes, dim=1, descending=True, stable=True).indices  # [B, K]
    weights = weights.gather(1, order[..., None].expand(-1, -1, n))  # [B, K, L]
    sizes = sizes.gather(1, order)  # [B, K]
    rank = torch.argsort(order, dim=1)  # [B, K]: old cluster -> new position
    assign = rank.gather(1, assign)  # [B, L]
    means = torch.bmm(weights.to(points.dtype), points)  # [B, K, D]
    return Clusters(means=means, sizes=sizes, assignment=assign, weights=weights)
