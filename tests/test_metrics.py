"""Hand-computed and property tests of fim_predictor.metrics (fast)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from fim_predictor.metrics import (
    ArgoverseAccumulator,
    CalibrationAccumulator,
    DrivableArea,
    NuScenesAccumulator,
    OffroadAccumulator,
    argoverse_metrics,
    calibration_bins,
    calibration_samples,
    expected_calibration_error,
    format_table,
    mode_errors,
    nuscenes_metrics,
    offroad_metrics,
    rank_modes,
)

F64 = torch.float64


def two_by_three() -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """2 samples x 3 modes x 2 steps; per-mode errors are worked out in the comments."""
    target = torch.tensor([[[0.0, 0.0], [10.0, 0.0]], [[0.0, 0.0], [0.0, 0.0]]], dtype=F64)
    pred = torch.tensor(
        [
            [
                [[0.0, 1.0], [10.0, 3.0]],  # errors 1, 3   -> ADE 2.0,  FDE 3.0, max 3
                [[0.0, 0.0], [10.0, 1.0]],  # errors 0, 1   -> ADE 0.5,  FDE 1.0, max 1
                [[0.0, 4.0], [10.0, 0.5]],  # errors 4, 0.5 -> ADE 2.25, FDE 0.5, max 4
            ],
            [
                [[3.0, 4.0], [3.0, 4.0]],  # errors 5, 5  -> ADE 5.0, FDE 5.0, max 5
                [[0.0, 0.0], [0.0, 2.0]],  # errors 0, 2  -> ADE 1.0, FDE 2.0, max 2 (exactly)
                [[6.0, 8.0], [0.0, 3.0]],  # errors 10, 3 -> ADE 6.5, FDE 3.0, max 10
            ],
        ],
        dtype=F64,
    )
    prob = torch.tensor([[0.5, 0.3, 0.2], [1.0, 1.0, 2.0]], dtype=F64)  # sample 1 does not sum to 1
    return pred, prob, target


def test_mode_errors_hand() -> None:
    pred, _, target = two_by_three()
    e = mode_errors(pred, target)
    torch.testing.assert_close(e.ade, torch.tensor([[2.0, 0.5, 2.25], [5.0, 1.0, 6.5]], dtype=F64))
    torch.testing.assert_close(e.fde, torch.tensor([[3.0, 1.0, 0.5], [5.0, 2.0, 3.0]], dtype=F64))
    torch.testing.assert_close(e.max_error, torch.tensor([[3.0, 1.0, 4.0], [5.0, 2.0, 10.0]], dtype=F64))
    assert e.valid.all()


def test_argoverse_hand_k2() -> None:
    pred, prob, target = two_by_three()
    m = argoverse_metrics(pred, prob, target, k=2)
    # s0: keep m0, m1 (p 0.625, 0.375); best by FDE m1.  s1: ranked m2 (2), m0 (1), m1 (1) -> keep m2, m0
    # (p 2/3, 1/3); best m2 (FDE 3 < 5).
    assert m.best_index.tolist() == [1, 2]
    assert m.top_index.tolist() == [0, 2]
    torch.testing.assert_close(m.min_ade, torch.tensor([0.5, 6.5], dtype=F64))
    torch.testing.assert_close(m.min_fde, torch.tensor([1.0, 3.0], dtype=F64))
    assert m.miss.tolist() == [False, True]
    torch.testing.assert_close(m.p_best, torch.tensor([0.375, 2 / 3], dtype=F64))
    torch.testing.assert_close(m.p_top, torch.tensor([0.625, 2 / 3], dtype=F64))
    torch.testing.assert_close(m.brier, torch.tensor([0.390625, 1 / 9], dtype=F64))
    torch.testing.assert_close(m.brier_min_fde, torch.tensor([1.390625, 3 + 1 / 9], dtype=F64))
    torch.testing.assert_close(m.brier_min_ade, torch.tensor([0.890625, 6.5 + 1 / 9], dtype=F64))
    torch.testing.assert_close(m.p_min_fde, torch.tensor([1 - math.log(0.375), 3 - math.log(2 / 3)], dtype=F64))
    torch.testing.assert_close(m.p_min_ade, torch.tensor([0.5 - math.log(0.375), 6.5 - math.log(2 / 3)], dtype=F64))


def test_argoverse_hand_k3_and_mr_boundary() -> None:
    pred, prob, target = two_by_three()
    m = argoverse_metrics(pred, prob, target, k=3)
    # s0: best m2 (FDE 0.5), p 0.2.  s1: p (0.25, 0.25, 0.5), best m1 with FDE exactly 2.0 -> not a miss (strict >).
    assert m.best_index.tolist() == [2, 1]
    torch.testing.assert_close(m.min_ade, torch.tensor([2.25, 1.0], dtype=F64))
    torch.testing.assert_close(m.min_fde, torch.tensor([0.5, 2.0], dtype=F64))
    assert m.miss.tolist() == [False, False]
    torch.testing.assert_close(m.brier, torch.tensor([0.64, 0.5625], dtype=F64))
    torch.testing.assert_close(m.brier_min_fde, torch.tensor([1.14, 2.5625], dtype=F64))
    # p-minFDE floors p at 0.05
    low = argoverse_metrics(pred, torch.tensor([[1.0, 0.0, 0.0], [1.0, 0, 0]], dtype=F64), target, k=3)
    torch.testing.assert_close(low.p_min_fde, low.min_fde - math.log(0.05))


def test_nuscenes_hand_independent_minima_and_mr_boundary() -> None:
    pred, prob, target = two_by_three()
    m = nuscenes_metrics(pred, prob, target, ks=(3, 1, 2))
    assert m.ks == (1, 2, 3)
    # s0 ranked m0, m1, m2; s1 ranked m2, m0, m1
    torch.testing.assert_close(m.min_ade, torch.tensor([[2.0, 0.5, 0.5], [6.5, 5.0, 1.0]], dtype=F64))
    torch.testing.assert_close(m.min_fde, torch.tensor([[3.0, 1.0, 0.5], [3.0, 3.0, 2.0]], dtype=F64))
    # s1 top-3: m1's max error is exactly 2.0 -> still a miss (>=), while Argoverse k=3 says not a miss.
    assert m.miss.tolist() == [[True, False, False], [True, True, True]]
    # independent minima: s0 k=3 minADE 0.5 (mode 1) vs Argoverse minADE 2.25 (ADE of the min-FDE mode 2)
    a = argoverse_metrics(pred, prob, target, k=3)
    assert float(m.min_ade[0, 2]) == 0.5 and float(a.min_ade[0]) == 2.25


def test_miss_threshold_boundary_exactly_two_metres() -> None:
    target = torch.zeros(1, 3, 2, dtype=F64)
    pred = torch.zeros(1, 1, 3, 2, dtype=F64)
    pred[0, 0, -1] = torch.tensor([1.2, 1.6], dtype=F64)  # |(1.2, 1.6)| = 2.0 exactly in float64
    assert float(torch.linalg.vector_norm(pred[0, 0, -1])) == 2.0
    prob = torch.ones(1, 1, dtype=F64)
    assert not bool(argoverse_metrics(pred, prob, target, k=1).miss[0])
    assert bool(nuscenes_metrics(pred, prob, target, ks=(1,)).miss[0, 0])
    pred[0, 0, -1, 0] = 1.19  # just inside
    assert not bool(nuscenes_metrics(pred, prob, target, ks=(1,)).miss[0, 0])


def test_probability_ties_keep_earlier_mode() -> None:
    prob = torch.tensor([[0.2, 0.4, 0.4, 0.0, 0.4]])
    assert rank_modes(prob, 2).tolist() == [[1, 2]]
    assert rank_modes(prob).tolist() == [[1, 2, 4, 0, 3]]
    target = torch.zeros(1, 2, 2)
    pred = torch.zeros(1, 5, 2, 2)
    pred[0, :, :, 0] = torch.tensor([0.0, 5.0, 1.0, 0.0, 0.5])[:, None]  # mode 2 would win, but k=1 keeps mode 1
    m = argoverse_metrics(pred, prob, target, k=1)
    assert m.best_index.tolist() == [1] and m.top_index.tolist() == [1]
    assert float(m.p_best[0]) == 1.0 and float(m.brier[0]) == 0.0
    m2 = argoverse_metrics(pred, prob, target, k=2)  # keeps modes 1, 2 (not 4)
    assert m2.best_index.tolist() == [2]
    torch.testing.assert_close(m2.p_best, torch.tensor([0.5]))


def test_fde_ties_earlier_mode_wins() -> None:
    target = torch.zeros(2, 2, 2)
    pred = torch.zeros(2, 3, 2, 2)
    pred[:, :, -1, 0] = torch.tensor([1.0, 1.0, 3.0])  # modes 0 and 1 tie on FDE
    pred[:, 1, 0, 0] = 2.0  # mode 1 has a larger ADE
    # sample 0: mode 1 more probable -> ranked first -> wins the tie; sample 1: equal probs -> mode 0 wins
    prob = torch.tensor([[0.3, 0.6, 0.1], [0.4, 0.4, 0.2]])
    m = argoverse_metrics(pred, prob, target, k=3)
    assert m.best_index.tolist() == [1, 0]
    torch.testing.assert_close(m.min_ade, torch.tensor([1.5, 0.5]))
    torch.testing.assert_close(m.p_best, torch.tensor([0.6, 0.4]))


def test_k_larger_than_modes_uses_all() -> None:
    pred, prob, target = two_by_three()
    a, b, c = (argoverse_metrics(pred, prob, target, k=k) for k in (3, 6, None))
    for x, y in ((a, b), (a, c)):
        for f in ("min_ade", "min_fde", "brier_min_fde", "p_best", "best_index"):
            torch.testing.assert_close(getattr(x, f), getattr(y, f))
    n = nuscenes_metrics(pred, prob, target, ks=(3, 10))
    torch.testing.assert_close(n.min_ade[:, 0], n.min_ade[:, 1])
    assert n.miss[:, 0].tolist() == n.miss[:, 1].tolist()


def test_renormalisation_and_all_zero_probabilities() -> None:
    pred, prob, target = two_by_three()
    m1 = argoverse_metrics(pred, prob, target, k=3)
    m2 = argoverse_metrics(pred, prob * 7.0, target, k=3)  # scale-invariant after renormalisation
    torch.testing.assert_close(m1.brier_min_fde, m2.brier_min_fde)
    z = argoverse_metrics(pred, torch.zeros(2, 3, dtype=F64), target, k=2)
    # all zero: stable sort keeps modes 0, 1, uniform 0.5 each; best by FDE is mode 1 in both samples
    assert z.best_index.tolist() == [1, 1] and z.top_index.tolist() == [0, 0]
    torch.testing.assert_close(z.p_best, torch.tensor([0.5, 0.5], dtype=F64))
    torch.testing.assert_close(z.brier, torch.tensor([0.25, 0.25], dtype=F64))


@pytest.mark.parametrize("bad", [-0.1, float("nan"), float("inf")])
def test_invalid_probability_raises(bad: float) -> None:
    pred, prob, target = two_by_three()
    prob[0, 1] = bad
    for fn in (argoverse_metrics, nuscenes_metrics):
        with pytest.raises(ValueError, match="prob"):
            fn(pred, prob, target)
    with pytest.raises(ValueError, match="prob"):
        ArgoverseAccumulator().update(pred, prob, target)


def test_bad_shapes_raise() -> None:
    pred, prob, target = two_by_three()
    with pytest.raises(ValueError, match="prob"):
        argoverse_metrics(pred, prob[:, :2], target)
    with pytest.raises(ValueError, match="target"):
        argoverse_metrics(pred, prob, target[:, :1])
    with pytest.raises(ValueError, match="pred"):
        argoverse_metrics(pred[0], prob, target)
    with pytest.raises(ValueError, match="target_mask"):
        argoverse_metrics(pred, prob, target, torch.ones(2, 2))
    with pytest.raises(ValueError, match="k"):
        argoverse_metrics(pred, prob, target, k=0)
    nan_pred = pred.clone()
    nan_pred[0, 0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="pred"):
        argoverse_metrics(nan_pred, prob, target)


def test_target_mask_partial_and_empty() -> None:
    target = torch.tensor([[[0.0, 0.0], [0.0, 0.0], [float("nan"), float("nan")]]] * 2, dtype=F64)
    mask = torch.tensor([[True, True, False], [False, False, False]])
    pred = torch.zeros(2, 2, 3, 2, dtype=F64)
    pred[:, 0, :, 1] = torch.tensor([1.0, 3.0, 100.0], dtype=F64)  # ADE over 2 valid steps 2.0, FDE at step 1 = 3
    pred[:, 1, :, 1] = torch.tensor([4.0, 2.5, 0.0], dtype=F64)  # ADE 3.25, FDE 2.5
    prob = torch.tensor([[0.5, 0.5]] * 2, dtype=F64)
    e = mode_errors(pred, target, mask)
    torch.testing.assert_close(e.ade[0], torch.tensor([2.0, 3.25], dtype=F64))
    torch.testing.assert_close(e.fde[0], torch.tensor([3.0, 2.5], dtype=F64))
    torch.testing.assert_close(e.max_error[0], torch.tensor([3.0, 4.0], dtype=F64))
    assert e.valid.tolist() == [True, False] and torch.isnan(e.ade[1]).all()
    m = argoverse_metrics(pred, prob, target, mask, k=2)
    assert m.best_index.tolist() == [1, -1] and m.valid.tolist() == [True, False]
    assert float(m.min_ade[0]) == 3.25 and math.isnan(float(m.min_fde[1])) and not bool(m.miss[1])
    acc = ArgoverseAccumulator(k=2)
    acc.update(pred, prob, target, mask)
    r = acc.compute()
    assert (r.count, r.excluded) == (1, 1)
    assert r.min_ade == 3.25 and r.min_fde == 2.5 and r.miss_rate == 1.0
    n = NuScenesAccumulator(ks=(1, 2))
    n.update(pred, prob, target, mask)
    rn = n.compute()
    assert (rn.count, rn.excluded) == (1, 1)
    assert rn.at(2) == (2.0, 2.5, 1.0)  # independent minima: ADE of mode 0, FDE of mode 1; both max >= 2
    with pytest.raises(ValueError, match="target"):  # NaN at a valid step
        argoverse_metrics(pred, prob, target)


def random_batch(B: int, K: int = 6, T: int = 12, seed: int = 0) -> tuple[torch.Tensor, ...]:
    g = torch.Generator().manual_seed(seed)
    target = torch.cumsum(torch.randn(B, T, 2, generator=g), dim=1)
    pred = target[:, None] + torch.randn(B, K, T, 2, generator=g) * 1.5
    prob = torch.rand(B, K, generator=g)
    mask = torch.rand(B, T, generator=g) > 0.2
    mask[:3] = False  # a few samples with no valid future
    return pred, prob, target, mask


def _accumulators() -> list:
    return [ArgoverseAccumulator(k=6), ArgoverseAccumulator(k=1), NuScenesAccumulator(ks=(1, 5, 10))]


def test_accumulator_equals_one_shot_and_merge() -> None:
    pred, prob, target, mask = random_batch(40)
    whole = _accumulators()
    for a in whole:
        a.update(pred, prob, target, mask)
    chunks = [slice(0, 7), slice(7, 25), slice(25, 40)]
    parts = [_accumulators() for _ in chunks]
    for accs, s in zip(parts, chunks, strict=True):
        for a in accs:
            a.update(pred[s], prob[s], target[s], mask[s])
    seq = _accumulators()
    for s in chunks:
        for a in seq:
            a.update(pred[s], prob[s], target[s], mask[s])
    merged = parts[0]
    for other in parts[1:]:
        for a, b in zip(merged, other, strict=True):
            assert a.merge(b) is a
    for w, s, m in zip(whole, seq, merged, strict=True):
        torch.testing.assert_close(w.state, s.state, rtol=1e-12, atol=1e-12)
        torch.testing.assert_close(w.state, m.state, rtol=1e-12, atol=1e-12)
    r = whole[0].compute()
    assert r.count == 37 and r.excluded == 3
    one = argoverse_metrics(pred, prob, target, mask, k=6)
    assert r.min_fde == pytest.approx(float(one.min_fde[one.valid].double().mean()), rel=1e-6)
    assert r.miss_rate == pytest.approx(float(one.miss[one.valid].double().mean()), rel=1e-12)
    with pytest.raises(ValueError, match="settings"):
        whole[0].merge(whole[1])
    with pytest.raises(ValueError, match="merge"):
        whole[0].merge(whole[2])
    whole[0].reset()
    assert whole[0].compute().count == 0 and math.isnan(whole[0].compute().min_ade)


def test_all_reduce_without_distributed_is_noop() -> None:
    pred, prob, target, mask = random_batch(10)
    a = ArgoverseAccumulator()
    a.update(pred, prob, target, mask)
    before = a.state
    assert a.all_reduce() is a
    torch.testing.assert_close(a.state, before)


SQUARE = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0], [0.0, 10.0]])


def test_drivable_area_square_raster_callable_hole() -> None:
    pts = np.array([[5.0, 5.0], [-1.0, 5.0], [11.0, 5.0], [5.0, -0.5], [5.0, 10.5], [0.1, 9.9], [20, 20]])
    expected = [True, False, False, False, False, True, False]
    assert DrivableArea([SQUARE]).contains(pts).tolist() == expected
    assert DrivableArea([SQUARE[::-1]]).contains(pts).tolist() == expected  # orientation does not matter
    raster = DrivableArea.from_raster(np.ones((10, 10), bool), origin=(0.0, 0.0), resolution=1.0)
    assert raster.contains(pts).tolist() == expected
    fn = DrivableArea.from_callable(lambda p: (p[:, 0] > 0) & (p[:, 0] < 10) & (p[:, 1] > 0) & (p[:, 1] < 10))
    assert fn.contains(pts).tolist() == expected
    hole = SQUARE * 0.2 + 4.0  # [4, 6]^2
    union = DrivableArea([SQUARE, hole])
    evenodd = DrivableArea([SQUARE, hole], fill_rule="evenodd")
    assert union.contains(pts[:1]).tolist() == [True] and evenodd.contains(pts[:1]).tolist() == [False]
    tri = DrivableArea([np.array([[0.0, 0.0], [4.0, 0.0], [0.0, 4.0]])])
    assert tri.contains(np.array([[1.0, 1.0], [2.5, 2.5], [-1, 1]])).tolist() == [True, False, False]
    with pytest.raises(ValueError, match="polygon"):
        DrivableArea([np.zeros((2, 2))])


def test_offroad_topk_and_best() -> None:
    T = 4
    target = torch.tensor([[[1.0, 1.0]] * T] * 3)
    pred = torch.zeros(3, 3, T, 2)
    pred[:, 0] = torch.tensor([[1.0, 1.0], [2.0, 2.0], [3.0, 3.0], [4.0, 4.0]])  # all on road, FDE far
    pred[:, 1] = torch.tensor([[1.0, 1.0], [-1.0, 1.0], [12.0, 1.0], [1.0, 1.0]])  # 2 off, FDE 0 -> best
    pred[:, 2] = torch.tensor([[-5.0, 1.0]] * T)  # all off
    prob = torch.tensor([[0.5, 0.3, 0.2]] * 3)
    drivable = [[SQUARE], DrivableArea([SQUARE]), None]
    m = offroad_metrics(pred, prob, drivable, k=2)
    assert m.valid.tolist() == [True, True, False]
    assert m.offroad_points.tolist() == [2, 2, 0] and m.points.tolist() == [8, 8, 0]
    assert m.offroad_modes.tolist() == [1, 1, 0] and m.modes.tolist() == [2, 2, 0]
    torch.testing.assert_close(m.rate[:2], torch.tensor([0.25, 0.25], dtype=F64))
    m3 = offroad_metrics(pred, prob, drivable, k=3)
    assert m3.offroad_points.tolist() == [6, 6, 0]
    b = offroad_metrics(pred, prob, drivable, k=3, modes="best", target=target)
    assert b.offroad_points.tolist() == [2, 2, 0] and b.points.tolist() == [4, 4, 0]
    acc = OffroadAccumulator(k=3)
    acc.update(pred, prob, drivable)
    r = acc.compute()
    assert (r.count, r.skipped, r.points) == (2, 1, 24)
    assert r.offroad_rate == 0.5 and r.offroad_traj_rate == 2 / 3
    with pytest.raises(ValueError, match="target"):
        offroad_metrics(pred, prob, drivable, modes="best")
    with pytest.raises(ValueError, match="drivable"):
        offroad_metrics(pred, prob, drivable[:2])


def test_ece_constructed_bins() -> None:
    conf = torch.tensor([0.05, 0.15, 0.15, 0.95])
    hit = torch.tensor([False, True, False, True])
    r = expected_calibration_error(conf, hit, n_bins=10)
    # bin 0: conf .05 acc 0 (gap .05, n 1); bin 1: conf .15 acc .5 (gap .35, n 2); bin 9: conf .95 acc 1 (gap .05)
    assert r.ece == pytest.approx((0.05 + 2 * 0.35 + 0.05) / 4)
    assert r.mce == pytest.approx(0.35)
    assert [b.count for b in r.bins] == [1, 2, 0, 0, 0, 0, 0, 0, 0, 1]
    assert r.bins[1].accuracy == 0.5 and math.isnan(r.bins[2].confidence)
    assert "| [0.10, 0.20) | 2 |" in r.reliability_table()
    # edges: left-closed bins, 1.0 in the last bin, float32 0.7 lands in [0.7, 0.8)
    edges = torch.tensor([0.0, 0.1, 0.7, 0.99, 1.0], dtype=torch.float32)
    assert calibration_bins(edges, 10).tolist() == [0, 1, 7, 9, 9]
    with pytest.raises(ValueError, match="confidence"):
        expected_calibration_error(torch.tensor([1.5]), torch.tensor([True]))


def test_calibration_samples_and_accumulator() -> None:
    pred, prob, target = two_by_three()
    s = calibration_samples(pred, prob, target, k=2)
    # k=2: s0 top mode 0 (p .625) but best is mode 1 -> miss; s1 top mode 2 (p 2/3) is best -> hit
    torch.testing.assert_close(s.confidence, torch.tensor([0.625, 2 / 3], dtype=F64))
    assert s.hit.tolist() == [False, True]
    w = calibration_samples(pred, prob, target, k=2, event="within_threshold")
    assert w.hit.tolist() == [False, False]  # top-mode FDEs 3.0 and 3.0 > 2
    acc = CalibrationAccumulator(k=2, n_bins=10)
    acc.update(pred, prob, target)
    r = acc.compute()
    assert r.count == 2 and [b.count for b in r.bins][6] == 2
    assert r.ece == pytest.approx(abs(0.5 - (0.625 + 2 / 3) / 2))
    other = CalibrationAccumulator(k=2, n_bins=10)
    other.update(pred, prob, target)
    assert acc.merge(other).compute().ece == pytest.approx(r.ece)


def test_format_table_and_as_dict() -> None:
    pred, prob, target, mask = random_batch(16)
    a = ArgoverseAccumulator(k=6)
    n = NuScenesAccumulator(ks=(1, 5))
    a.update(pred, prob, target, mask)
    n.update(pred, prob, target, mask)
    ra, rn = a.compute(), n.compute()
    d = ra.as_dict()
    assert list(d)[:3] == ["minADE_6", "minFDE_6", "MR_6"] and d["count"] == 13
    table = format_table({"av2": ra, "nusc": rn, "both": {**ra.as_dict(), **rn.as_dict()}})
    lines = table.splitlines()
    assert lines[0].startswith("| name | minADE_6 | minFDE_6 | MR_6 |")
    assert len(lines) == 5 and lines[1].startswith("|---|")
    assert lines[2].split("|")[2].strip() == f"{ra.min_ade:.4f}"
    assert "| - |" in lines[3]  # nuScenes row has no minADE_6
    assert "minADE_1" in lines[0] and "| 13 |" in lines[2]


def test_float32_matches_float64() -> None:
    pred, prob, target, mask = random_batch(20)
    m32 = argoverse_metrics(pred, prob, target, mask)
    m64 = argoverse_metrics(pred.double(), prob.double(), target.double(), mask)
    v = m64.valid
    torch.testing.assert_close(m32.min_fde[v].double(), m64.min_fde[v], rtol=1e-5, atol=1e-5)
    assert m32.min_fde.dtype == torch.float32


def test_against_av2_per_mode() -> None:
    av2_metrics = pytest.importorskip("av2.datasets.motion_forecasting.eval.metrics")
    pred, prob, target, _ = random_batch(25, K=6, T=60, seed=3)
    prob = prob / prob.sum(dim=1, keepdim=True)
    pred, prob, target = pred.double(), prob.double(), target.double()
    e = mode_errors(pred, target)
    for b in range(pred.shape[0]):
        P, G, p = pred[b].numpy(), target[b].numpy(), prob[b].numpy()
        np.testing.assert_allclose(e.ade[b].numpy(), av2_metrics.compute_ade(P, G), rtol=1e-10)
        np.testing.assert_allclose(e.fde[b].numpy(), av2_metrics.compute_fde(P, G), rtol=1e-10)
        np.testing.assert_array_equal(e.fde[b].numpy() > 2.0, av2_metrics.compute_is_missed_prediction(P, G))
        # the leaderboard recipe on all 6 modes = av2 per-mode values at our best mode
        m = argoverse_metrics(pred[b : b + 1], prob[b : b + 1], target[b : b + 1], k=6)
        j = int(m.best_index[0])
        brier_fde = av2_metrics.compute_brier_fde(P, G, p, normalize=True)
        assert float(m.brier_min_fde[0]) == pytest.approx(float(brier_fde[j]), rel=1e-10)
        assert float(m.min_fde[0]) == pytest.approx(float(av2_metrics.compute_fde(P, G).min()), rel=1e-12)
        assert bool(m.miss[0]) == bool(av2_metrics.compute_is_missed_prediction(P, G)[j])


def _reference_sample(P: np.ndarray, p: np.ndarray, G: np.ndarray, k: int) -> tuple[float, ...]:
    """Loop-based leaderboard recipe (av2 per-mode formulas, python's stable sorted, strict < scan)."""
    order = sorted(range(len(p)), key=lambda i: -p[i])[:k]
    kept = np.array([p[i] for i in order])
    kept = kept / kept.sum() if kept.sum() > 0 else np.full(len(kept), 1 / len(kept))
    best, best_fde = 0, math.inf
    for r, i in enumerate(order):
        fde = float(np.linalg.norm(P[i, -1] - G[-1]))
        if fde < best_fde:
            best, best_fde = r, fde
    ade = float(np.linalg.norm(P[order[best]] - G, axis=-1).mean())
    pb = kept[best]
    return ade, best_fde, float(best_fde > 2.0), best_fde + (1 - pb) ** 2, order[best]


def _reference_nuscenes(P: np.ndarray, p: np.ndarray, G: np.ndarray, k: int) -> tuple[float, float, float]:
    order = sorted(range(len(p)), key=lambda i: -p[i])[:k]
    err = np.linalg.norm(P[order] - G, axis=-1)
    return float(err.mean(1).min()), float(err[:, -1].min()), float((err.max(1) >= 2.0).all())


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_against_loop_reference_with_ties(seed: int) -> None:
    pred, prob, target, _ = random_batch(30, K=6, T=8, seed=seed)
    pred, prob, target = pred.double(), prob.double(), target.double()
    prob = torch.round(prob * 3) / 3  # many probability ties (and some zero rows)
    prob[:2] = 0.0
    pred[5:10, 3] = pred[5:10, 1]  # FDE ties between modes 1 and 3
    for k in (1, 3, 6, 8):
        m = argoverse_metrics(pred, prob, target, k=k)
        n = nuscenes_metrics(pred, prob, target, ks=(k,))
        for b in range(pred.shape[0]):
            P, p, G = pred[b].numpy(), prob[b].numpy(), target[b].numpy()
            ade, fde, miss, bfde, j = _reference_sample(P, p, G, k)
            assert int(m.best_index[b]) == j
            assert float(m.min_ade[b]) == pytest.approx(ade, rel=1e-12)
            assert float(m.min_fde[b]) == pytest.approx(fde, rel=1e-12)
            assert float(m.miss[b]) == miss
            assert float(m.brier_min_fde[b]) == pytest.approx(bfde, rel=1e-12)
            nade, nfde, nmiss = _reference_nuscenes(P, p, G, k)
            assert float(n.min_ade[b, 0]) == pytest.approx(nade, rel=1e-12)
            assert float(n.min_fde[b, 0]) == pytest.approx(nfde, rel=1e-12)
            assert float(n.miss[b, 0]) == nmiss
