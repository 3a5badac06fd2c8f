"""Shapes and behaviour of every FiM module on tiny inputs."""

from __future__ import annotations

import dataclasses

import pytest
import torch
from test_model_support import needs_mamba, one_torch_thread, tiny_batch, tiny_config, tiny_decoder  # noqa: F401 (autouse fixture)

from fim_env.grid import GridSpec
from fim_predictor.model.agent_encoder import AgentEncoder
from fim_predictor.model.clustering import farthest_point_seeds, kmeans
from fim_predictor.model.config import GridConfig
from fim_predictor.model.context_encoder import ContextEncoder, agent_poses, lane_poses
from fim_predictor.model.cross_attention_reasoner import CrossAttentionReasoner
from fim_predictor.model.grid_queries import GridQueries
from fim_predictor.model.map_encoder import MapEncoder
from fim_predictor.model.mode_decoder import ModeDecoder
from fim_predictor.model.occupancy_head import OccupancyHead
from fim_predictor.model.proposal_decoder import ProposalDecoder
from fim_predictor.model.qirl_head import QIRLHead, Reasoning
from fim_predictor.model.refinement import TrajectoryQueries

C = 32
HEADS = {"num_heads": 4, "dropout": 0.0}  # the tiny config's attention settings


def context_encoder() -> ContextEncoder:
    return ContextEncoder(C, layers=1, rpe_hidden=16, distance_scale=50.0, **HEADS)


def qirl_head(config) -> QIRLHead:
    return QIRLHead(C, grid=config.grid.spec, plan_horizon=config.grid.plan_horizon, reward_layers=2)


@pytest.fixture(scope="module")
def setup():
    torch.manual_seed(0)
    config = tiny_config()
    batch = tiny_batch(config)
    agent_encoder = AgentEncoder(C, scales=2, blocks=1, num_types=10, input_scale=10.0, kinematics=True)
    agents = agent_encoder(batch.agent_features, batch.agent_mask, batch.agent_types)
    lanes = MapEncoder(C, layers=2, num_types=4)(batch.lane_features, batch.lane_types, batch.lane_intersection)
    nm = batch.lane_features.shape[1]
    lane_valid = torch.arange(nm)[None] < batch.lane_count[:, None]
    context = context_encoder()(
        agents,
        batch.agent_mask.any(-1),
        agent_poses(batch.agent_features, batch.agent_mask),
        lanes,
        lane_valid,
        lane_poses(batch.lane_features),
    )
    grid_tokens = GridQueries(C, grid=config.grid.spec, layers=1, distance_bias=True, **HEADS)(context)
    return config, batch, agents, lanes, context, grid_tokens


def test_encoder_shapes(setup) -> None:
    config, batch, agents, lanes, context, grid_tokens = setup
    b, na = batch.agent_types.shape
    nm = batch.lane_types.shape[1]
    assert agents.shape == (b, na, C)
    assert lanes.shape == (b, nm, C)
    assert context.tokens.shape == (b, na + nm, C)
    assert context.valid.shape == (b, na + nm) and context.poses.shape == (b, na + nm, 3)
    assert grid_tokens.shape == (b, 144, C)
    assert torch.isfinite(grid_tokens).all()
    # padding tokens are zeroed after the context encoder
    assert (context.tokens[~context.valid] == 0).all()


@pytest.mark.parametrize("th", [1, 5, 50])
def test_agent_encoder_any_history_length(th: int) -> None:
    x = torch.randn(2, 3, th, 6)
    mask = torch.ones(2, 3, th, dtype=torch.bool)
    out = AgentEncoder(C, scales=2, blocks=1, num_types=10)(x, mask, torch.zeros(2, 3, dtype=torch.long))
    assert out.shape == (2, 3, C)


def test_context_encoder_ignores_padding_tokens(setup) -> None:
    config, batch, agents, lanes, context, _ = setup
    enc = context_encoder().eval()
    na = agents.shape[1]
    valid_a = batch.agent_mask.any(-1)
    a_pose = agent_poses(batch.agent_features, batch.agent_mask)
    nm = lanes.shape[1]
    l_valid = torch.arange(nm)[None] < batch.lane_count[:, None]
    l_pose = lane_poses(batch.lane_features)
    out1 = enc(agents, valid_a, a_pose, lanes, l_valid, l_pose).tokens
    garbage = lanes.clone()
    garbage[~l_valid] = 100.0
    out2 = enc(agents, valid_a, a_pose, garbage, l_valid, l_pose).tokens
    torch.testing.assert_close(out1[:, :na], out2[:, :na])


def test_qirl_head_gathers_grid_tokens_along_grts(setup) -> None:
    config, batch, *_, grid_tokens = setup
    head = qirl_head(config)
    gen = torch.Generator().manual_seed(0)
    r = head(grid_tokens, num_rollouts=5, generator=gen, demo_path=batch.demo_path, demo_length=batch.demo_length)
    b = grid_tokens.shape[0]
    assert r.reward.shape == (b, 12, 12)
    assert r.irl_nll.shape == (b,) and torch.isfinite(r.irl_nll).all()
    assert r.cells.shape == (b, 5, 9, 2) and r.positions.shape == (b, 5, 9, 2)
    tokens = r.sequence_tokens()
    assert tokens.shape == (b, 5, 9, C)
    assert (r.cells[:, :, 0] == torch.tensor(config.grid.agent_cell)).all()
    bb, ll, tt = 1, 3, 4
    i, j = r.cells[bb, ll, tt].tolist()
    torch.testing.assert_close(tokens[bb, ll, tt], grid_tokens[bb, i * 12 + j])
    torch.testing.assert_close(r.positions[bb, ll, tt], torch.tensor([(i - 3) * 2.0, (j - 6) * 2.0]))


def test_cross_attention_reasoner_shape(setup) -> None:
    config, *_, grid_tokens = setup
    r = CrossAttentionReasoner(C, num_queries=7, **HEADS)(grid_tokens)
    assert r.tokens.shape == (grid_tokens.shape[0], 7, 1, C) and r.positions is None and r.reward is None


@pytest.mark.parametrize("hw", [(12, 12), (25, 25), (48, 32)])
def test_occupancy_head_shapes(hw) -> None:
    head = OccupancyHead(C, steps=4, base_channels=8, levels=2)
    h, w = hw
    out = head(torch.randn(2, h * w, C), torch.randn(2, h, w), (h, w))
    assert out.shape == (2, 4, h, w)
    assert head(torch.randn(2, h * w, C), None, (h, w)).shape == (2, 4, h, w)


def test_proposal_decoder_cell_embedding_equals_token_path(setup) -> None:
    config, batch, _, _, context, grid_tokens = setup
    torch.manual_seed(1)
    head = qirl_head(config)
    dec = ProposalDecoder(C, future_steps=8, reasoning_steps=9, num_queries=1, has_positions=True, **HEADS)
    r = head(grid_tokens, num_rollouts=6, generator=torch.Generator().manual_seed(0))
    fast = dec(context, r)
    slow = dec(context, Reasoning(tokens=r.sequence_tokens(), positions=r.positions))
    assert fast.trajectories.shape == (grid_tokens.shape[0], 6, 8, 2)
    assert fast.features.shape == (grid_tokens.shape[0], 6, C)
    torch.testing.assert_close(fast.trajectories, slow.trajectories, rtol=1e-4, atol=1e-5)


def test_proposal_decoder_without_reasoning(setup) -> None:
    config, _, _, _, context, _ = setup
    dec = ProposalDecoder(C, future_steps=8, reasoning_steps=0, num_queries=10, **HEADS)
    out = dec(context, None)
    assert out.trajectories.shape == (context.tokens.shape[0], 10, 8, 2)


def test_kmeans_shapes_order_and_gradient() -> None:
    torch.manual_seed(0)
    centres = torch.tensor([[0.0, 0.0], [10.0, 0.0], [0.0, 10.0]])
    pts = torch.cat([centres[k] + 0.1 * torch.randn(n, 2) for k, n in enumerate([5, 3, 8])])[None].repeat(2, 1, 1)
    pts.requires_grad_(True)
    out = kmeans(pts, 3, iterations=5)
    assert out.means.shape == (2, 3, 2) and out.sizes.tolist() == [[8, 5, 3]] * 2
    torch.testing.assert_close(out.means[0], torch.stack([pts[0, 8:].mean(0), pts[0, :5].mean(0), pts[0, 5:8].mean(0)]))
    assert out.assignment.shape == (2, 16) and (out.assignment[0, :5] == 1).all()
    out.means[:, 0].sum().backward()
    assert pts.grad[0, 8:].abs().sum() > 0 and pts.grad[0, :8].abs().sum() == 0
    again = kmeans(pts.detach(), 3, iterations=5)
    assert torch.equal(again.means, out.means.detach())


def test_kmeans_fewer_points_than_clusters_and_duplicates() -> None:
    pts = torch.tensor([[[0.0, 0.0], [1.0, 1.0]]], requires_grad=True)
    out = kmeans(pts, 4)
    assert out.means.shape == (1, 4, 2)
    assert out.sizes.tolist() == [[1, 1, 0, 0]]
    assert torch.isfinite(out.means).all()
    # empty clusters return their seed point (here the repeated first seed)
    same = torch.zeros(1, 5, 2)
    dup = kmeans(same, 3)
    assert dup.sizes.tolist() == [[5, 0, 0]] and torch.equal(dup.means, torch.zeros(1, 3, 2))
    assert farthest_point_seeds(torch.tensor([[[0.0], [5.0], [1.0]]]), 2).tolist() == [[2, 1]]


@pytest.mark.parametrize("refine_layers", [0, 2])
def test_trajectory_queries_shape(setup, refine_layers: int) -> None:
    *_, context, _ = setup
    tq = TrajectoryQueries(C, future_steps=8, token_stride=1, layers=refine_layers, **HEADS)
    b = context.tokens.shape[0]
    assert tq(torch.randn(b, 3, 8, 2), torch.randn(b, 3, C), context).shape == (b, 3, 8, C)


@pytest.mark.parametrize(
    "head", ["mlp", pytest.param("mamba", marks=needs_mamba), pytest.param("bimamba", marks=needs_mamba)]
)
@pytest.mark.parametrize("mode_sa", [True, False])
def test_mode_decoder_shapes(head: str, mode_sa: bool) -> None:
    md = ModeDecoder(
        C,
        head=head,
        mamba_layers=1,
        mamba_state=4,
        mode_self_attention=mode_sa,
        token_stride=1,
        relative_scores=True,
        **HEADS,
    )
    out = md(torch.randn(2, 3, 8, C), torch.tensor([[0.5, 0.25, 0.25]] * 2))
    assert out.offsets.shape == (2, 3, 8, 2) and out.logits.shape == (2, 3)


def test_grid_config_derives_agent_cell() -> None:
    g = GridConfig(height=16, width=10)
    assert g.agent_cell == (4, 5) and g.num_cells == 160
    assert g.spec.agent_cell == (4, 5) and type(g.spec) is GridSpec
    assert GridConfig.from_spec(g.spec, plan_horizon=7, layers=2) == GridConfig(
        height=16, width=10, plan_horizon=7, layers=2
    )
    with pytest.raises(ValueError, match="outside"):  # the geometry is validated by GridSpec
        GridConfig(height=4, width=4, agent_cell=(5, 0))


@pytest.mark.parametrize("reasoner", ["qirl", "cross_attention", "none"])
def test_only_the_composed_model_reads_the_config(reasoner: str) -> None:
    """Every part of FiMModel is built from plain numbers: none keeps a FiMConfig or one of its sub-configs."""
    from fim_predictor.model import config as config_module
    from fim_predictor.model.fim import FiMModel

    kinds = tuple(
        v
        for v in vars(config_module).values()
        if isinstance(v, type) and dataclasses.is_dataclass(v) and v is not GridSpec
    )
    model = FiMModel(tiny_config(reasoner=reasoner, decoder=tiny_decoder(member_weights=True)))
    for name, module in model.named_modules():
        if module is model:
            continue
        held = [key for key, value in vars(module).items() if isinstance(value, kinds)]
        assert not held, f"{name} holds config objects in {held}"


def test_relative_score_head_starts_at_the_cluster_shares_and_sees_mode_differences() -> None:
    from fim_predictor.model.mode_decoder import ScoreHead

    torch.manual_seed(0)
    head = ScoreHead(8, relative=True)
    sizes = torch.tensor([[0.5, 0.25, 0.125, 0.125], [0.7, 0.1, 0.1, 0.1]])  # [B, K] shares of L
    features = torch.randn(2, 4, 8) + 5.0  # a large common part, as in trained mode features
    with torch.no_grad():
        head.net[-1].weight.zero_()
        head.net[-1].bias.zero_()
    torch.testing.assert_close(torch.softmax(head(features, sizes), -1), sizes)
    # a shift common to every mode changes only the uncentred input; the centred one is unchanged
    torch.manual_seed(1)
    fresh = ScoreHead(8, relative=True)
    a, b = fresh(features, sizes), fresh(features + 3.0, sizes)
    assert not torch.allclose(a, b)
    with torch.no_grad():
        fresh.net[0].weight[:, 8:16] = 0.0  # drop the uncentred copy: the logits ignore the common shift
    torch.testing.assert_close(fresh(features, sizes), fresh(features + 3.0, sizes))
    # an empty cluster gets a finite, low logit
    with torch.no_grad():
        empty = head(features, torch.tensor([[1.0, 0.0, 0.0, 0.0], [0.25, 0.25, 0.25, 0.25]]))
    assert torch.isfinite(empty).all() and float(empty[0, 1]) < float(empty[0, 0])
    plain = ScoreHead(8)
    assert plain.prior_weight is None and plain.net[0].in_features == 9 and head.net[0].in_features == 17
