"""The FiM network, composed.

The FiM network: encoders -> grid queries -> reasoner (QIRL / C.A. / none) -> proposals -> K-means ->
refinement + (Bi-)Mamba mode decoder, with the auxiliary occupancy head.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import torch
from torch import nn
from torch.profiler import record_function

from fim_predictor.data.dataset import batch_checks
from fim_predictor.losses.total import FiMLoss, fim_loss
from fim_predictor.model.agent_encoder import AgentEncoder
from fim_predictor.model.anchors import cv_anchor, grt_anchor, lane_anchors, nearest_paths, step_speed
from fim_predictor.model.clustering import kmeans, nms_clusters
from fim_predictor.model.config import FiMConfig
from fim_predictor.model.context_encoder import Context, ContextEncoder, agent_poses, lane_poses
from fim_predictor.model.contract import check_compatible
from fim_predictor.model.cross_attention_reasoner import CrossAttentionReasoner
from fim_predictor.model.fixed_mode import FixedModeMotionScore, FixedModeToken, observed_motion, shares_with_candidate
from fim_predictor.model.grid_queries import GridQueries
from fim_predictor.model.lane_scores import LANE_SCORE_FEATURES, lane_relation
from fim_predictor.model.map_encoder import MapEncoder
from fim_predictor.model.member_weights import MemberWeights
from fim_predictor.model.mode_decoder import ModeDecoder, ScoreHead
from fim_predictor.model.occupancy_head import OccupancyHead
from fim_predictor.model.output import FiMOutput
from fim_predictor.model.proposal_decoder import ProposalDecoder
from fim_predictor.model.qirl_head import QIRLHead, Reasoning
from fim_predictor.model.refinement import TrajectoryQueries

if TYPE_CHECKING:
    from fim_predictor.data.dataset import Batch


def check_batch(batch: Batch, config: FiMConfig) -> None:
    """Reject batches the model cannot use, with a clear message.

    The values (NaN/inf, the target's last observation, the demo's start cell) are read where the batch was made:
    :func:`~fim_predictor.data.dataset.collate_samples` records them on the host (``batch.checks``), so a
    collated batch is checked here without reading a tensor back from the GPU. A batch without that record
    (built by hand, or by ``dataclasses.replace``) is read here.

    Raises:
        ValueError: If any float tensor of the batch holds NaN/inf (naming the field), a tensor has too few
            dimensions, or the batch does not match the config
            (:func:`~fim_predictor.model.contract.check_compatible`).
    """
    checks = batch.checks if batch.checks is not None else batch_checks(batch)
    if checks.non_finite:
        raise ValueError(f"batch.{checks.non_finite[0]} holds NaN or inf values")
    if batch.agent_features.ndim != 4 or batch.agent_features.shape[-1] != 6:
        raise ValueError(f"batch.agent_features must be [B, Na, Th, 6], got {tuple(batch.agent_features.shape)}")
    if batch.lane_features.ndim != 4 or batch.lane_features.shape[-1] != 4:
        raise ValueError(f"batch.lane_features must be [B, Nm, Ns, 4], got {tuple(batch.lane_features.shape)}")
    if not checks.target_observed:
        raise ValueError("batch.agent_mask: agent 0 (the target) must be observed at the current (last) step")
    check_compatible(config, batch, demo_starts=checks.demo_starts)


class FiMModel(nn.Module):
    """The FiM network ("Foresight in Motion"), every ablation switch in :class:`FiMConfig`.

    Usage::

        model = FiMModel(preset_config("av2"))
        out = model(batch, generator=torch.Generator().manual_seed(step))
        losses = model.loss(batch, out)
        losses.total.backward()

    Randomness: the GRT rollouts (``reasoner="qirl"``) draw from ``generator``; in training mode without one
    they use torch's global generator (so ``torch.manual_seed`` fixes them), in eval mode without one a
    generator seeded with ``qirl.eval_seed`` on the model's device (so evaluation is reproducible).

    Args:
        config: The model config.
    """

    def __init__(self, config: FiMConfig) -> None:
        super().__init__()
        self.config = config
        c = config.hidden_size
        enc, grid, dec = config.encoder, config.grid, config.decoder
        qirl = config.reasoner == "qirl"
        attention = {"num_heads": enc.num_heads, "dropout": enc.dropout}  # every attention block of the model
        self.agent_encoder = AgentEncoder(
            c,
            scales=enc.agent_scales,
            blocks=enc.agent_blocks,
            num_types=enc.num_agent_types,
            input_scale=enc.input_scale,
            kinematics=enc.kinematics,
        )
        self.map_encoder = MapEncoder(c, layers=enc.map_layers, num_types=enc.num_lane_types)
        self.context_encoder = ContextEncoder(
            c,
            layers=enc.context_layers,
            rpe_hidden=enc.rpe_hidden,
            distance_scale=enc.rpe_distance_scale,
            **attention,
        )
        self.grid_queries = None
        if config.uses_grid:
            self.grid_queries = GridQueries(
                c, grid=grid.spec, layers=grid.layers, distance_bias=grid.distance_bias, **attention
            )
        self.qirl = None
        if qirl:
            self.qirl = QIRLHead(
                c,
                grid=grid.spec,
                plan_horizon=grid.plan_horizon,
                reward_layers=config.qirl.reward_layers,
                demo_rollouts=config.qirl.demo_rollouts,
            )
        self.cross_attention = None
        if config.reasoner == "cross_attention":
            self.cross_attention = CrossAttentionReasoner(c, num_queries=config.num_proposal_queries, **attention)
        steps = {"qirl": grid.plan_horizon + 1, "cross_attention": 1, "none": 0}[config.reasoner]
        self.proposal_decoder = ProposalDecoder(
            c,
            future_steps=config.future_steps,
            output_scale=dec.output_scale,
            context_attention=dec.proposal_context_attention,
            reasoning_steps=steps,
            num_queries=config.num_proposal_queries,
            has_positions=qirl,
            query_inputs=dec.query_inputs,
            has_anchor=config.proposal_anchor != "none",
            has_path=dec.grt_query and qirl,
            **attention,
        )
        # decoder.anchor="blend": the logit of the share of the GRT path in each anchor (0: halfway)
        self.anchor_mix = nn.Parameter(torch.zeros(())) if config.proposal_anchor == "blend" else None
        self.occupancy_head = None
        if config.use_ogm:
            self.occupancy_head = OccupancyHead(
                c,
                steps=config.ogm_steps,
                base_channels=config.ogm.base_channels,
                levels=config.ogm.levels,
                detach_reward=config.ogm.detach_reward,
            )
        self.trajectory_queries = self.mode_decoder = None
        lane_features = LANE_SCORE_FEATURES if dec.lane_scores else 0
        if dec.refinement:
            self.trajectory_queries = TrajectoryQueries(
                c,
                future_steps=config.future_steps,
                token_stride=dec.token_stride,
                layers=dec.refine_layers,
                pose_bias=dec.refine_pose_bias,
                rpe_hidden=enc.rpe_hidden,
                distance_scale=enc.rpe_distance_scale,
                **attention,
            )
            self.mode_decoder = ModeDecoder(
                c,
                head=dec.head,
                mamba_layers=dec.mamba_layers,
                mamba_state=dec.mamba_state,
                mode_self_attention=dec.mode_self_attention,
                token_stride=dec.token_stride,
                relative_scores=dec.relative_scores,
                lane_features=lane_features,
                **attention,
            )
        self.member_weights = MemberWeights(c) if dec.refinement and dec.member_weights else None
        self.fixed_mode_token = FixedModeToken(c) if dec.fixed_mode != "none" else None
        self.fixed_mode_motion = FixedModeMotionScore() if dec.fixed_mode_motion else None
        self.proposal_score_head = None
        if not dec.refinement:
            self.proposal_score_head = ScoreHead(c, relative=dec.relative_scores, lane_features=lane_features)

    # ------------------------------------------------------------------------------------------------ parts
    def encode(self, batch: Batch) -> Context:
        """Context tokens of a (checked) batch."""
        agent_valid = batch.agent_mask.any(dim=-1)  # [B, Na]
        agents = self.agent_encoder(batch.agent_features, batch.agent_mask, batch.agent_types)  # [B, Na, C]
        lanes = self.map_encoder(batch.lane_features, batch.lane_types, batch.lane_intersection)  # [B, Nm, C]
        nm = batch.lane_features.shape[1]
        lane_valid = torch.arange(nm, device=lanes.device)[None] < batch.lane_count[:, None]  # [B, Nm]
        return self.context_encoder(
            agents,
            agent_valid,
            agent_poses(batch.agent_features, batch.agent_mask),
            lanes,
            lane_valid,
            lane_poses(batch.lane_features),
        )

    def anchors(
        self,
        batch: Batch,
        reasoning: Reasoning | None,
        paths: torch.Tensor | None = None,
        *,
        lanes: torch.Tensor | None = None,
    ) -> torch.Tensor | None:
        """The proposal anchors of ``decoder.anchor`` (see :mod:`fim_predictor.model.anchors`).

        ``[B, L, Tf, 2]`` for ``"grt"`` and ``"blend"``, ``[B, 1, Tf, 2]`` for ``"cv"``, None for ``"none"``;
        ``paths`` are the :meth:`grt_paths` and ``lanes`` the :func:`lane_anchors` when the caller has them.
        """
        kind = self.config.proposal_anchor
        if kind == "none":
            return None
        if kind == "cv":
            return self.cv_paths(batch, None, lanes=lanes)  # [B, 1, Tf, 2]
        grt = self.grt_paths(batch, reasoning) if paths is None else paths  # [B, L, Tf, 2]
        if kind == "grt":
            return grt
        cv = self.cv_paths(batch, grt, lanes=lanes).to(grt.dtype)  # [B, 1 or L, Tf, 2]
        return cv + torch.sigmoid(self.anchor_mix) * (grt - cv)  # [B, L, Tf, 2]

    def cv_paths(self, batch: Batch, grt: torch.Tensor | None, *, lanes: torch.Tensor | None = None) -> torch.Tensor:
        """The constant-speed part of the ``"cv"`` and ``"blend"`` anchors (no gradient).

        Straight: ``[B, 1, Tf, 2]``. With ``decoder.lane_anchor``: along the lane, ``[B, 1, Tf, 2]`` (the
        straightest branch) without GRTs, ``[B, L, Tf, 2]`` (the branch nearest each GRT path) with them;
        ``lanes`` are the batch's :func:`lane_anchors` when the caller has them.
        """
        if not self.config.decoder.lane_anchor:
            return cv_anchor(batch)[:, None]  # [B, 1, Tf, 2]
        lanes = self.lane_paths(batch) if lanes is None else lanes  # [B, M, Tf, 2]
        return lanes[:, :1] if grt is None else nearest_paths(lanes, grt)  # [B, 1 or L, Tf, 2]

    def lane_paths(self, batch: Batch) -> torch.Tensor:
        """``[B, M, Tf, 2]`` the target's lane-following paths (:func:`lane_anchors`, ``decoder.lane_lateral_rate``)."""
        return lane_anchors(batch, lateral_per_metre=self.config.decoder.lane_lateral_rate)

    def fixed_candidate(self, batch: Batch, *, lanes: torch.Tensor | None = None) -> torch.Tensor | None:
        """``[B, 1, Tf, 2]`` the fixed candidate mode of ``decoder.fixed_mode`` (no gradient), or None."""
        kind = self.config.decoder.fixed_mode
        if kind == "none":
            return None
        if kind == "cv":
            return cv_anchor(batch)[:, None]  # [B, 1, Tf, 2]
        return (self.lane_paths(batch) if lanes is None else lanes)[:, :1]  # [B, 1, Tf, 2]

    def mode_lane_relation(
        self, batch: Batch, modes: torch.Tensor, *, lanes: torch.Tensor | None = None
    ) -> torch.Tensor | None:
        """``[B, K, G]`` where each mode ends relative to the target's lane (``decoder.lane_scores``), else None.

        See :mod:`fim_predictor.model.lane_scores`; the lane paths are the lane anchor's (``lanes`` when the
        caller has them).
        """
        if not self.config.decoder.lane_scores:
            return None
        return lane_relation(modes, self.lane_paths(batch) if lanes is None else lanes)  # [B, K, G]

    def grt_paths(self, batch: Batch, reasoning: Reasoning | None) -> torch.Tensor:
        """``[B, L, Tf, 2]`` each GRT driven from the target's current speed to its last cell (no gradient)."""
        assert reasoning is not None and reasoning.positions is not None
        return grt_anchor(reasoning.positions, step_speed(batch), future_steps=self.config.future_steps)

    def _generator(self, generator: torch.Generator | None, device: torch.device) -> torch.Generator | None:
        if generator is not None or self.training:
            return generator
        return torch.Generator(device=device).manual_seed(self.config.qirl.eval_seed)

    # ---------------------------------------------------------------------------------------------- forward
    def forward(self, batch: Batch, *, generator: torch.Generator | None = None) -> FiMOutput:
        """Predict K trajectories with probabilities.

        Args:
            batch: A :class:`~fim_predictor.data.dataset.Batch` made with :meth:`FiMConfig.sample_config`.
            generator: Seeds the GRT rollouts (see the class docstring).

        Returns:
            :class:`FiMOutput`.

        Raises:
            ValueError: On NaN/inf inputs or a batch that does not match the config.
        """
        cfg = self.config
        # record_function scopes name the stages for torch.profiler (benchmarks/model_speed.py); they cost a few
        # microseconds each when no profiler runs and do not change any result.
        with record_function("fim/check_batch"):
            check_batch(batch, cfg)
        with record_function("fim/encoders"):
            context = self.encode(batch)  # tokens [B, N, C]
        grid_tokens = None
        if self.grid_queries is not None:
            with record_function("fim/grid_cross_attention"):
                grid_tokens = self.grid_queries(context)  # [B, H*W, C]
        num = cfg.num_proposals(self.training)
        reasoning: Reasoning | None = None
        member_logits = None
        if self.qirl is not None:  # scopes fim/reward_head, fim/irl_solve, fim/rollouts inside
            reasoning = self.qirl(
                grid_tokens,
                num_rollouts=num,
                generator=self._generator(generator, grid_tokens.device),
                demo_path=batch.demo_path,
                demo_length=batch.demo_length,
            )
        elif self.cross_attention is not None:
            with record_function("fim/cross_attention_reasoner"):
                reasoning = self.cross_attention(grid_tokens)
        with record_function("fim/proposal_decoder"):
            path = None
            if cfg.decoder.grt_query and reasoning is not None and reasoning.positions is not None:
                path = self.grt_paths(batch, reasoning)  # [B, L, Tf, 2]
            dec = cfg.decoder
            uses_lanes = dec.lane_anchor or dec.lane_scores or dec.fixed_mode == "lane"
            lanes = self.lane_paths(batch) if uses_lanes else None  # [B, M, Tf, 2], once
            anchor = self.anchors(batch, reasoning, path, lanes=lanes)  # [B, L or 1, Tf, 2] or None
            proposals = self.proposal_decoder(context, reasoning, anchor=anchor, path=path)  # [B, L, Tf, 2], [B, L, C]
        with record_function("fim/clustering"):
            all_props = proposals.trajectories  # [B, L, Tf, 2]
            if anchor is not None:  # the proposals are offsets from their anchors (decoder.anchor)
                all_props = all_props + anchor.to(all_props.dtype)  # [B, L, Tf, 2]
            b, n, tf, _ = all_props.shape
            flat = all_props.reshape(b, n, tf * 2)  # [B, L, 2 Tf]
            fixed = self.fixed_candidate(batch, lanes=lanes)  # [B, 1, Tf, 2] or None
            k = cfg.decoder.num_modes - (fixed is not None)  # modes the clustering makes
            if cfg.decoder.clustering == "nms":
                clusters = nms_clusters(flat, k, radius=cfg.decoder.nms_radius)
            else:
                clusters = kmeans(flat, k, iterations=cfg.decoder.kmeans_iterations)
            centres = clusters.means.view(b, k, tf, 2)  # [B, K', Tf, 2]
            features = clusters.average(proposals.features)  # [B, K', C]
            sizes = clusters.sizes  # [B, K']
            if fixed is not None:  # the candidate is the last mode (decoder.fixed_mode)
                fixed = fixed.to(centres.dtype)  # [B, 1, Tf, 2]
                sizes = shares_with_candidate(flat, clusters.means, fixed.reshape(b, 1, tf * 2))  # [B, K]
                centres = torch.cat([centres, fixed], dim=1)  # [B, K, Tf, 2]
                features = torch.cat([features, self.fixed_mode_token(proposals.features)], dim=1)  # [B, K, C]
            fraction = sizes.to(centres.dtype) / n  # [B, K]
        if self.mode_decoder is not None:
            with record_function("fim/refinement"):
                base = centres.detach()  # [B, K, Tf, 2]
                if self.member_weights is not None:
                    member_logits = self.member_weights.scores(proposals.features.detach())  # [B, L]
                    base = self.member_weights(all_props, member_logits, clusters.weights)  # [B, K', Tf, 2]
                    if fixed is not None:
                        base = torch.cat([base, fixed], dim=1)  # [B, K, Tf, 2]
                queries = self.trajectory_queries(base, features, context)  # [B, K, Tf, C]
            with record_function("fim/mode_decoder"):  # scope fim/mamba inside
                lane = self.mode_lane_relation(batch, base, lanes=lanes)  # [B, K, G] or None
                modes = self.mode_decoder(queries, fraction, lane)  # offsets [B, K, Tf, 2], logits [B, K]
                offsets = modes.offsets  # [B, K, Tf, 2]
                if fixed is not None:  # the fixed candidate is exact: no learned offset
                    offsets = torch.cat([offsets[:, :-1], torch.zeros_like(offsets[:, -1:])], dim=1)
                trajectories = base + offsets  # [B, K, Tf, 2]
                logits = modes.logits  # [B, K]
        else:
            with record_function("fim/mode_decoder"):
                trajectories = centres  # [B, K, Tf, 2]
                lane = self.mode_lane_relation(batch, centres, lanes=lanes)  # [B, K, G] or None
                logits = self.proposal_score_head(features, fraction, lane)  # [B, K]
        if fixed is not None and self.fixed_mode_motion is not None:
            motion = observed_motion(batch.agent_features, batch.agent_mask).to(logits.dtype)  # [B, 3]
            fixed_logit = logits[:, -1:] + self.fixed_mode_motion(motion)[:, None]  # [B, 1]
            logits = torch.cat([logits[:, :-1], fixed_logit], dim=1)  # [B, K]
        occupancy = None
        if self.occupancy_head is not None:
            with record_function("fim/occupancy"):
                reward = reasoning.reward if reasoning is not None else None
                occupancy = self.occupancy_head(
                    grid_tokens, reward, (cfg.grid.height, cfg.grid.width)
                )  # [B, T_ogm, H, W]
        return FiMOutput(
            trajectories=trajectories,
            probabilities=torch.softmax(logits / cfg.decoder.score_temperature, dim=-1),  # decoder.score_temperature
            logits=logits,
            proposals=centres,
            all_proposals=all_props,
            cluster_sizes=sizes,
            reward=None if reasoning is None else reasoning.reward,
            grt_cells=None if reasoning is None else reasoning.cells,
            grt_positions=None if reasoning is None else reasoning.positions,
            occupancy_logits=occupancy,
            irl_nll=None if reasoning is None else reasoning.irl_nll,
            member_logits=member_logits,
        )

    def loss(self, batch: Batch, output: FiMOutput) -> FiMLoss:
        """The training objective of ``output`` (see :func:`fim_predictor.losses.fim_loss`)."""
        return fim_loss(output, batch, self.config)

    # ------------------------------------------------------------------------------------------ reward source
    @torch.no_grad()
    def reward_maps(self, batch: Batch) -> torch.Tensor:
        """``[B, H, W]`` reward maps of a batch (encoders + grid queries + QIRL head only; no rollouts).

        Raises:
            ValueError: If the model has no QIRL head, or on a bad batch.
        """
        if self.qirl is None or self.grid_queries is None:
            raise ValueError(f"reward maps need reasoner='qirl', this model has reasoner={self.config.reasoner!r}")
        check_batch(batch, self.config)
        return self.qirl.reward(self.grid_queries(self.encode(batch)))

    def reward_map(self, scene: object, target: int) -> np.ndarray:
        """The learned reward map of one agent of a scene.

        The learned reward map of one agent of a scene, so a trained model is a reward source for
        ``FiM-Grid-v0``.

        Builds the sample with :func:`fim_env.sample.build_sample` and :meth:`FiMConfig.sample_config`, runs the
        encoders and the QIRL head in eval mode (the training mode is restored afterwards).

        Args:
            scene: A :class:`fim_env.scenes.Scene`.
            target: Agent index.

        Returns:
            ``[H, W]`` float32 reward (cell ``(i, j)`` as in :mod:`fim_env.grid`).

        Raises:
            ValueError: Without a QIRL head. ``FiMDataError`` from the sample builder for an unusable target.
        """
        from fim_env.sample import build_sample
        from fim_predictor.data.dataset import collate_samples

        sample = build_sample(scene, target, self.config.sample_config())
        device = next(self.parameters()).device
        batch = collate_samples([sample]).to(device)
        was_training = self.training
        self.eval()
        try:
            reward = self.reward_maps(batch)[0]  # [H, W]
        finally:
            self.train(was_training)
        return reward.float().cpu().numpy()
