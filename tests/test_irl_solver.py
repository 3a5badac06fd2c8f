"""soft_value_iteration / state_visitation: brute force, dense tabular reference, invariants, bad input."""

import itertools
import math

import numpy as np
import pytest
import torch

from fim_irl import (
    MOVES_4,
    MOVES_8,
    action_mask,
    soft_value_iteration,
    state_visitation,
)


def enumerate_paths(R, valid, start, T, moves):
    """All T-move paths from start (list of cell tuples) with their reward sums (float64)."""
    H, W = R.shape
    paths = []

    def rec(p):
        if len(p) == T + 1:
            paths.append(tuple(p))
            return
        i, j = p[-1]
        for di, dj in moves:
            ni, nj = i + di, j + dj
            if 0 <= ni < H and 0 <= nj < W and (valid is None or valid[ni, nj]):
                rec(p + [(ni, nj)])

    rec([tuple(start)])
    scores = np.array([sum(float(R[i, j]) for i, j in p) for p in paths])
    return paths, scores


def logsumexp(x):
    m = np.max(x)
    return m + math.log(np.exp(x - m).sum())


def tiny_case(seed, blocked):
    g = torch.Generator().manual_seed(seed)
    R = torch.randn(2, 3, 3, generator=g, dtype=torch.float64)
    valid = torch.ones(2, 3, 3, dtype=torch.bool)
    if blocked:
        valid[0, 1, 1] = False
        valid[1, 0, 2] = False
        valid[1, 2, 0] = False
    start = torch.tensor([[0, 0], [1, 1]])
    return R, valid, start


SOLVERS = ["linear", "log"]


@pytest.mark.parametrize("solver", SOLVERS)
@pytest.mark.parametrize("moves", [MOVES_8, MOVES_4], ids=["moves8", "moves4"])
@pytest.mark.parametrize("blocked", [False, True], ids=["open", "blocked"])
def test_brute_force_logz_paths_visitation(moves, blocked, solver):
    R, valid, start = tiny_case(0, blocked)
    T = 3
    res = soft_value_iteration(R, horizon=T, valid=valid, moves=moves, start=start, solver=solver)
    assert res.solver == solver
    pi = res.policy  # [B, T, A, H, W]
    vis = state_visitation(res)
    for b in range(2):
        paths, scores = enumerate_paths(R[b].numpy(), valid[b].numpy(), start[b].tolist(), T, moves)
        lz = logsumexp(scores)
        assert res.log_z[b].item() == pytest.approx(lz, abs=1e-10)
        probs = np.exp(scores - lz)
        assert probs.sum() == pytest.approx(1.0, abs=1e-12)
        D = np.zeros((T + 1, 3, 3))
        for p, pr in zip(paths, probs, strict=True):
            prod = 1.0
            for t in range(T):
                a = moves.index((p[t + 1][0] - p[t][0], p[t + 1][1] - p[t][1]))
                prod *= pi[b, t, a, p[t][0], p[t][1]].item()
            assert prod == pytest.approx(pr, rel=1e-9, abs=1e-14)
            for t, (i, j) in enumerate(p):
                D[t, i, j] += pr
        np.testing.assert_allclose(vis.per_step[b].numpy(), D, atol=1e-12)
        # explicit-policy forward path agrees with the lean one
        np.testing.assert_allclose(state_visitation(pi, start=start, moves=moves).per_step[b].numpy(), D, atol=1e-12)


def dense_reference(R, valid, T, moves):
    """imitation-style tabular MCE (dense [S, A, S]); our V_T = R (last step has no action choice)."""
    H, W = R.shape
    S, A = H * W, len(moves)
    P = np.zeros((S, A, S))
    allowed = np.zeros((S, A), dtype=bool)
    for i, j in itertools.product(range(H), range(W)):
        for a, (di, dj) in enumerate(moves):
            ni, nj = i + di, j + dj
            if 0 <= ni < H and 0 <= nj < W and valid[ni, nj]:
                P[i * W + j, a, ni * W + nj] = 1.0
                allowed[i * W + j, a] = True
    r = np.where(valid.reshape(-1), R.reshape(-1), -np.inf)
    V = np.zeros((T + 1, S))
    pi = np.zeros((T, S, A))
    V[T] = r
    for t in range(T - 1, -1, -1):
        with np.errstate(invalid="ignore", divide="ignore"):
            nxt = np.where(allowed, np.einsum("sap,p->sa", P, np.where(np.isfinite(V[t + 1]), V[t + 1], 0)), -np.inf)
            nxt = np.where(allowed & (P @ np.isfinite(V[t + 1]).astype(float) > 0), nxt, -np.inf)
            Q = r[:, None] + nxt
            m = Q.max(1, keepdims=True)
            V[t] = (m + np.log(np.exp(Q - np.where(np.isfinite(m), m, 0)).sum(1, keepdims=True)))[:, 0]
            pi[t] = np.where(np.isfinite(V[t])[:, None], np.exp(Q - V[t][:, None]), 0.0)
    return V, pi, P


@pytest.mark.parametrize("solver", SOLVERS)
@pytest.mark.parametrize("moves", [MOVES_8, MOVES_4], ids=["moves8", "moves4"])
def test_dense_tabular_reference(moves, solver):
    g = torch.Generator().manual_seed(3)
    B, H, W, T = 3, 5, 6, 7
    R = torch.randn(B, H, W, generator=g, dtype=torch.float64) * 2
    valid = torch.rand(B, H, W, generator=g) > 0.2
    start = torch.tensor([[2, 2], [0, 5], [4, 0]])
    valid[torch.arange(B), start[:, 0], start[:, 1]] = True
    res = soft_value_iteration(R, horizon=T, valid=valid, moves=moves, start=start, solver=solver)
    vis = state_visitation(res)
    pol = res.policy
    A = len(moves)
    for b in range(B):
        V, pi, P = dense_reference(R[b].numpy(), valid[b].numpy(), T, moves)
        ours = res.values[b].reshape(T + 1, -1).numpy()
        fin = np.isfinite(V)
        assert (np.isfinite(ours) == fin).all()
        np.testing.assert_allclose(ours[fin], V[fin], atol=1e-10)
        np.testing.assert_allclose(pol[b].reshape(T, A, -1).permute(0, 2, 1).numpy(), pi, atol=1e-12)
        D = np.zeros((T + 1, H * W))
        D[0, start[b, 0] * W + start[b, 1]] = 1
        for t in range(T):
            D[t + 1] = np.einsum("s,sa,sap->p", D[t], pi[t], P)
        np.testing.assert_allclose(vis.per_step[b].reshape(T + 1, -1).numpy(), D, atol=1e-12)
    # imitation's V (last step chooses among all A actions) would be ours + log(A) when nothing is masked


@pytest.mark.parametrize("solver", SOLVERS)
def test_policy_rows_and_svf_sum(solver):
    g = torch.Generator().manual_seed(1)
    B, H, W, T = 4, 9, 8, 6
    R = torch.randn(B, H, W, generator=g)
    valid = torch.rand(B, H, W, generator=g) > 0.3
    start = torch.tensor([[4, 4]] * B)
    valid[:, 4, 4] = True
    for moves in (MOVES_8, MOVES_4):
        res = soft_value_iteration(R, horizon=T, valid=valid, moves=moves, start=start, solver=solver)
        pi = res.policy
        mask = action_mask(valid, moves=moves)  # [B, A, H, W]
        assert (pi[~mask[:, None].expand_as(pi)] == 0).all()
        rows = pi.sum(dim=2)  # [B, T, H, W]
        fin = torch.isfinite(res.values[:, :T])
        torch.testing.assert_close(rows[fin], torch.ones_like(rows[fin]), atol=1e-5, rtol=0)
        assert (rows[~fin] == 0).all()
        vis = state_visitation(res)
        torch.testing.assert_close(vis.svf.sum(dim=(1, 2)), torch.full((B,), T + 1.0), atol=1e-4, rtol=0)
        torch.testing.assert_close(vis.per_step.sum(dim=(2, 3)), torch.ones(B, T + 1), atol=1e-5, rtol=0)
        assert (vis.svf[~valid] == 0).all()


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_extreme_rewards_no_nan(dtype):
    g = torch.Generator().manual_seed(2)
    B, H, W, T = 3, 12, 10, 9
    R = (torch.randn(B, H, W, generator=g) * 1e4).to(dtype)
    R[0, 3:6, 2:8] = float("-inf")
    R[1, :, 0] = float("-inf")
    R[2] = 1e4 * torch.sign(torch.randn(H, W, generator=g)).to(dtype)
    start = torch.tensor([[0, 0], [5, 5], [11, 9]])
    valid = torch.ones(B, H, W, dtype=torch.bool)
    valid[2, 6, :] = False
    res = soft_value_iteration(R, horizon=T, valid=valid, start=start)
    assert not torch.isnan(res.values).any()
    assert torch.isfinite(res.log_z).all()
    vis = state_visitation(res)
    assert not torch.isnan(vis.per_step).any()
    torch.testing.assert_close(vis.svf.sum(dim=(1, 2)), torch.full((B,), T + 1.0, dtype=dtype), atol=1e-3, rtol=0)
    assert (vis.svf[torch.isinf(R)] == 0).all()
    pi = res.policy
    assert not torch.isnan(pi).any()
    # the exact autograd recursion (stacked log-sum-exp) gives the same values
    ref = soft_value_iteration(R, horizon=T, valid=valid, start=start, differentiable=True)
    fin = torch.isfinite(ref.values)
    assert torch.equal(fin, torch.isfinite(res.values))
    rtol = 1e-5 if dtype == torch.float32 else 1e-12
    torch.testing.assert_close(
        res.values[fin], ref.values[fin], rtol=rtol, atol=1e-2 if dtype == torch.float32 else 1e-8
    )


def test_wide_range_rewards_exact_fallback():
    """Rewards whose values span far more than float32's exp range: the per-cell fallback keeps it exact."""
    g = torch.Generator().manual_seed(5)
    B, H, W, T = 2, 20, 20, 15
    R = (torch.randn(B, H, W, generator=g) * 5).double()
    start = torch.tensor([[10, 10], [0, 0]])
    ref = soft_value_iteration(R, horizon=T, start=start, differentiable=True)
    res32 = soft_value_iteration(R.float(), horizon=T, start=start)
    assert res32.solver == "log"  # too wide for the linear path: auto fell back
    assert any(f is not None for f in res32._lean.flagged)  # and the per-cell exact fallback was exercised
    with pytest.raises(ValueError, match="solver='linear' cannot represent"):
        soft_value_iteration(R.float(), horizon=T, start=start, solver="linear")
    torch.testing.assert_close(res32.values.double(), ref.values, rtol=2e-6, atol=1e-3)
    v32 = state_visitation(res32).per_step.double()
    v64 = state_visitation(ref).per_step
    torch.testing.assert_close(v32, v64, atol=1e-5, rtol=0)


def test_float64_on_request_and_float32_default():
    R = torch.zeros(1, 4, 4)
    res = soft_value_iteration(R, horizon=2, start=torch.tensor([[1, 1]]))
    assert res.values.dtype == torch.float32
    res64 = soft_value_iteration(R.double(), horizon=2, start=torch.tensor([[1, 1]]))
    assert res64.values.dtype == torch.float64 and res64.log_z.dtype == torch.float64
    assert state_visitation(res64).svf.dtype == torch.float64
    # zero reward: log Z = log(number of paths) = log(9 * 9) from an interior cell of a 4x4 grid... count directly
    _, scores = enumerate_paths(np.zeros((4, 4)), None, (1, 1), 2, MOVES_8)
    assert res64.log_z.item() == pytest.approx(math.log(len(scores)))


def test_horizon_one_and_single_cell():
    R = torch.tensor([[[2.0]]])
    res = soft_value_iteration(R, horizon=1, start=torch.tensor([[0, 0]]))
    assert res.log_z.item() == pytest.approx(4.0)  # stay twice... the only path visits the cell twice
    vis = state_visitation(res)
    assert vis.svf.item() == pytest.approx(2.0)


def test_custom_move_set_without_stay():
    moves = ((0, 1), (1, 0))  # right / down only
    R = torch.zeros(1, 3, 3, dtype=torch.float64)
    res = soft_value_iteration(R, horizon=2, moves=moves, start=torch.tensor([[0, 0]]))
    assert res.log_z.item() == pytest.approx(math.log(4))  # RR, RD, DR, DD
    res2 = soft_value_iteration(R, horizon=4, moves=moves, start=torch.tensor([[0, 0]]))
    assert res2.log_z.item() == pytest.approx(math.log(6))  # C(4, 2)


def test_bad_inputs():
    R = torch.zeros(2, 4, 5)
    with pytest.raises(ValueError, match=r"reward must have shape \[B, H, W\]"):
        soft_value_iteration(torch.zeros(4, 5), horizon=2)
    with pytest.raises(ValueError, match="reward must be float32 or float64"):
        soft_value_iteration(torch.zeros(2, 4, 5, dtype=torch.int64), horizon=2)
    with pytest.raises(ValueError, match="NaN"):
        soft_value_iteration(torch.full((1, 2, 2), float("nan")), horizon=2)
    with pytest.raises(ValueError, match="horizon must be >= 1"):
        soft_value_iteration(R, horizon=0)
    with pytest.raises(ValueError, match="horizon must be an integer"):
        soft_value_iteration(R, horizon=2.5)
    with pytest.raises(ValueError, match=r"valid must have shape \[2, 4, 5\]"):
        soft_value_iteration(R, horizon=2, valid=torch.ones(3, 3, dtype=torch.bool))
    with pytest.raises(ValueError, match="valid must have dtype torch.bool"):
        soft_value_iteration(R, horizon=2, valid=torch.ones(2, 4, 5))
    with pytest.raises(ValueError, match="start must lie on the 4x5 grid"):
        soft_value_iteration(R, horizon=2, start=torch.tensor([[0, 0], [4, 0]]))
    with pytest.raises(ValueError, match=r"start must have shape \[2, 2\]"):
        soft_value_iteration(R, horizon=2, start=torch.tensor([[0, 0, 0]]))
    with pytest.raises(ValueError, match="start must hold integer"):
        soft_value_iteration(R, horizon=2, start=torch.tensor([[0.0, 0.0], [1.0, 1.0]]))
    valid = torch.ones(2, 4, 5, dtype=torch.bool)
    valid[1, 2, 2] = False
    with pytest.raises(ValueError, match="start must be a valid"):
        soft_value_iteration(R, horizon=2, valid=valid, start=torch.tensor([[0, 0], [2, 2]]))
    with pytest.raises(ValueError, match="moves must have shape"):
        soft_value_iteration(R, horizon=2, moves=[(0, 0, 0)])
    with pytest.raises(ValueError, match="solver must be"):
        soft_value_iteration(R, horizon=2, solver="fast")
    with pytest.raises(ValueError, match="moves must be distinct"):
        soft_value_iteration(R, horizon=2, moves=[(0, 0), (0, 0)])
    res = soft_value_iteration(R, horizon=2)
    with pytest.raises(ValueError, match="start must be given"):
        state_visitation(res)
    with pytest.raises(ValueError, match=r"policy must be a float tensor \[B, T, A, H, W\]"):
        state_visitation(torch.zeros(2, 3, 4), start=torch.zeros(2, 2, dtype=torch.long))
    with pytest.raises(ValueError, match="moves must be given"):
        state_visitation(torch.zeros(1, 2, 7, 3, 3), start=torch.zeros(1, 2, dtype=torch.long))
