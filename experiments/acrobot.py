"""Acrobot with varied link masses and lengths: DPT vs HiP-MDP vs PCA (Table 1, Figure 2).

python -m experiments.acrobot [--quick] [--out DIR] [--seed N] [--runs N]
                              [--num-test N | --test-instances FILE]
"""

from __future__ import annotations

import dataclasses
import sys

from dpt_jax.learn.bnn import BNNConfig
from dpt_jax.learn.ddqn import DDQNConfig
from dpt_jax.learn.policy import PolicyConfig
from dpt_jax.transfer.config import BatchConfig, EvalConfig, OracleConfig, TransferConfig
from dpt_jax.transfer.families import (
    ACROBOT_NUM_TRAIN,
    ACROBOT_PANEL_SEED,
    acrobot_domain,
    parse_instances,
)
from experiments.runner import DAGGER_ROUNDS, ExperimentSpec, main

PAPER = {"returns": {"PCA": "-42.7", "HiP-MDP": "-30.8", "DPT": "-27.7"}}


# 2-core CPU budget: (128, 128) instead of the paper's (256, 512), 150 episodes per instance
# (docs/results.md#deviations-from-the-paper).
EXPERT_DDQN = DDQNConfig(
    hidden=(128, 128), num_episodes=150, eps_decay=0.98, buffer_capacity=60_000
)


CONFIG = TransferConfig(
    batch=BatchConfig(
        ddqn=EXPERT_DDQN,
        bnn=BNNConfig(num_alternations=40),
        policy=PolicyConfig(num_steps=5000),
        expert_rollout_episodes=20,
        dagger_rounds=DAGGER_ROUNDS,
    ),
    eval=EvalConfig(
        update_every=20,
        max_updates=20,
        infer_num_samples=10,
        hipmdp_ddqn=dataclasses.replace(EXPERT_DDQN, num_episodes=3, buffer_capacity=30_000),
    ),
    # Oracle as HIV's (docs/results.md#oracle-study); 5 scoring episodes, since episodes
    # here start from random states.
    oracle=OracleConfig(starts=("expert",), snapshot_episodes=5),
)
"""Acrobot's default budgets (``--quick``: ``CONFIG.quick()``)."""



SPEC = ExperimentSpec(
    name="acrobot",
    build_domain=acrobot_domain,
    config=CONFIG,
    paper=PAPER,
    parse_instances=lambda doc: parse_instances(doc, "acrobot"),
    panel_size=20,
    quick_panel_size=2,
    num_train=ACROBOT_NUM_TRAIN,
    panel_seed=ACROBOT_PANEL_SEED,
)

if __name__ == "__main__":
    sys.exit(main(SPEC))
