"""Acrobot with varied link masses and lengths: DPT vs HiP-MDP vs PCA (Table 1, Figure 2).

python -m experiments.acrobot [--quick] [--out DIR] [--seed N] [--runs N]
                              [--num-test N | --test-instances FILE]
"""

from __future__ import annotations

from dpt_jax.learn.bnn import BNNConfig
from dpt_jax.learn.policy import PolicyConfig
from dpt_jax.transfer.families import (
    ACROBOT_EXPERT_DDQN,
    ACROBOT_NUM_TRAIN,
    ACROBOT_PANEL_SEED,
    acrobot_domain,
)
from experiments import shutdown
from experiments.runner import ExperimentSpec, experiment_config, main

PAPER = {"returns": {"PCA": "-42.7", "HiP-MDP": "-30.8", "DPT": "-27.7"}}


CONFIG = experiment_config(
    ACROBOT_EXPERT_DDQN,
    hipmdp=(3, 30_000),
    oracle_snapshots=5,  # as HIV's oracle, with 5 scoring episodes: episodes start at random
    batch=dict(bnn=BNNConfig(num_alternations=40), policy=PolicyConfig(num_steps=5000),
               expert_rollout_episodes=20),
    test=dict(update_every=20, max_updates=20),
)
"""Acrobot's default budgets (``--quick``: ``CONFIG.quick()``)."""


SPEC = ExperimentSpec(
    "acrobot", acrobot_domain, CONFIG, PAPER,
    num_train=ACROBOT_NUM_TRAIN, panel_seed=ACROBOT_PANEL_SEED,
)

if __name__ == "__main__":
    shutdown.run_cli(lambda: main(SPEC))
