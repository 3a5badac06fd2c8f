"""Proposal anchors (decoder.anchor), query inputs, token stride, teacher forcing and the new loss terms."""

from __future__ import annotations

import pytest
import torch
from test_model_support import (  # noqa: F401 (one_torch_thread: autouse fixture)
    assert_gradients_reach_every_parameter,
    needs_mamba,
    one_torch_thread,
    tiny_batch,
    tiny_config,
    tiny_decoder,
    train_steps_stay_finite,
)

from fim_predictor.baselines import constant_velocity, lane_constant_velocity
from fim_predictor.checkpoint import migrate_config_dict, model_config_from_dict, model_config_to_dict
from fim_predictor.model.anchors import (
    along_path,
    cv_anchor,
    grt_anchor,
    lane_anchors,
    nearest_paths,
    smooth_path,
    step_speed,
)
from fim_predictor.model.config import LossConfig, QIRLConfig
from fim_predictor.model.fim import FiMModel

VARIANTS = {
    "grt-anchor": dict(decoder=tiny_decoder(anchor="grt")),
    "grt-anchor-teacher-forcing": dict(
        decoder=tiny_decoder(anchor="grt"),
        qirl=QIRLConfig(num_rollouts_train=16, num_rollouts_eval=24, reward_layers=2, demo_rollouts=1),
    ),
    "cv-anchor-stride": dict(decoder=tiny_decoder(token_stride=2)),
    "cv-anchor-bimamba-stride": dict(decoder=tiny_decoder(head="bimamba", mamba_layers=1, token_stride=4)),
    "cv-anchor": dict(decoder=tiny_decoder(anchor="cv")),
    "cv-anchor-grt-query": dict(decoder=tiny_decoder(anchor="cv", grt_query=True)),
    "grt-anchor-grt-query": dict(decoder=tiny_decoder(anchor="grt", grt_query=True)),
    "blend-anchor": dict(decoder=tiny_decoder(anchor="blend")),
    "blend-anchor-grt-query": dict(decoder=tiny_decoder(anchor="blend", grt_query=True)),
    "lane-cv-anchor": dict(decoder=tiny_decoder(anchor="cv", lane_anchor=True)),
    "lane-blend-anchor-grt-query": dict(decoder=tiny_decoder(anchor="blend", lane_anchor=True, grt_query=True)),
    "lane-cv-anchor-vanilla": dict(reasoner="none", decoder=tiny_decoder(lane_anchor=True)),
    "vanilla-grt-query-ignored": dict(reasoner="none", decoder=tiny_decoder(grt_query=True)),
    "cv-anchor-vanilla": dict(reasoner="none"),
    "none-anchor": dict(decoder=tiny_decoder(anchor="none")),
    "no-refinement": dict(decoder=tiny_decoder(refinement=False)),
    "output-scale": dict(decoder=tiny_decoder(anchor="none", output_scale=10.0)),
    "legacy-objective": dict(
        loss=LossConfig(cls_on="probabilities", cls_ce_weight=0.0, proposal_weight=0.0, refined_winner="proposal")
    ),
}


@pytest.mark.parametrize("name", [pytest.param(k, marks=needs_mamba) if "mamba" in k else k for k in VARIANTS])
def test_variant_forward_backward_and_training(name: str) -> None:
    torch.manual_seed(0)
    config = tiny_config(**VARIANTS[name])
    batch = tiny_batch(config, scenes=2, targets=1)
    model = FiMModel(config)
    out = model(batch, generator=torch.Generator().manual_seed(0))
    assert out.trajectories.shape == (2, 3, 8, 2)
    losses = model.loss(batch, out)
    if config.loss.cls_ce_weight > 0:
        assert losses.cls.item() > 0.0  # the cross-entropy always has a gradient
    if config.loss.proposal_weight > 0:
        assert losses.reg_all.item() > 0.0
    losses.total.backward()
    assert_gradients_reach_every_parameter(model)
    train_steps_stay_finite(model, batch, steps=2)


def test_anchor_default_and_bad_values() -> None:
    assert tiny_config().proposal_anchor == "cv"
    assert tiny_config(decoder=tiny_decoder(anchor="grt")).proposal_anchor == "grt"
    with pytest.raises(ValueError, match="needs reasoner='qirl'"):
        tiny_config(reasoner="none", decoder=tiny_decoder(anchor="grt"))
    with pytest.raises(ValueError, match="anchor must be"):
        tiny_decoder(anchor="lane")
    with pytest.raises(ValueError, match="multiple of decoder.token_stride"):
        tiny_config(decoder=tiny_decoder(token_stride=3))  # Tf = 8
    with pytest.raises(ValueError):
        QIRLConfig(num_rollouts_train=4, demo_rollouts=5)
    with pytest.raises(ValueError):
        LossConfig(refined_winner="best")


def test_cv_anchor_offsets_proposals_by_constant_velocity() -> None:
    torch.manual_seed(0)
    plain = FiMModel(tiny_config(decoder=tiny_decoder(anchor="none", query_inputs=False)))
    anchored = FiMModel(tiny_config(decoder=tiny_decoder(anchor="cv", query_inputs=False)))
    anchored.load_state_dict(plain.state_dict())  # the switch adds no parameters
    batch = tiny_batch(plain.config, scenes=2, targets=1, speed=8.0)
    anchor = cv_anchor(batch)
    torch.testing.assert_close(anchor, constant_velocity(batch)[0][:, 0])
    assert float(anchor[:, -1, 0].min()) > 1.0  # moving forward
    plain.eval(), anchored.eval()
    with torch.no_grad():
        a, b = plain(batch), anchored(batch)
    torch.testing.assert_close(b.all_proposals, a.all_proposals + anchor[:, None])


def test_grt_anchor_follows_the_path_at_the_current_speed_and_ends_on_its_last_cell() -> None:
    # a straight path of 10 cells of 2 m, then stays; speed 0.5 m/step over 40 steps: 20 m, as long as the path
    straight = torch.zeros(1, 1, 14, 2)
    straight[..., :11, 0] = torch.arange(11) * 2.0
    straight[..., 11:, 0] = 20.0
    anchor = grt_anchor(straight, torch.tensor([0.5]), future_steps=40)  # [1, 1, 40, 2]
    torch.testing.assert_close(anchor[0, 0, :, 0], torch.arange(1, 41) * 0.5)  # a = 0: constant speed
    assert float(anchor[..., 1].abs().max()) == 0.0
    # slower than needed: it accelerates and still ends on the last cell, never moving backwards
    fast = grt_anchor(straight, torch.tensor([0.1]), future_steps=40)
    assert float(fast[0, 0, -1, 0]) == pytest.approx(20.0)
    assert bool((fast[0, 0, 1:, 0] >= fast[0, 0, :-1, 0]).all())
    # much faster than the path allows: it stops at the end instead of overshooting and coming back
    slow_path = grt_anchor(straight, torch.tensor([3.0]), future_steps=40)
    assert float(slow_path[..., 0].max()) == pytest.approx(20.0)
    assert bool((slow_path[0, 0, 1:, 0] >= slow_path[0, 0, :-1, 0] - 1e-6).all())
    # a path that never leaves the agent's cell: the anchor stays at the origin
    torch.testing.assert_close(grt_anchor(torch.zeros(1, 1, 5, 2), torch.tensor([2.0]), future_steps=6),
                               torch.zeros(1, 1, 6, 2))  # fmt: skip


def test_grt_anchor_turns_with_an_l_shaped_path() -> None:
    path = torch.tensor([[0.0, 0.0], [2.0, 0.0], [4.0, 0.0], [4.0, 2.0], [4.0, 4.0]])[None, None]  # 8 m
    anchor = grt_anchor(path, torch.tensor([0.8]), future_steps=10)  # [1, 1, 10, 2]
    torch.testing.assert_close(anchor[0, 0, -1], torch.tensor([4.0, 4.0]))  # ends on the last cell
    assert float(anchor[0, 0, 2, 1]) < 0.5 < float(anchor[0, 0, -2, 1])  # first along x, then along y


def test_smooth_and_along_path() -> None:
    pts = torch.tensor([[0.0, 0.0], [1.0, 1.0], [2.0, 0.0], [3.0, 1.0]])
    smooth = smooth_path(pts)
    torch.testing.assert_close(smooth[[0, -1]], pts[[0, -1]])  # the ends stay
    torch.testing.assert_close(smooth[1], torch.tensor([1.0, 0.5]))
    line = torch.tensor([[0.0, 0.0], [3.0, 0.0], [3.0, 0.0], [3.0, 4.0]])  # a repeated point
    got = along_path(line, torch.tensor([0.0, 1.5, 3.0, 5.0, 7.0]))
    torch.testing.assert_close(got, torch.tensor([[0.0, 0.0], [1.5, 0.0], [3.0, 0.0], [3.0, 2.0], [3.0, 4.0]]))


def test_model_grt_anchor_is_the_rollout_path_and_step_speed_is_the_cv_step() -> None:
    torch.manual_seed(0)
    config = tiny_config(decoder=tiny_decoder(anchor="grt"))
    model = FiMModel(config).eval()
    batch = tiny_batch(config, scenes=2, targets=1, speed=6.0)
    torch.testing.assert_close(step_speed(batch), torch.linalg.vector_norm(cv_anchor(batch)[:, 0], dim=-1))
    with torch.no_grad():
        out = model(batch)
        anchor = grt_anchor(out.grt_positions, step_speed(batch), future_steps=config.future_steps)
    # each proposal is its own GRT's anchor plus a residual that starts near 0 (initialised heads)
    assert float((out.all_proposals - anchor).abs().mean()) < float(anchor.abs().mean())


def test_teacher_forcing_puts_the_demo_among_the_training_grts_only() -> None:
    torch.manual_seed(0)
    config = tiny_config(qirl=QIRLConfig(num_rollouts_train=16, num_rollouts_eval=24, reward_layers=2, demo_rollouts=2))
    model = FiMModel(config)
    batch = tiny_batch(config, scenes=2, targets=1)
    demo = batch.demo_path.long()  # [B, H_plan + 1, 2]
    out = model.train()(batch, generator=torch.Generator().manual_seed(0))
    assert torch.equal(out.grt_cells[:, 0], demo) and torch.equal(out.grt_cells[:, 1], demo)
    with torch.no_grad():
        evaluated = model.eval()(batch)
    assert evaluated.grt_cells.shape[1] == 24
    sampled = tiny_config(
        qirl=QIRLConfig(num_rollouts_train=16, num_rollouts_eval=24, reward_layers=2, demo_rollouts=0)
    )
    free = FiMModel(sampled)
    free.load_state_dict(model.state_dict())
    torch.manual_seed(0)
    a = free.train()(batch, generator=torch.Generator().manual_seed(0)).grt_cells
    torch.manual_seed(0)
    b = model.train()(batch, generator=torch.Generator().manual_seed(0)).grt_cells
    assert torch.equal(a[:, 2:], b[:, 2:])  # the other GRTs are the same samples


def test_grt_query_gives_each_proposal_the_geometry_of_its_own_grt() -> None:
    torch.manual_seed(0)
    config = tiny_config(decoder=tiny_decoder(anchor="cv", grt_query=True))
    model = FiMModel(config).eval()
    batch = tiny_batch(config, scenes=2, targets=1, speed=6.0)
    with torch.no_grad():
        out = model(batch)
        paths = model.grt_paths(batch, _Reasoned(out.grt_positions))  # [B, L, Tf, 2]
        context = model.encode(batch)
        decoder = model.proposal_decoder
        anchor = model.anchors(batch, None)  # [B, 1, Tf, 2]: cv, one for all proposals
        with_path = decoder.query_terms(context, anchor, paths)  # [B, L, C]
        without = decoder.query_terms(context, anchor)  # [B, 1, C]
    torch.testing.assert_close(paths, grt_anchor(out.grt_positions, step_speed(batch), future_steps=8))
    # the query term is a function of the GRT's path: equal paths give equal terms, different ones differ
    flat = paths.flatten(2)  # [B, L, Tf*2]
    same = (flat[:, :, None] - flat[:, None]).abs().amax(-1) < 1e-6  # [B, L, L]
    gap = (with_path[:, :, None] - with_path[:, None]).abs().amax(-1)  # [B, L, L]
    assert bool((gap[same] < 1e-5).all()) and bool((gap[~same] > 1e-6).all()) and bool((~same).any())
    assert without.shape[1] == 1 and not torch.allclose(with_path, without.expand_as(with_path))


def test_blend_anchor_starts_halfway_between_cv_and_the_grt_and_learns_the_mix() -> None:
    torch.manual_seed(0)
    config = tiny_config(decoder=tiny_decoder(anchor="blend"))
    model = FiMModel(config)
    batch = tiny_batch(config, scenes=2, targets=1, speed=6.0)
    out = model(batch, generator=torch.Generator().manual_seed(0))
    paths = grt_anchor(out.grt_positions, step_speed(batch), future_steps=8)  # [B, L, Tf, 2]
    blend = model.anchors(batch, _Reasoned(out.grt_positions), paths)
    torch.testing.assert_close(blend, 0.5 * (cv_anchor(batch)[:, None] + paths))
    model.loss(batch, out).total.backward()
    assert model.anchor_mix.grad is not None and float(model.anchor_mix.grad) != 0.0
    with torch.no_grad():
        model.anchor_mix.fill_(20.0)  # all the way to the GRTs
    torch.testing.assert_close(model.anchors(batch, _Reasoned(out.grt_positions), paths), paths)
    with pytest.raises(ValueError, match="needs reasoner='qirl'"):
        tiny_config(reasoner="none", decoder=tiny_decoder(anchor="blend"))


def test_nearest_paths_picks_the_candidate_closest_to_each_path() -> None:
    t = torch.arange(1.0, 6.0)[:, None]  # [Tf, 1]
    straight = torch.cat([t, 0 * t], -1)  # [Tf, 2]
    left = torch.cat([t, 0.5 * t], -1)
    right = torch.cat([t, -0.5 * t], -1)
    candidates = torch.stack([straight, left, right])[None]  # [1, 3, Tf, 2]
    paths = torch.stack([right + 0.1, straight - 0.2, left * 1.1, left * 0.0])[None]  # [1, 4, Tf, 2]
    chosen = nearest_paths(candidates, paths)
    expected = torch.stack([right, straight, left, straight])[None]
    torch.testing.assert_close(chosen, expected)


def test_lane_anchor_follows_the_lane_and_the_grt_picks_the_branch() -> None:
    torch.manual_seed(0)
    lane = tiny_config(decoder=tiny_decoder(anchor="blend", lane_anchor=True))
    model = FiMModel(lane)
    batch = tiny_batch(lane, scenes=2, targets=1, speed=6.0)
    branches = lane_anchors(batch)  # [B, M, Tf, 2]
    torch.testing.assert_close(branches[:, :1], lane_constant_velocity(batch)[0])
    out = model(batch, generator=torch.Generator().manual_seed(0))
    paths = grt_anchor(out.grt_positions, step_speed(batch), future_steps=8)  # [B, L, Tf, 2]
    base = nearest_paths(branches, paths)  # [B, L, Tf, 2]
    torch.testing.assert_close(model.anchors(batch, _Reasoned(out.grt_positions), paths), 0.5 * (base + paths))
    cv = FiMModel(tiny_config(decoder=tiny_decoder(anchor="cv", lane_anchor=True)))
    torch.testing.assert_close(cv.anchors(batch, None), branches[:, :1])
    with pytest.raises(ValueError, match="lane_anchor needs anchor"):
        tiny_decoder(anchor="grt", lane_anchor=True)


class _Reasoned:
    """The one field of a Reasoning that ``FiMModel.grt_paths`` reads."""

    def __init__(self, positions: torch.Tensor) -> None:
        self.positions = positions


def test_refined_winner_own_differs_from_the_proposals_winner() -> None:
    torch.manual_seed(0)
    config = tiny_config()
    model = FiMModel(config)
    batch = tiny_batch(config, scenes=2, targets=1)
    out = model(batch, generator=torch.Generator().manual_seed(0))
    # put the best refined mode elsewhere than the best proposal: the own-winner loss is the smaller one
    out.trajectories = out.trajectories.detach().clone()
    out.trajectories[:, 2] = batch.future
    own = model.loss(batch, out).reg_refined
    legacy = tiny_config(loss=LossConfig(refined_winner="proposal"))
    theirs = FiMModel(legacy).loss(batch, out).reg_refined
    assert float(own) == pytest.approx(0.0, abs=1e-6)
    assert float(theirs) >= float(own)


def test_checkpoints_from_before_the_options_keep_their_model() -> None:
    legacy = model_config_to_dict(tiny_config())
    for section, keys in {
        "encoder": ["input_scale", "kinematics"],
        "qirl": ["demo_rollouts"],
        "decoder": ["anchor", "query_inputs", "token_stride", "grt_query", "relative_scores"],
        "loss": ["proposal_weight", "refined_winner"],
    }.items():
        for key in keys:
            legacy[section].pop(key)
    legacy["decoder"]["cv_anchor"] = True
    legacy["loss"]["cls_on"], legacy["loss"]["cls_ce_weight"] = "probabilities", 0.0
    old = model_config_from_dict(migrate_config_dict(legacy))
    assert old.decoder.anchor == "cv" and old.decoder.query_inputs is False and old.decoder.token_stride == 1
    assert old.decoder.grt_query is False and old.decoder.relative_scores is False
    assert old.encoder.input_scale == 1.0 and old.encoder.kinematics is False and old.qirl.demo_rollouts == 0
    assert old.loss.proposal_weight == 0.0 and old.loss.refined_winner == "proposal"
    legacy["decoder"]["cv_anchor"] = False
    assert model_config_from_dict(migrate_config_dict(legacy)).decoder.anchor == "none"
    # a YAML-like partial dict gets today's defaults
    assert model_config_from_dict({"decoder": {"num_modes": 3}}).decoder.anchor == "cv"
    # the old model builds and runs
    model = FiMModel(old)
    batch = tiny_batch(old, scenes=1, targets=1)
    with torch.no_grad():
        assert model.eval()(batch).trajectories.shape == (1, 3, 8, 2)


def test_output_scale_multiplies_the_proposal_head() -> None:
    torch.manual_seed(0)
    plain = FiMModel(tiny_config(decoder=tiny_decoder(anchor="none")))
    scaled = FiMModel(tiny_config(decoder=tiny_decoder(anchor="none", output_scale=10.0)))
    scaled.load_state_dict(plain.state_dict())
    batch = tiny_batch(plain.config, scenes=2, targets=1)
    plain.eval(), scaled.eval()
    with torch.no_grad():
        a, b = plain(batch), scaled(batch)
    torch.testing.assert_close(b.all_proposals, a.all_proposals * 10.0)
    with pytest.raises(ValueError):
        tiny_decoder(output_scale=0.0)
