"""Configuration of Algorithm 1, one sub-config per phase: the batch phase, the test phase and the
oracle. Each checkpointed stage is keyed on the part it reads (:mod:`dpt_jax.transfer.stages`), so
a test-phase setting never retrains the batch phase."""

from __future__ import annotations

import dataclasses
import math
import typing
from typing import Any

from dpt_jax.learn.bnn import BNNConfig
from dpt_jax.learn.ddqn import DDQNConfig
from dpt_jax.learn.policy import PolicyConfig
from dpt_jax.validation import check_fields, check_int

# Each config's fields and their allowed ranges, checked by its __post_init__ (check_fields).
BATCH_RANGES = {
    "expert_snapshot_episodes": (int, 0),
    "expert_rollout_episodes": (int, 1),
    "expert_rollout_epsilon": (float, 0.0, 1.0),
    "distill_members": (int, 1),
    "dagger_rounds": (int, 0),
    "dagger_episodes": (int, 1),
    "dagger_steps": (int, 1),
    "dagger_epsilon": (float, 0.0, 1.0),
    "bnn_max_transitions": (int, 1),
    "pca_components": (int, 1),
}
EVAL_RANGES = {
    "update_every": (int, 1),
    "max_updates": (int, 0),
    "pca_update_every": (int, 1),
    "pca_max_updates": (int, 0),
    "epsilon": (float, 0.0, 1.0),
    "infer_steps": (int, 0),
    "infer_multistart": (bool,),
    "infer_num_samples": (int, 1),
    "infer_learning_rate": (float, 0.0, math.inf, False),
    "hipmdp_model_samples": (int, 1),
    "num_runs": (int, 1),
}
ORACLE_RANGES = {"episodes": (int, 0), "steps": (int, 0), "snapshot_episodes": (int, 0)}


@dataclasses.dataclass(frozen=True)
class BatchConfig:
    """The batch phase: the experts, the BNN, the distilled policies and the PCA baseline."""

    ddqn: DDQNConfig = DDQNConfig()
    """Per-instance expert DDQNs (and the oracle's, with its own episode budget)."""
    bnn: BNNConfig = BNNConfig()
    """The BB-alpha BNN transition model with latent embeddings."""
    policy: PolicyConfig = PolicyConfig()
    """The distilled policies pi(s, w) and pi_PCA(s, w_PCA)."""
    expert_snapshot_episodes: int = 0
    """Greedy episodes scoring each expert's network after every chunk of training; the
    best-scoring chunk's network is kept (0: the last one, as in the paper)."""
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
    dagger_epsilon: float = 0.0
    """Exploration of the relabelling episodes (the experiments use the test phase's epsilon:
    the episodes then visit the states a transfer episode visits)."""
    bnn_max_transitions: int = 20_000
    """Cap on the transitions of D used to fit the BNN (a seeded uniform subsample)."""
    pca_components: int = 3
    """Dimension of the PCA embedding."""

    def __post_init__(self) -> None:
        check_fields(self, "batch", BATCH_RANGES)


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    """The test phase: how every method meets a new instance in its first episode."""

    update_every: int = 5
    """Transitions between two re-fits of w_b."""
    max_updates: int = 10
    """Number of w_b re-fits in the first episode (then w_b stays fixed)."""
    epsilon: float = 0.0
    """Exploration rate of DPT, HiP-MDP and PCA while acting."""
    infer_steps: int = 100
    """Adam steps of each w_b re-fit (posterior fixed); 0 with ``infer_multistart``: w_b snaps to
    the best-fitting of the current w_b and the training w_n, where pi was trained."""
    infer_multistart: bool = True
    """Start each w_b re-fit from the best-fitting of the current w_b and the training w_n."""
    infer_num_samples: int | None = None
    """Sampled networks of each w_b re-fit, fixed for its steps (None: the BNN's num_samples)."""
    infer_learning_rate: float | None = None
    """Adam step size of each w_b re-fit (None: the BNN's latent_learning_rate)."""
    pca_update_every: int | None = None
    """PCA's transitions between re-projections (None: ``update_every``): the features of a few
    transitions fall far from the batch's, docs/results.md#pcas-own-schedule."""
    pca_max_updates: int | None = None
    """PCA's number of re-projections in the first episode (None: ``max_updates``)."""
    hipmdp_ddqn: DDQNConfig = DDQNConfig(num_episodes=50)
    """HiP-MDP baseline: its DDQN; ``num_episodes`` simulated BNN episodes after each w_b update."""
    hipmdp_model_samples: int = 10
    """HiP-MDP baseline: sampled networks averaged per simulated transition."""
    num_runs: int = 5
    """Independent runs (keys) per test instance."""

    def pca_schedule(self) -> tuple[int, int]:
        """``(update_every, max_updates)`` of PCA's re-projections."""
        every = self.update_every if self.pca_update_every is None else self.pca_update_every
        updates = self.max_updates if self.pca_max_updates is None else self.pca_max_updates
        return every, updates

    def __post_init__(self) -> None:
        check_fields(self, "eval", EVAL_RANGES)
        if self.infer_steps == 0 and not self.infer_multistart:
            raise ValueError("eval.infer_steps = 0 needs eval.infer_multistart = True "
                             "(otherwise w_b never leaves the mean training latent)")
        if self.hipmdp_ddqn.num_steps:
            raise ValueError(
                "eval.hipmdp_ddqn.num_steps must be 0: HiP-MDP's plans count simulated episodes "
                f"(hipmdp_ddqn.num_episodes), got {self.hipmdp_ddqn.num_steps}"
            )


ORACLE_STARTS = ("fresh", "expert")


@dataclasses.dataclass(frozen=True)
class OracleConfig:
    """The oracle: a DDQN trained on each test instance itself (see dpt_jax.transfer.oracle)."""

    episodes: int = 0
    """DDQN episodes on each test instance (0: the experts' budget)."""
    steps: int = 0
    """DDQN transitions on each test instance instead (0: the experts' budget; not with
    ``episodes``)."""
    starts: tuple[str, ...] = ("fresh",)
    """One DDQN per entry on each test instance, each from a fresh network ("fresh") or from the
    training expert that does best on the instance ("expert"); the best is kept."""
    snapshot_episodes: int = 0
    """Greedy episodes scoring its network after every chunk; the best kept (0: the last)."""

    def __post_init__(self) -> None:
        check_fields(self, "oracle", ORACLE_RANGES)
        if self.episodes and self.steps:
            raise ValueError(
                f"oracle.episodes ({self.episodes}) and oracle.steps ({self.steps}): set one "
                "budget, the other 0"
            )
        starts = self.starts
        if (
            not isinstance(starts, (tuple, list))
            or not starts
            or any(s not in ORACLE_STARTS for s in starts)
        ):
            raise ValueError(
                f"oracle.starts must be a non-empty tuple of {ORACLE_STARTS}, got {starts!r}"
            )
        object.__setattr__(self, "starts", tuple(starts))

    def ddqn(self, experts: DDQNConfig) -> DDQNConfig:
        """The oracle's DDQN: the experts' ``experts`` with this budget, if one is set."""
        if self.steps:
            return dataclasses.replace(experts, num_steps=self.steps)
        if self.episodes:
            return dataclasses.replace(experts, num_episodes=self.episodes, num_steps=0)
        return experts


# --quick: every budget capped at these values, everything else the domain's own (see quick()).
QUICK_CAPS = {
    "ddqn.num_episodes": 6,
    "ddqn.num_steps": 2_000,
    "ddqn.buffer_capacity": 5_000,
    "ddqn.hidden": 64,
    "bnn.num_samples": 10,
    "bnn.num_alternations": 2,
    "bnn.posterior_steps": 50,
    "bnn.latent_steps": 20,
    "policy.num_steps": 200,
    "expert_rollout_episodes": 2,
    "expert_snapshot_episodes": 1,
    "distill_members": 2,
    "dagger_rounds": 1,
    "dagger_episodes": 2,
    "dagger_steps": 100,
    "bnn_max_transitions": 4_000,
    "infer_steps": 20,
    "infer_num_samples": 10,
    "hipmdp_ddqn.num_episodes": 1,
    "hipmdp_ddqn.num_steps": 0,  # refused: plans count simulated episodes
    "hipmdp_ddqn.buffer_capacity": 2_000,
    "hipmdp_ddqn.hidden": 64,
    "hipmdp_model_samples": 5,
    "num_runs": 2,
    "oracle.episodes": 6,
    "oracle.steps": 2_000,
    "oracle.snapshot_episodes": 1,
}
"""The caps of :meth:`TransferConfig.quick`: a smoke test of every code path in minutes."""


def _field_names(obj: Any) -> list[str]:
    return [f.name for f in dataclasses.fields(obj)]


def _unknown(path: str, where: str, obj: Any) -> str:
    at = where or "the configuration"
    if not dataclasses.is_dataclass(obj):
        return f"unknown config field {path!r}: {at} is a value, not a group"
    return f"unknown config field {path!r}: {at} has the fields {', '.join(_field_names(obj))}"


def _replace_path(obj: Any, parts: list[str], value: Any, path: str, done: str = "") -> Any:
    """``obj`` with the leaf at ``parts`` set to ``value`` (each level rebuilt and validated)."""
    name = parts[0]
    if not dataclasses.is_dataclass(obj) or name not in _field_names(obj):
        raise ValueError(_unknown(path, done, obj))
    if len(parts) > 1:
        here = f"{done}.{name}" if done else name
        value = _replace_path(getattr(obj, name), parts[1:], value, path, here)
    return dataclasses.replace(obj, **{name: value})


def _cap_ddqn(cfg: DDQNConfig, prefix: str) -> DDQNConfig:
    cap = lambda name: QUICK_CAPS[f"{prefix}.{name}"]  # noqa: E731
    return dataclasses.replace(
        cfg,
        num_episodes=min(cfg.num_episodes, cap("num_episodes")),
        num_steps=min(cfg.num_steps, cap("num_steps")),
        eps_anneal_steps=min(cfg.eps_anneal_steps, cap("num_steps") // 2),
        buffer_capacity=min(cfg.buffer_capacity, cap("buffer_capacity")),
        hidden=tuple(min(h, cap("hidden")) for h in cfg.hidden),
    )


@dataclasses.dataclass(frozen=True)
class TransferConfig:
    """Everything Algorithm 1 needs besides the domain: the batch phase, the test phase, the
    oracle."""

    batch: BatchConfig = BatchConfig()
    """The batch phase (experts, BNN, distillation, PCA)."""
    eval: EvalConfig = EvalConfig()
    """The test phase on new instances."""
    oracle: OracleConfig = OracleConfig()
    """The oracle on each test instance (a reference of the score)."""

    def __post_init__(self) -> None:
        for name, kind in (("batch", BatchConfig), ("eval", EvalConfig), ("oracle", OracleConfig)):
            if not isinstance(getattr(self, name), kind):
                raise ValueError(f"{name} must be a {kind.__name__}, got {getattr(self, name)!r}")

    def replace(self, **changes: Any) -> TransferConfig:
        """A copy with ``changes`` applied: ``batch=...``, or dotted leaves at any depth as
        keywords (``{"eval.num_runs": 3, "batch.ddqn.num_episodes": 5}``), validated again; a
        ValueError names an unknown path and the fields there."""
        out = self
        for path, value in changes.items():
            out = _replace_path(out, path.split("."), value, path)
        return out

    def leaf(self, path: str) -> Any:
        """The value at the dotted ``path`` (a ValueError names an unknown one)."""
        obj = self
        for i, part in enumerate(path.split(".")):
            if not dataclasses.is_dataclass(obj) or part not in _field_names(obj):
                raise ValueError(_unknown(path, ".".join(path.split(".")[:i]), obj))
            obj = getattr(obj, part)
        return obj

    def leaf_type(self, path: str) -> Any:
        """The annotated type of the dotted ``path`` (``int``, ``float | None``, ...)."""
        parts = path.split(".")
        owner = self.leaf(".".join(parts[:-1])) if len(parts) > 1 else self
        self.leaf(path)
        return typing.get_type_hints(type(owner))[parts[-1]]

    def for_batch(self, num_train: int, reference: int) -> TransferConfig:
        """These budgets for a batch of ``num_train`` instances, set for ``reference`` of them.

        Past ``reference``, the budgets counted over the whole batch (``bnn_max_transitions``,
        ``policy.num_steps``, ``dagger_steps``) grow by ``num_train / reference``; nothing else
        changes (docs/results.md#scaling-the-batch).
        Design notes: docs/design_notes/transfer.md#transferconfigfor_batch
        """
        check_int("num_train", num_train, 1)
        check_int("reference", reference, 1)
        if num_train <= reference:
            return self
        grow = lambda v: int(round(v * num_train / reference))  # noqa: E731
        b = self.batch
        return self.replace(batch=dataclasses.replace(
            b,
            bnn_max_transitions=grow(b.bnn_max_transitions),
            policy=dataclasses.replace(b.policy, num_steps=grow(b.policy.num_steps)),
            dagger_steps=grow(b.dagger_steps),
        ))

    def quick(self) -> TransferConfig:
        """The ``--quick`` budgets derived from these: every budget capped at its
        :data:`QUICK_CAPS` value, every other setting (learning rates, epsilons, the re-fit
        schedule, the oracle's starts) kept, so a quick run takes every code path of the full
        one in minutes. Its scores mean nothing."""
        cap = QUICK_CAPS
        b, e, o = self.batch, self.eval, self.oracle
        batch = dataclasses.replace(
            b,
            ddqn=_cap_ddqn(b.ddqn, "ddqn"),
            bnn=dataclasses.replace(b.bnn, **{
                f: min(getattr(b.bnn, f), cap[f"bnn.{f}"])
                for f in ("num_samples", "num_alternations", "posterior_steps", "latent_steps")
            }),
            policy=dataclasses.replace(
                b.policy, num_steps=min(b.policy.num_steps, cap["policy.num_steps"])
            ),
            **{f: min(getattr(b, f), cap[f]) for f in (
                "expert_rollout_episodes", "expert_snapshot_episodes", "distill_members",
                "dagger_rounds", "dagger_episodes", "dagger_steps", "bnn_max_transitions",
            )},
        )
        samples = e.infer_num_samples
        test = dataclasses.replace(
            e,
            infer_steps=min(e.infer_steps, cap["infer_steps"]),
            infer_num_samples=None if samples is None else min(samples, cap["infer_num_samples"]),
            hipmdp_ddqn=_cap_ddqn(e.hipmdp_ddqn, "hipmdp_ddqn"),
            hipmdp_model_samples=min(e.hipmdp_model_samples, cap["hipmdp_model_samples"]),
            num_runs=min(e.num_runs, cap["num_runs"]),
        )
        if o.steps or (b.ddqn.num_steps and not o.episodes):  # the oracle counts transitions
            budget = {"steps": min(o.steps or b.ddqn.num_steps, cap["oracle.steps"])}
        else:
            budget = {"episodes": min(o.episodes or b.ddqn.num_episodes, cap["oracle.episodes"])}
        oracle = dataclasses.replace(
            o, **budget,
            snapshot_episodes=min(o.snapshot_episodes, cap["oracle.snapshot_episodes"]),
        )
        return TransferConfig(batch=batch, eval=test, oracle=oracle)
