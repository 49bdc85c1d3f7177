"""Pure-JAX HiP-MDP environment families: HIV treatment, Acrobot, 2D navigation."""
