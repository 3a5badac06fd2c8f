"""fim_irl's linear-space fast path against the log-space path, and its pooled workspaces."""

import gc
import threading

import pytest
import torch

from fim_irl import MOVES_4, MOVES_8, _workspace, sample_rollouts, soft_value_iteration, state_visitation


def random_mdp(seed: int):
    """A small random batch: shape, horizon (crossing the 8-step check and the 16-step renormalisations), blocks."""
    g = torch.Generator().manual_seed(seed)
    B = int(torch.randint(1, 5, (1,), generator=g))
    H = int(torch.randint(2, 12, (1,), generator=g))
    W = int(torch.randint(2, 12, (1,), generator=g))
    T = int(torch.randint(1, 40, (1,), generator=g))
    dtype = torch.float64 if seed % 3 == 0 else torch.float32
    R = (torch.randn(B, H, W, generator=g) * 2).to(dtype)
    valid = torch.rand(B, H, W, generator=g) > 0.2
    start = torch.stack([torch.randint(0, H, (B,), generator=g), torch.randint(0, W, (B,), generator=g)], dim=1)
    valid[torch.arange(B), start[:, 0], start[:, 1]] = True
    moves = MOVES_4 if seed % 4 == 1 else MOVES_8
    return R, valid if seed % 2 else None, start, T, moves


def assert_same_solution(fast, ref, start):
    """log Z, values, visitation and sampled-cell policies of two results agree to float rounding."""
    tol = dict(rtol=1e-4, atol=1e-5) if fast.reward.dtype == torch.float32 else dict(rtol=1e-9, atol=1e-10)
    torch.testing.assert_close(fast.log_z, ref.log_z, **tol)
    fin = torch.isfinite(ref.values)
    assert torch.equal(fin, torch.isfinite(fast.values))
    torch.testing.assert_close(fast.values[fin], ref.values[fin], **tol)
    vf, vr = state_visitation(fast), state_visitation(ref)
    torch.testing.assert_close(vf.per_step, vr.per_step, **tol)
    torch.testing.assert_close(vf.svf, vr.svf, **tol)
    assert vf.svf.is_contiguous()
    cells = start[:, None, :]  # [B, 1, 2]
    for t in (0, fast.horizon - 1):
        torch.testing.assert_close(fast.log_policy_at(t, cells).exp(), ref.log_policy_at(t, cells).exp(), **tol)


@pytest.mark.parametrize("seed", range(40))
def test_fast_path_matches_log_path(seed):
    R, valid, start, T, moves = random_mdp(seed)
    auto = soft_value_iteration(R, horizon=T, valid=valid, moves=moves, start=start)
    ref = soft_value_iteration(R, horizon=T, valid=valid, moves=moves, start=start, solver="log")
    assert ref.solver == "log"
    if auto.solver == "log":  # an isolated cell decays like exp(T * (R - max R)): the fast path must refuse
        with pytest.raises(ValueError, match="solver='linear'"):
            soft_value_iteration(R, horizon=T, valid=valid, moves=moves, start=start, solver="linear")
    assert_same_solution(auto, ref, start)


def test_fast_path_taken_for_moderate_rewards():
    taken = 0
    for seed in range(40):
        R, valid, start, T, moves = random_mdp(seed)
        taken += soft_value_iteration(R, horizon=T, valid=valid, moves=moves, start=start).solver == "linear"
    assert taken >= 32  # 36 of 40 here; the others hold cells that decay below exp(-85)


def test_reused_workspace_does_not_alias_live_results():
    g = torch.Generator().manual_seed(0)
    shape, T = (3, 9, 7), 20
    start = torch.tensor([[4, 3]] * 3)
    Rs = [torch.randn(shape, generator=g) for _ in range(3)]
    a = soft_value_iteration(Rs[0], horizon=T, start=start)
    va = state_visitation(a).per_step.clone()
    b = soft_value_iteration(Rs[1], horizon=T, start=start)  # a is alive: b gets its own workspace
    vb = state_visitation(b).per_step.clone()
    assert torch.equal(state_visitation(a).per_step, va)
    del a
    gc.collect()
    c = soft_value_iteration(Rs[2], horizon=T, start=start)  # takes a's workspace back from the pool
    assert torch.equal(state_visitation(b).per_step, vb)
    assert_same_solution(c, soft_value_iteration(Rs[2], horizon=T, start=start, solver="log"), start)
    fresh_b = soft_value_iteration(Rs[1], horizon=T, start=start)
    assert torch.equal(state_visitation(fresh_b).per_step, vb)  # same input, recycled buffers: same bits


def test_failed_fast_attempt_then_fast_solve():
    start = torch.tensor([[0, 0]])
    wide = torch.zeros(1, 8, 8)
    wide[0, 4:, :] = -200.0  # exp(-200) underflows float32: auto must fall back
    res = soft_value_iteration(wide, horizon=24, start=start)
    assert res.solver == "log"
    with pytest.raises(ValueError, match="solver='linear'"):
        soft_value_iteration(wide, horizon=24, start=start, solver="linear")
    R = torch.randn(1, 8, 8, generator=torch.Generator().manual_seed(1))
    fast = soft_value_iteration(R, horizon=24, start=start)
    assert fast.solver == "linear"
    assert_same_solution(fast, soft_value_iteration(R, horizon=24, start=start, solver="log"), start)


def test_forward_pass_repeatable_and_thread_safe():
    g = torch.Generator().manual_seed(2)
    res = soft_value_iteration(torch.randn(4, 16, 16, generator=g), horizon=30, start=torch.tensor([[8, 8]] * 4))
    ref = state_visitation(res).per_step.clone()
    other = torch.tensor([[1, 2], [3, 4], [5, 6], [7, 8]])
    ref_other = state_visitation(res, start=other).per_step.clone()
    out: list = [None] * 8
    errors: list = []

    def work(i):
        try:
            out[i] = state_visitation(res, start=other if i % 2 else None).per_step
        except Exception as exc:  # pragma: no cover - reported below
            errors.append(exc)

    threads = [threading.Thread(target=work, args=(i,)) for i in range(8)]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    assert not errors
    for i, v in enumerate(out):
        assert torch.equal(v, ref_other if i % 2 else ref)


def test_pool_respects_its_byte_cap(monkeypatch):
    _workspace.clear()
    monkeypatch.setattr(_workspace, "_MAX_BYTES", 1 << 20)
    results = [soft_value_iteration(torch.randn(8, 32, 32), horizon=30) for _ in range(3)]  # ~1.7 MB each
    del results
    gc.collect()
    assert _workspace._idle_bytes <= 1 << 20
    _workspace.clear()
    assert _workspace._idle_bytes == 0


@pytest.mark.parametrize("solver", ["linear", "log"])
def test_visitation_frequency_equals_state_visitation_svf(solver):
    from fim_irl.soft_vi import visitation_frequency

    g = torch.Generator().manual_seed(3)
    res = soft_value_iteration(
        torch.randn(3, 10, 12, generator=g), horizon=25, start=torch.tensor([[1, 1], [5, 6], [9, 11]]), solver=solver
    )
    svf = visitation_frequency(res)
    assert torch.equal(svf, state_visitation(res).svf)
    assert torch.equal(visitation_frequency(res), svf)  # the pooled per-step buffer is reused safely


def test_pool_drops_least_recently_returned_first(monkeypatch):
    _workspace.clear()
    monkeypatch.setattr(_workspace, "_MAX_BYTES", 3 * 4096)
    a, b, c = (torch.empty(1024) for _ in range(3))  # 4 kB each
    big = torch.empty(4 * 1024)
    _workspace.put("a", a)
    _workspace.put("b", b)
    _workspace.put("big", big)  # larger than the cap: not kept, nothing dropped for it
    assert _workspace._idle_bytes == 2 * 4096
    _workspace.put("c", c)
    _workspace.put("a2", torch.empty(1024))  # over the cap: "a" (the oldest) goes
    assert _workspace.take("a") is None
    assert _workspace.take("b") is b and _workspace.take("c") is c
    assert _workspace.take("big") is None
    _workspace.clear()


def test_fast_result_survives_deepcopy_and_pickle():
    import copy
    import pickle

    g = torch.Generator().manual_seed(4)
    res = soft_value_iteration(torch.randn(2, 9, 9, generator=g), horizon=20, start=torch.tensor([[4, 4], [0, 8]]))
    ref = state_visitation(res).per_step
    for twin in (copy.deepcopy(res), pickle.loads(pickle.dumps(res))):
        assert twin.solver == "linear"
        assert torch.equal(state_visitation(twin).per_step, ref)
        assert torch.equal(twin.log_z, res.log_z) and torch.equal(twin.values, res.values)


@pytest.mark.parametrize("seed", [0, 2, 3, 6, 8, 11])
def test_fast_sampler_matches_explicit_policy_sampler(seed):
    R, valid, start, T, moves = random_mdp(seed)
    res = soft_value_iteration(R, horizon=T, valid=valid, moves=moves, start=start)
    assert res.solver == "linear"
    fast = sample_rollouts(res, num_samples=200, generator=torch.Generator().manual_seed(seed))
    slow = sample_rollouts(
        res.policy, start=start, moves=moves, num_samples=200, generator=torch.Generator().manual_seed(seed)
    )
    same = (fast.cells == slow.cells).all(-1).all(-1)  # [B, L] whole paths
    assert same.float().mean() > 0.99  # the same draws invert the same CDF, up to rounding at its steps
    assert torch.equal(fast.actions[same], slow.actions[same])
    tol = dict(rtol=1e-4, atol=1e-4) if R.dtype == torch.float32 else dict(rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(fast.log_prob[same], slow.log_prob[same], **tol)
    assert fast.cells.is_contiguous() and fast.actions.is_contiguous() and fast.log_prob.dtype == R.dtype


@pytest.mark.parametrize("horizon", [4, 6, 20])
def test_dead_start_stays_in_its_scene(horizon):
    """A start with log Z = -inf must not put NaN into the other scenes (their gutter rows are shared)."""
    R = torch.zeros(3, 5, 5)
    R[0] = float("-inf")  # a whole scene forbidden
    R[1, :3, :3] = float("-inf")  # a start ringed by forbidden cells
    start = torch.tensor([[1, 1], [0, 0], [2, 2]])
    for solver in ("auto", "log"):
        res = soft_value_iteration(R, horizon=horizon, start=start, solver=solver)
        D = state_visitation(res).per_step
        assert res.log_z[:2].eq(float("-inf")).all() and torch.isfinite(res.log_z[2])
        assert not D.isnan().any()
        torch.testing.assert_close(D[2].sum(dim=(1, 2)), torch.ones(horizon + 1))
        assert D[:2, 1:].eq(0).all()  # nothing leaves a dead start


def test_rollouts_refuse_a_start_on_a_forbidden_reward_cell():
    R = torch.zeros(1, 4, 4)
    R[0, 1, 1] = float("-inf")  # allowed by `valid`, but no path through it has positive probability
    for solver in ("auto", "log"):
        res = soft_value_iteration(R, horizon=4, start=torch.tensor([[1, 1]]), solver=solver)
        with pytest.raises(ValueError, match="log Z = -inf"):
            sample_rollouts(res, num_samples=3, generator=torch.Generator().manual_seed(0))


@pytest.mark.parametrize("k", [3, 4, 8])
def test_large_box_move_sets_keep_their_mass(k):
    """(2k+1)^2 moves grow y faster than 9 per step: renormalisation must come sooner, or mass is flushed."""
    moves = [(i, j) for i in range(-k, k + 1) for j in range(-k, k + 1)]
    R = torch.zeros(1, 40, 40)
    start = torch.tensor([[20, 20]])
    for T in (16, 24, 40):
        fast = soft_value_iteration(R, horizon=T, moves=moves, start=start)
        ref = soft_value_iteration(R, horizon=T, moves=moves, start=start, solver="log")
        assert fast.solver == "linear"
        torch.testing.assert_close(fast.log_z, ref.log_z, rtol=1e-5, atol=1e-4)
        D = state_visitation(fast).per_step
        torch.testing.assert_close(D.sum(dim=(2, 3)), torch.ones(1, T + 1), rtol=0, atol=1e-5)
        torch.testing.assert_close(D, state_visitation(ref).per_step, rtol=0, atol=1e-6)


def test_pool_caps_its_item_count(monkeypatch):
    _workspace.clear()
    monkeypatch.setattr(_workspace, "_MAX_ITEMS", 4)
    for i in range(10):
        _workspace.put(("tiny", i), torch.empty(1))
    assert len(_workspace._idle) == 4 and _workspace.take(("tiny", 0)) is None
    assert _workspace.take(("tiny", 9)) is not None
    _workspace.clear()


def test_pool_lock_is_reentrant():
    """A result's finaliser may run (and call put) from a garbage collection inside take() or put()."""
    done = threading.Event()

    def work():
        with _workspace._lock:
            _workspace.put(("reentrant",), torch.empty(4))
            assert _workspace.take(("reentrant",)) is not None
        done.set()

    th = threading.Thread(target=work, daemon=True)
    th.start()
    th.join(timeout=10)
    assert done.is_set()
