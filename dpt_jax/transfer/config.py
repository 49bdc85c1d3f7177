"""Configuration of Algorithm 1: the batch training phase and the test-phase schedule."""

from __future__ import annotations

import dataclasses

from dpt_jax.learn.bnn import BNNConfig
from dpt_jax.learn.ddqn import DDQNConfig
from dpt_jax.learn.policy import PolicyConfig
from dpt_jax.validation import check_int, check_range


@dataclasses.dataclass(frozen=True)
class TransferConfig:
    """Everything Algorithm 1 needs besides the domain: learners, budgets and schedules."""

    ddqn: DDQNConfig = DDQNConfig()
    """Per-instance expert DDQNs of the batch phase (and the oracle, with the same budget)."""
    bnn: BNNConfig = BNNConfig()
    """The BB-alpha BNN transition model with latent embeddings."""
    policy: PolicyConfig = PolicyConfig()
    """The distilled policies pi(s, w) and pi_PCA(s, w_PCA)."""
    expert_snapshot_episodes: int = 0
    """Greedy episodes scoring each expert's (and the oracle's) network after every chunk of
    training; the best-scoring chunk's network is kept (0: the last one, as in the paper)."""
    expert_rollout_episodes: int = 50
    """Greedy expert episodes per training instance used for distillation."""
    expert_rollout_epsilon: float = 0.0
    """Exploration of the distillation rollouts; labels stay the expert's greedy action."""
    distill_members: int = 1
    """Networks per distilled policy, fitted with their own keys; they act on their mean
    log-probabilities (1: the paper's single network)."""
    dagger_rounds: int = 0
    """DAgger relabelling rounds after the first distillation fit (0: plain cloning, the paper)."""
    dagger_episodes: int = 10
    """Episodes of the distilled policy per training instance in each relabelling round."""
    dagger_steps: int = 2500
    """Gradient steps of the refit on all rows after each relabelling round."""
    bnn_max_transitions: int = 20_000
    """Cap on the transitions of D used to fit the BNN (a seeded uniform subsample)."""
    pca_components: int = 3
    """Dimension of the PCA embedding."""
    update_every: int = 5
    """Test phase: transitions between two re-fits of w_b."""
    max_updates: int = 10
    """Test phase: number of w_b re-fits in the first episode (then w_b stays fixed)."""
    test_epsilon: float = 0.0
    """Test phase: exploration rate of DPT, HiP-MDP and PCA while acting."""
    infer_steps: int = 100
    """Gradient steps of each w_b re-fit (posterior fixed)."""
    infer_multistart: bool = True
    """Start each w_b re-fit from the best-fitting of the current w_b and the training w_n."""
    hipmdp_ddqn: DDQNConfig = DDQNConfig(num_episodes=50)
    """HiP-MDP baseline: its DDQN; ``num_episodes`` simulated BNN episodes after each w_b update."""
    hipmdp_model_samples: int = 10
    """HiP-MDP baseline: sampled networks averaged per simulated transition."""
    select_horizon: int = 20
    """DPT-select (an option): model steps scoring each candidate policy latent (0: the
    episode's length; 20 scored as 200 on HIV validation patients at a tenth of the cost,
    docs/results.md#scaling-the-batch)."""
    num_runs: int = 5
    """Test phase: independent runs (keys) per test instance."""
    oracle_episodes: int = 0
    """Oracle: DDQN episodes on each test instance (0: the experts' ``ddqn.num_episodes``)."""
    oracle_starts: tuple[str, ...] = ("fresh",)
    """Oracle: one DDQN per entry on each test instance, each from a fresh network ("fresh") or
    from the training expert that does best on the instance ("expert"); the best is kept."""
    oracle_snapshot_episodes: int = 0
    """Oracle: greedy episodes scoring its network after every chunk; the best kept (0: last)."""

    def __post_init__(self) -> None:
        check_int("expert_snapshot_episodes", self.expert_snapshot_episodes, 0)
        check_int("expert_rollout_episodes", self.expert_rollout_episodes, 1)
        check_range("expert_rollout_epsilon", self.expert_rollout_epsilon, 0.0, 1.0)
        check_int("distill_members", self.distill_members, 1)
        check_int("dagger_rounds", self.dagger_rounds, 0)
        check_int("dagger_episodes", self.dagger_episodes, 1)
        check_int("dagger_steps", self.dagger_steps, 1)
        check_int("bnn_max_transitions", self.bnn_max_transitions, 1)
        check_int("pca_components", self.pca_components, 1)
        check_int("update_every", self.update_every, 1)
        check_int("max_updates", self.max_updates, 0)
        check_range("test_epsilon", self.test_epsilon, 0.0, 1.0)
        check_int("infer_steps", self.infer_steps, 1)
        if not isinstance(self.infer_multistart, bool):
            raise ValueError(f"infer_multistart must be a bool, got {self.infer_multistart!r}")
        check_int("hipmdp_model_samples", self.hipmdp_model_samples, 1)
        check_int("select_horizon", self.select_horizon, 0)
        check_int("num_runs", self.num_runs, 1)
        check_int("oracle_episodes", self.oracle_episodes, 0)
        starts = self.oracle_starts
        if (
            not isinstance(starts, (tuple, list))
            or not starts
            or any(s not in ("fresh", "expert") for s in starts)
        ):
            raise ValueError(
                "oracle_starts must be a non-empty tuple of 'fresh' or 'expert', got "
                f"{starts!r}"
            )
        object.__setattr__(self, "oracle_starts", tuple(starts))
        check_int("oracle_snapshot_episodes", self.oracle_snapshot_episodes, 0)

    def for_batch(self, num_train: int, reference: int) -> TransferConfig:
        """These budgets for a batch of ``num_train`` instances, set for ``reference`` of them.

        The rule (docs/results.md#scaling-the-batch): budgets counted per training instance
        (expert, rollout and relabelling episodes, the latents' steps) stay as they are, so they
        grow with the batch by themselves; budgets counted over the whole batch, the BNN's
        transition cap and the distilled policies' gradient steps (``policy.num_steps``,
        ``dagger_steps``), are multiplied by ``num_train / reference`` past ``reference``, so
        every instance keeps its share of the model's data and of the policy's passes over its
        rows. The BNN's posterior steps stay fixed (its cost; the transitions of similar
        instances overlap). Below ``reference`` nothing changes.
        """
        check_int("num_train", num_train, 1)
        check_int("reference", reference, 1)
        if num_train <= reference:
            return self
        grow = lambda v: int(round(v * num_train / reference))  # noqa: E731
        return self.replace(
            bnn_max_transitions=grow(self.bnn_max_transitions),
            policy=dataclasses.replace(self.policy, num_steps=grow(self.policy.num_steps)),
            dagger_steps=grow(self.dagger_steps),
        )

    def replace(self, **changes) -> TransferConfig:
        """A copy with ``changes`` applied (validated again)."""
        return dataclasses.replace(self, **changes)
