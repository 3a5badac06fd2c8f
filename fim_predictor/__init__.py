"""fim_predictor: the FiM network, its data pipeline and command-line tools."""
