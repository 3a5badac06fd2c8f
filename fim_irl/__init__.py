"""fim_irl: batched, differentiable grid MaxEnt IRL (pure torch).

The grid MDP (cells ``(i, j)``, the move sets, the stay rule) is defined once in :mod:`fim_irl.moves`; the
solvers (:func:`soft_value_iteration`, :func:`state_visitation`, :func:`maxent_irl_loss`,
:func:`sample_rollouts`, :func:`most_likely_path`) and the learners all follow it. The MaxEnt NLL and its gradient
are :func:`maxent_nll`, of a finished solve; every loss and learner takes them from there.
"""

from .behaviour_cloning import BCPolicy, BCResult, fit_behaviour_cloning
from .deep_maxent import DeepMaxEntResult, RewardCNN, fit_deep_maxent
from .learners import LinearMaxEntResult, feature_counts, fit_linear_maxent
from .loss import DemoPath, demo_visitation, maxent_irl_loss, maxent_nll, prepare_demo
from .moves import MOVES_4, MOVES_8, STAY, action_mask, moves_tensor, step_cells
from .rollouts import MostLikelyPath, Rollouts, cells_to_metres, most_likely_path, sample_rollouts
from .soft_vi import SoftVIResult, Visitation, soft_value_iteration, state_visitation

__all__ = [
    "MOVES_4",
    "MOVES_8",
    "STAY",
    "BCPolicy",
    "BCResult",
    "DeepMaxEntResult",
    "DemoPath",
    "LinearMaxEntResult",
    "MostLikelyPath",
    "RewardCNN",
    "Rollouts",
    "SoftVIResult",
    "Visitation",
    "action_mask",
    "cells_to_metres",
    "demo_visitation",
    "feature_counts",
    "fit_behaviour_cloning",
    "fit_deep_maxent",
    "fit_linear_maxent",
    "maxent_irl_loss",
    "maxent_nll",
    "most_likely_path",
    "moves_tensor",
    "prepare_demo",
    "sample_rollouts",
    "soft_value_iteration",
    "state_visitation",
    "step_cells",
]
