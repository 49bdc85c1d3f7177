"""Where a transfer falls short: the latent inference, or the distilled policy itself.

Design notes: docs/design_notes/transfer.md#dpt_jaxtransferdiagnosticspy
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from dpt_jax.learn import bnn, ddqn
from dpt_jax.transfer import methods, play
from dpt_jax.transfer.batch_artifacts import BatchArtifacts
from dpt_jax.transfer.domain import Domain


class TransferGap(NamedTuple):
    """Raw returns and fault flags of the reference policies on each test instance."""

    held_returns: jax.Array
    """(num_test, num_train + 1, runs): pi held at ``w_n`` (index n) or at their mean (last)."""
    held_faults: jax.Array
    """Same shape, True where the episode hit a numerical fault."""
    expert_returns: jax.Array
    """(num_test, num_train, runs): training expert ``n`` acting greedily."""
    expert_faults: jax.Array
    """Same shape, True where the episode hit a numerical fault."""


class DistillFidelity(NamedTuple):
    """Raw returns and fault flags of pi on the training instances themselves."""

    own_returns: jax.Array
    """(num_train, episodes): pi held at the instance's own latent ``w_n``."""
    own_faults: jax.Array
    """Same shape, True where the episode hit a numerical fault."""
    mean_returns: jax.Array
    """(num_train, episodes): pi held at the mean latent."""
    mean_faults: jax.Array
    """Same shape, True where the episode hit a numerical fault."""


def held_latents(art: BatchArtifacts) -> jax.Array:
    """The latents pi is held at: each training ``w_n``, then their mean, shape (n + 1, k)."""
    return methods.held_latents(art.bnn_state)


def transfer_gap(
    domain: Domain, art: BatchArtifacts, epsilon: float, ddqn_cfg: ddqn.DDQNConfig,
    keys: jax.Array,
) -> TransferGap:
    """Both references on every test instance; ``keys`` (num_test, runs), e.g. the test phase's.
    pi acts ``epsilon``-greedily, as the methods act; the experts (``ddqn_cfg``'s networks)
    greedily."""
    keys = _check_keys(keys, domain.num_test, "runs")
    env, params = domain.env, domain.test_params
    held = (art.distill.policy_state, held_latents(art))
    hr, hf = play.player(env, play.Distilled(float(epsilon), env.num_actions), True, (None, 0))(
        held, keys, params
    )
    greedy = ddqn.GreedyAct(ddqn_cfg.hidden, env.num_actions)
    er, ef = play.player(env, greedy, True)(art.experts.q_params, keys, params)
    return TransferGap(held_returns=hr, held_faults=hf, expert_returns=er, expert_faults=ef)


def distillation_fidelity(
    domain: Domain, art: BatchArtifacts, epsilon: float, keys: jax.Array
) -> DistillFidelity:
    """pi at each training instance's own latent, and at the mean latent, acting in that instance
    as DPT acts; ``keys`` (num_train, episodes). Compare with the experts' greedy returns."""
    keys = _check_keys(keys, domain.num_train, "episodes")
    env, members = domain.env, art.distill.policy_state
    act = play.Distilled(float(epsilon), env.num_actions)
    own_r, own_f = play.player(env, act, policy_axes=(None, 0))(
        (members, art.bnn_state.latents), keys, domain.train_params
    )
    mean_r, mean_f = play.player(env, act, policy_axes=None)(
        (members, bnn.latent_mean(art.bnn_state)), keys, domain.train_params
    )
    return DistillFidelity(
        own_returns=own_r, own_faults=own_f, mean_returns=mean_r, mean_faults=mean_f
    )


def _check_keys(keys: jax.Array, rows: int, per: str) -> jax.Array:
    keys = jnp.asarray(keys)
    if keys.ndim != 2 or keys.shape[0] != rows:
        raise ValueError(f"keys must have shape ({rows}, {per}), got {keys.shape}")
    return keys
