"""maxent_nll, the one MaxEnt NLL: gradient SVF - counts, and every loss / learner / the QIRL head reports it."""

import pytest
import torch
from test_irl_loss import setup_case
from test_model_support import one_torch_thread, tiny_batch, tiny_config  # noqa: F401 (autouse fixture)

import fim_irl.loss
from fim_irl import (
    demo_visitation,
    fit_linear_maxent,
    maxent_irl_loss,
    maxent_nll,
    soft_value_iteration,
    state_visitation,
)
from fim_predictor.model.qirl_head import QIRLHead

B, H, W, T = 3, 5, 6, 6  # as setup_case


def case(dtype=torch.float64):
    """:func:`setup_case` (rewards ``[B, H, W]``, a wall, starts, demos) and the demos' counts ``[B, H, W]``."""
    reward, valid, start, demo, _ = setup_case(dtype)
    counts = demo_visitation(demo, start=start, horizon=T, shape=(B, H, W), valid=valid, dtype=dtype)
    return reward, valid, start, demo, counts


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_gradient_is_svf_minus_counts(dtype):
    reward, valid, start, _, counts = case(dtype)
    solved = soft_value_iteration(reward, horizon=T, valid=valid, start=start)
    r = reward.clone().requires_grad_(True)
    nll = maxent_nll(r, solved=solved, counts=counts)  # [B]
    assert nll.shape == (B,)
    torch.testing.assert_close(nll.detach(), solved.log_z - (reward * counts).sum(dim=(1, 2)), rtol=0, atol=1e-5)
    weight = torch.tensor([0.5, 2.0, -1.0], dtype=dtype)
    (grad,) = torch.autograd.grad((weight * nll).sum(), r)
    svf = state_visitation(solved).svf
    assert torch.equal(grad, weight[:, None, None] * (svf - counts))
    assert (grad[~valid] == 0).all()


def test_differentiable_solve_is_differentiated_by_autograd():
    reward, valid, start, _, counts = case()
    r = reward.clone().requires_grad_(True)
    nll = maxent_nll(
        r, solved=soft_value_iteration(r, horizon=T, valid=valid, start=start, differentiable=True), counts=counts
    )
    (grad,) = torch.autograd.grad(nll.sum(), r, create_graph=True)
    assert grad.requires_grad  # a graph through the recursion: higher-order use works
    svf = state_visitation(soft_value_iteration(reward, horizon=T, valid=valid, start=start)).svf
    torch.testing.assert_close(grad.detach(), svf - counts, rtol=0, atol=1e-10)


def test_visitation_only_when_a_gradient_is_needed(monkeypatch):
    reward, valid, start, _, counts = case()
    solved = soft_value_iteration(reward, horizon=T, valid=valid, start=start)
    calls = []
    real = fim_irl.loss.visitation_frequency
    monkeypatch.setattr(fim_irl.loss, "visitation_frequency", lambda res: calls.append(res) or real(res))
    value = maxent_nll(reward, solved=solved, counts=counts)
    with torch.no_grad():
        assert torch.equal(maxent_nll(reward.clone().requires_grad_(True), solved=solved, counts=counts), value)
    assert not calls
    assert torch.equal(maxent_nll(reward.clone().requires_grad_(True), solved=solved, counts=counts), value)
    assert len(calls) == 1


def test_bad_inputs():
    reward, valid, start, _, counts = case()
    with pytest.raises(ValueError, match="with a start"):
        maxent_nll(reward, solved=soft_value_iteration(reward, horizon=T), counts=counts)
    with pytest.raises(ValueError, match="counts must have the reward's shape"):
        maxent_nll(reward, solved=soft_value_iteration(reward, horizon=T, start=start), counts=counts[:1])


@pytest.mark.parametrize("gradient", ["analytic", "autograd"])
def test_maxent_irl_loss_is_maxent_nll(gradient):
    reward, valid, start, demo, counts = case()
    r1, r2 = reward.clone().requires_grad_(True), reward.clone().requires_grad_(True)
    loss = maxent_irl_loss(r1, demo_path=demo, start=start, horizon=T, valid=valid, reduction="none", gradient=gradient)
    solved = soft_value_iteration(reward, horizon=T, valid=valid, start=start)
    nll = maxent_nll(r2, solved=solved, counts=counts)
    torch.testing.assert_close(loss, nll, rtol=0, atol=0 if gradient == "analytic" else 1e-12)
    (g1,) = torch.autograd.grad(loss.sum(), r1)
    (g2,) = torch.autograd.grad(nll.sum(), r2)
    torch.testing.assert_close(g1, g2, rtol=0, atol=0 if gradient == "analytic" else 1e-10)


def test_linear_learners_report_the_nll_of_their_weights():
    g = torch.Generator().manual_seed(1)
    feats = torch.randn(2, 3, H, W, generator=g)  # two scenes
    _, _, start, demo, _ = case(torch.float32)
    start, demo = start[:2], demo[:2]
    theta = torch.tensor([0.3, -0.2, 0.1])
    ref = maxent_irl_loss(torch.einsum("sfhw,f->shw", feats, theta), demo_path=demo, start=start, horizon=T).item()
    per_demo = fit_linear_maxent(feats, demo_path=demo, start=start, horizon=T, steps=1, init=theta)
    assert per_demo.history == [ref]
    rows = torch.tensor([0, 0, 1])  # scene 0 twice: its demo weighs 2 / 3
    grouped = fit_linear_maxent(
        feats, demo_path=demo[rows], start=start, horizon=T, steps=1, init=theta, scene_index=rows
    )
    ref3 = maxent_irl_loss(
        torch.einsum("sfhw,f->shw", feats[rows], theta), demo_path=demo[rows], start=start[rows], horizon=T
    ).item()
    assert grouped.history[0] == pytest.approx(ref3, rel=1e-6)


def test_qirl_head_irl_nll_equals_maxent_irl_loss():
    config = tiny_config()
    batch = tiny_batch(config)
    torch.manual_seed(0)
    head = QIRLHead(16, grid=config.grid.spec, plan_horizon=config.grid.plan_horizon, reward_layers=2)
    tokens = torch.randn(len(batch), config.grid.num_cells, 16, requires_grad=True)
    out = head(tokens, num_rollouts=3, generator=None, demo_path=batch.demo_path, demo_length=batch.demo_length)
    ref = maxent_irl_loss(
        out.reward,
        demo_path=batch.demo_path,
        start=head.start_cells(len(batch), tokens.device),
        horizon=config.grid.plan_horizon,
        demo_length=batch.demo_length.clamp(min=0) + 1,  # the head's demo_length counts moves, the loss cells
        reduction="none",
    )
    assert torch.equal(out.irl_nll, ref)
    (g_head,) = torch.autograd.grad(out.irl_nll.sum(), tokens, retain_graph=True)
    (g_ref,) = torch.autograd.grad(ref.sum(), tokens)
    assert torch.equal(g_head, g_ref)
