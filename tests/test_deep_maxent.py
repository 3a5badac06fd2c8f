"""Deep MaxEnt (fim_irl.fit_deep_maxent with its default RewardCNN) and behaviour cloning (fit_behaviour_cloning)."""

import math

import pytest
import torch

from fim_irl import (
    MOVES_8,
    BCResult,
    RewardCNN,
    fit_behaviour_cloning,
    fit_deep_maxent,
    maxent_irl_loss,
    sample_rollouts,
    soft_value_iteration,
)

H, W, T = 10, 12, 10
TRUE_THETA = torch.tensor([0.5, -1.5, -2.0])


def scenes(num, seed, per_scene=4):
    """Features [N, 3, H, W] (lane band, off-lane, goal distance) and demos sampled from a known linear reward."""
    g = torch.Generator().manual_seed(seed)
    ii, jj = torch.meshgrid(torch.arange(H).float(), torch.arange(W).float(), indexing="ij")
    feats = []
    for _ in range(num):
        centre = int(torch.randint(2, H - 2, (1,), generator=g))
        lane = ((ii - centre).abs() <= 1).float()
        gi = float(torch.randint(0, H, (1,), generator=g))
        dist = torch.sqrt((ii - gi) ** 2 + (jj - (W - 1)) ** 2) / (H + W)
        feats.append(torch.stack([lane, 1 - lane, dist]))
    feats = torch.stack(feats)
    start = torch.tensor([[H // 2, 0]]).expand(num, 2)
    res = soft_value_iteration(torch.einsum("sfhw,f->shw", feats, TRUE_THETA), horizon=T, start=start)
    demo = sample_rollouts(res, num_samples=per_scene, generator=g).cells.reshape(num * per_scene, T + 1, 2)
    return feats.repeat_interleave(per_scene, 0), start.repeat_interleave(per_scene, 0), demo


def test_deep_maxent_lowers_training_nll():
    f, st, demo = scenes(8, seed=0)
    before = maxent_irl_loss(torch.zeros(len(f), H, W), demo_path=demo, start=st, horizon=T).item()
    result = fit_deep_maxent(features=f, demo_path=demo, start=st, horizon=T, epochs=10, lr=0.02, seed=0)
    after = maxent_irl_loss(result.reward(f), demo_path=demo, start=st, horizon=T).item()
    assert result.history[-1] < result.history[0]
    assert after < before - 1.0, (before, after)  # well below the uniform reward's NLL
    assert isinstance(result.model, RewardCNN)
    assert result.reward(f).shape == (len(f), H, W)


def test_deep_maxent_same_seed_same_result():
    f, st, demo = scenes(6, seed=1)
    kw = {"features": f, "demo_path": demo, "start": st, "horizon": T, "epochs": 2, "batch_size": 8}
    state = torch.get_rng_state()
    a = fit_deep_maxent(seed=3, **kw)
    assert torch.equal(torch.get_rng_state(), state)  # the global RNG is left untouched
    b = fit_deep_maxent(seed=3, **kw)
    c = fit_deep_maxent(seed=4, **kw)
    assert a.step_losses == b.step_losses
    assert torch.equal(a.reward(f), b.reward(f))
    assert not torch.equal(a.reward(f), c.reward(f))


def test_deep_maxent_bad_inputs():
    f, st, demo = scenes(2, seed=2, per_scene=1)
    kw = {"demo_path": demo, "start": st, "horizon": T}
    with pytest.raises(ValueError, match=r"features must be a float tensor \[N, F, H, W\]"):
        fit_deep_maxent(features=f[0], **kw)
    with pytest.raises(ValueError, match="epochs must be an integer >= 0"):
        fit_deep_maxent(features=f, epochs=-1, **kw)
    with pytest.raises(ValueError, match="batch_size must be an integer >= 1"):
        fit_deep_maxent(features=f, batch_size=0, **kw)
    with pytest.raises(ValueError, match="hidden must be an integer >= 1"):
        fit_deep_maxent(features=f, hidden=0, **kw)
    with pytest.raises(ValueError, match="seed must be an integer >= 0"):
        fit_deep_maxent(features=f, seed=-1, **kw)
    with pytest.raises(ValueError, match="model must map"):
        fit_deep_maxent(torch.nn.Conv2d(3, 2, 1), features=f, epochs=1, **kw)
    with pytest.raises(ValueError, match="model must be a torch.nn.Module"):
        fit_deep_maxent("cnn", features=f, **kw)
    with pytest.raises(ValueError, match="demo_path must have shape"):
        fit_deep_maxent(features=f, demo_path=demo[:1], start=st, horizon=T)
    with pytest.raises(ValueError, match="RewardCNN.channels"):
        RewardCNN(0)


def test_behaviour_cloning_fits_and_reproduces():
    f, st, demo = scenes(10, seed=3)
    kw = {"features": f, "demo_path": demo, "start": st, "horizon": T, "batch_size": 16}
    a = fit_behaviour_cloning(epochs=15, seed=0, **kw)
    nll = a.nll(f, demo_path=demo, start=st, horizon=T)
    assert nll.shape == (len(f),)
    assert a.history[-1] < a.history[0]
    assert nll.mean().item() < T * math.log(9) - 2.0  # well below the uniform policy's
    b = fit_behaviour_cloning(epochs=15, seed=0, **kw)
    assert a.step_losses == b.step_losses
    assert (
        fit_behaviour_cloning(epochs=1, seed=1, **kw).step_losses
        != fit_behaviour_cloning(epochs=1, seed=0, **kw).step_losses
    )
    cells = a.sample(f, start=st, horizon=T, num_samples=5, generator=torch.Generator().manual_seed(0))
    assert cells.shape == (len(f), 5, T + 1, 2)
    steps = (cells[:, :, 1:] - cells[:, :, :-1]).abs()
    assert int(steps.max()) <= 1 and bool((cells[..., 0] >= 0).all() and (cells[..., 0] < H).all())
    again = a.sample(f, start=st, horizon=T, num_samples=5, generator=torch.Generator().manual_seed(0))
    assert torch.equal(cells, again)
    with pytest.raises(ValueError, match="epochs must be an integer >= 0"):
        fit_behaviour_cloning(epochs=-1, **kw)


class _Uniform(torch.nn.Module):
    def forward(self, features, start):
        return torch.zeros(features.shape[0], len(MOVES_8), *features.shape[2:])


def test_behaviour_cloning_nll_of_a_uniform_policy():
    """Zero logits: pi is uniform over the moves allowed at each cell, so NLL = sum_t log(#allowed(s_t))."""
    f = torch.zeros(1, 3, H, W)
    start = torch.tensor([[0, 0]])
    demo = torch.tensor([[[0, 0], [1, 1], [2, 2], [2, 3]]])  # corner (4 moves), then interior (9), stays padded
    nll = BCResult(model=_Uniform()).nll(f, demo_path=demo, start=start, horizon=5)
    expected = math.log(4) + 4 * math.log(9)
    assert nll.item() == pytest.approx(expected, abs=1e-5)
