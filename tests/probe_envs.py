"""Probe environments (bsuite / rejax style) with Q-values known in closed form.

One tabular environment, :class:`TabularProbe`, implements the
:class:`dpt_jax.envs.core.Environment` protocol; each probe is an *instance* (a params pytree), so
all probes train side by side in one ``vmap`` with a single compilation. States are one-hot
observations, the episode starts in state 0, and ``params`` hold per ``(state, action)`` tables
of reward, next state, termination, truncation and fault.

Probes (``γ`` the learner's discount):

1. ``one_step_constant(r)``: one terminal step with reward ``r`` -> ``Q(0, a) = r``.
2. ``one_step_action_reward(rs)``: reward ``rs[a]``, terminal -> ``Q(0, a) = rs[a]``.
3. ``two_step_chain(r)``: 0 -> 1 (reward 0) -> terminal (reward ``r``) -> ``Q(0) = γ·r, Q(1) = r``.
4. ``terminal_loop(r)``: terminal step back into state 0 -> ``Q(0) = r`` (not ``r/(1-γ)``).
5. ``truncated_loop(r)``: truncated (not terminated) step back into 0 -> ``Q(0) = r/(1-γ)``.
6. ``action_chain()``: two steps, rewards depend on the action at both (no ties between actions).
7. ``faulty()``: the first transition faults (NaN observation), then one terminal step.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from dpt_jax.envs.core import Environment, stack_trees

NUM_STATES = 3
NUM_ACTIONS = 3


@struct.dataclass
class ProbeParams:
    """Per ``(state, action)`` tables, each of shape ``(NUM_STATES, NUM_ACTIONS)``."""

    reward: jax.Array
    next_state: jax.Array
    terminated: jax.Array
    truncated: jax.Array
    fault: jax.Array


@struct.dataclass
class ProbeState:
    """Current tabular state."""

    s: jax.Array


class TabularProbe(Environment):
    """A 3-state, 3-action tabular MDP given by its params; episodes of at most 3 steps."""

    name = "tabular_probe"
    num_actions = NUM_ACTIONS
    obs_dim = NUM_STATES
    max_steps = 3

    @property
    def default_params(self) -> ProbeParams:
        return one_step_constant(1.0)

    def presets(self) -> ProbeParams:
        return stack_trees([one_step_constant(1.0), two_step_chain(1.0)])

    def sample_params(self, key: jax.Array, n: int) -> ProbeParams:
        return stack_trees([one_step_constant(float(r)) for r in jax.random.normal(key, (n,))])

    def reset(self, key, params):
        s = jnp.asarray(0, jnp.int32)
        return jax.nn.one_hot(s, NUM_STATES), ProbeState(s=s)

    def step(self, key, state, action, params):
        s, a = state.s, action
        nxt = params.next_state[s, a]
        fault = params.fault[s, a]
        obs = jax.nn.one_hot(nxt, NUM_STATES) + jnp.where(fault, jnp.nan, 0.0)
        return (
            obs,
            ProbeState(s=nxt),
            params.reward[s, a],
            params.terminated[s, a],
            params.truncated[s, a],
            {"fault": fault},
        )


def _tables(edges: dict[tuple[int, int], tuple[float, int, bool, bool, bool]]) -> ProbeParams:
    """Build tables from ``{(s, a): (reward, next, terminated, truncated, fault)}``; all other
    pairs terminate with reward 0 into state 2."""
    shape = (NUM_STATES, NUM_ACTIONS)
    reward = np.zeros(shape, np.float32)
    nxt = np.full(shape, 2, np.int32)
    term = np.ones(shape, bool)
    trunc = np.zeros(shape, bool)
    fault = np.zeros(shape, bool)
    for (s, a), (r, n, te, tr, f) in edges.items():
        reward[s, a], nxt[s, a], term[s, a], trunc[s, a], fault[s, a] = r, n, te, tr, f
    return ProbeParams(*(jnp.asarray(x) for x in (reward, nxt, term, trunc, fault)))


def _all_actions(s: int, edge: tuple) -> dict:
    return {(s, a): edge for a in range(NUM_ACTIONS)}


def one_step_constant(r: float) -> ProbeParams:
    return _tables(_all_actions(0, (r, 2, True, False, False)))


def one_step_action_reward(rs: tuple[float, float, float]) -> ProbeParams:
    return _tables({(0, a): (rs[a], 2, True, False, False) for a in range(NUM_ACTIONS)})


def two_step_chain(r: float) -> ProbeParams:
    return _tables(
        _all_actions(0, (0.0, 1, False, False, False)) | _all_actions(1, (r, 2, True, False, False))
    )


def action_chain() -> ProbeParams:
    """Two steps with action-dependent rewards (no ties): Q(1) = (1, -1, 0), Q(0) = r0 + γ."""
    first = {(0, a): (0.25 * a, 1, False, False, False) for a in range(NUM_ACTIONS)}
    second = {(1, a): (r, 2, True, False, False) for a, r in enumerate((1.0, -1.0, 0.0))}
    return _tables(first | second)


def terminal_loop(r: float) -> ProbeParams:
    return _tables(_all_actions(0, (r, 0, True, False, False)))


def truncated_loop(r: float) -> ProbeParams:
    return _tables(_all_actions(0, (r, 0, False, True, False)))


def faulty() -> ProbeParams:
    return _tables(
        _all_actions(0, (1.0, 1, False, False, True))
        | _all_actions(1, (1.0, 2, True, False, False))
    )


def exact_q(params: ProbeParams, gamma: float, iters: int = 200) -> np.ndarray:
    """Q* of an instance by value iteration in float64 (truncation bootstraps, termination not)."""
    r = np.asarray(params.reward, np.float64)
    nxt = np.asarray(params.next_state)
    cont = 1.0 - np.asarray(params.terminated, np.float64)
    q = np.zeros_like(r)
    for _ in range(iters):
        q = r + gamma * cont * q.max(axis=1)[nxt]
    return q


@struct.dataclass
class NoiseParams:
    """The reward noise's standard deviation of one instance."""

    scale: jax.Array


@struct.dataclass
class NoiseState:
    t: jax.Array


class NoiseProbe(Environment):
    """No policy can do better than another: each of 10 steps pays N(0, scale^2) whatever the
    action, and the observation is fresh N(0, 1) noise (a network's greedy action varies). Any
    policy beating random here beats it by chance."""

    name = "noise_probe"
    num_actions = NUM_ACTIONS
    obs_dim = 2
    max_steps = 10

    @property
    def default_params(self) -> NoiseParams:
        return NoiseParams(scale=jnp.asarray(1.0))

    def presets(self) -> NoiseParams:
        return NoiseParams(scale=jnp.asarray([1.0, 2.0]))

    def sample_params(self, key: jax.Array, n: int) -> NoiseParams:
        return NoiseParams(scale=jnp.exp(0.3 * jax.random.normal(key, (n,))))

    def reset(self, key, params):
        return jax.random.normal(key, (2,)), NoiseState(t=jnp.asarray(0, jnp.int32))

    def step(self, key, state, action, params):
        k_obs, k_rew = jax.random.split(key)
        t = state.t + 1
        reward = params.scale * jax.random.normal(k_rew, ())
        return (jax.random.normal(k_obs, (2,)), NoiseState(t=t), reward, jnp.asarray(False),
                t >= self.max_steps, {"fault": jnp.asarray(False)})  # fmt: skip
