"""DPT-sim's simulated returns (dpt_jax.transfer.sim_choice) against a plain Python loop."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from dpt_jax.learn import bnn, bnn_inference
from dpt_jax.transfer import sim_choice
from dpt_jax.transfer.episode import SeenTransitions

CFG = bnn.BNNConfig(hidden=(4,), num_samples=3, latent_dim=1, batch_size=8)
NUM_ACTIONS, CANDIDATES, HORIZON = 2, 3, 6


def _state():
    rng = np.random.default_rng(0)
    n = 16
    data = bnn.TransitionData(
        obs=jnp.asarray(rng.normal(size=(n, 2)), jnp.float32),
        action=jnp.asarray(rng.integers(0, NUM_ACTIONS, n), jnp.int32),
        next_obs=jnp.asarray(rng.normal(size=(n, 2)), jnp.float32),
        instance=jnp.zeros(n, jnp.int32),
        valid=jnp.ones(n, bool),
    )
    return bnn.init(jax.random.key(0), CFG, data, NUM_ACTIONS, 1)


def act_all(obs):  # candidate 0 always 0, 1 always 1, 2 by the sign of the first feature
    return jnp.stack([0, 1, (obs[2, 0] > 0).astype(jnp.int32)]).astype(jnp.int32)


def reward(obs, action, next_obs):
    return jnp.sum(next_obs) - 0.5 * action, next_obs[0] > 3.0


def _loop(key, state, w, obs, steps_left):
    keys = jax.random.split(key, HORIZON)
    totals = []
    for c in range(CANDIDATES):
        cur, total, alive = np.asarray(obs), 0.0, True
        for h in range(HORIZON):
            if not alive or h >= steps_left:
                break
            a = [0, 1, int(cur[0] > 0)][c]
            nxt = bnn_inference.predict(keys[h], CFG, state, jnp.asarray(cur), jnp.asarray(a), w, 2)
            r, term = reward(cur, a, nxt)
            total += float(r)
            cur, alive = np.asarray(nxt), not bool(term)
        totals.append(total)
    return np.array(totals)


def test_simulated_returns_match_a_plain_loop_and_stop_at_the_episode_end():
    state = _state()
    w, obs = jnp.array([0.3]), jnp.array([0.5, -1.0])
    fn = jax.jit(lambda k, s: sim_choice.simulated_returns(
        k, CFG, state, w, obs, s, HORIZON, act_all, CANDIDATES, reward, 2))
    for steps_left in (HORIZON, 3, 0):
        got = np.asarray(fn(jax.random.key(4), jnp.asarray(steps_left)))
        np.testing.assert_allclose(got, _loop(jax.random.key(4), state, w, obs, steps_left),
                                   rtol=1e-5, atol=1e-5)
    assert np.all(np.asarray(fn(jax.random.key(4), jnp.asarray(0))) == 0.0)


def test_a_simulation_that_goes_non_finite_is_minus_infinity():
    state = _state()
    bad = lambda o, a, n: (jnp.where(a == 1, jnp.nan, 1.0), jnp.asarray(False))  # noqa: E731
    got = np.asarray(sim_choice.simulated_returns(
        jax.random.key(1), CFG, state, jnp.array([0.0]), jnp.zeros(2), jnp.asarray(4), HORIZON,
        lambda o: jnp.array([0, 1, 0], jnp.int32), CANDIDATES, bad, 2))
    np.testing.assert_array_equal(got, [4.0, -np.inf, 4.0])


def test_current_is_the_latest_valid_observation():
    seen = SeenTransitions.empty(5, 2)
    obs, t, any_seen = sim_choice.current(seen)
    assert not bool(any_seen) and int(t) == 0
    seen = seen.replace(next_obs=seen.next_obs.at[2].set(7.0), valid=seen.valid.at[:3].set(True))
    obs, t, any_seen = sim_choice.current(seen)
    assert bool(any_seen) and int(t) == 3 and np.all(np.asarray(obs) == 7.0)
