"""HIV treatment: DPT vs HiP-MDP vs PCA on new patients (Table 1's HIV columns, Figure 2).

python -m experiments.hiv [--quick] [--out DIR] [--seed N] [--runs N]
                          [--num-test N | --test-instances FILE]
"""

from __future__ import annotations

import sys

from dpt_jax.learn.bnn import BNNConfig
from dpt_jax.learn.ddqn import DDQNConfig
from dpt_jax.learn.policy import PolicyConfig
from dpt_jax.transfer.config import TransferConfig
from dpt_jax.transfer.families import hiv_domain, parse_instances
from experiments.runner import ExperimentSpec, main

PAPER = {
    "returns": {"PCA": "100.8 / 207.8", "HiP-MDP": "726.7 / 580.0", "DPT": "1425.0 / 562.2"},
    "unit_note": (
        "The paper's HIV returns (patients 1 / 2) are in a rescaled unit its text does not define; "
        "they are not comparable with our raw returns (which span ~1e5 for a bad policy to ~7e10 "
        "for a patient driven to the healthy steady state). Compare scores and ratios instead."
    ),
}


def config(quick: bool) -> TransferConfig:
    """Default (or ``--quick``) budgets for HIV."""
    if quick:
        return TransferConfig(
            ddqn=DDQNConfig(
                hidden=(64, 64), num_episodes=6, normalize_rewards=True, buffer_capacity=5_000
            ),
            bnn=BNNConfig(
                alpha=0.45,
                batch_size=100,
                num_samples=10,
                num_alternations=2,
                posterior_steps=50,
                latent_steps=20,
            ),
            policy=PolicyConfig(num_steps=200),
            expert_rollout_episodes=2,
            bnn_max_transitions=4_000,
            update_every=5,
            max_updates=10,
            infer_steps=20,
            hipmdp_ddqn=DDQNConfig(
                hidden=(64, 64), num_episodes=1, normalize_rewards=True, buffer_capacity=2_000
            ),
            hipmdp_model_samples=5,
        )
    return TransferConfig(
        ddqn=DDQNConfig(num_episodes=500, normalize_rewards=True),
        bnn=BNNConfig(alpha=0.45, batch_size=100, num_alternations=60),
        policy=PolicyConfig(num_steps=5000),
        expert_rollout_episodes=50,
        update_every=5,
        max_updates=10,
        hipmdp_ddqn=DDQNConfig(num_episodes=50, normalize_rewards=True),
    )


SPEC = ExperimentSpec(
    name="hiv",
    build_domain=hiv_domain,
    config=config,
    paper=PAPER,
    parse_instances=lambda doc: parse_instances(doc, "hiv"),
)

if __name__ == "__main__":
    sys.exit(main(SPEC))
