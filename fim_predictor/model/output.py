"""The typed result of :meth:`fim_predictor.model.fim.FiMModel.forward`."""

from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass
class FiMOutput:
    """Everything the FiM network predicts for a batch (target frame, metres).

    Attributes:
        trajectories: ``[B, K, Tf, 2]`` final trajectories (refined proposals, or the proposals without
            refinement).
        probabilities: ``[B, K]`` softmax of ``logits``.
        logits: ``[B, K]`` mode logits.
        proposals: ``[B, K, Tf, 2]`` K-means cluster means of the proposals.
        all_proposals: ``[B, L, Tf, 2]`` every proposal before clustering.
        cluster_sizes: ``[B, K]`` long members per cluster (the prior behind the probabilities).
        reward: ``[B, H, W]`` reward map (``reasoner="qirl"``), else None.
        grt_cells: ``[B, L, H_plan + 1, 2]`` long GRT cells (``qirl``), else None.
        grt_positions: ``[B, L, H_plan + 1, 2]`` GRT cell centres in metres (``qirl``), else None.
        occupancy_logits: ``[B, T_ogm, H, W]`` (``use_ogm``), else None.
        irl_nll: ``[B]`` MaxEnt NLL of the demo paths, not normalised (``qirl``), else None.
        member_logits: ``[B, L]`` logits of the proposals as members of their clusters
            (``decoder.member_weights``), else None.
    """

    trajectories: torch.Tensor
    probabilities: torch.Tensor
    logits: torch.Tensor
    proposals: torch.Tensor
    all_proposals: torch.Tensor
    cluster_sizes: torch.Tensor
    reward: torch.Tensor | None = None
    grt_cells: torch.Tensor | None = None
    grt_positions: torch.Tensor | None = None
    occupancy_logits: torch.Tensor | None = None
    irl_nll: torch.Tensor | None = None
    member_logits: torch.Tensor | None = None
