"""Algorithm 1 of the DPT paper: batch training, DPT test phase, HiP-MDP and PCA baselines."""
