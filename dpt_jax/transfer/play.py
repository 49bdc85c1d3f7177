"""The one episode player: a policy's episodes, vmapped over instances and keys.

An ``act(policy, key, obs) -> action`` is a value (a frozen dataclass or a module-level
function), so equal acts share one compiled player. The oracle, the diagnostics, the pre-flight
check, the experts' snapshots and the distillation's rollouts all play through :func:`player`;
the test-phase methods wrap :func:`episode`.

Design notes: docs/design_notes/transfer.md#dpt_jaxtransferplaypy
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp

from dpt_jax import compile_cache
from dpt_jax.envs.core import Environment, Trajectory, rollout
from dpt_jax.learn import ddqn, policy

PyTree = Any
Act = Callable[[PyTree, jax.Array, jax.Array], jax.Array]
"""``act(policy, key, obs) -> action``."""


@dataclasses.dataclass(frozen=True)
class Distilled:
    """``act((members, w), key, obs)``: the distilled members' greedy action at latent ``w``,
    ``epsilon``-greedy."""

    epsilon: float
    num_actions: int

    def __call__(self, held: tuple[policy.PolicyState, jax.Array], key, obs) -> jax.Array:
        members, w = held
        greedy = policy.ensemble_act(members, obs, w)
        return ddqn.epsilon_greedy(key, greedy, self.epsilon, self.num_actions)


@dataclasses.dataclass(frozen=True)
class Uniform:
    """``act(_, key, obs)``: a uniformly random action (the policy is ignored)."""

    num_actions: int

    def __call__(self, _: Any, key, obs) -> jax.Array:
        return jax.random.randint(key, (), 0, self.num_actions)


def constant(action: jax.Array, key: jax.Array, obs: jax.Array) -> jax.Array:
    """``act(action, key, obs)``: always ``action`` (which may be traced)."""
    return jnp.asarray(action, jnp.int32)


def episode(env: Environment, act: Act) -> Callable[[PyTree, jax.Array, PyTree], Trajectory]:
    """``(policy, key, params) -> Trajectory``: one episode of ``act`` with ``policy``."""

    def play(pol: PyTree, key: jax.Array, params: PyTree) -> Trajectory:
        return rollout(env, lambda k, obs: act(pol, k, obs), key, params)

    return play


@compile_cache.builder
def player(
    env: Environment, act: Act, grid: bool = False, policy_axes: Any = 0,
    trajectories: bool = False,
) -> Callable:
    """Jitted ``(policies, keys, params)``: ``keys`` (n, E), ``params`` leading axis n (the
    instances), each episode played with its own key.

    ``grid=False``: policy ``i`` on instance ``i`` (``policy_axes``, the policies' ``vmap`` axes
    over the instances; None: one policy on every instance), results (n, E). ``grid=True``: every
    policy on every instance (``policy_axes``: their axes over the m policies), (n, m, E).
    Returns ``(returns, any_fault)``, or with ``trajectories`` the episodes themselves."""
    play = episode(env, act)

    def one(pol, key, params):
        traj = play(pol, key, params)
        return traj if trajectories else (traj.episode_return, traj.any_fault)

    def over_keys(pol, keys, params):  # each episode its own copy of the instance's params
        e = keys.shape[:1]
        copies = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, e + jnp.shape(x)), params)
        return jax.vmap(one, in_axes=(None, 0, 0))(pol, keys, copies)

    if grid:
        def per_instance(pols, keys, params):
            return jax.vmap(over_keys, in_axes=(policy_axes, None, None))(pols, keys, params)

        return jax.jit(jax.vmap(per_instance, in_axes=(None, 0, 0)))
    return jax.jit(jax.vmap(over_keys, in_axes=(policy_axes, 0, 0)))


def episode_keys(keys: jax.Array, episodes: int) -> jax.Array:
    """``(n, episodes)`` keys: each of ``keys`` (n,) split into ``episodes``."""
    return jax.vmap(lambda k: jax.random.split(k, episodes))(keys)
