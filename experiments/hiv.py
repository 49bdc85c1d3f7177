"""HIV treatment: DPT vs HiP-MDP vs PCA on new patients (Table 1's HIV columns, Figure 2).

python -m experiments.hiv [--quick] [--out DIR] [--seed N] [--runs N] [--num-train N]
                          [--num-test N | --test-instances FILE]
"""

from __future__ import annotations

from dpt_jax.learn.bnn import BNNConfig
from dpt_jax.learn.policy import PolicyConfig
from dpt_jax.transfer.families import (
    HIV_EXPERT_DDQN,
    HIV_NUM_TRAIN,
    HIV_PANEL_SEED,
    hiv_domain,
)
from experiments import shutdown
from experiments.runner import ExperimentSpec, experiment_config, main

PAPER = {
    "returns": {"PCA": "100.8 / 207.8", "HiP-MDP": "726.7 / 580.0", "DPT": "1425.0 / 562.2"},
    "unit_note": (
        "The paper's HIV returns (patients 1 / 2) are in a rescaled unit its text does not define; "
        "they are not comparable with our raw returns (which span ~1e5 for a bad policy to ~7e10 "
        "for a patient driven to the healthy steady state). Compare scores and ratios instead."
    ),
}


# Jitter on the standardized latents keeps pi(s, w) usable beside them; std 1.0 chosen on the 20
# validation patients (docs/studies/hiv_latent_jitter.md).
LATENT_NOISE = 1.0

# Three networks on their mean log-probabilities: one network's score moved with its seed; 3 chosen
# on the 20 validation patients (docs/studies/hiv_distilled_ensemble.md).
DISTILL_MEMBERS = 3


CONFIG = experiment_config(
    HIV_EXPERT_DDQN,
    hipmdp=(10, 20_000),
    # Oracle: fine-tuned from the best training expert on the patient, best greedy chunk kept
    # (16 of 20 validation patients within 5% of R_best; docs/studies/oracle_study.md).
    oracle_snapshots=1,
    batch=dict(
        bnn=BNNConfig(alpha=0.45, batch_size=100, num_alternations=40),
        policy=PolicyConfig(num_steps=5000, latent_noise=LATENT_NOISE),
        distill_members=DISTILL_MEMBERS,
        # A patient's greedy episodes are identical: exploring ones (labels greedy) show pi more
        # states; chosen on the 20 validation patients (docs/studies/hiv_distillation_rollouts.md).
        expert_rollout_episodes=20,
        expert_rollout_epsilon=0.1,
        bnn_max_transitions=20_000,
    ),
    # 10 re-fits of w_b, one every 2 transitions: chosen on the 20 validation patients over
    # pipeline seeds 0-4 (docs/studies/hiv_refit_schedule.md); 50 Adam steps per re-fit: the
    # same DPT scores as 100 at half the cost (docs/studies/hiv_refit_steps.md).
    test=dict(update_every=2, max_updates=10, infer_steps=50),
)
"""HIV's default budgets (``--quick``: ``CONFIG.quick()``)."""


SPEC = ExperimentSpec(
    "hiv", hiv_domain, CONFIG, PAPER, num_train=HIV_NUM_TRAIN, panel_seed=HIV_PANEL_SEED
)

if __name__ == "__main__":
    shutdown.run_cli(lambda: main(SPEC))
