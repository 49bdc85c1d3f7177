"""A family seen as one environment whose every episode is a random instance (domain randomization).

The environment of the latent-free ``robust`` baseline (:mod:`dpt_jax.transfer.robust`).

Design notes: docs/design_notes/envs.md#dpt_jaxenvsmixturepy
"""

from __future__ import annotations

from typing import Any

import jax
from flax import struct

from dpt_jax.envs.core import Environment, index_tree

PyTree = Any


@struct.dataclass
class MixtureParams:
    """The instances episodes are drawn from."""

    instances: PyTree
    """The wrapped family's parameters, stacked along a leading axis."""


@struct.dataclass
class MixtureState:
    """The wrapped environment's state and the instance of the running episode."""

    inner: PyTree
    params: PyTree
    index: jax.Array
    """() int32, which row of :attr:`MixtureParams.instances` the episode is on."""


class Mixture(Environment):
    """``env`` with each episode's instance drawn uniformly from :class:`MixtureParams`."""

    def __init__(self, env: Environment):
        self.env = env
        self.name = f"mixture of {env.name}"
        self.num_actions = env.num_actions
        self.obs_dim = env.obs_dim
        self.max_steps = env.max_steps

    def __eq__(self, other: object) -> bool:  # one compiled program per wrapped environment
        return isinstance(other, Mixture) and other.env == self.env

    def __hash__(self) -> int:
        return hash(("Mixture", self.env))

    @property
    def spec(self) -> dict[str, Any]:
        return {"name": "mixture", "env": self.env.spec}

    def reset(self, key: jax.Array, params: MixtureParams) -> tuple[jax.Array, MixtureState]:
        pick_key, reset_key = jax.random.split(key)
        n = jax.tree_util.tree_leaves(params.instances)[0].shape[0]
        index = jax.random.randint(pick_key, (), 0, n)
        instance = index_tree(params.instances, index)
        obs, inner = self.env.reset(reset_key, instance)
        return obs, MixtureState(inner=inner, params=instance, index=index)

    def step(self, key: jax.Array, state: MixtureState, action: jax.Array, params: MixtureParams):
        del params  # the episode's instance is in the state
        obs, inner, reward, terminated, truncated, info = self.env.step(
            key, state.inner, action, state.params
        )
        return obs, state.replace(inner=inner), reward, terminated, truncated, info
