"""Per-instance reward standardization: a uniformly random policy's per-step reward statistics.

Design notes: docs/design_notes/learn.md#dpt_jaxlearnreward_statspy
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp

from dpt_jax.envs.core import Environment, rollout
from dpt_jax.validation import check_int

PyTree = Any


def random_policy_reward_stats(
    env: Environment, key: jax.Array, params: PyTree, num_episodes: int = 20
) -> jax.Array:
    """``(mean, std)`` (shape ``(2,)``) of the raw per-step reward of a uniform random policy.

    Pools the valid steps of ``num_episodes`` (static) full episodes on one instance ``params``;
    jittable, and vmappable over ``key`` and ``params``. Non-finite rewards are not filtered: a
    fault shows up as NaN statistics rather than being hidden.
    """
    check_int("num_episodes", num_episodes, low=1)
    num_actions = int(env.num_actions)

    def policy(k: jax.Array, obs: jax.Array) -> jax.Array:
        return jax.random.randint(k, (), 0, num_actions)

    keys = jax.random.split(key, num_episodes)
    traj = jax.vmap(lambda k: rollout(env, policy, k, params))(keys)
    w = traj.valid.astype(jnp.float32)
    n = jnp.maximum(jnp.sum(w), 1.0)
    r = jnp.where(traj.valid, traj.reward, 0.0).astype(jnp.float32)
    mean = jnp.sum(r) / n
    var = jnp.sum(w * (r - mean) ** 2) / n
    return jnp.stack([mean, jnp.sqrt(var)])
