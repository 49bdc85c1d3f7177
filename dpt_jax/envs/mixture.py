"""A family seen as one environment whose every episode is a random instance (domain randomization).

The environment of the latent-free ``robust`` baseline (:mod:`dpt_jax.transfer.robust`).

Design notes: docs/design_notes/envs.md#dpt_jaxenvsmixturepy
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from dpt_jax.envs.core import Environment, index_tree

PyTree = Any


@struct.dataclass
class MixtureParams:
    """The instances episodes are drawn from."""

    instances: PyTree
    """The wrapped family's parameters, stacked along a leading axis n."""
    context: jax.Array | None = None
    """(n, k) rows, the episode's appended to each observation (``Mixture(env, context_dim=k)``)."""
    reward_norm: jax.Array | None = None
    """(n, 2) ``(mu, sigma)`` rows: rewards standardized by the episode's instance's; None: raw."""


@struct.dataclass
class MixtureState:
    """The wrapped environment's state and the instance of the running episode."""

    inner: PyTree
    params: PyTree
    index: jax.Array
    """() int32, which row of :attr:`MixtureParams.instances` the episode is on."""


class Mixture(Environment):
    """``env`` with each episode's instance drawn uniformly from :class:`MixtureParams`; with
    ``context_dim`` k > 0 its observation gains the instance's ``context`` row (k columns)."""

    def __init__(self, env: Environment, context_dim: int = 0):
        self.env = env
        self.context_dim = int(context_dim)
        self.name = f"mixture of {env.name}"
        self.num_actions = env.num_actions
        self.obs_dim = env.obs_dim + self.context_dim
        self.max_steps = env.max_steps

    @property
    def spec(self) -> dict[str, Any]:
        extra = {"context_dim": self.context_dim} if self.context_dim else {}
        return {"name": "mixture", "env": self.env.spec, **extra}

    def _observe(self, obs: jax.Array, params: MixtureParams, index: jax.Array) -> jax.Array:
        if (params.context is None) != (self.context_dim == 0) or (
            params.context is not None and params.context.shape[-1] != self.context_dim
        ):
            raise ValueError(f"MixtureParams.context must have {self.context_dim} columns")
        if params.context is None:
            return obs
        return jnp.concatenate([obs, jnp.asarray(params.context, obs.dtype)[index]], axis=-1)

    def reset(self, key: jax.Array, params: MixtureParams) -> tuple[jax.Array, MixtureState]:
        pick_key, reset_key = jax.random.split(key)
        n = jax.tree_util.tree_leaves(params.instances)[0].shape[0]
        index = jax.random.randint(pick_key, (), 0, n)
        instance = index_tree(params.instances, index)
        obs, inner = self.env.reset(reset_key, instance)
        return self._observe(obs, params, index), MixtureState(inner, instance, index)

    def step(self, key: jax.Array, state: MixtureState, action: jax.Array, params: MixtureParams):
        obs, inner, reward, terminated, truncated, info = self.env.step(
            key, state.inner, action, state.params  # the episode's instance is in the state
        )
        if params.reward_norm is not None:
            mu, sigma = jnp.asarray(params.reward_norm, jnp.float32)[state.index]
            reward = (reward - mu) / sigma
        obs = self._observe(obs, params, state.index)
        return obs, state.replace(inner=inner), reward, terminated, truncated, info
