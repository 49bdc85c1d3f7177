"""Where a transfer falls short: the latent inference, or the distilled policy itself.

DPT's test episode acts with ``pi(s, w_b)`` at an inferred ``w_b``. :func:`transfer_gap` measures
two references on each test instance, with the test phase's own keys:

- ``pi(s, w)`` held for the whole episode at each training latent ``w_n`` and at their mean (where
  ``w_b`` starts), acting as DPT acts (``test_epsilon``-greedy). If pi does well at some ``w_n``
  but DPT does not, the inference picked the wrong region; if pi does badly at every ``w_n``, the
  behaviour the instance needs is not in ``pi(s, w)`` at any training latent.
- Each training expert acting greedily in the test instance (as the oracle acts): whether any
  training instance's behaviour works there at all.

Returns and fault flags only; one compiled call covers every (instance, reference, run).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from dpt_jax.envs.core import rollout
from dpt_jax.learn import bnn
from dpt_jax.transfer.config import TransferConfig
from dpt_jax.transfer.domain import Domain
from dpt_jax.transfer.methods import distilled_act, make_greedy
from dpt_jax.transfer.training import BatchArtifacts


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


def held_latents(art: BatchArtifacts) -> jax.Array:
    """The latents pi is held at: each training ``w_n``, then their mean, shape (n + 1, k)."""
    latents = art.bnn_state.latents
    return jnp.concatenate([latents, bnn.latent_mean(art.bnn_state)[None]], axis=0)


def transfer_gap(
    domain: Domain, art: BatchArtifacts, cfg: TransferConfig, keys: jax.Array
) -> TransferGap:
    """Both references on every test instance; ``keys`` (num_test, runs), e.g. the test phase's."""
    keys = jnp.asarray(keys)
    if keys.ndim != 2 or keys.shape[0] != domain.num_test:
        raise ValueError(f"keys must have shape ({domain.num_test}, runs), got {keys.shape}")
    env = domain.env
    act = distilled_act(env, cfg, art.distill.policy_state)

    def held(key, params, w):
        traj = rollout(env, lambda k, obs: act(w, k, obs), key, params)
        return traj.episode_return, traj.any_fault

    def expert(key, params, q_params):  # acting as the oracle acts
        res = make_greedy(env, cfg.ddqn, q_params)(key, params)
        return res.episode_return, jnp.any(res.fault)

    def per_instance(run_keys, params, ws, q_params):
        over_runs = lambda f, x: jax.vmap(lambda k: f(k, params, x))(run_keys)  # noqa: E731
        h = jax.vmap(lambda w: over_runs(held, w))(ws)
        e = jax.vmap(lambda qp: over_runs(expert, qp))(q_params)
        return h, e

    (hr, hf), (er, ef) = jax.jit(jax.vmap(per_instance, in_axes=(0, 0, None, None)))(
        keys, domain.test_params, held_latents(art), art.experts.q_params
    )
    return TransferGap(held_returns=hr, held_faults=hf, expert_returns=er, expert_faults=ef)
