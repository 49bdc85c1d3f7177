"""2D navigation: DPT vs HiP-MDP vs PCA in both classes (Table 1, Figures 1 and 2).

python -m experiments.navigation [--quick] [--out DIR] [--seed N] [--runs N]
                                 [--num-test N | --test-instances FILE]
"""

from __future__ import annotations

from dpt_jax.learn.bnn import BNNConfig
from dpt_jax.learn.policy import PolicyConfig
from dpt_jax.transfer.families import NAV_EXPERT_DDQN, navigation_domain
from experiments import shutdown
from experiments.runner import ExperimentSpec, experiment_config, main

PAPER = {"returns": {"PCA": "317.9", "HiP-MDP": "809.9", "DPT": "891.9"}}


# Jitter on the standardized latents: without it a re-fitted w_b beside the two training latents
# fell off pi's map (DPT 0.75 against 0.97; docs/studies/navigation_latent_jitter.md).
LATENT_NOISE = 0.5


# The paper's test-phase exploration; the relabelling episodes act as the transfer episodes do.
TEST_EPSILON = 0.15

CONFIG = experiment_config(
    NAV_EXPERT_DDQN,
    hipmdp=(10, 20_000),
    oracle_snapshots=5,  # as HIV's oracle, with 5 scoring episodes: episodes start at random
    batch=dict(
        bnn=BNNConfig(hidden=(25, 25, 25), learning_rate=5e-5, latent_dim=3, num_alternations=40),
        policy=PolicyConfig(num_steps=5000, latent_noise=LATENT_NOISE),
        dagger_epsilon=TEST_EPSILON,
    ),
    test=dict(update_every=5, max_updates=20, epsilon=TEST_EPSILON),
)
"""Navigation's default budgets (``--quick``: ``CONFIG.quick()``)."""


SPEC = ExperimentSpec(  # its paths figure (Figure 1): experiments.figures.DOMAIN_FIGURES
    "navigation", navigation_domain, CONFIG, PAPER, fixed_instances=True
)

if __name__ == "__main__":
    shutdown.run_cli(lambda: main(SPEC))
