"""A functional, fixed-capacity ring-buffer replay memory (a pytree; jit and vmap friendly).

Design notes: docs/design_notes/learn.md#dpt_jaxlearnreplaypy
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from dpt_jax.validation import check_int


@struct.dataclass
class Transition:
    """A batch (or one) of transitions ``(s, a, r, s', terminated)``."""

    obs: jax.Array
    action: jax.Array
    reward: jax.Array
    next_obs: jax.Array
    terminated: jax.Array


@struct.dataclass
class ReplayBuffer:
    """Ring buffer of capacity ``C``: arrays with leading axis ``C`` plus ``size`` and ``pos``."""

    obs: jax.Array  # (C, d) float32
    action: jax.Array  # (C,) int32
    reward: jax.Array  # (C,) float32
    next_obs: jax.Array  # (C, d) float32
    terminated: jax.Array  # (C,) bool
    size: jax.Array  # () int32, number of filled slots (<= C)
    pos: jax.Array  # () int32, slot of the next write

    @property
    def capacity(self) -> int:
        """Number of slots (static)."""
        return self.action.shape[-1]


def replay_init(capacity: int, obs_dim: int) -> ReplayBuffer:
    """An empty buffer with ``capacity`` slots for ``obs_dim``-dimensional observations."""
    check_int("capacity", capacity, low=1)
    check_int("obs_dim", obs_dim, low=1)
    return ReplayBuffer(
        obs=jnp.zeros((capacity, obs_dim), jnp.float32),
        action=jnp.zeros((capacity,), jnp.int32),
        reward=jnp.zeros((capacity,), jnp.float32),
        next_obs=jnp.zeros((capacity, obs_dim), jnp.float32),
        terminated=jnp.zeros((capacity,), jnp.bool_),
        size=jnp.asarray(0, jnp.int32),
        pos=jnp.asarray(0, jnp.int32),
    )


def replay_add(
    buf: ReplayBuffer,
    obs: jax.Array,
    action: jax.Array,
    reward: jax.Array,
    next_obs: jax.Array,
    terminated: jax.Array,
    valid: jax.Array | bool = True,
) -> ReplayBuffer:
    """Write one transition at ``pos``, overwriting the oldest when full; no-op unless ``valid``."""
    valid = jnp.asarray(valid, jnp.bool_)
    i = buf.pos

    def write(arr: jax.Array, value: jax.Array) -> jax.Array:
        value = jnp.asarray(value, arr.dtype)
        return arr.at[i].set(jnp.where(valid, value, arr[i]))

    capacity = buf.capacity
    return ReplayBuffer(
        obs=write(buf.obs, obs),
        action=write(buf.action, action),
        reward=write(buf.reward, reward),
        next_obs=write(buf.next_obs, next_obs),
        terminated=write(buf.terminated, terminated),
        size=jnp.where(valid, jnp.minimum(buf.size + 1, capacity), buf.size).astype(jnp.int32),
        pos=jnp.where(valid, (buf.pos + 1) % capacity, buf.pos).astype(jnp.int32),
    )


def replay_sample(buf: ReplayBuffer, key: jax.Array, batch_size: int) -> Transition:
    """``batch_size`` transitions drawn uniformly with replacement from the filled slots.

    An empty buffer yields slot 0 (zeros); callers mask updates until the buffer holds data.
    """
    idx = jax.random.randint(key, (batch_size,), 0, jnp.maximum(buf.size, 1))
    return Transition(
        obs=buf.obs[idx],
        action=buf.action[idx],
        reward=buf.reward[idx],
        next_obs=buf.next_obs[idx],
        terminated=buf.terminated[idx],
    )
