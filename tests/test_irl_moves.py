"""The one definition of the grid dynamics: move sets, step_cells (torch + numpy), action_mask."""

import numpy as np
import pytest
import torch

from fim_irl import MOVES_4, MOVES_8, STAY, action_mask, soft_value_iteration, step_cells


def test_move_sets():
    assert len(MOVES_8) == 9 and len(MOVES_4) == 5
    assert MOVES_8[STAY] == (0, 0) and MOVES_4[STAY] == (0, 0)
    assert set(MOVES_8) == {(di, dj) for di in (-1, 0, 1) for dj in (-1, 0, 1)}
    assert set(MOVES_4) == {(0, 0), (-1, 0), (1, 0), (0, -1), (0, 1)}
    assert MOVES_8[1:] == tuple(sorted(MOVES_8[1:]))  # raster order after stay


def test_step_cells_rules_torch_and_numpy():
    valid = torch.ones(3, 4, dtype=torch.bool)
    valid[1, 2] = False
    cells = torch.tensor([[0, 0], [0, 0], [1, 1], [1, 1], [2, 3], [1, 1]])
    actions = torch.tensor([MOVES_8.index((1, 1)), MOVES_8.index((-1, 0)), MOVES_8.index((0, 1)), 0, 8, 8])
    nxt, bad = step_cells(cells, actions, shape=(3, 4), valid=valid)
    assert nxt.tolist() == [[1, 1], [0, 0], [1, 1], [1, 1], [2, 3], [2, 2]]
    assert bad.tolist() == [False, True, True, False, True, False]
    nn_, bn = step_cells(cells.numpy(), actions.numpy(), shape=(3, 4), valid=valid.numpy())
    assert isinstance(nn_, np.ndarray) and isinstance(bn, np.ndarray)
    np.testing.assert_array_equal(nn_, nxt.numpy())
    np.testing.assert_array_equal(bn, bad.numpy())
    # a single cell and a Python int action, as an env would call it
    c, b = step_cells(np.array([0, 3]), 5, shape=(3, 4))
    assert c.tolist() == [0, 3] and bool(b)
    # batched valid [B, H, W]
    vb = torch.ones(2, 3, 4, dtype=torch.bool)
    vb[1, 0, 1] = False
    nb, bb = step_cells(torch.tensor([[[0, 0]], [[0, 0]]]), torch.tensor([[5], [5]]), shape=(3, 4), valid=vb)
    assert nb[:, 0].tolist() == [[0, 1], [0, 0]] and bb[:, 0].tolist() == [False, True]


def test_action_mask_matches_step_cells_and_policy_support():
    g = torch.Generator().manual_seed(0)
    valid = torch.rand(2, 5, 6, generator=g) > 0.3
    for moves in (MOVES_8, MOVES_4):
        mask = action_mask(valid, moves=moves)
        assert mask.shape == (2, len(moves), 5, 6)
        ii, jj = torch.meshgrid(torch.arange(5), torch.arange(6), indexing="ij")
        cells = torch.stack([ii, jj], -1).reshape(1, -1, 2).expand(2, -1, -1)
        for a in range(len(moves)):
            _, bad = step_cells(cells, torch.full(cells.shape[:2], a), shape=(5, 6), valid=valid, moves=moves)
            assert torch.equal(~bad.reshape(2, 5, 6), mask[:, a])
        res = soft_value_iteration(torch.zeros(2, 5, 6), horizon=2, valid=valid, moves=moves)
        pi = res.policy
        fin = torch.isfinite(res.values[:, :2])[:, :, None]
        assert torch.equal(pi > 0, mask[:, None] & fin)
    assert action_mask(valid[0]).shape == (9, 5, 6)


def test_step_cells_bad_input():
    with pytest.raises(ValueError, match=r"cells must have shape \[..., 2\]"):
        step_cells(torch.zeros(3, 3, dtype=torch.long), torch.zeros(3, dtype=torch.long), shape=(4, 4))
    with pytest.raises(ValueError, match="actions must lie in"):
        step_cells(torch.zeros(2, 2, dtype=torch.long), torch.tensor([0, 9]), shape=(4, 4))
    with pytest.raises(ValueError, match="cells must lie on the 4x4 grid"):
        step_cells(torch.tensor([[4, 0]]), torch.tensor([0]), shape=(4, 4))
    with pytest.raises(ValueError, match="cells must be integers"):
        step_cells(torch.zeros(1, 2), torch.tensor([0]), shape=(4, 4))
    with pytest.raises(ValueError, match="valid must have shape"):
        step_cells(
            torch.zeros(1, 2, dtype=torch.long),
            torch.tensor([0]),
            shape=(4, 4),
            valid=torch.ones(3, 3, dtype=torch.bool),
        )
    with pytest.raises(ValueError, match="shape must be"):
        step_cells(torch.zeros(1, 2, dtype=torch.long), torch.tensor([0]), shape=(4,))
    with pytest.raises(ValueError, match="valid must be a bool mask"):
        action_mask(torch.ones(2, 2))
