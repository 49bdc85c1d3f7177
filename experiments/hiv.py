"""HIV treatment: DPT vs HiP-MDP vs PCA on new patients (Table 1's HIV columns, Figure 2).

python -m experiments.hiv [--quick] [--out DIR] [--seed N] [--runs N]
                          [--num-test N | --test-instances FILE]
"""

from __future__ import annotations

import dataclasses
import sys

from dpt_jax.learn.bnn import BNNConfig
from dpt_jax.learn.ddqn import DDQNConfig
from dpt_jax.learn.policy import PolicyConfig
from dpt_jax.transfer.config import TransferConfig
from dpt_jax.transfer.families import HIV_PANEL_SEED, hiv_domain, parse_instances
from experiments.runner import DAGGER, QUICK_DAGGER, ExperimentSpec, main

PAPER = {
    "returns": {"PCA": "100.8 / 207.8", "HiP-MDP": "726.7 / 580.0", "DPT": "1425.0 / 562.2"},
    "unit_note": (
        "The paper's HIV returns (patients 1 / 2) are in a rescaled unit its text does not define; "
        "they are not comparable with our raw returns (which span ~1e5 for a bad policy to ~7e10 "
        "for a patient driven to the healthy steady state). Compare scores and ratios instead."
    ),
}


# A 2-core CPU budget: (128, 128) instead of the paper's (256, 512) (about 8x fewer FLOPs per
# update) and 200 episodes per patient; the standardized rewards are compressed with symlog so
# Q-learning can fit them (see dpt_jax.learn.ddqn). On the 20 validation patients the paper's 500
# episodes (decay 0.995, best greedy chunk kept: expert_snapshot_episodes=1) scored 0.66 and 200
# with the best chunk kept 0.73, against 0.80 (README).
EXPERT_DDQN = DDQNConfig(
    hidden=(128, 128),
    num_episodes=200,
    eps_decay=0.99,
    normalize_rewards=True,
    reward_transform="symlog",
    buffer_capacity=40_000,
)

# Distillation sees only the training latents; jittering them (std 1.0 after standardization)
# keeps pi(s, w) on the right expert when the re-fitted w_b lands between or beside them. Chosen
# on 20 validation patients (--num-test 20 --test-seed 777), mean DPT score over distillation
# seeds: std 0.25 -> 0.65, 0.5 -> 0.70, 1.0 -> 0.77, 2.0 -> 0.76.
LATENT_NOISE = 1.0

# Three distilled networks act on their mean log-probabilities: one network's score moved with its
# seed (0.73 to 0.79 over 5 seeds on the 20 validation patients, mean 0.76); ensembles of 2, 3, 4
# and 5 of them scored 0.77, 0.80, 0.80 and 0.79. Three costs three fits of 5000 + 3 x 2500 steps.
DISTILL_MEMBERS = 3


def config(quick: bool) -> TransferConfig:
    """Default (or ``--quick``) budgets for HIV."""
    if quick:
        return TransferConfig(
            ddqn=DDQNConfig(
                hidden=(64, 64),
                num_episodes=6,
                normalize_rewards=True,
                reward_transform="symlog",
                buffer_capacity=5_000,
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
            distill_members=2,
            expert_rollout_episodes=2,
            bnn_max_transitions=4_000,
            update_every=5,
            max_updates=10,
            infer_steps=20,
            hipmdp_ddqn=DDQNConfig(
                hidden=(64, 64),
                num_episodes=1,
                normalize_rewards=True,
                reward_transform="symlog",
                buffer_capacity=2_000,
            ),
            hipmdp_model_samples=5,
            **QUICK_DAGGER,
        )
    return TransferConfig(
        ddqn=EXPERT_DDQN,
        bnn=BNNConfig(alpha=0.45, batch_size=100, num_alternations=40, infer_num_samples=10),
        policy=PolicyConfig(num_steps=5000, latent_noise=LATENT_NOISE),
        distill_members=DISTILL_MEMBERS,
        # A patient's greedy episodes are all the same (the ODE and its start are deterministic):
        # exploring rollouts (labels stay greedy) show pi more states. On the 20 validation
        # patients: 50 greedy episodes (the paper) 0.71, 50 with epsilon 0.1 0.78, 20 with 0.1 0.80
        # (20 with 0.2: 0.77, with 0.3: 0.81, single patients flipping; 0.1 stays).
        expert_rollout_episodes=20,
        expert_rollout_epsilon=0.1,
        bnn_max_transitions=20_000,
        # 10 re-fits of w_b, one after every 2 transitions (the paper: "a few"): w_b settles by the
        # 20th of 200 steps, while the treatment's course is still open. Mean DPT score on the 20
        # validation patients over pipeline seeds 0-4: every 2 transitions 0.75, 3 0.73, 4 0.71,
        # 5 0.70 (2 above 5 on 4 of the 5 seeds), every transition 0.73 (README).
        update_every=2,
        max_updates=10,
        # 50 Adam steps per w_b re-fit: on 10 new patients (the 2 defaults and 8 more) the
        # same DPT scores as 100, at half the cost (100 new patients adapt in one call in < 10 s)
        infer_steps=50,
        hipmdp_ddqn=dataclasses.replace(EXPERT_DDQN, num_episodes=10, buffer_capacity=20_000),
        **DAGGER,
    )


SPEC = ExperimentSpec(
    name="hiv",
    build_domain=hiv_domain,
    config=config,
    paper=PAPER,
    parse_instances=lambda doc: parse_instances(doc, "hiv"),
    panel_size=20,
    quick_panel_size=2,
    panel_seed=HIV_PANEL_SEED,
)

if __name__ == "__main__":
    sys.exit(main(SPEC))
