"""decoder.refine_pose_bias: the refinement's queries attend around where their trajectory goes."""

from __future__ import annotations

import math

import pytest
import torch
from test_model_support import (  # noqa: F401 (one_torch_thread: autouse fixture)
    assert_gradients_reach_every_parameter,
    one_torch_thread,
    tiny_batch,
    tiny_config,
    tiny_decoder,
)

from fim_predictor.checkpoint import model_config_from_dict, model_config_to_dict
from fim_predictor.model.context_encoder import Context, cross_pose_features, relative_pose_features
from fim_predictor.model.fim import FiMModel
from fim_predictor.model.refinement import TrajectoryQueries


def test_cross_pose_features_put_the_key_in_the_query_frame() -> None:
    query = torch.tensor([[[1.0, 2.0, math.pi / 2]]])  # [1, 1, 3] facing +y
    keys = torch.tensor([[[1.0, 12.0, math.pi / 2], [-4.0, 2.0, 0.0]]])  # [1, 2, 3]
    rel = cross_pose_features(query, keys, 10.0)[0, 0]  # [2, 5]
    # 10 m straight ahead, same heading; 5 m to the right... of +y is -x: the second key lies 5 m to the left
    torch.testing.assert_close(rel[0], torch.tensor([1.0, 0.0, 1.0, 1.0, 0.0]), atol=1e-6, rtol=0)
    torch.testing.assert_close(rel[1], torch.tensor([0.0, 0.5, 0.5, 0.0, -1.0]), atol=1e-6, rtol=0)


def test_relative_pose_features_are_the_square_case() -> None:
    poses = torch.randn(2, 5, 3, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(relative_pose_features(poses, 50.0), cross_pose_features(poses, poses, 50.0))


def _queries(pose_bias: bool, layers: int = 2) -> TrajectoryQueries:
    torch.manual_seed(0)
    return TrajectoryQueries(
        16, future_steps=6, token_stride=3, layers=layers, num_heads=2, dropout=0.0, pose_bias=pose_bias
    )


def _context(poses: torch.Tensor) -> Context:
    b, n, _ = poses.shape
    tokens = torch.randn(b, n, 16, generator=torch.Generator().manual_seed(1))
    return Context(tokens=tokens, valid=torch.ones(b, n, dtype=torch.bool), poses=poses, pos_embedding=tokens * 0)


def test_pose_bias_reads_each_token_pose_from_its_last_step() -> None:
    module = _queries(True)
    proposals = torch.zeros(1, 1, 6, 2)  # [B, K, Tf, 2]
    proposals[0, 0, :, 0] = torch.arange(1, 7, dtype=torch.float32)  # straight ahead: tokens end at x = 3, 6
    proposals[0, 0, 5] = torch.tensor([3.0, 3.0])  # the second token turns left: from (3, 0) to (3, 3)
    key = torch.tensor([[[3.0, 0.0, 0.0]]])  # one context token at (3, 0)
    bias = module.pose_bias(proposals, _context(key))  # [layers, B, h, K*n, N]
    assert bias.shape == (2, 1, 2, 2, 1)
    expected = module.rpe(
        torch.tensor([[0.0, 0.0, 0.0, 1.0, 0.0], [-3.0 / 50, 0.0, 3.0 / 50, 0.0, -1.0]])
    )  # first token sits on the key; the second (heading +y, at (3, 3)) has it 3 m behind
    torch.testing.assert_close(bias[:, 0, :, :, 0].permute(2, 0, 1).reshape(2, -1), expected, atol=1e-5, rtol=0)


def test_pose_bias_changes_the_queries_only_when_on_and_moves_with_the_context() -> None:
    proposals = torch.randn(2, 3, 6, 2, generator=torch.Generator().manual_seed(2)) * 5
    features = torch.randn(2, 3, 16, generator=torch.Generator().manual_seed(3))
    poses = torch.randn(2, 4, 3, generator=torch.Generator().manual_seed(4)) * 5  # [B, N, 3]
    moved = poses.clone()
    moved[:, 0, :2] += 30.0  # one context token elsewhere: only its attention weight can change
    near, far = _context(poses), _context(moved)
    off, on = _queries(False), _queries(True)
    assert off.rpe is None and on.rpe is not None
    # without the bias the key poses enter only through pos_embedding (zero here): the result ignores them
    torch.testing.assert_close(off(proposals, features, near), off(proposals, features, far))
    assert not torch.allclose(on(proposals, features, near), on(proposals, features, far))
    assert _queries(True, layers=0).rpe is None  # nothing to bias
    with pytest.raises(RuntimeError, match="pose_bias=True"):
        off.pose_bias(proposals, near)


def test_model_with_pose_bias_trains_every_parameter_and_old_configs_read_off() -> None:
    config = tiny_config(decoder=tiny_decoder(refine_pose_bias=True))
    model = FiMModel(config).train()
    batch = tiny_batch(config)
    out = model(batch)
    model.loss(batch, out).total.backward()
    assert_gradients_reach_every_parameter(model)
    assert any("trajectory_queries.rpe" in n for n, _ in model.named_parameters())
    stored = model_config_to_dict(config)
    assert stored["decoder"]["refine_pose_bias"] is True
    del stored["decoder"]["refine_pose_bias"]  # a checkpoint from before the option
    assert model_config_from_dict(stored).decoder.refine_pose_bias is False


def test_pose_bias_needs_no_extra_inputs_and_is_deterministic() -> None:
    config = tiny_config(decoder=tiny_decoder(refine_pose_bias=True))
    torch.manual_seed(0)
    a = FiMModel(config).eval()
    torch.manual_seed(0)
    b = FiMModel(config).eval()
    batch = tiny_batch(config)
    with torch.no_grad():
        torch.testing.assert_close(a(batch).trajectories, b(batch).trajectories)


@pytest.mark.parametrize("pose_bias", [False, True])
def test_refinement_shapes_with_and_without_pose_bias(pose_bias: bool) -> None:
    module = _queries(pose_bias)
    out = module(torch.zeros(2, 3, 6, 2), torch.zeros(2, 3, 16), _context(torch.zeros(2, 4, 3)))
    assert out.shape == (2, 3, 2, 16)
