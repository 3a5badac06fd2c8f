"""Configuration of the FiM network: one dataclass per component, nested in :class:`FiMConfig`.

The FiM paper does not publish its grid, horizon, number of rollouts, loss weights, hidden size or U-Net shape;
the defaults below are our documented choices (see each field). Every field is a setting; what follows from the
settings (the GRT demo horizon, the number of grid cells, the proposal queries left unset) is a read-only property,
so a sub-config is never written to by the config that holds it.

Model / data contract. The model never rasterises anything itself: the demonstration path, the occupancy
targets and the futures come with the :class:`~fim_predictor.data.dataset.Batch`, made by
:func:`fim_env.sample.build_sample` from a :class:`~fim_env.sample.SampleConfig`. The sample settings a model
fixes are set once, here (``history_steps``, ``future_steps``, ``ogm_steps``, ``grid`` with its geometry, a
:class:`~fim_env.grid.GridSpec`, and ``plan_horizon``; ``grt_horizon`` gives ``demo_future_steps``):
:meth:`FiMConfig.sample_config` derives the :class:`~fim_env.sample.SampleConfig` that makes batches for a model,
and :func:`fim_predictor.model.contract.check_compatible` checks a sample config or a batch against it (raising a
:class:`ValueError` naming every mismatched field). GRT-S/M/L only change ``demo_future_steps`` (``1x / 1.5x / 2x``
the prediction horizon, taken from the long future where the source has it; past the scene's end the long future
is masked, so the demo is then as long as the data allows).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Literal

from fim_env.grid import GridSpec
from fim_env.sample import SampleConfig

GRT_FACTORS: dict[str, float] = {"S": 1.0, "M": 1.5, "L": 2.0}
Reasoner = Literal["none", "cross_attention", "qirl"]
Head = Literal["mlp", "mamba", "bimamba"]
Anchor = Literal["none", "cv", "grt", "blend"]
Clustering = Literal["kmeans", "nms"]
FixedMode = Literal["none", "cv", "lane"]


@dataclass
class EncoderConfig:
    """Agent, map and context encoders.

    Attributes:
        agent_scales: Scales of the LaneGCN-style 1-D CNN (time strides 1, 2, 2, ...); 3 as in LaneGCN/SIMPL.
        agent_blocks: Residual blocks per scale (LaneGCN: 2).
        map_layers: PointNet stages (shared MLP + max-pool, the pooled feature concatenated back); 2.
        context_layers: Self-attention layers over agent + lane tokens (SIMPL uses 4; 3 keeps CPU cost down).
        num_heads: Attention heads of every attention block in the model.
        rpe_hidden: Hidden width of the relative-pose MLP that turns each token pair's relative pose into one
            attention bias per head and layer (a bias, not added keys/values, so memory is ``O(N^2 * heads)``).
        rpe_distance_scale: Metres that normalise relative distances in the relative pose features.
        dropout: Dropout of attention and feed-forward blocks.
        num_agent_types: Size of the agent-type embedding (``fim_env.scenes.AgentType``).
        num_lane_types: Size of the lane-type embedding (``fim_env.sample.LANE_TYPES``).
        input_scale: Metres (and m/s) per unit of the agent encoder's position, displacement and velocity inputs
            (10.0: a 30 m/s car reads 3.0, not 30). 1.0 feeds raw metres (checkpoints made before the option).
        kinematics: Add an embedding of each agent's current state (velocity, speed, heading, last displacement)
            to its token. The CNN's GroupNorm(1) normalises each agent's sequence as a whole, which hides absolute
            speed (a linear probe on the tokens recovered the target's speed with R^2 0.37 without it).
    """

    agent_scales: int = 3
    agent_blocks: int = 2
    map_layers: int = 2
    context_layers: int = 3
    num_heads: int = 4
    rpe_hidden: int = 16
    rpe_distance_scale: float = 50.0
    dropout: float = 0.1
    num_agent_types: int = 10
    num_lane_types: int = 4
    input_scale: float = 10.0
    kinematics: bool = True

    def __post_init__(self) -> None:
        if min(self.agent_scales, self.agent_blocks, self.map_layers, self.num_heads) < 1:
            raise ValueError("agent_scales, agent_blocks, map_layers and num_heads must be >= 1")
        if self.context_layers < 0:
            raise ValueError("context_layers must be >= 0")
        if not self.input_scale > 0:
            raise ValueError(f"input_scale must be > 0, got {self.input_scale}")


@dataclass(frozen=True)
class GridConfig(GridSpec):
    """The planning grid: the data's :class:`fim_env.grid.GridSpec` (inherited), ``plan_horizon`` and the grid queries.

    The geometry (``height``, ``width``, ``resolution``, ``agent_cell`` and its validation) is the data's
    :class:`~fim_env.grid.GridSpec`; :attr:`spec` is that plain spec, the one :meth:`FiMConfig.sample_config`
    hands to the samples. Frozen like the spec: change it with :func:`dataclasses.replace`.

    Attributes:
        height: ``H``, cells along +x (forward).
        width: ``W``, cells along +y (left).
        resolution: ``d``, metres per cell.
        agent_cell: ``(i0, j0)``; ``None`` = ``(H // 4, W // 2)`` (resolved by ``GridSpec``).
        plan_horizon: ``H_plan``, moves of the demonstration path and of every GRT.
        layers: Cross-attention layers of the grid queries over the context tokens.
        distance_bias: Add a learned, per-head ``-w_h * distance(cell centre, token)`` attention bias so a cell
            attends mostly to what is near it (cheap locality prior).
    """

    plan_horizon: int = 30
    layers: int = 1
    distance_bias: bool = True

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.plan_horizon < 1:
            raise ValueError(f"plan_horizon must be >= 1, got {self.plan_horizon}")
        if self.layers < 1:
            raise ValueError("grid layers must be >= 1")

    @classmethod
    def from_spec(cls, spec: GridSpec, **settings: object) -> GridConfig:
        """The grid config of a data grid ``spec`` with the other fields from ``settings`` (or their defaults)."""
        return cls(**_geometry(spec), **settings)  # type: ignore[arg-type]

    @property
    def spec(self) -> GridSpec:
        """The plain :class:`fim_env.grid.GridSpec` of the geometry (what samples are built with)."""
        return GridSpec(**_geometry(self))

    @property
    def num_cells(self) -> int:
        """``H * W``."""
        return self.height * self.width


def _geometry(spec: GridSpec) -> dict[str, object]:
    """The :class:`~fim_env.grid.GridSpec` fields of ``spec`` (a spec or a :class:`GridConfig`)."""
    return {f.name: getattr(spec, f.name) for f in dataclasses.fields(GridSpec)}


@dataclass
class QIRLConfig:
    """The QIRL head (reward map, MaxEnt IRL, GRT rollouts).

    Attributes:
        num_rollouts_train: ``L`` GRTs per scene in training (P2T: 200; 64 keeps CPU training affordable and is
            still >> K).
        num_rollouts_eval: ``L`` GRTs per scene in eval mode (P2T: 1000).
        reward_layers: 1x1 convolutions of the reward head (the last maps to one channel).
        eval_seed: Seed of the generator used in eval mode when the caller gives none (fixed, so evaluation is
            reproducible).
        normalize_irl: Divide the per-scene MaxEnt NLL by ``H_plan + 1`` (a per-cell NLL, comparable across
            horizons and on the scale of the other losses).
        demo_rollouts: In training, this many of the ``L`` GRTs are replaced by the demonstration path (teacher
            forcing), so from the first step one proposal reads a GRT that leads where the agent went; never applied
            in eval mode. 0 (default) = every GRT sampled: with one forced GRT the all-proposal winner was nearly
            always the forced one, so the proposals of sampled GRTs, the only ones at evaluation, learned little
            (quickstart: brier-minFDE_6 5.59 against 5.30 without it after 3 epochs, ``benchmarks/RESULTS.md``).
    """

    num_rollouts_train: int = 64
    num_rollouts_eval: int = 256
    reward_layers: int = 3
    eval_seed: int = 0
    normalize_irl: bool = True
    demo_rollouts: int = 0

    def __post_init__(self) -> None:
        if self.num_rollouts_train < 1 or self.num_rollouts_eval < 1:
            raise ValueError("num_rollouts_train and num_rollouts_eval must be >= 1")
        if self.reward_layers < 1:
            raise ValueError("reward_layers must be >= 1")
        if not 0 <= self.demo_rollouts <= self.num_rollouts_train:
            raise ValueError(
                f"demo_rollouts must be in [0, num_rollouts_train={self.num_rollouts_train}], got {self.demo_rollouts}"
            )


@dataclass
class OGMConfig:
    """The occupancy (OGM) head: a small U-Net over (grid tokens, reward map).

    Attributes:
        base_channels: Channels of the U-Net's first level (doubling per level).
        levels: Down-sampling levels (stride 2 each).
        detach_reward: Feed the reward map detached (the OGM loss then does not shape the reward).
    """

    base_channels: int = 32
    levels: int = 2
    detach_reward: bool = False

    def __post_init__(self) -> None:
        if self.base_channels < 1 or self.levels < 1:
            raise ValueError("base_channels and levels must be >= 1")


@dataclass
class DecoderConfig:
    """Proposal decoder, clustering, refinement and the mode decoder.

    Attributes:
        num_modes: ``K`` trajectories out (6 for Argoverse and highway; 10 for nuScenes, whose metrics use the
            top 5 and 10).
        num_proposal_queries: ``L`` learnable proposal queries used when the reasoner is not ``qirl`` (with
            ``qirl`` there is one proposal per GRT and ``L`` is the number of rollouts). ``None`` = the number of
            training rollouts (:attr:`FiMConfig.num_proposal_queries` resolves it).
        head: Mode decoder: ``"bimamba"`` (two CLS tokens, forward + backward scans), ``"mamba"`` (one CLS at
            the end, forward scan) or ``"mlp"``.
        mamba_layers: Mamba depth (the paper: 4 best, 2 and 8 worse).
        mamba_state: Mamba ``d_state``.
        mode_self_attention: Self-attention over the K mode tokens.
        relative_scores: Mode logits from the mode features centred over the modes (beside the features) plus a
            learned multiple of the log cluster share (:class:`~fim_predictor.model.mode_decoder.ScoreHead`); off in
            checkpoints made before it.
        refinement: Refine the K proposals (trajectory queries + mode decoder + offsets); off: ``Y = proposals``.
        refine_layers: DETR-like cross-attention layers of the trajectory queries over the context.
        refine_pose_bias: The refinement's cross-attention is biased by the pose of each query token's trajectory
            point relative to each context token (:class:`~fim_predictor.model.refinement.TrajectoryQueries`), so
            each mode attends to the lanes and agents near where it goes (off; it did not make the refinement
            refine on the quickstart, ``benchmarks/history/RESULTS-2026-12-24.md`` "Sixth pass").
        member_weights: The refinement starts each mode from a learned weighting of its cluster's proposals
            (:class:`~fim_predictor.model.member_weights.MemberWeights`; equal weights = the K-means mean) instead
            of the plain mean, and adds its offsets to that.
        fixed_mode: One of the ``K`` modes is not learned but a fixed candidate, so that on steady driving one mode
            is exactly as close as the simple extrapolation: ``"lane"`` the target's current speed along its lane
            (the straightest branch of :func:`~fim_predictor.model.anchors.lane_anchors`; straight where no lane
            matches), ``"cv"`` the straight constant-velocity extrapolation, ``"none"`` (default) all ``K`` modes
            from the clustering. The candidate is the last mode; the clustering then makes ``K - 1`` modes, the
            candidate's trajectory gets no learned offset, and its probability comes from the same score head as
            the others' (its features are a learned embedding plus the mean proposal feature, its share the
            proposals nearer to it than to every cluster mean).
        fixed_mode_motion: The fixed candidate's logit adds a learned term of the target's observed motion (its
            current speed, how far it moved over the observed history, how much history is observed;
            :class:`~fim_predictor.model.fixed_mode.FixedModeMotionScore`), which starts at zero. Needs
            ``fixed_mode``; off in checkpoints made before it.
        proposal_context_attention: Proposal queries also cross-attend to the context tokens (always on for
            ``reasoner="none"``, where it is their only input).
        kmeans_iterations: Lloyd iterations of the clustering (fixed, deterministic).
        clustering: How the ``L`` proposals become ``K`` modes: ``"kmeans"`` (the paper; the default) or ``"nms"``
            (:func:`~fim_predictor.model.clustering.nms_clusters`: seeds picked by endpoint density with
            suppression within ``nms_radius``, so a dominant future keeps one mode with most of the proposals
            instead of being split into near-duplicates).
        nms_radius: Metres between proposal endpoints within which an ``"nms"`` seed suppresses a proposal.
        anchor: What each proposal is regressed as an offset from (:mod:`fim_predictor.model.anchors`):
            ``"grt"`` its own GRT, driven at the target's current speed with one constant acceleration that ends on
            the GRT's last cell (each proposal follows its own plan, so proposals are as diverse as the GRTs);
            ``"cv"`` (default) the target's straight constant-velocity extrapolation (one anchor for all proposals;
            they differ by their GRT-conditioned residuals); ``"none"`` the origin (the paper's anchor-free wording,
            heads initialised near 0). ``"grt"`` needs the QIRL reasoner and a trained reward: at the quickstart's
            budget its GRTs, sampled from a still poor reward, spread the modes over 23 m and it trailed ``"cv"``
            (``benchmarks/RESULTS.md``). ``"blend"``: ``cv + sigmoid(m) (grt - cv)`` with one learned ``m``
            (starting at 0, halfway): proposals start as diverse as half their GRTs, never all on one line, and
            training moves the mix toward the GRTs as far as they help (needs QIRL). A config of a version before
            this option with ``cv_anchor: true`` reads as ``"cv"``, else ``"none"``.
        lane_anchor: The constant-velocity part of the ``"cv"`` and ``"blend"`` anchors follows the target's current
            lane (its branches; with GRTs each proposal takes the branch nearest its GRT path) instead of a straight
            line (:func:`~fim_predictor.model.anchors.lane_anchors`); off in checkpoints made before it.
        lane_scores: Each mode's logit adds a learned term of where the mode ends relative to the target's lane
            paths (distance to the straightest branch and to the nearest, and the offset along and across the
            heading; :mod:`fim_predictor.model.lane_scores`). The mode nearest the lane-following path wins most
            often, which the score head did not learn from the mode features alone. Off in checkpoints made
            before it.
        lane_lateral_rate: Metres the lane-following paths (the lane anchor, the ``"lane"`` fixed mode, the lane
            scores) close on the lane centre per metre driven, at most
            (:func:`~fim_predictor.baselines.lane_branch_paths`): a vehicle moves sideways only as it drives on, so a
            stopped one, parked beside its lane, stays where it is. None (default, and checkpoints made before it):
            the offset decays over 2 s whatever the speed.
        score_temperature: ``T`` of the probabilities, ``softmax(logits / T)``. Training leaves it at 1 (the
            classification loss reads the logits); ``fim calibrate`` (:mod:`fim_predictor.temperature`) fits it on
            held-out samples after training and writes it into the checkpoint.
        token_stride: Future steps per trajectory query token of the refinement and the mode decoder (``r``): the
            (Bi-)Mamba and the refinement's cross-attention run over ``Tf / r`` tokens, each embedding and
            regressing ``r`` consecutive steps. 1 = one token per step (the paper's ``Q_T`` in ``R^{K x Tf x C}``);
            3 runs the Mamba over 10 instead of 30 tokens at 3 s. ``Tf`` must be a multiple of it.
        query_inputs: Proposal queries add an embedding of their anchor and of the target's token
            (:class:`~fim_predictor.model.proposal_decoder.ProposalDecoder`); off in checkpoints made before it.
        grt_query: Each proposal query also embeds its own GRT as a timed path (the ``"grt"`` anchor's
            trajectory, :func:`~fim_predictor.model.anchors.grt_anchor`), whatever the proposals are residuals of:
            with ``anchor="cv"`` the proposals share one anchor, and this gives each query the geometry of its own
            plan as an input rather than only a max-pool of its cells' features. Needs ``query_inputs``; ignored
            without the QIRL reasoner (no GRTs).
        output_scale: Metres per unit of the proposal regression head's output (1.0 = raw metres, the heads
            initialised near 0); e.g. 10.0 predicts in units of 10 m, which reaches the tens of metres of a
            3 s highway future in fewer steps.
    """

    num_modes: int = 6
    num_proposal_queries: int | None = None
    head: Head = "bimamba"
    mamba_layers: int = 4
    mamba_state: int = 16
    mode_self_attention: bool = True
    relative_scores: bool = True
    refinement: bool = True
    refine_layers: int = 1
    refine_pose_bias: bool = False
    member_weights: bool = False
    fixed_mode: FixedMode = "none"
    fixed_mode_motion: bool = False
    proposal_context_attention: bool = True
    kmeans_iterations: int = 10
    clustering: Clustering = "kmeans"
    nms_radius: float = 2.0
    anchor: Anchor = "cv"
    lane_anchor: bool = False
    lane_scores: bool = False
    lane_lateral_rate: float | None = None
    score_temperature: float = 1.0
    query_inputs: bool = True
    grt_query: bool = False
    token_stride: int = 1
    output_scale: float = 1.0

    def __post_init__(self) -> None:
        if self.num_modes < 1:
            raise ValueError(f"num_modes must be >= 1, got {self.num_modes}")
        if self.head not in ("mlp", "mamba", "bimamba"):
            raise ValueError(f"head must be 'mlp', 'mamba' or 'bimamba', got {self.head!r}")
        if self.mamba_layers < 1 or self.mamba_state < 1:
            raise ValueError("mamba_layers and mamba_state must be >= 1")
        if self.num_proposal_queries is not None and self.num_proposal_queries < 1:
            raise ValueError("num_proposal_queries must be >= 1")
        if not self.output_scale > 0:
            raise ValueError(f"output_scale must be > 0, got {self.output_scale}")
        if self.kmeans_iterations < 0 or self.refine_layers < 0:
            raise ValueError("kmeans_iterations and refine_layers must be >= 0")
        if self.clustering not in ("kmeans", "nms"):
            raise ValueError(f"clustering must be 'kmeans' or 'nms', got {self.clustering!r}")
        if self.fixed_mode not in ("none", "cv", "lane"):
            raise ValueError(f"fixed_mode must be 'none', 'cv' or 'lane', got {self.fixed_mode!r}")
        if self.fixed_mode != "none" and self.num_modes < 2:
            raise ValueError("fixed_mode needs num_modes >= 2 (one fixed candidate beside the learned modes)")
        if self.fixed_mode_motion and self.fixed_mode == "none":
            raise ValueError("fixed_mode_motion needs a fixed_mode ('cv' or 'lane'), got fixed_mode='none'")
        if not (math.isfinite(self.score_temperature) and self.score_temperature > 0):
            raise ValueError(f"score_temperature must be a finite number > 0, got {self.score_temperature}")
        if not self.nms_radius > 0:
            raise ValueError(f"nms_radius must be > 0, got {self.nms_radius}")
        if self.token_stride < 1:
            raise ValueError(f"token_stride must be >= 1, got {self.token_stride}")
        if self.anchor not in ("none", "cv", "grt", "blend"):
            raise ValueError(f"anchor must be 'none', 'cv', 'grt' or 'blend', got {self.anchor!r}")
        if self.lane_lateral_rate is not None and not self.lane_lateral_rate > 0:
            raise ValueError(f"lane_lateral_rate must be > 0 or None, got {self.lane_lateral_rate}")
        if self.lane_anchor and self.anchor not in ("cv", "blend"):
            raise ValueError(f"lane_anchor needs anchor 'cv' or 'blend' (its straight part), got {self.anchor!r}")


@dataclass
class LossConfig:
    """Loss weights and conventions: ``L = L_IRL + a L_OGM + b L_REG + c L_CLS``.

    Attributes:
        ogm_weight: ``a`` (1.0).
        reg_weight: ``b`` (1.0, LaneGCN; applied to proposal and refined regression each).
        mean_weight: Weight of the winner-takes-all Huber of the K proposals, the cluster means (``reg_proposal``;
            1.0). With 0 only the ``L`` proposals (``proposal_weight``) and the refined trajectories are
            regressed: the means stay plain averages of their clusters, and moving them onto the truth is the
            refinement's job alone. Measured on the quickstart, it did not make the refinement refine either
            (``benchmarks/history/RESULTS-2026-12-24.md``, "Sixth pass"; ``decoder.member_weights`` does).
        cls_weight: ``c`` (1.0, LaneGCN).
        winner: Winner-takes-all rule: ``"fde"`` (smallest endpoint error at the last valid step, LaneGCN; agrees
            with the minFDE-based metrics) or ``"ade"`` (smallest mean error over valid steps, QCNet).
        huber_beta: SmoothL1 ``beta`` in metres.
        cls_threshold: Max-margin only where the winner's endpoint error is below this (2.0 m).
        cls_min_gap: ... over modes whose endpoint error exceeds the winner's by more than this (0.2 m).
        cls_margin: Margin on the scores (0.2).
        cls_on: Scores the margin applies to: ``"logits"`` (LaneGCN, the default) or ``"probabilities"``
            (softmax, SIMPL; bounded in [0, 1], so a margin of 0.2 is reached with barely separated modes).
        cls_ce_weight: Weight of a cross-entropy (NLL of the softmax) on the winner of the final trajectories
            (smallest endpoint error), added to ``L_CLS`` (1.0; 0.0 = max-margin only, as in the paper). Unlike the
            max-margin it has a gradient on every sample, also while no winner is within ``cls_threshold`` or no
            other mode is ``cls_min_gap`` worse (collapsed modes), so the probabilities train from the first step.
        proposal_weight: Weight of a winner-takes-all Huber over all ``L`` proposals before clustering
            (``reg_all``), so every proposal, not only the K cluster means, learns to turn its GRT into a
            trajectory (1.0; 0.0 = the K means only, as before this option).
        refined_winner: Winner of the refined-trajectory regression: ``"own"`` (the refined mode closest to the
            ground truth, a residual target of its own) or ``"proposal"`` (the proposals' winner, QCNet).
        member_ce_weight: Weight of a cross-entropy of the member logits (``decoder.member_weights``) on the
            proposal of smallest average error among all ``L``, added to ``L_CLS``: the scores that weight each
            cluster's members learn on every sample which proposals follow the truth, not only through the winning
            mode (their features are detached, so this head does not move the proposals). The average error, not the
            endpoint one: with the endpoint winner as target the weights chose members that end well and wander on
            the way (minADE_6 1.55 -> 1.83 m on the quickstart, benchmarks/RESULTS.md).
        focal_alpha: Focal loss ``alpha`` (0.25).
        focal_gamma: Focal loss ``gamma`` (2.0).
        focal_normalization: ``"positives"`` (sum / number of occupied cells, RetinaNet) or ``"mean"``
            (torchvision's mean over all cells; tiny on sparse maps).
    """

    ogm_weight: float = 1.0
    reg_weight: float = 1.0
    mean_weight: float = 1.0
    cls_weight: float = 1.0
    winner: Literal["fde", "ade"] = "fde"
    huber_beta: float = 1.0
    cls_threshold: float = 2.0
    cls_min_gap: float = 0.2
    cls_margin: float = 0.2
    cls_on: Literal["probabilities", "logits"] = "logits"
    cls_ce_weight: float = 1.0
    proposal_weight: float = 1.0
    refined_winner: Literal["own", "proposal"] = "own"
    member_ce_weight: float = 1.0
    focal_alpha: float = 0.25
    focal_gamma: float = 2.0
    focal_normalization: Literal["positives", "mean"] = "positives"

    def __post_init__(self) -> None:
        if self.winner not in ("fde", "ade"):
            raise ValueError(f"winner must be 'fde' or 'ade', got {self.winner!r}")
        if self.cls_on not in ("probabilities", "logits"):
            raise ValueError(f"cls_on must be 'probabilities' or 'logits', got {self.cls_on!r}")
        if self.focal_normalization not in ("positives", "mean"):
            raise ValueError(f"focal_normalization must be 'positives' or 'mean', got {self.focal_normalization!r}")
        if self.refined_winner not in ("own", "proposal"):
            raise ValueError(f"refined_winner must be 'own' or 'proposal', got {self.refined_winner!r}")
        if (
            min(
                self.ogm_weight,
                self.reg_weight,
                self.mean_weight,
                self.cls_weight,
                self.cls_ce_weight,
                self.proposal_weight,
                self.member_ce_weight,
            )
            < 0
        ):
            raise ValueError("loss weights must be >= 0")


@dataclass
class FiMConfig:
    """The whole FiM network.

    Attributes:
        hidden_size: ``C``, width of every token (128; 32 in tests).
        history_steps: ``Th`` of the data (the agent CNN accepts any length; checked against batches).
        future_steps: ``Tf``, predicted steps.
        ogm_steps: ``T_ogm``, occupancy frames of the OGM head.
        reasoner: ``"qirl"`` (reward map + MaxEnt IRL + GRTs), ``"cross_attention"`` (C.A. ablation: learnable
            reasoning queries cross-attend to the grid tokens, no IRL) or ``"none"`` (Vanilla: no reasoning).
        use_ogm: Occupancy head and its loss.
        grt_horizon: GRT supervision horizon ``"S"`` / ``"M"`` / ``"L"`` (demo from 1x / 1.5x / 2x ``Tf``).
        data_preset: Name of the :mod:`fim_predictor.data.presets` entry whose non-model settings (agents, lanes,
            radii, occupancy stride) :meth:`sample_config` starts from.
        encoder, grid, qirl, ogm, decoder, loss: Component configs (``grid`` also holds the data's grid geometry
            and ``plan_horizon``). They are read, never written: several configs may share one.
    """

    hidden_size: int = 128
    history_steps: int = 20
    future_steps: int = 30
    ogm_steps: int = 6
    reasoner: Reasoner = "qirl"
    use_ogm: bool = True
    grt_horizon: Literal["S", "M", "L"] = "S"
    data_preset: str = "highway"
    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    grid: GridConfig = field(default_factory=GridConfig)
    qirl: QIRLConfig = field(default_factory=QIRLConfig)
    ogm: OGMConfig = field(default_factory=OGMConfig)
    decoder: DecoderConfig = field(default_factory=DecoderConfig)
    loss: LossConfig = field(default_factory=LossConfig)

    def __post_init__(self) -> None:
        if self.hidden_size < 1 or self.hidden_size % self.encoder.num_heads:
            raise ValueError(
                f"hidden_size ({self.hidden_size}) must be a positive multiple of num_heads ({self.encoder.num_heads})"
            )
        if self.history_steps < 1 or self.future_steps < 1 or self.ogm_steps < 1:
            raise ValueError("history_steps, future_steps and ogm_steps must be >= 1")
        if self.reasoner not in ("none", "cross_attention", "qirl"):
            raise ValueError(f"reasoner must be 'none', 'cross_attention' or 'qirl', got {self.reasoner!r}")
        if self.grt_horizon not in GRT_FACTORS:
            raise ValueError(f"grt_horizon must be one of {sorted(GRT_FACTORS)}, got {self.grt_horizon!r}")
        if self.future_steps % self.decoder.token_stride:
            raise ValueError(
                f"future_steps ({self.future_steps}) must be a multiple of decoder.token_stride "
                f"({self.decoder.token_stride})"
            )
        if self.decoder.anchor in ("grt", "blend") and self.reasoner != "qirl":
            raise ValueError(
                f"decoder.anchor={self.decoder.anchor!r} needs reasoner='qirl' (the GRTs), "
                f"got reasoner={self.reasoner!r}"
            )

    @property
    def demo_future_steps(self) -> int:
        """Future steps the demo path is rasterised from: ``grt_horizon``'s factor (1, 1.5, 2) times ``Tf``."""
        return round(GRT_FACTORS[self.grt_horizon] * self.future_steps)

    @property
    def long_future_steps(self) -> int:
        """Future steps the data must keep (``= demo_future_steps >= future_steps``)."""
        return self.demo_future_steps

    @property
    def num_proposal_queries(self) -> int:
        """``decoder.num_proposal_queries``, or the training rollouts where it is unset (None)."""
        return self.decoder.num_proposal_queries or self.qirl.num_rollouts_train

    @property
    def proposal_anchor(self) -> str:
        """``decoder.anchor``: ``"grt"``, ``"blend"``, ``"cv"`` or ``"none"``."""
        return self.decoder.anchor

    @property
    def uses_grid(self) -> bool:
        """Whether grid tokens are built (a grid reasoner or the OGM head)."""
        return self.reasoner != "none" or self.use_ogm

    def num_proposals(self, training: bool) -> int:
        """``L``, the proposals per scene (rollouts for ``qirl``, learnable queries otherwise)."""
        if self.reasoner == "qirl":
            return self.qirl.num_rollouts_train if training else self.qirl.num_rollouts_eval
        return self.num_proposal_queries

    def replace(self, **changes: object) -> FiMConfig:
        """A copy with top-level fields changed (sub-configs are copied)."""
        kwargs = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.init}
        for name in ("encoder", "grid", "qirl", "ogm", "decoder", "loss"):
            kwargs[name] = _copy_sub(kwargs[name])
        kwargs.update(changes)
        return FiMConfig(**kwargs)  # type: ignore[arg-type]

    def sample_config(self, base: SampleConfig | None = None) -> SampleConfig:
        """The :class:`SampleConfig` that makes batches for this model (the one place its sample fields are set).

        Args:
            base: Settings for what the model does not fix (agents, lanes, radii, occupancy stride); default the
                ``data_preset``.

        Returns:
            ``base`` with the model's history and future lengths, ``long_future_steps`` and ``demo_future_steps``
            of its GRT horizon, grid geometry, ``plan_horizon`` and ``ogm_steps``.
        """
        if base is None:
            from fim_predictor.data.presets import preset

            base = preset(self.data_preset)
        return dataclasses.replace(
            base,
            history_steps=self.history_steps,
            future_steps=self.future_steps,
            long_future_steps=self.long_future_steps,
            demo_future_steps=self.demo_future_steps,
            grid=self.grid.spec,
            plan_horizon=self.grid.plan_horizon,
            ogm_steps=self.ogm_steps,
        )


def _copy_sub(config: object) -> object:
    return dataclasses.replace(config, **{})  # type: ignore[type-var]


def preset_config(name: str, **changes: object) -> FiMConfig:
    """The model config matching a data preset (grid, horizons, occupancy frames), with optional changes.

    Args:
        name: ``"highway"``, ``"av2"`` or ``"nuscenes"`` (see :mod:`fim_predictor.data.presets`).
        **changes: Top-level :class:`FiMConfig` fields to set (e.g. ``hidden_size=32``,
            ``decoder=DecoderConfig(num_modes=5)``).

    Raises:
        ValueError: For an unknown preset.
    """
    from fim_predictor.data.presets import preset

    data = preset(name)
    assert data.grid is not None
    grid = changes.pop("grid", None) or GridConfig.from_spec(data.grid, plan_horizon=data.plan_horizon)
    modes = {"nuscenes": 10}.get(name, 6)  # nuScenes reports K = 5 and 10: predict 10, rank the top 5
    decoder = changes.pop("decoder", None) or DecoderConfig(num_modes=modes)
    return FiMConfig(
        history_steps=data.history_steps,
        future_steps=data.future_steps,
        ogm_steps=data.ogm_steps,
        data_preset=name,
        grid=grid,  # type: ignore[arg-type]
        decoder=decoder,  # type: ignore[arg-type]
        **changes,  # type: ignore[arg-type]
    )
