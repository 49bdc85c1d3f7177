"""2D navigation: DPT vs HiP-MDP vs PCA in both classes (Table 1, Figures 1 and 2).

python -m experiments.navigation [--quick] [--out DIR] [--seed N] [--runs N]
                                 [--num-test N | --test-instances FILE]
"""

from __future__ import annotations

import dataclasses
import sys

from dpt_jax.learn.bnn import BNNConfig
from dpt_jax.learn.ddqn import DDQNConfig
from dpt_jax.learn.policy import PolicyConfig
from dpt_jax.transfer.config import BatchConfig, EvalConfig, OracleConfig, TransferConfig
from dpt_jax.transfer.families import navigation_domain, parse_instances
from experiments import report
from experiments.runner import DAGGER_ROUNDS, ExperimentSpec, main

PAPER = {"returns": {"PCA": "317.9", "HiP-MDP": "809.9", "DPT": "891.9"}}


# 2-core CPU budget: (128, 128) instead of the paper's (256, 512), 300 episodes
# (docs/results.md#deviations-from-the-paper).
EXPERT_DDQN = DDQNConfig(
    hidden=(128, 128), num_episodes=300, eps_decay=0.99, buffer_capacity=30_000
)

# Jitter on the standardized latents: without it a re-fitted w_b beside the two training latents
# fell off pi's map (DPT 0.75 against 0.97; docs/results.md#navigation-latent-jitter).
LATENT_NOISE = 0.5


# The paper's test-phase exploration; the relabelling episodes act as the transfer episodes do.
TEST_EPSILON = 0.15

CONFIG = TransferConfig(
    batch=BatchConfig(
        ddqn=EXPERT_DDQN,
        bnn=BNNConfig(hidden=(25, 25, 25), learning_rate=5e-5, latent_dim=3, num_alternations=40),
        policy=PolicyConfig(num_steps=5000, latent_noise=LATENT_NOISE),
        dagger_rounds=DAGGER_ROUNDS,
        dagger_epsilon=TEST_EPSILON,
    ),
    eval=EvalConfig(
        update_every=5,
        max_updates=20,
        epsilon=TEST_EPSILON,
        infer_num_samples=10,
        hipmdp_ddqn=dataclasses.replace(EXPERT_DDQN, num_episodes=10, buffer_capacity=20_000),
    ),
    # Oracle as HIV's (docs/results.md#oracle-study); 5 scoring episodes, since episodes
    # here start from random states.
    oracle=OracleConfig(starts=("expert",), snapshot_episodes=5),
)
"""Navigation's default budgets (``--quick``: ``CONFIG.quick()``)."""



SPEC = ExperimentSpec(
    name="navigation",
    build_domain=navigation_domain,
    config=CONFIG,
    paper=PAPER,
    parse_instances=lambda doc: parse_instances(doc, "navigation"),
    fixed_instances=True,
    extra_figures=report.write_paths,
)

if __name__ == "__main__":
    sys.exit(main(SPEC))
