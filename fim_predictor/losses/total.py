"""The FiM training objective ``L = L_IRL + a L_OGM + b L_REG + c L_CLS``, every term kept for logging."""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import TYPE_CHECKING

import torch
import torch.nn.functional as F

from fim_predictor.losses.classification import max_margin_loss
from fim_predictor.losses.focal import sigmoid_focal_loss
from fim_predictor.losses.regression import endpoint_errors, winner_index, wta_huber_loss

if TYPE_CHECKING:  # the model imports this module; keep the runtime import one way
    from fim_predictor.data.dataset import Batch
    from fim_predictor.model.config import FiMConfig
    from fim_predictor.model.output import FiMOutput


@dataclass
class FiMLoss:
    """Loss terms (each a scalar tensor; a zero tensor where its switch is off).

    Attributes:
        total: ``irl + a * ogm + b * (m * reg_proposal + w * reg_all + reg_refined) + c * cls``
            (``m = loss.mean_weight``, ``w = loss.proposal_weight``).
        irl: MaxEnt IRL NLL (mean over scenes; per cell when ``qirl.normalize_irl``).
        ogm: Focal BCE of the occupancy logits.
        reg_proposal: WTA Huber of the K proposals (the cluster means).
        reg_all: WTA Huber of all L proposals before clustering (every proposal can win).
        reg_refined: WTA Huber of the refined trajectories (``loss.refined_winner``: their own winner, or the
            proposals', QCNet).
        cls: Max-margin classification (+ ``loss.cls_ce_weight`` x cross-entropy on the winner; with
            ``decoder.member_weights`` + ``loss.member_ce_weight`` x cross-entropy of the member logits on the
            proposal of smallest average error among all ``L``).
    """

    total: torch.Tensor
    irl: torch.Tensor
    ogm: torch.Tensor
    reg_proposal: torch.Tensor
    reg_all: torch.Tensor
    reg_refined: torch.Tensor
    cls: torch.Tensor

    def as_dict(self) -> dict[str, float]:
        """Every term as a float (for logging)."""
        return {f.name: float(getattr(self, f.name).detach()) for f in fields(self)}


def fim_loss(output: FiMOutput, batch: Batch, config: FiMConfig) -> FiMLoss:
    """All loss terms of a forward pass.

    Regression: the winner among the K proposals (``loss.winner``: endpoint or average error) supervises the
    proposals; the winner among all L proposals supervises that proposal (``loss.proposal_weight``); with
    refinement the refined trajectories are supervised through their own winner (or the proposals', QCNet; see
    ``loss.refined_winner``). Classification: LaneGCN max-margin on ``logits`` (or ``probabilities``) with the
    winner and gaps from the detached endpoint errors of the final trajectories, plus ``loss.cls_ce_weight`` times
    the cross-entropy of the logits on that winner.

    Args:
        output: The forward pass.
        batch: The :class:`~fim_predictor.data.dataset.Batch` it came from.
        config: The model config (switches and weights).

    Returns:
        :class:`FiMLoss`.
    """
    lc = config.loss
    target = batch.future.to(output.trajectories.dtype)  # [B, Tf, 2]
    mask = batch.future_mask  # [B, Tf]
    zero = output.trajectories.sum() * 0.0
    winner = winner_index(output.proposals, target, mask, lc.winner)  # [B]
    reg_proposal = wta_huber_loss(output.proposals, target, mask, winner, beta=lc.huber_beta)
    reg_all = zero
    if lc.proposal_weight > 0:
        every = winner_index(output.all_proposals, target, mask, lc.winner)  # [B] of L
        reg_all = wta_huber_loss(output.all_proposals, target, mask, every, beta=lc.huber_beta)
    reg_refined = zero
    if config.decoder.refinement:
        own = lc.refined_winner == "own"
        refined = winner_index(output.trajectories, target, mask, lc.winner) if own else winner  # [B]
        reg_refined = wta_huber_loss(output.trajectories, target, mask, refined, beta=lc.huber_beta)
    scores = output.probabilities if lc.cls_on == "probabilities" else output.logits  # [B, K]
    errors = endpoint_errors(output.trajectories.detach(), target, mask)  # [B, K]
    cls = max_margin_loss(scores, errors, threshold=lc.cls_threshold, min_gap=lc.cls_min_gap, margin=lc.cls_margin)
    if lc.cls_ce_weight > 0:  # NLL of the final trajectories' winner, a gradient on every sample
        cls = cls + lc.cls_ce_weight * F.cross_entropy(output.logits, errors.argmin(dim=1))
    if output.member_logits is not None and lc.member_ce_weight > 0:  # which proposal follows the truth best
        best = winner_index(output.all_proposals.detach(), target, mask, "ade")  # [B] of L
        cls = cls + lc.member_ce_weight * F.cross_entropy(output.member_logits, best)
    irl = zero
    if output.irl_nll is not None:
        irl = output.irl_nll.mean()
        if config.qirl.normalize_irl:
            irl = irl / (config.grid.plan_horizon + 1)
    ogm = zero
    if output.occupancy_logits is not None:
        ogm = sigmoid_focal_loss(
            output.occupancy_logits,
            batch.occupancy,
            alpha=lc.focal_alpha,
            gamma=lc.focal_gamma,
            normalization=lc.focal_normalization,
        )
    reg = lc.mean_weight * reg_proposal + lc.proposal_weight * reg_all + reg_refined
    total = irl + lc.ogm_weight * ogm + lc.reg_weight * reg + lc.cls_weight * cls
    return FiMLoss(
        total=total, irl=irl, ogm=ogm, reg_proposal=reg_proposal, reg_all=reg_all, reg_refined=reg_refined, cls=cls
    )
