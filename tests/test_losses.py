"""Loss unit tests: WTA winner selection, Huber, LaneGCN max-margin, focal loss and the total."""

from __future__ import annotations

import pytest
import torch
from test_model_support import one_torch_thread, tiny_batch, tiny_config  # noqa: F401 (autouse fixture)

from fim_predictor.losses import (
    average_errors,
    endpoint_errors,
    fim_loss,
    last_valid_index,
    max_margin_loss,
    sigmoid_focal_loss,
    winner_index,
    wta_huber_loss,
)
from fim_predictor.model.config import LossConfig
from fim_predictor.model.fim import FiMModel


def _case():
    target = torch.tensor([[[1.0, 0.0], [2.0, 0.0], [3.0, 0.0], [9.0, 9.0]]])  # [1, 4, 2]; last step invalid
    mask = torch.tensor([[True, True, True, False]])
    modes = torch.zeros(1, 3, 4, 2)
    modes[0, 0] = target[0] + torch.tensor([0.0, 3.0])  # off by 3 everywhere
    modes[0, 1] = target[0] + torch.tensor([[0.0, 2.5], [0.0, 2.5], [0.0, 0.5], [0.0, 0.0]])  # best endpoint
    modes[0, 2] = target[0] + torch.tensor([[0.0, 0.0], [0.0, 0.0], [0.0, 1.0], [0.0, 0.0]])  # best average
    return modes, target, mask


def test_winner_selection_fde_vs_ade() -> None:
    modes, target, mask = _case()
    assert last_valid_index(mask).tolist() == [2]
    torch.testing.assert_close(endpoint_errors(modes, target, mask), torch.tensor([[3.0, 0.5, 1.0]]))
    torch.testing.assert_close(average_errors(modes, target, mask), torch.tensor([[3.0, 5.5 / 3, 1 / 3]]))
    assert winner_index(modes, target, mask, "fde").tolist() == [1]
    assert winner_index(modes, target, mask, "ade").tolist() == [2]
    with pytest.raises(ValueError, match="rule"):
        winner_index(modes, target, mask, "minmax")  # type: ignore[arg-type]


def test_winner_ties_go_to_the_lowest_index() -> None:
    modes = torch.zeros(1, 3, 2, 2)
    target = torch.ones(1, 2, 2)
    assert winner_index(modes, target, torch.ones(1, 2, dtype=torch.bool)).tolist() == [0]


def test_wta_huber_hand_computed() -> None:
    modes, target, mask = _case()
    modes.requires_grad_(True)
    # winner 1: residuals (0, 2.5), (0, 2.5), (0, 0.5) on the 3 valid steps -> 6 coordinates
    loss = wta_huber_loss(modes, target, mask, torch.tensor([1]), beta=1.0)
    expected = (2.0 + 2.0 + 0.5 * 0.5**2) / 6
    assert loss.item() == pytest.approx(expected)
    loss.backward()
    assert modes.grad[0, 0].abs().sum() == 0 and modes.grad[0, 2].abs().sum() == 0
    assert modes.grad[0, 1, 3].abs().sum() == 0  # the masked step gets nothing


def test_max_margin_hand_computed() -> None:
    scores = torch.tensor([[0.5, 0.3, 0.2], [0.1, 0.6, 0.3], [0.2, 0.3, 0.5]], requires_grad=True)
    errors = torch.tensor([[1.0, 0.5, 0.65], [0.1, 1.0, 0.2], [3.0, 4.0, 5.0]])
    # sample 0: winner 1, only mode 0 exceeds it by > 0.2: relu(0.2 - (0.3 - 0.5)) = 0.4
    # sample 1: winner 0, only mode 1 qualifies: relu(0.2 - (0.1 - 0.6)) = 0.7
    # sample 2: winner's error 3.0 >= 2.0, ignored
    loss = max_margin_loss(scores, errors)
    assert loss.item() == pytest.approx(0.55)
    loss.backward()
    assert scores.grad[2].abs().sum() == 0
    satisfied = max_margin_loss(torch.tensor([[0.9, 0.05, 0.05]]), torch.tensor([[0.1, 1.0, 1.0]]))
    assert satisfied.item() == 0.0
    none = max_margin_loss(torch.tensor([[0.5, 0.5]], requires_grad=True), torch.tensor([[5.0, 6.0]]))
    assert none.item() == 0.0 and none.requires_grad


def test_focal_loss_hand_computed() -> None:
    logits = torch.tensor([0.3, -1.0, 2.0])
    targets = torch.tensor([True, False, False])
    p = torch.sigmoid(logits)
    per = torch.stack(
        [
            -0.25 * (1 - p[0]) ** 2 * torch.log(p[0]),
            -0.75 * p[1] ** 2 * torch.log(1 - p[1]),
            -0.75 * p[2] ** 2 * torch.log(1 - p[2]),
        ]
    )
    torch.testing.assert_close(sigmoid_focal_loss(logits, targets, normalization="none"), per)
    torch.testing.assert_close(sigmoid_focal_loss(logits, targets, normalization="mean"), per.mean())
    torch.testing.assert_close(sigmoid_focal_loss(logits, targets), per.sum() / 1.0)
    # gamma 0, alpha < 0: plain BCE
    bce = torch.nn.functional.binary_cross_entropy_with_logits(logits, targets.float())
    torch.testing.assert_close(sigmoid_focal_loss(logits, targets, alpha=-1, gamma=0, normalization="mean"), bce)
    with pytest.raises(ValueError, match="same shape"):
        sigmoid_focal_loss(logits, targets[:2])


def test_focal_loss_matches_torchvision() -> None:
    ops = pytest.importorskip("torchvision.ops")
    torch.manual_seed(0)
    logits = torch.randn(2, 3, 5, 5)
    targets = torch.rand(2, 3, 5, 5) > 0.8
    ours = sigmoid_focal_loss(logits, targets, normalization="mean")
    torch.testing.assert_close(ours, ops.sigmoid_focal_loss(logits, targets.float(), reduction="mean"))


def test_total_is_the_weighted_sum() -> None:
    torch.manual_seed(0)
    config = tiny_config()
    config.loss = LossConfig(ogm_weight=0.5, reg_weight=2.0, cls_weight=3.0, proposal_weight=0.25, mean_weight=0.5)
    batch = tiny_batch(config, scenes=1, targets=2)
    model = FiMModel(config)
    out = model(batch, generator=torch.Generator().manual_seed(0))
    terms = fim_loss(out, batch, config)
    reg = 0.5 * terms.reg_proposal + 0.25 * terms.reg_all + terms.reg_refined
    expected = terms.irl + 0.5 * terms.ogm + 2.0 * reg + 3.0 * terms.cls
    torch.testing.assert_close(terms.total, expected)
    # irl is the per-cell NLL (normalize_irl): the raw NLL / (H_plan + 1)
    torch.testing.assert_close(terms.irl, out.irl_nll.mean() / 9)
    assert set(terms.as_dict()) == {"total", "irl", "ogm", "reg_proposal", "reg_all", "reg_refined", "cls"}


def test_mean_weight_zero_leaves_the_cluster_means_unregressed() -> None:
    torch.manual_seed(0)
    config = tiny_config()
    config.loss = LossConfig(mean_weight=0.0, proposal_weight=0.0, cls_weight=0.0, ogm_weight=0.0)
    batch = tiny_batch(config, scenes=1, targets=2)
    model = FiMModel(config)
    out = model(batch, generator=torch.Generator().manual_seed(0))
    terms = fim_loss(out, batch, config)
    assert float(terms.reg_proposal.detach()) > 0  # still computed and logged
    torch.testing.assert_close(terms.total, terms.irl + terms.reg_refined)
    # the refined trajectories start from the detached means: no regression gradient reaches the proposal head
    # through its positions, only through the mode features of the refinement
    grads = torch.autograd.grad(terms.reg_refined, out.proposals, retain_graph=True, allow_unused=True)[0]
    assert grads is None or float(grads.abs().sum()) == 0.0
    with pytest.raises(ValueError, match=">= 0"):
        LossConfig(mean_weight=-1.0)
