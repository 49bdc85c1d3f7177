"""The environment protocol shared by the HiP-MDP families, and scanned, vmapped rollouts.

Design notes: docs/design_notes/envs.md#dpt_jaxenvscorepy
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

PyTree = Any
Policy = Callable[[jax.Array, jax.Array], jax.Array]
"""A policy maps ``(key, obs)`` to an integer action."""


class Environment:
    """Base class of the HiP-MDP families. Subclasses implement the pure methods below."""

    name: str = "environment"
    num_actions: int
    obs_dim: int
    max_steps: int

    def __eq__(self, other: object) -> bool:
        """Equal when of one type with equal :attr:`spec`: an environment is stateless, so two
        equal ones simulate the same family and share every compiled function and stage."""
        return type(other) is type(self) and _frozen(other.spec) == _frozen(self.spec)

    def __hash__(self) -> int:
        return hash((type(self), _frozen(self.spec)))

    @property
    def spec(self) -> dict[str, Any]:
        """What identifies the dynamics besides ``params`` (name, numerical scheme): the one
        identity of the family, for compiling and for cache keys."""
        return {"name": self.name}

    def cache_identity(self) -> dict[str, Any]:
        """What a stage's key hashes of the family (:func:`dpt_jax.artifacts.config_key`)."""
        return self.spec

    @property
    def default_params(self) -> PyTree:
        """The nominal instance (no perturbation)."""
        raise NotImplementedError

    def presets(self) -> PyTree:
        """The reference instances, stacked along a leading axis."""
        raise NotImplementedError

    def sample_params(self, key: jax.Array, n: int) -> PyTree:
        """``n`` instances drawn from the family's prior (leading axis ``n``)."""
        raise NotImplementedError

    def reset(self, key: jax.Array, params: PyTree) -> tuple[jax.Array, PyTree]:
        """Start an episode: ``(obs, state)``."""
        raise NotImplementedError

    def step(
        self, key: jax.Array, state: PyTree, action: jax.Array, params: PyTree
    ) -> tuple[jax.Array, PyTree, jax.Array, jax.Array, jax.Array, dict[str, jax.Array]]:
        """One decision: ``(obs, state, reward, terminated, truncated, info)``."""
        raise NotImplementedError

    @property
    def num_presets(self) -> int:
        """Number of reference instances."""
        return int(jax.tree_util.tree_leaves(self.presets())[0].shape[0])

    def preset(self, index: int) -> PyTree:
        """The reference instance ``index`` (no leading axis)."""
        n = self.num_presets
        if not 0 <= index < n:
            raise ValueError(f"instance must be in [0, {n - 1}], got {index}")
        return index_tree(self.presets(), index)


def _frozen(value: Any) -> Any:
    """A hashable value standing for ``value`` (a spec: containers, numbers, strings, arrays)."""
    if isinstance(value, dict):
        return tuple(sorted((str(k), _frozen(v)) for k, v in value.items()))
    if isinstance(value, (list, tuple)):
        return (type(value).__name__, *(_frozen(v) for v in value))
    if isinstance(value, (np.ndarray, jax.Array)):
        x = np.asarray(value)
        return ("array", x.shape, str(x.dtype), x.tobytes())
    hash(value)  # a TypeError names what a spec may not hold
    return value


def index_tree(tree: PyTree, index: int | jax.Array) -> PyTree:
    """Select entry ``index`` of the leading axis of every leaf."""
    return jax.tree_util.tree_map(lambda x: x[index], tree)


def stack_trees(trees: list[PyTree]) -> PyTree:
    """Stack a list of pytrees with equal structure along a new leading axis."""
    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *trees)


@struct.dataclass
class Trajectory:
    """A fixed-length, time-major rollout. Steps after the episode ended have ``valid=False``."""

    obs: jax.Array
    action: jax.Array
    reward: jax.Array
    next_obs: jax.Array
    terminated: jax.Array
    truncated: jax.Array
    valid: jax.Array
    fault: jax.Array

    @property
    def episode_return(self) -> jax.Array:
        """Sum of rewards over valid steps (the time axis is the last axis of ``reward``)."""
        return jnp.sum(jnp.where(self.valid, self.reward, 0.0), axis=-1)

    @property
    def any_fault(self) -> jax.Array:
        """True if any valid step produced a fault."""
        return jnp.any(self.fault & self.valid, axis=-1)



def step_unless_done(
    env: Environment,
    key: jax.Array,
    obs: jax.Array,
    state: PyTree,
    done: jax.Array,
    action: jax.Array,
    params: PyTree,
) -> tuple[jax.Array, PyTree, jax.Array, Trajectory]:
    """``env.step``, with ``(obs, state)`` kept as they were once the episode is ``done``: the one
    done-mask of every fixed-length episode. Returns the next ``(obs, state, done)`` and the
    step's :class:`Trajectory` row (``valid = ~done``; ``fault`` as the env reported it)."""
    next_obs, next_state, reward, terminated, truncated, info = env.step(key, state, action, params)
    keep = lambda new, old: jnp.where(done, old, new)  # noqa: E731
    row = Trajectory(
        obs=obs,
        action=action,
        reward=reward,
        next_obs=next_obs,
        terminated=terminated,
        truncated=truncated,
        valid=~done,
        fault=info["fault"],
    )
    next_state = jax.tree_util.tree_map(keep, next_state, state)
    return keep(next_obs, obs), next_state, done | terminated | truncated, row


def rollout(
    env: Environment,
    policy: Policy,
    key: jax.Array,
    params: PyTree,
    num_steps: int | None = None,
) -> Trajectory:
    """Run one episode of ``policy`` for ``num_steps`` (default ``env.max_steps``) in a scan.

    Once the episode ends (terminated or truncated) the state is frozen and later steps are marked
    invalid, so the output has a fixed shape. Jit- and vmap-friendly: vmap over ``key`` and/or
    ``params`` with :func:`batch_rollout`.
    """
    steps = env.max_steps if num_steps is None else num_steps
    reset_key, scan_key = jax.random.split(key)
    obs0, state0 = env.reset(reset_key, params)

    def body(carry, step_key):
        obs, state, done = carry
        policy_key, env_key = jax.random.split(step_key)
        action = policy(policy_key, obs)
        obs, state, done, out = step_unless_done(env, env_key, obs, state, done, action, params)
        return (obs, state, done), out

    _, traj = jax.lax.scan(
        body, (obs0, state0, jnp.asarray(False)), jax.random.split(scan_key, steps)
    )
    return traj


def batch_rollout(
    env: Environment,
    policy: Policy,
    keys: jax.Array,
    params: PyTree,
    num_steps: int | None = None,
) -> Trajectory:
    """:func:`rollout` vmapped over a leading axis shared by ``keys`` and ``params``.

    Leaves of the result have shape ``(n, num_steps, ...)``.
    """
    return jax.vmap(lambda k, p: rollout(env, policy, k, p, num_steps))(keys, params)
