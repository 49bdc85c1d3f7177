"""DPT-sim (an option): DPT whose action comes from the batch's candidate policy with the highest
return simulated on the BNN at the fitted ``w_b``, from the current state to the episode's end.

Design notes: docs/design_notes/transfer.md#dpt_jaxtransfersim_choicepy
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp

from dpt_jax.learn import bnn, bnn_inference

ActAll = Callable[[jax.Array], jax.Array]
"""``obs (C, d) -> actions (C,)``: candidate ``c``'s greedy action at row ``c``."""


def simulated_returns(
    key: jax.Array,
    bnn_cfg: bnn.BNNConfig,
    bnn_state: bnn.BNNState,
    w: jax.Array,
    obs: jax.Array,
    steps_left: jax.Array,
    horizon: int,
    act_all: ActAll,
    num_candidates: int,
    model_reward: Callable,
    num_samples: int,
) -> jax.Array:
    """``(C,)`` undiscounted returns of the ``C = num_candidates`` candidates over ``steps_left``
    (at most ``horizon``) steps from ``obs`` on the BNN at ``w``; each step's sampled networks are
    shared by all candidates (common random numbers). ``-inf`` where a simulation went
    non-finite."""
    num = num_candidates
    start = jnp.broadcast_to(obs, (num,) + obs.shape)

    def step(carry, inputs):
        cur, total, alive, finite = carry
        k, h = inputs
        action = act_all(cur)
        nxt = bnn_inference.predict(k, bnn_cfg, bnn_state, cur, action, w, num_samples)
        reward, terminated = jax.vmap(model_reward)(cur, action, nxt)
        live = alive & (h < steps_left)
        ok = jnp.all(jnp.isfinite(nxt), axis=-1) & jnp.isfinite(reward)
        total = total + jnp.where(live & ok, reward, 0.0)
        finite = finite & (ok | ~live)
        alive = live & ~terminated
        nxt = jnp.where(ok[:, None], nxt, cur)
        return (nxt, total, alive, finite), None

    carry = (start, jnp.zeros((num,), jnp.float32), jnp.ones((num,), bool), jnp.ones((num,), bool))
    steps = (jax.random.split(key, horizon), jnp.arange(horizon))
    (_, total, _, finite), _ = jax.lax.scan(step, carry, steps)
    return jnp.where(finite, total, -jnp.inf)


def current(seen) -> tuple[jax.Array, jax.Array, jax.Array]:
    """``(obs, t, any)``: the latest observation among the seen transitions, the number of steps
    taken (the index after the last valid row) and whether any row is valid."""
    rows = jnp.arange(seen.valid.shape[0])
    last = jnp.max(jnp.where(seen.valid, rows, -1))
    idx = jnp.maximum(last, 0)
    return seen.next_obs[idx], last + 1, last >= 0
