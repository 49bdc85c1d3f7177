"""Where a transfer falls short: the latent inference, or the distilled policy itself.

Design notes: docs/design_notes/transfer.md#dpt_jaxtransferdiagnosticspy
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from dpt_jax import compile_cache
from dpt_jax.envs.core import Environment, rollout
from dpt_jax.learn import bnn, ddqn, policy
from dpt_jax.transfer import methods
from dpt_jax.transfer.batch_artifacts import BatchArtifacts
from dpt_jax.transfer.domain import Domain
from dpt_jax.transfer.methods import distilled_act, greedy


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
    pi acts ``epsilon``-greedily, as the methods act; the experts (``ddqn_cfg``) greedily."""
    keys = _check_keys(keys, domain.num_test, "runs")
    (hr, hf), (er, ef) = _gap_fn(domain.env, epsilon, ddqn_cfg)(
        art.distill.policy_state, held_latents(art), art.experts.q_params, keys,
        domain.test_params,
    )
    return TransferGap(held_returns=hr, held_faults=hf, expert_returns=er, expert_faults=ef)


@compile_cache.builder
def _gap_fn(env: Environment, epsilon: float, ddqn_cfg: ddqn.DDQNConfig):
    held = _held_episode(env, epsilon)
    expert_episode = greedy(env, ddqn_cfg)

    def expert(key, params, q_params):  # acting as the oracle acts
        res = expert_episode(q_params, key, params)
        return res.episode_return, jnp.any(res.fault)

    def per_instance(members, ws, q_params, run_keys, params):
        over_runs = lambda f, x: jax.vmap(lambda k: f(k, params, x))(run_keys)  # noqa: E731
        h = jax.vmap(lambda w: over_runs(lambda k, p, x: held(members, k, p, x), w))(ws)
        e = jax.vmap(lambda qp: over_runs(expert, qp))(q_params)
        return h, e

    return jax.jit(jax.vmap(per_instance, in_axes=(None, None, None, 0, 0)))


def distillation_fidelity(
    domain: Domain, art: BatchArtifacts, epsilon: float, keys: jax.Array
) -> DistillFidelity:
    """pi at each training instance's own latent, and at the mean latent, acting in that instance
    as DPT acts; ``keys`` (num_train, episodes). Compare with the experts' greedy returns."""
    keys = _check_keys(keys, domain.num_train, "episodes")
    (own_r, own_f), (mean_r, mean_f) = _fidelity_fn(domain.env, epsilon)(
        art.distill.policy_state, bnn.latent_mean(art.bnn_state), keys, domain.train_params,
        art.bnn_state.latents,
    )
    return DistillFidelity(
        own_returns=own_r, own_faults=own_f, mean_returns=mean_r, mean_faults=mean_f
    )


@compile_cache.builder
def _fidelity_fn(env: Environment, epsilon: float):
    held = _held_episode(env, epsilon)

    def per_instance(members, w_mean, episode_keys, params, w_own):
        over = lambda w: jax.vmap(lambda k: held(members, k, params, w))(episode_keys)  # noqa: E731
        return over(w_own), over(w_mean)

    return jax.jit(jax.vmap(per_instance, in_axes=(None, None, 0, 0, 0)))


def _held_episode(env: Environment, epsilon: float):
    """``(members, key, params, w) -> (return, any_fault)``: pi held at latent ``w``."""

    def held(members: policy.PolicyState, key, params, w):
        act = distilled_act(env, epsilon, members)
        traj = rollout(env, lambda k, obs: act(w, k, obs), key, params)
        return traj.episode_return, traj.any_fault

    return held


def _check_keys(keys: jax.Array, rows: int, per: str) -> jax.Array:
    keys = jnp.asarray(keys)
    if keys.ndim != 2 or keys.shape[0] != rows:
        raise ValueError(f"keys must have shape ({rows}, {per}), got {keys.shape}")
    return keys
