"""The adaptive first-episode scan against a plain Python loop with the same schedule."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dpt_jax.envs import navigation
from dpt_jax.transfer.episode import adaptive_episode, schedule_blocks

ENV = navigation.Navigation()
_STEP = jax.jit(ENV.step)


def _act(astate, key, obs):
    # The action depends on the adaptation state: the number of updates so far, and the number
    # of transitions the last update saw.
    updates, seen_count = astate
    return ((updates + seen_count + (obs[0] > -1.5)) % ENV.num_actions).astype(jnp.int32)


def _adapt(astate, key, seen):
    updates, _ = astate
    return updates + 1, jnp.sum(seen.valid).astype(jnp.int32)


_ACT = jax.jit(_act)
_SPLIT = jax.jit(jax.random.split)


def _loop(key, params, update_every, max_updates):
    """The same episode written as a Python loop over steps, adapting on the schedule."""
    T = ENV.max_steps
    blocks, _ = schedule_blocks(T, update_every, max_updates)
    reset_key, block_key, tail_key = jax.random.split(key, 3)
    obs, state = ENV.reset(reset_key, params)
    astate = (jnp.int32(0), jnp.int32(0))
    seen_valid = 0
    rewards, done = [], False
    step_keys = []
    for bkey in jax.random.split(block_key, blocks):
        steps_key, _ = jax.random.split(bkey)
        step_keys += [(k, True) for k in jax.random.split(steps_key, update_every)]
        step_keys.append(("adapt", None))
    step_keys += [(k, False) for k in jax.random.split(tail_key, T - blocks * update_every)]
    for k, _record in step_keys:
        if isinstance(k, str):
            astate = (astate[0] + 1, jnp.int32(seen_valid))
            continue
        act_key, env_key = _SPLIT(k)
        action = _ACT(astate, act_key, obs)
        nobs, nstate, r, term, trunc, _ = _STEP(env_key, state, action, params)
        if not done:
            rewards.append(float(r))
            if _record:
                seen_valid += 1
            obs, state = nobs, nstate
            done = bool(term | trunc)
        else:
            rewards.append(None)
    return rewards, astate


@pytest.mark.pipeline
@pytest.mark.parametrize("update_every,max_updates", [(5, 4), (7, 100), (10, 0)])
def test_adaptive_episode_matches_python_loop(update_every, max_updates):
    params = navigation.NavParams(theta=1)
    key = jax.random.key(4)
    run = jax.jit(
        lambda k: adaptive_episode(
            ENV, k, params, (jnp.int32(0), jnp.int32(0)), _act, _adapt, update_every, max_updates
        )
    )
    result, final = run(key)
    ref_rewards, ref_final = _loop(key, params, update_every, max_updates)
    valid = np.asarray(result.valid)
    assert valid.shape == (ENV.max_steps,)
    np.testing.assert_array_equal(valid, [r is not None for r in ref_rewards])
    np.testing.assert_allclose(
        np.asarray(result.reward)[valid], [r for r in ref_rewards if r is not None], rtol=1e-6
    )
    assert int(final[0]) == int(ref_final[0])
    assert int(final[1]) == int(ref_final[1])
    blocks, remaining = schedule_blocks(ENV.max_steps, update_every, max_updates)
    assert int(final[0]) == blocks and blocks * update_every + remaining == ENV.max_steps
