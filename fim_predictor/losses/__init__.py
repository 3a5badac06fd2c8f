"""Losses of the FiM network: WTA Huber regression, max-margin classification, focal BCE and their total."""

from fim_predictor.losses.classification import max_margin_loss
from fim_predictor.losses.focal import sigmoid_focal_loss
from fim_predictor.losses.regression import (
    average_errors,
    endpoint_errors,
    last_valid_index,
    winner_index,
    wta_huber_loss,
)
from fim_predictor.losses.total import FiMLoss, fim_loss

__all__ = [
    "FiMLoss",
    "average_errors",
    "endpoint_errors",
    "fim_loss",
    "last_valid_index",
    "max_margin_loss",
    "sigmoid_focal_loss",
    "winner_index",
    "wta_huber_loss",
]
