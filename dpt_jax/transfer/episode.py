"""One first episode on a new instance, with periodic adaptation, as a single scanned function.

Design notes: docs/design_notes/transfer.md#dpt_jaxtransferepisodepy
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from dpt_jax.envs.core import Environment, Trajectory, step_unless_done
from dpt_jax.learn import bnn, bnn_inference
from dpt_jax.transfer.config import EvalConfig

PyTree = Any
ActFn = Callable[[PyTree, jax.Array, jax.Array], jax.Array]
"""``(adapt_state, key, obs) -> action``."""
AdaptFn = Callable[[PyTree, jax.Array, "SeenTransitions"], PyTree]
"""``(adapt_state, key, seen) -> adapt_state``."""


@struct.dataclass
class SeenTransitions:
    """The transitions of the current episode so far, padded to a fixed number of rows."""

    obs: jax.Array
    action: jax.Array
    next_obs: jax.Array
    valid: jax.Array

    @classmethod
    def empty(cls, capacity: int, obs_dim: int) -> SeenTransitions:
        """No transitions yet, room for ``capacity``."""
        return cls(
            obs=jnp.zeros((capacity, obs_dim), jnp.float32),
            action=jnp.zeros((capacity,), jnp.int32),
            next_obs=jnp.zeros((capacity, obs_dim), jnp.float32),
            valid=jnp.zeros((capacity,), bool),
        )


def schedule_blocks(max_steps: int, update_every: int, max_updates: int) -> tuple[int, int]:
    """``(adaptive_blocks, remaining_steps)`` for an episode of ``max_steps`` steps."""
    blocks = min(max_updates, max_steps // update_every)
    return blocks, max_steps - blocks * update_every


def seen_capacity(blocks: int, update_every: int) -> int:
    """Rows of the seen-transitions buffer: all that ``blocks`` adaptive blocks can fill (>= 1)."""
    return max(1, blocks * update_every)


def adaptive_episode(
    env: Environment,
    key: jax.Array,
    params: PyTree,
    adapt_state: PyTree,
    act: ActFn,
    adapt: AdaptFn,
    update_every: int,
    max_updates: int,
) -> tuple[Trajectory, PyTree]:
    """Run the first episode on instance ``params``; return its trajectory (faults only on valid
    steps) and the final adapt state."""
    T = env.max_steps
    blocks, remaining = schedule_blocks(T, update_every, max_updates)
    capacity = seen_capacity(blocks, update_every)
    reset_key, block_key, tail_key = jax.random.split(key, 3)
    obs0, env_state0 = env.reset(reset_key, params)

    def step(carry, step_key, record: bool):
        obs, env_state, done, t, seen, astate = carry
        act_key, env_key = jax.random.split(step_key)
        action = act(astate, act_key, obs)
        next_obs, next_env_state, next_done, row = step_unless_done(
            env, env_key, obs, env_state, done, action, params
        )
        valid = row.valid
        if record:
            seen = SeenTransitions(
                obs=seen.obs.at[t].set(jnp.where(valid, obs, seen.obs[t])),
                action=seen.action.at[t].set(jnp.where(valid, action, seen.action[t])),
                next_obs=seen.next_obs.at[t].set(
                    jnp.where(valid, row.next_obs, seen.next_obs[t])
                ),
                valid=seen.valid.at[t].set(valid & ~row.fault),
            )
        new_carry = (next_obs, next_env_state, next_done, t + 1, seen, astate)
        return new_carry, row.replace(fault=row.fault & valid)

    def record_step(carry, step_key):
        return step(carry, step_key, record=True)

    def tail_step(carry, step_key):
        return step(carry, step_key, record=False)

    def block(carry, bkey):
        steps_key, adapt_key = jax.random.split(bkey)
        carry, records = jax.lax.scan(record_step, carry, jax.random.split(steps_key, update_every))
        obs, env_state, done, t, seen, astate = carry
        astate = adapt(astate, adapt_key, seen)
        return (obs, env_state, done, t, seen, astate), records

    carry = (
        obs0,
        env_state0,
        jnp.asarray(False),
        jnp.asarray(0, jnp.int32),
        SeenTransitions.empty(capacity, env.obs_dim),
        adapt_state,
    )
    records = []
    if blocks > 0:
        carry, block_records = jax.lax.scan(block, carry, jax.random.split(block_key, blocks))
        records.append(
            jax.tree_util.tree_map(lambda x: x.reshape((-1,) + x.shape[2:]), block_records)
        )
    if remaining > 0:
        carry, tail_records = jax.lax.scan(tail_step, carry, jax.random.split(tail_key, remaining))
        records.append(tail_records)
    result = jax.tree_util.tree_map(lambda *xs: jnp.concatenate(xs, axis=0), *records)
    return result, carry[-1]


def refit_latent(
    key: jax.Array, cfg: EvalConfig, bnn_cfg: bnn.BNNConfig, bnn_state: bnn.BNNState, seen, w
) -> jax.Array:
    """One test-phase w_b re-fit on the transitions seen so far (posterior fixed), warm-started at
    ``w`` (or, with ``cfg.infer_multistart``, from the best of it and the training latents)."""
    return bnn_inference.infer_latent(
        key, bnn_cfg, bnn_state, seen.obs, seen.action, seen.next_obs, seen.valid, w,
        cfg.infer_steps, num_samples=cfg.infer_num_samples,
        candidates=bnn_state.latents if cfg.infer_multistart else None,
        learning_rate=cfg.infer_learning_rate,
    )
