"""Off-road rate: the fraction of predicted points outside the drivable area."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Literal, NamedTuple, TypeAlias

import numpy as np
import numpy.typing as npt
import torch

from ._validation import check_k, check_pred, check_prob
from .accumulator import MetricAccumulator
from .argoverse import argoverse_metrics
from .errors import rank_modes

__all__ = [
    "DrivableArea",
    "DrivableLike",
    "OffroadAccumulator",
    "OffroadResult",
    "OffroadSampleMetrics",
    "offroad_metrics",
]

_CHUNK = 1 << 22  # points x edges per vectorised ray-casting block


def _polygon_inside(points: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """Even-odd ray casting (ray towards +x) of ``points [N, 2]`` against one closed polygon ``[P, 2]``.

    Half-open edge rule ``(yi > y) != (yj > y)``: points exactly on an edge may land on either side.
    """
    inside = np.zeros(len(points), dtype=bool)
    lo, hi = poly.min(axis=0), poly.max(axis=0)
    sel = np.flatnonzero(np.all((points >= lo) & (points <= hi), axis=1))
    if sel.size == 0:
        return inside
    xi, yi = poly[:, 0], poly[:, 1]
    xj, yj = np.roll(xi, -1), np.roll(yi, -1)
    dy = yj - yi
    slope = (xj - xi) / np.where(dy == 0, 1.0, dy)
    step = max(1, _CHUNK // len(poly))
    for s in range(0, sel.size, step):
        idx = sel[s : s + step]
        px, py = points[idx, 0:1], points[idx, 1:2]
        straddle = (yi > py) != (yj > py)  # [n, P]
        x_cross = xi + (py - yi) * slope
        inside[idx] = (np.count_nonzero(straddle & (px < x_cross), axis=1) % 2) == 1
    return inside


class DrivableArea:
    """A drivable area that answers point-membership queries, in the frame of the predictions.

    Three representations:

    * polygons (the constructor): a point is drivable when it is inside any polygon (``fill_rule="union"``) or
      inside an odd number of them (``fill_rule="evenodd"``, so a polygon nested in another is a hole). Membership
      uses vectorised even-odd ray casting in numpy; points exactly on a boundary are undefined (either side).
    * a raster (:meth:`from_raster`): a bool mask, cell ``[r, c]`` covering
      ``x in [x0 + c * res, x0 + (c + 1) * res)``, ``y in [y0 + r * res, y0 + (r + 1) * res)``; points outside the
      raster are not drivable.
    * a callable (:meth:`from_callable`): ``fn(points [N, 2] float64) -> bool [N]``.

    Args:
        polygons: Closed polygons, each ``[P, 2]`` with ``P >= 3`` (the closing vertex need not repeat the first).
        fill_rule: ``"union"`` or ``"evenodd"``.

    Raises:
        ValueError: On a polygon with a wrong shape or non-finite vertices, or an unknown fill rule.
    """

    def __init__(self, polygons: Sequence[npt.ArrayLike], *, fill_rule: Literal["union", "evenodd"] = "union") -> None:
        if fill_rule not in ("union", "evenodd"):
            raise ValueError(f"fill_rule must be 'union' or 'evenodd', got {fill_rule!r}")
        polys = []
        for i, p in enumerate(polygons):
            a = np.asarray(p, dtype=np.float64)
            if a.ndim != 2 or a.shape[1] != 2 or a.shape[0] < 3:
                raise ValueError(f"polygon {i} must have shape [P, 2] with P >= 3, got {a.shape}")
            if not np.isfinite(a).all():
                raise ValueError(f"polygon {i} has non-finite vertices")
            polys.append(a)
        self._polygons: tuple[np.ndarray, ...] = tuple(polys)
        self._fill_rule = fill_rule
        self._fn: Callable[[np.ndarray], np.ndarray] | None = None

    @classmethod
    def from_callable(cls, fn: Callable[[np.ndarray], npt.ArrayLike]) -> DrivableArea:
        """Wrap a membership function ``fn(points [N, 2] float64) -> bool [N]``."""
        if not callable(fn):
            raise ValueError("fn must be callable")
        area = cls(())
        area._fn = lambda pts: np.asarray(fn(pts))
        return area

    @classmethod
    def from_raster(
        cls, mask: npt.ArrayLike, *, origin: tuple[float, float] = (0.0, 0.0), resolution: float = 1.0
    ) -> DrivableArea:
        """A rasterised drivable area.

        Args:
            mask: ``[H, W]`` bool, True where drivable; row index along ``y``, column index along ``x``.
            origin: ``(x0, y0)``, the lower-left corner of cell ``[0, 0]``.
            resolution: Cell size in metres (``> 0``).

        Raises:
            ValueError: On a mask that is not 2-D or a non-positive resolution.
        """
        m = np.asarray(mask).astype(bool)
        if m.ndim != 2:
            raise ValueError(f"mask must have shape [H, W], got {m.shape}")
        if not (resolution > 0 and math.isfinite(resolution)):
            raise ValueError(f"resolution must be a finite number > 0, got {resolution!r}")
        x0, y0 = float(origin[0]), float(origin[1])
        H, W = m.shape

        def lookup(pts: np.ndarray) -> np.ndarray:
            c = np.floor((pts[:, 0] - x0) / resolution)
            r = np.floor((pts[:, 1] - y0) / resolution)
            ok = (r >= 0) & (r < H) & (c >= 0) & (c < W)
            out = np.zeros(len(pts), dtype=bool)
            out[ok] = m[r[ok].astype(np.int64), c[ok].astype(np.int64)]
            return out

        area = cls(())
        area._fn = lookup
        return area

    @property
    def polygons(self) -> tuple[np.ndarray, ...]:
        """The polygons (empty for a raster or callable area)."""
        return self._polygons

    @property
    def is_empty(self) -> bool:
        """True for a polygon area without polygons (treated as "no drivable area known")."""
        return self._fn is None and not self._polygons

    def contains(self, points: npt.ArrayLike) -> np.ndarray:
        """Whether each point is drivable.

        Args:
            points: ``[N, 2]`` points ``(x, y)``.

        Returns:
            ``[N]`` bool.

        Raises:
            ValueError: On a wrong shape, or a callable answering with a wrong shape.
        """
        pts = np.asarray(points, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 2:
            raise ValueError(f"points must have shape [N, 2], got {pts.shape}")
        if self._fn is not None:
            out = np.asarray(self._fn(pts)).astype(bool).reshape(-1)
            if out.shape != (len(pts),):
                raise ValueError(f"the drivable-area callable must return [N]={len(pts)} bools, got {out.shape}")
            return out
        acc = np.zeros(len(pts), dtype=bool)
        for poly in self._polygons:
            ins = _polygon_inside(pts, poly)
            acc = (acc | ins) if self._fill_rule == "union" else (acc ^ ins)
        return acc


DrivableLike: TypeAlias = DrivableArea | Sequence[npt.ArrayLike] | Callable[[np.ndarray], npt.ArrayLike] | None
"""A sample's drivable area: a :class:`DrivableArea`, a list of ``[P, 2]`` polygons, a callable, or None."""


def _as_area(d: DrivableLike) -> DrivableArea | None:
    if d is None:
        return None
    if isinstance(d, DrivableArea):
        area = d
    elif callable(d):
        area = DrivableArea.from_callable(d)
    elif isinstance(d, np.ndarray | torch.Tensor) and np.ndim(d) == 2:
        area = DrivableArea([np.asarray(d)])  # a single [P, 2] polygon
    else:
        area = DrivableArea(d)
    return None if area.is_empty else area


class OffroadSampleMetrics(NamedTuple):
    """Per-sample off-road counts of a batch.

    Attributes:
        offroad_points: ``[B]`` long, evaluated points outside the drivable area (0 when skipped).
        points: ``[B]`` long, evaluated points (``modes x T``; 0 when skipped).
        offroad_modes: ``[B]`` long, evaluated trajectories with at least one off-road point.
        modes: ``[B]`` long, evaluated trajectories.
        rate: ``[B]`` ``offroad_points / points`` (NaN when skipped).
        valid: ``[B]`` bool, the sample was evaluated (it had a drivable area, and for ``modes="best"`` a valid
            future step).
    """

    offroad_points: torch.Tensor
    points: torch.Tensor
    offroad_modes: torch.Tensor
    modes: torch.Tensor
    rate: torch.Tensor
    valid: torch.Tensor


def offroad_metrics(
    pred: torch.Tensor,
    prob: torch.Tensor,
    drivable: Sequence[DrivableLike],
    *,
    k: int | None = 6,
    modes: Literal["topk", "best"] = "topk",
    target: torch.Tensor | None = None,
    target_mask: torch.Tensor | None = None,
) -> OffroadSampleMetrics:
    """Off-road points of the predicted trajectories of each sample.

    Two options for which trajectories are evaluated:

    * ``modes="topk"``: all points of the ``k`` most probable modes (stable sort; all modes when ``K < k`` or
      ``k`` is None). No ground truth needed.
    * ``modes="best"``: the points of the Argoverse best mode (top-k by probability, best by FDE; see
      :func:`argoverse_metrics`); needs ``target`` (and optionally ``target_mask``). Samples without a valid future
      step are skipped.

    All ``T`` predicted steps are evaluated (``target_mask`` only matters for choosing the best mode). Samples whose
    drivable area is None or an empty polygon list are skipped (``valid`` False).

    Args:
        pred: ``[B, K, T, 2]`` predicted trajectories, in the drivable area's frame.
        prob: ``[B, K]`` mode scores; finite and ``>= 0``.
        drivable: ``B`` entries, each a :class:`DrivableArea`, a list of ``[P, 2]`` polygons (or one ``[P, 2]``
            array), a membership callable ``fn(points [N, 2]) -> bool [N]``, or None.
        k: Top-k (None: all modes).
        modes: ``"topk"`` or ``"best"``.
        target: ``[B, T, 2]`` ground truth; required for ``modes="best"``.
        target_mask: Optional ``[B, T]`` bool of valid future steps (``modes="best"`` only).

    Returns:
        :class:`OffroadSampleMetrics`.

    Raises:
        ValueError: On bad shapes, ``prob`` negative or non-finite, ``len(drivable) != B``, an unknown ``modes``, or
            ``modes="best"`` without ``target``.
    """
    k = check_k(k)
    if modes not in ("topk", "best"):
        raise ValueError(f"modes must be 'topk' or 'best', got {modes!r}")
    p = check_pred(pred)
    B = p.shape[0]
    pr = check_prob(prob, B, p.shape[1], p.dtype, p.device)
    if isinstance(drivable, DrivableArea) or len(drivable) != B:
        raise ValueError(f"drivable must be a sequence of {B} drivable areas (one per sample, None to skip)")
    if modes == "best":
        if target is None:
            raise ValueError("modes='best' needs target (the best mode is chosen by FDE)")
        am = argoverse_metrics(p, pr, target, target_mask, k=k)
        sel = am.best_index.clamp(min=0)[:, None]  # [B, 1]
        has_best = am.valid.cpu()
    else:
        sel = rank_modes(pr, k)  # [B, k']
        has_best = torch.ones(B, dtype=torch.bool)
    traj = p.gather(1, sel[:, :, None, None].expand(-1, -1, p.shape[2], 2)).cpu().to(torch.float64).numpy()
    n_modes, T = traj.shape[1], traj.shape[2]
    off_pts = np.zeros(B, dtype=np.int64)
    off_modes = np.zeros(B, dtype=np.int64)
    valid = np.zeros(B, dtype=bool)
    for b in range(B):
        area = _as_area(drivable[b])
        if area is None or not bool(has_best[b]):
            continue
        off = ~area.contains(traj[b].reshape(-1, 2)).reshape(n_modes, T)
        off_pts[b] = off.sum()
        off_modes[b] = off.any(axis=1).sum()
        valid[b] = True
    v = torch.from_numpy(valid)
    pts = torch.from_numpy(valid.astype(np.int64) * n_modes * T)
    offp = torch.from_numpy(off_pts)
    rate = torch.where(v, offp.to(torch.float64) / pts.clamp(min=1), torch.tensor(float("nan"), dtype=torch.float64))
    return OffroadSampleMetrics(
        offroad_points=offp,
        points=pts,
        offroad_modes=torch.from_numpy(off_modes),
        modes=torch.from_numpy(valid.astype(np.int64) * n_modes),
        rate=rate,
        valid=v,
    )


@dataclass(frozen=True)
class OffroadResult:
    """Dataset-level off-road rates.

    Attributes:
        k: Top-k (None: all modes).
        modes: ``"topk"`` or ``"best"``.
        count: Samples evaluated.
        skipped: Samples skipped (no drivable area, or no valid future for ``modes="best"``).
        points: Points evaluated.
        offroad_rate: Pooled fraction of evaluated points that are off-road (``sum off / sum points``).
        offroad_traj_rate: Pooled fraction of evaluated trajectories with any off-road point (nuScenes-devkit-like).
    """

    k: int | None
    modes: str
    count: int
    skipped: int
    points: int
    offroad_rate: float
    offroad_traj_rate: float

    def as_dict(self) -> dict[str, float | int]:
        """Names like ``offroad_6`` / ``offroad-best_6`` for logging."""
        s = ("" if self.modes == "topk" else "-best") + "_" + ("all" if self.k is None else str(self.k))
        return {
            f"offroad{s}": self.offroad_rate,
            f"offroad-traj{s}": self.offroad_traj_rate,
            "offroad_count": self.count,
            "offroad_skipped": self.skipped,
        }


class OffroadAccumulator(MetricAccumulator[OffroadResult]):
    """Accumulates :func:`offroad_metrics` over batches (and DDP ranks).

    State layout: ``[count, skipped, offroad_points, points, offroad_modes, modes]``.

    Args:
        k: Top-k (None: all modes).
        modes: ``"topk"`` or ``"best"``.
    """

    def __init__(self, k: int | None = 6, modes: Literal["topk", "best"] = "topk") -> None:
        super().__init__(6)
        if modes not in ("topk", "best"):
            raise ValueError(f"modes must be 'topk' or 'best', got {modes!r}")
        self.k = check_k(k)
        self.modes: Literal["topk", "best"] = modes

    def _config(self) -> tuple[int | None, str]:
        return (self.k, self.modes)

    def update(
        self,
        pred: torch.Tensor,
        prob: torch.Tensor,
        drivable: Sequence[DrivableLike],
        target: torch.Tensor | None = None,
        target_mask: torch.Tensor | None = None,
    ) -> OffroadSampleMetrics:
        """Add a batch (arguments as :func:`offroad_metrics`); returns its per-sample counts."""
        m = offroad_metrics(pred, prob, drivable, k=self.k, modes=self.modes, target=target, target_mask=target_mask)
        self.add(m)
        return m

    def add(self, m: OffroadSampleMetrics) -> None:
        """Add per-sample counts computed with this accumulator's settings."""
        n = int(m.valid.sum())
        vals = [n, m.valid.numel() - n, int(m.offroad_points.sum()), int(m.points.sum())]
        vals += [int(m.offroad_modes.sum()), int(m.modes.sum())]
        self._add(torch.tensor(vals, dtype=torch.float64))

    def compute(self) -> OffroadResult:
        """Pooled rates (NaN when nothing was evaluated)."""
        c, sk, op, pts, om, md = self._state.tolist()
        return OffroadResult(
            self.k,
            self.modes,
            int(c),
            int(sk),
            int(pts),
            op / pts if pts > 0 else math.nan,
            om / md if md > 0 else math.nan,
        )
