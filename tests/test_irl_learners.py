"""Learners: linear MaxEnt IRL recovers feature counts of demos from a known reward; the deep variant fits."""

import pytest
import torch
from torch import nn

from fim_irl import (
    demo_visitation,
    feature_counts,
    fit_deep_maxent,
    fit_linear_maxent,
    maxent_irl_loss,
    sample_rollouts,
    soft_value_iteration,
    state_visitation,
)

H, W, T = 10, 12, 10
TRUE_THETA = torch.tensor([0.5, -1.5, -2.0])  # lane, off-road, goal distance


def synthetic_scenes(num_scenes, seed):
    """Per-cell features [S, 3, H, W]: a horizontal lane band, its complement (off-road), distance to a goal."""
    g = torch.Generator().manual_seed(seed)
    ii, jj = torch.meshgrid(torch.arange(H).float(), torch.arange(W).float(), indexing="ij")
    feats = []
    for _ in range(num_scenes):
        centre = int(torch.randint(2, H - 2, (1,), generator=g))
        lane = ((ii - centre).abs() <= 1).float()
        gi, gj = float(torch.randint(0, H, (1,), generator=g)), float(W - 1)
        dist = torch.sqrt((ii - gi) ** 2 + (jj - gj) ** 2) / (H + W)
        feats.append(torch.stack([lane, 1 - lane, dist]))
    feats = torch.stack(feats)
    start = torch.stack([torch.full((num_scenes,), H // 2), torch.zeros(num_scenes, dtype=torch.long)], 1)
    return feats, start


def demos_from_true_reward(feats, start, per_scene, seed):
    reward = torch.einsum("sfhw,f->shw", feats, TRUE_THETA)
    res = soft_value_iteration(reward, horizon=T, start=start)
    ro = sample_rollouts(res, num_samples=per_scene, generator=torch.Generator().manual_seed(seed))
    S = feats.shape[0]
    demo = ro.cells.reshape(S * per_scene, T + 1, 2)
    f = feats.repeat_interleave(per_scene, dim=0)
    st = start.repeat_interleave(per_scene, dim=0)
    return f, st, demo


def test_linear_maxent_recovers_feature_counts():
    feats, start = synthetic_scenes(30, seed=0)
    f, st, demo = demos_from_true_reward(feats, start, per_scene=20, seed=1)
    scene_index = torch.arange(30).repeat_interleave(20)
    result = fit_linear_maxent(
        feats, demo_path=demo, start=start, horizon=T, steps=250, lr=0.1, scene_index=scene_index
    )
    rel = (result.expected_counts - result.empirical_counts).abs() / result.empirical_counts.abs()
    assert (rel < 0.05).all(), rel
    assert result.history[-1] < result.history[0]
    # lane and off-road are complementary (a constant shift of R does not change the policy): compare differences
    th = result.weights
    assert (th[0] - th[1]).item() == pytest.approx(2.0, abs=0.3)
    assert th[2].item() == pytest.approx(-2.0, abs=0.5)
    # the NLL reached equals the NLL of the true reward up to sampling noise (it may be lower: the MLE)
    true_nll = maxent_irl_loss(torch.einsum("sfhw,f->shw", f, TRUE_THETA), demo_path=demo, start=st, horizon=T)
    assert result.history[-1] <= true_nll.item() + 1e-3
    # the learned policy's counts also match the true reward's expected counts
    res = soft_value_iteration(result.reward(feats), horizon=T, start=start)
    true = soft_value_iteration(torch.einsum("sfhw,f->shw", feats, TRUE_THETA), horizon=T, start=start)
    c_learned = feature_counts(feats, visitation=state_visitation(res).svf).mean(0)
    c_true = feature_counts(feats, visitation=state_visitation(true).svf).mean(0)
    assert ((c_learned - c_true).abs() / c_true.abs() < 0.1).all()


def test_linear_maxent_per_demo_matches_grouped():
    feats, start = synthetic_scenes(4, seed=6)
    f, st, demo = demos_from_true_reward(feats, start, per_scene=5, seed=7)
    a = fit_linear_maxent(f, demo_path=demo, start=st, horizon=T, steps=15)
    b = fit_linear_maxent(
        feats, demo_path=demo, start=start, horizon=T, steps=15, scene_index=torch.arange(4).repeat_interleave(5)
    )
    torch.testing.assert_close(a.weights, b.weights, atol=1e-5, rtol=0)
    assert a.history == pytest.approx(b.history, abs=1e-4)


def test_linear_maxent_minibatch_deterministic():
    feats, start = synthetic_scenes(8, seed=2)
    f, st, demo = demos_from_true_reward(feats, start, per_scene=10, seed=3)
    a = fit_linear_maxent(
        f, demo_path=demo, start=st, horizon=T, steps=20, batch_size=16, generator=torch.Generator().manual_seed(0)
    )
    b = fit_linear_maxent(
        f, demo_path=demo, start=st, horizon=T, steps=20, batch_size=16, generator=torch.Generator().manual_seed(0)
    )
    assert torch.equal(a.weights, b.weights) and a.history == b.history
    sgd = fit_linear_maxent(f, demo_path=demo, start=st, horizon=T, steps=20, lr=0.05, optimizer="sgd")
    assert sgd.history[-1] < sgd.history[0]


def make_model(seed):
    torch.manual_seed(seed)
    return nn.Sequential(nn.Conv2d(3, 8, 1), nn.Tanh(), nn.Conv2d(8, 1, 1))


def test_deep_maxent_fits():
    feats, start = synthetic_scenes(20, seed=4)
    f, st, demo = demos_from_true_reward(feats, start, per_scene=10, seed=5)
    model = make_model(0)
    result = fit_deep_maxent(
        model,
        features=f,
        demo_path=demo,
        start=st,
        horizon=T,
        epochs=12,
        batch_size=50,
        lr=0.03,
        generator=torch.Generator().manual_seed(0),
    )
    true_nll = maxent_irl_loss(torch.einsum("sfhw,f->shw", f, TRUE_THETA), demo_path=demo, start=st, horizon=T).item()
    assert result.history[-1] < result.history[0]
    assert result.history[-1] - true_nll < 0.1 * (result.history[0] - true_nll)  # closes >= 90% of the gap
    with torch.no_grad():
        r = model(feats)[:, 0]
    svf = state_visitation(soft_value_iteration(r, horizon=T, start=start)).svf
    exp_c = feature_counts(feats, visitation=svf).mean(0)
    emp_c = feature_counts(f, visitation=demo_visitation(demo, start=st, horizon=T, shape=(len(f), H, W))).mean(0)
    assert ((exp_c - emp_c).abs() / emp_c.abs() < 0.1).all(), (exp_c, emp_c)
    # deterministic per seed
    again = fit_deep_maxent(
        make_model(0),
        features=f,
        demo_path=demo,
        start=st,
        horizon=T,
        epochs=2,
        batch_size=50,
        lr=0.03,
        generator=torch.Generator().manual_seed(0),
    )
    again2 = fit_deep_maxent(
        make_model(0),
        features=f,
        demo_path=demo,
        start=st,
        horizon=T,
        epochs=2,
        batch_size=50,
        lr=0.03,
        generator=torch.Generator().manual_seed(0),
    )
    assert again.step_losses == again2.step_losses


def test_learner_bad_inputs():
    feats, start = synthetic_scenes(2, seed=0)
    demo = start[:, None, :]
    with pytest.raises(ValueError, match=r"features must be a float tensor \[N, F, H, W\]"):
        fit_linear_maxent(feats[0], demo_path=demo, start=start, horizon=T)
    with pytest.raises(ValueError, match="optimizer must be"):
        fit_linear_maxent(feats, demo_path=demo, start=start, horizon=T, optimizer="lbfgs")
    with pytest.raises(ValueError, match=r"init must have shape \[3\]"):
        fit_linear_maxent(feats, demo_path=demo, start=start, horizon=T, init=torch.zeros(2))
    with pytest.raises(ValueError, match="model must map"):
        fit_deep_maxent(nn.Conv2d(3, 2, 1), features=feats, demo_path=demo, start=start, horizon=T, epochs=1)
    with pytest.raises(ValueError, match="batch_size must be an integer >= 1"):
        fit_deep_maxent(make_model(0), features=feats, demo_path=demo, start=start, horizon=T, batch_size=0)
