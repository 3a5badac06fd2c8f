"""fim_irl: batched, differentiable grid MaxEnt IRL (pure torch)."""
