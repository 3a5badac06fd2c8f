"""maxent_irl_loss: value, exact gradient (analytic == autograd == finite differences), demo conventions."""

import pytest
import torch

from fim_irl import MOVES_4, MOVES_8, demo_visitation, maxent_irl_loss, soft_value_iteration, state_visitation


def setup_case(dtype=torch.float64, seed=0):
    g = torch.Generator().manual_seed(seed)
    B, H, W, T = 3, 5, 6, 6
    R = torch.randn(B, H, W, generator=g, dtype=dtype)
    valid = torch.ones(B, H, W, dtype=torch.bool)
    valid[1, 2, 2:5] = False
    start = torch.tensor([[0, 0], [2, 1], [4, 5]])
    demo = torch.tensor(
        [
            [[0, 0], [1, 1], [2, 2], [3, 3], [3, 4], [3, 4], [4, 5]],
            [[2, 1], [1, 2], [1, 3], [1, 4], [2, 5], [3, 5], [-1, -1]],  # -1 padding, stay-padded
            [[4, 5], [4, 4], [3, 3], [9, 9], [0, 0], [0, 0], [0, 0]],  # leaves the grid at step 3: truncated
        ]
    )
    return R, valid, start, demo, T


@pytest.mark.parametrize("moves", [MOVES_8])
def test_loss_value_and_gradients(moves):
    R, valid, start, demo, T = setup_case()
    R1 = R.clone().requires_grad_(True)
    loss_a = maxent_irl_loss(R1, demo_path=demo, start=start, horizon=T, valid=valid, reduction="sum")
    (ga,) = torch.autograd.grad(loss_a, R1)
    R2 = R.clone().requires_grad_(True)
    loss_g = maxent_irl_loss(
        R2, demo_path=demo, start=start, horizon=T, valid=valid, reduction="sum", gradient="autograd"
    )
    (gg,) = torch.autograd.grad(loss_g, R2)
    assert loss_a.item() == pytest.approx(loss_g.item(), abs=1e-10)
    torch.testing.assert_close(ga, gg, atol=1e-10, rtol=0)
    # gradient == SVF - demo counts
    res = soft_value_iteration(R, horizon=T, valid=valid, start=start)
    counts = demo_visitation(demo, start=start, horizon=T, shape=R.shape)
    torch.testing.assert_close(ga, state_visitation(res).svf - counts, atol=1e-12, rtol=0)
    # central finite differences on a subset of valid cells
    eps = 1e-5
    idx = [(0, 0, 0), (0, 2, 2), (1, 1, 3), (1, 4, 0), (2, 3, 3), (2, 4, 5), (2, 0, 0)]
    for b, i, j in idx:
        Rp, Rm = R.clone(), R.clone()
        Rp[b, i, j] += eps
        Rm[b, i, j] -= eps
        lp = maxent_irl_loss(Rp, demo_path=demo, start=start, horizon=T, valid=valid, reduction="sum")
        lm = maxent_irl_loss(Rm, demo_path=demo, start=start, horizon=T, valid=valid, reduction="sum")
        fd = (lp - lm).item() / (2 * eps)
        assert fd == pytest.approx(ga[b, i, j].item(), abs=1e-7)
    # blocked cells get zero gradient (never visited by either side)
    assert (ga[~valid] == 0).all()


def test_loss_equals_negative_log_path_probability():
    R, valid, start, demo, T = setup_case()
    per = maxent_irl_loss(R, demo_path=demo, start=start, horizon=T, valid=valid, reduction="none")
    res = soft_value_iteration(R, horizon=T, valid=valid, start=start)
    pi = res.policy
    for b, cells in enumerate(
        [
            [(0, 0), (1, 1), (2, 2), (3, 3), (3, 4), (3, 4), (4, 5)],
            [(2, 1), (1, 2), (1, 3), (1, 4), (2, 5), (3, 5), (3, 5)],
            [(4, 5), (4, 4), (3, 3), (3, 3), (3, 3), (3, 3), (3, 3)],
        ]
    ):
        lp = 0.0
        for t in range(T):
            a = MOVES_8.index((cells[t + 1][0] - cells[t][0], cells[t + 1][1] - cells[t][1]))
            lp += torch.log(pi[b, t, a, cells[t][0], cells[t][1]]).item()
        assert per[b].item() == pytest.approx(-lp, abs=1e-9)
    mean = maxent_irl_loss(R, demo_path=demo, start=start, horizon=T, valid=valid)
    assert mean.item() == pytest.approx(per.mean().item())


def test_demo_length_and_longer_demo():
    R, valid, start, demo, T = setup_case()
    a = maxent_irl_loss(R, demo_path=demo, start=start, horizon=T, valid=valid, demo_length=torch.tensor([7, 6, 3]))
    b = maxent_irl_loss(R, demo_path=demo, start=start, horizon=T, valid=valid)
    assert a.item() == pytest.approx(b.item())
    # a demo longer than T + 1 cells is cut to T + 1
    long = torch.cat([demo, demo[:, -1:].expand(-1, 5, -1)], dim=1)
    long[2] = demo[2, 0]
    c = maxent_irl_loss(R, demo_path=long[:, :], start=start, horizon=3, valid=valid, reduction="none")
    d = maxent_irl_loss(R, demo_path=long[:, :4], start=start, horizon=3, valid=valid, reduction="none")
    torch.testing.assert_close(c, d)


def test_float32_gradient_matches_float64():
    R, valid, start, demo, T = setup_case()
    R32 = R.float().requires_grad_(True)
    maxent_irl_loss(R32, demo_path=demo, start=start, horizon=T, valid=valid).backward()
    R64 = R.clone().requires_grad_(True)
    maxent_irl_loss(R64, demo_path=demo, start=start, horizon=T, valid=valid).backward()
    assert R32.grad.dtype == torch.float32
    torch.testing.assert_close(R32.grad.double(), R64.grad, atol=1e-5, rtol=0)


def test_moves4_gradient_autograd_agrees():
    R, valid, start, _, T = setup_case()
    demo = torch.tensor([[[0, 0], [0, 1], [1, 1]], [[2, 1], [1, 1], [1, 2]], [[4, 5], [4, 4], [4, 4]]])
    R1 = R.clone().requires_grad_(True)
    maxent_irl_loss(R1, demo_path=demo, start=start, horizon=T, valid=valid, moves=MOVES_4).backward()
    R2 = R.clone().requires_grad_(True)
    maxent_irl_loss(
        R2, demo_path=demo, start=start, horizon=T, valid=valid, moves=MOVES_4, gradient="autograd"
    ).backward()
    torch.testing.assert_close(R1.grad, R2.grad, atol=1e-10, rtol=0)
    with pytest.raises(ValueError, match="demo_path must step between neighbouring cells"):
        diagonal = torch.tensor([[[0, 0], [1, 1], [1, 1]]]).expand(3, -1, -1)
        maxent_irl_loss(R, demo_path=diagonal, start=torch.zeros(3, 2, dtype=torch.long), horizon=T, moves=MOVES_4)


def test_loss_bad_inputs():
    R, valid, start, demo, T = setup_case()
    with pytest.raises(ValueError, match="demo_path must step between neighbouring cells"):
        bad = demo.clone()
        bad[0, 2] = torch.tensor([4, 4])
        maxent_irl_loss(R, demo_path=bad, start=start, horizon=T, valid=valid)
    with pytest.raises(ValueError, match=r"demo_path\[:, 0\] must equal start"):
        maxent_irl_loss(R, demo_path=demo, start=start.flip(0), horizon=T)
    with pytest.raises(ValueError, match=r"demo_path must have shape \[3, Ld, 2\]"):
        maxent_irl_loss(R, demo_path=demo[:2], start=start, horizon=T)
    with pytest.raises(ValueError, match="demo_path must hold integer"):
        maxent_irl_loss(R, demo_path=demo.float(), start=start, horizon=T)
    with pytest.raises(ValueError, match="demo_path must not enter blocked cells"):
        bad = demo.clone()
        bad[1, 1:4] = torch.tensor([[2, 2], [2, 3], [2, 4]])
        maxent_irl_loss(R, demo_path=bad, start=start, horizon=T, valid=valid)
    with pytest.raises(ValueError, match="reduction must be"):
        maxent_irl_loss(R, demo_path=demo, start=start, horizon=T, reduction="avg")
    with pytest.raises(ValueError, match="gradient must be"):
        maxent_irl_loss(R, demo_path=demo, start=start, horizon=T, gradient="numeric")
    with pytest.raises(ValueError, match="horizon must be >= 1"):
        maxent_irl_loss(R, demo_path=demo, start=start, horizon=0)
    with pytest.raises(ValueError, match="moves has no"):
        maxent_irl_loss(
            R, demo_path=demo[:, :2], start=start, horizon=T, moves=[(0, 1), (1, 0), (1, 1), (-1, -1), (-1, 1)]
        )
    with pytest.raises(ValueError, match="demo_length must be >= 1"):
        maxent_irl_loss(R, demo_path=demo, start=start, horizon=T, demo_length=torch.tensor([0, 1, 1]))


def test_loss_with_minus_inf_cells_no_nan():
    R, valid, start, demo, T = setup_case(torch.float32)
    R[0, 4, 0:3] = float("-inf")
    R = R * 1e3
    R.requires_grad_(True)
    loss = maxent_irl_loss(R, demo_path=demo, start=start, horizon=T, valid=valid)
    loss.backward()
    assert torch.isfinite(loss)
    assert not torch.isnan(R.grad).any()
    assert (R.grad[0, 4, 0:3] == 0).all()
