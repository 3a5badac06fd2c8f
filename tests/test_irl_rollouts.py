"""sample_rollouts and most_likely_path: statistics, determinism, validity, Viterbi optimality."""

import math

import numpy as np
import pytest
import torch

from fim_irl import (
    MOVES_4,
    MOVES_8,
    cells_to_metres,
    most_likely_path,
    sample_rollouts,
    soft_value_iteration,
    state_visitation,
    step_cells,
)


def scene(seed=0, dtype=torch.float32):
    g = torch.Generator().manual_seed(seed)
    B, H, W, T = 3, 8, 9, 7
    R = torch.randn(B, H, W, generator=g, dtype=dtype)
    valid = torch.rand(B, H, W, generator=g) > 0.25
    start = torch.tensor([[4, 4], [0, 0], [7, 8]])
    valid[torch.arange(B), start[:, 0], start[:, 1]] = True
    return R, valid, start, T


@pytest.mark.parametrize("solver", ["linear", "log"])
def test_empirical_visitation_matches_svf(solver):
    """20,000 rollouts: per-cell and per-step |empirical - D| <= 5 sigma + 1/L (binomial std sqrt(D(1-D)/L))."""
    R, valid, start, T = scene(dtype=torch.float64)
    res = soft_value_iteration(R, horizon=T, valid=valid, start=start, solver=solver)
    D = state_visitation(res).per_step  # [B, T+1, H, W]
    L = 20_000
    ro = sample_rollouts(res, num_samples=L, generator=torch.Generator().manual_seed(7))
    B, W = R.shape[0], R.shape[2]
    emp = torch.zeros_like(D)
    for t in range(T + 1):
        k = ro.cells[:, :, t, 0] * W + ro.cells[:, :, t, 1]  # [B, L]
        emp[:, t].view(B, -1).scatter_add_(1, k, torch.ones_like(k, dtype=D.dtype))
    emp /= L
    sigma = torch.sqrt(D * (1 - D) / L)
    assert ((emp - D).abs() <= 5 * sigma + 1.0 / L).all()
    svf_emp = emp.sum(1)
    assert (svf_emp - state_visitation(res).svf).abs().max() < 0.05


@pytest.mark.parametrize("solver", ["linear", "log"])
def test_rollouts_valid_moves_and_log_prob(solver):
    for moves in (MOVES_8, MOVES_4):
        R, valid, start, T = scene(1)
        res = soft_value_iteration(R, horizon=T, valid=valid, moves=moves, start=start, solver=solver)
        ro = sample_rollouts(res, num_samples=300, generator=torch.Generator().manual_seed(0))
        B, L = ro.log_prob.shape
        assert ro.cells.shape == (B, L, T + 1, 2) and ro.cells.dtype == torch.long
        c = ro.cells
        assert ((c[..., 0] >= 0) & (c[..., 0] < 8) & (c[..., 1] >= 0) & (c[..., 1] < 9)).all()
        b = torch.arange(B)[:, None, None]
        assert valid[b, c[..., 0], c[..., 1]].all()  # never in a blocked cell
        step = c[:, :, 1:] - c[:, :, :-1]
        mv = torch.tensor(moves)
        assert (step == mv[ro.actions]).all()  # every step is the sampled move
        # log_prob = sum of log pi along the path (explicit policy tensor)
        pi = res.policy
        lp = torch.zeros(B, L)
        for t in range(T):
            lp += torch.log(pi[b[:, :, 0], t, ro.actions[:, :, t], c[:, :, t, 0], c[:, :, t, 1]])
        torch.testing.assert_close(ro.log_prob, lp, atol=1e-4, rtol=1e-5)
        # sampling from the explicit policy tensor gives the same paths for the same seed
        ro2 = sample_rollouts(pi, start=start, num_samples=300, generator=torch.Generator().manual_seed(0))
        assert (ro2.cells == ro.cells).float().mean() > 0.99  # CDFs equal up to rounding


def test_irl_dynamics_agree():
    """Rollout paths are reproduced exactly by step_cells applied to the actions recovered from the cells."""
    R, valid, start, T = scene(2)
    res = soft_value_iteration(R, horizon=T, valid=valid, start=start)
    ro = sample_rollouts(res, num_samples=200, generator=torch.Generator().manual_seed(1))
    B, L = ro.log_prob.shape
    mv = torch.tensor(MOVES_8)
    diff = ro.cells[:, :, 1:] - ro.cells[:, :, :-1]  # [B, L, T, 2]
    actions = (diff[..., None, :] == mv).all(-1).float().argmax(-1)  # recover action indices
    assert torch.equal(actions, ro.actions)
    cur = ro.cells[:, :, 0]
    for t in range(T):
        cur, invalid = step_cells(cur, actions[:, :, t], shape=(8, 9), valid=valid)
        assert not invalid.any()
        assert torch.equal(cur, ro.cells[:, :, t + 1])
    # numpy twin, one scene as an env would
    c = ro.cells[0, 0, 0].numpy()
    for t in range(T):
        c, inv = step_cells(c, int(actions[0, 0, t]), shape=(8, 9), valid=valid[0].numpy())
        assert not inv
        np.testing.assert_array_equal(c, ro.cells[0, 0, t + 1].numpy())


def test_seeded_determinism():
    R, valid, start, T = scene(3)
    res = soft_value_iteration(R, horizon=T, valid=valid, start=start)
    a = sample_rollouts(res, num_samples=64, generator=torch.Generator().manual_seed(42))
    b = sample_rollouts(res, num_samples=64, generator=torch.Generator().manual_seed(42))
    c = sample_rollouts(res, num_samples=64, generator=torch.Generator().manual_seed(43))
    assert torch.equal(a.cells, b.cells) and torch.equal(a.log_prob, b.log_prob)
    assert not torch.equal(a.cells, c.cells)


def test_positions_via_to_metres():
    R, valid, start, T = scene(4)
    res = soft_value_iteration(R, horizon=T, valid=valid, start=start)

    class Spec:  # any object with cells_to_metres, like fim_env's grid spec
        def cells_to_metres(self, cells):
            return np.asarray(cells, dtype=np.float64) * 2.0 - 1.0

    ro = sample_rollouts(res, num_samples=5, generator=torch.Generator().manual_seed(0), to_metres=Spec())
    torch.testing.assert_close(ro.positions, ro.cells.double() * 2.0 - 1.0)
    fn = lambda c: cells_to_metres(c, resolution=0.5, origin_cell=(2, 4))  # noqa: E731
    ro2 = sample_rollouts(res, num_samples=5, generator=torch.Generator().manual_seed(0), to_metres=fn)
    torch.testing.assert_close(ro2.positions, (ro2.cells.float() - torch.tensor([2.0, 4.0])) * 0.5)
    assert ro.positions.shape == ro.cells.shape


def brute_force_max(R, valid, start, T, moves):
    H, W = R.shape
    best = -math.inf

    def rec(i, j, t, acc):
        nonlocal best
        acc += R[i, j]
        if t == T:
            best = max(best, acc)
            return
        for di, dj in moves:
            ni, nj = i + di, j + dj
            if 0 <= ni < H and 0 <= nj < W and valid[ni, nj]:
                rec(ni, nj, t + 1, acc)

    rec(start[0], start[1], 0, 0.0)
    return best


@pytest.mark.parametrize("moves", [MOVES_8, MOVES_4], ids=["moves8", "moves4"])
def test_viterbi_is_optimal(moves):
    g = torch.Generator().manual_seed(5)
    R = torch.randn(2, 4, 4, generator=g, dtype=torch.float64)
    valid = torch.ones(2, 4, 4, dtype=torch.bool)
    valid[1, 1, 1:3] = False
    start = torch.tensor([[0, 0], [2, 2]])
    T = 4
    path = most_likely_path(R, horizon=T, valid=valid, start=start, moves=moves)
    for b in range(2):
        bf = brute_force_max(R[b].numpy(), valid[b].numpy(), start[b].tolist(), T, moves)
        assert path.score[b].item() == pytest.approx(bf, abs=1e-12)
    c = path.cells
    assert valid[torch.arange(2)[:, None], c[..., 0], c[..., 1]].all()
    res = soft_value_iteration(R, horizon=T, valid=valid, moves=moves, start=start)
    ro = sample_rollouts(res, num_samples=500, generator=torch.Generator().manual_seed(0))
    sums = R[torch.arange(2)[:, None, None], ro.cells[..., 0], ro.cells[..., 1]].sum(-1)
    assert (sums <= path.score[:, None] + 1e-12).all()
    # from a SoftVIResult: same path, plus its log-probability
    p2 = most_likely_path(res)
    assert torch.equal(p2.cells, path.cells) and p2.log_prob is not None
    greedy = most_likely_path(res, method="greedy")
    assert (greedy.log_prob <= 0).all()
    g2 = most_likely_path(res.policy, start=start, method="greedy", moves=moves)
    assert torch.equal(g2.cells, greedy.cells)


def test_rollout_bad_inputs():
    R, valid, start, T = scene(0)
    res = soft_value_iteration(R, horizon=T, valid=valid, start=start)
    with pytest.raises(ValueError, match="num_samples must be an integer >= 1"):
        sample_rollouts(res, num_samples=0)
    with pytest.raises(ValueError, match="start must be a valid"):
        blocked = (~valid[0]).nonzero()[0]
        sample_rollouts(res, start=torch.stack([blocked, start[1], start[2]]), num_samples=2)
    with pytest.raises(ValueError, match=r"policy must be a SoftVIResult or a \[B, T, A, H, W\] tensor"):
        sample_rollouts([1, 2], start=start, num_samples=2)
    with pytest.raises(ValueError, match="method must be"):
        most_likely_path(res, method="beam")
    with pytest.raises(ValueError, match="horizon must be given"):
        most_likely_path(R, start=start)
    with pytest.raises(ValueError, match="log Z = -inf"):
        Rinf = torch.full((1, 3, 3), float("-inf"))
        sample_rollouts(soft_value_iteration(Rinf, horizon=2, start=torch.tensor([[1, 1]])), num_samples=3)
