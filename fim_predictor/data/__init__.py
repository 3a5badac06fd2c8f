"""Dataset building and loading for the predictor."""
