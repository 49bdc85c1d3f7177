"""The latent-free ``robust`` baseline: one Double DQN trained on the whole batch at once.

Design notes: docs/design_notes/transfer.md#dpt_jaxtransferrobustpy
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
from flax import struct

from dpt_jax.envs.mixture import Mixture, MixtureParams
from dpt_jax.learn import ddqn
from dpt_jax.transfer.config import BatchConfig
from dpt_jax.transfer.domain import Domain
from dpt_jax.transfer.experts import train_dqns
from dpt_jax.transfer.keys import expert_keys
from dpt_jax.transfer.progress import Progress, null_progress

PyTree = Any


@struct.dataclass
class RobustStage:
    """The robust DDQN's greedy network and how its training went."""

    q_params: PyTree
    """Its Q-network (no instance axis)."""
    episode_returns: Any
    """(units,) training returns (episodes, or segments of a budget in transitions)."""
    reward_norm: Any
    """(2,) the (mu, sigma) it standardized rewards with: the random policy's over the batch."""
    train_seconds: Any


def robust_ddqn(expert: ddqn.DDQNConfig, num_train: int) -> ddqn.DDQNConfig:
    """The experts' DDQN with the batch's whole budget, ``num_train`` times one expert's: as many
    transitions (or episodes), a buffer as large as all the experts' together, and the same
    exploration curve over the budget (an ε decay per episode of ``eps_decay ** (1/n)``; a
    linear anneal over ``n`` times the steps)."""
    n = int(num_train)
    if expert.num_steps:
        return dataclasses.replace(
            expert, num_steps=expert.num_steps * n, eps_anneal_steps=expert.anneal_steps * n,
            buffer_capacity=expert.buffer_capacity * n,
        )
    return dataclasses.replace(
        expert, num_episodes=expert.num_episodes * n, eps_decay=expert.eps_decay ** (1.0 / n),
        buffer_capacity=expert.buffer_capacity * n,
    )


def mixture_domain(domain: Domain) -> tuple[Domain, MixtureParams]:
    """``domain`` with its environment wrapped in a :class:`Mixture` of its training batch, and
    the mixture's parameters with a leading axis of one (one learner)."""
    params = MixtureParams(instances=domain.train_params)
    stacked = jax.tree_util.tree_map(lambda x: x[None], params)
    mixed = dataclasses.replace(
        domain, env=Mixture(domain.env), train_params=stacked, train_names=("batch",),
        test_params=stacked, test_names=("batch",),
    )
    return mixed, stacked


def train_robust(
    domain: Domain, key: jax.Array, config: BatchConfig, progress: Progress = null_progress
) -> RobustStage:
    """Train the robust DDQN on ``domain``'s training batch (:func:`robust_ddqn`); the best
    chunk's network is kept as the experts' are (``expert_snapshot_episodes``, each episode
    on a random training instance)."""
    mixed, params = mixture_domain(domain)
    result = train_dqns(
        mixed, expert_keys(key), params, robust_ddqn(config.ddqn, domain.num_train), progress,
        desc="robust (one DDQN on the whole batch)",
        snapshot_episodes=config.expert_snapshot_episodes,
    )
    first = lambda tree: jax.tree_util.tree_map(lambda x: x[0], tree)  # noqa: E731
    return RobustStage(
        q_params=first(result.q_params),
        episode_returns=result.episode_returns[0],
        reward_norm=result.reward_norm[0],
        train_seconds=result.train_seconds,
    )
