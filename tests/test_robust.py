"""The latent-free robust baseline: the mixture environment, its budget rule, and what it learns on
a probe family whose latent-free Q-values are known (the mean over the instances)."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import probe_envs as pe
import pytest

from dpt_jax.envs.core import stack_trees
from dpt_jax.envs.mixture import Mixture, MixtureParams
from dpt_jax.learn import ddqn
from dpt_jax.learn.ddqn import DDQNConfig
from dpt_jax.transfer.config import BatchConfig
from dpt_jax.transfer.domain import Domain
from dpt_jax.transfer.robust import robust_ddqn, train_robust

ENV = pe.TabularProbe()
# Two one-step instances that reward other actions; the mean is best at action 0.
REWARDS = ((1.0, 0.0, 0.4), (0.0, 0.5, 0.4))
MEAN_Q = np.mean(np.asarray(REWARDS), axis=0)  # (0.5, 0.25, 0.4)
INSTANCES = stack_trees([pe.one_step_action_reward(r) for r in REWARDS])
CONFIG = DDQNConfig(
    hidden=(16,), gamma=0.5, learning_rate=1e-2, tau=0.1, batch_size=32, updates_per_block=2,
    train_every=2, learning_starts=32, eps_start=1.0, eps_decay=0.99, eps_min=0.6,
    num_episodes=300, buffer_capacity=512,
)


def _domain() -> Domain:
    return Domain(
        name="probe", env=ENV, train_params=INSTANCES, train_names=("a", "b"),
        test_params=INSTANCES, test_names=("a", "b"),
        model_reward=lambda obs, action, next_obs: (jnp.float32(0.0), jnp.asarray(True)),
    )


@pytest.mark.pipeline
def test_mixture_draws_every_instance_evenly_and_steps_the_one_it_drew():
    env = Mixture(ENV)
    params = MixtureParams(instances=INSTANCES)
    keys = jax.random.split(jax.random.key(0), 2000)
    obs, states = jax.vmap(lambda k: env.reset(k, params))(keys)
    picked = np.asarray(states.index)
    assert set(np.unique(picked)) == {0, 1}
    assert abs(picked.mean() - 0.5) < 0.05  # uniform: 1000 +- 22 of each
    np.testing.assert_array_equal(np.asarray(obs), np.tile(np.eye(3)[0], (2000, 1)))
    for action in range(3):
        _, _, reward, terminated, _, _ = jax.vmap(
            lambda k, s, a=action: env.step(k, s, a, params)
        )(keys, states)
        want = np.asarray(REWARDS)[picked, action]
        np.testing.assert_allclose(np.asarray(reward), want)
        assert np.all(np.asarray(terminated))
    # The hook: each instance's context row appended to the observation, its own (mu, sigma).
    wide = Mixture(ENV, context_dim=2)
    context, norm = np.asarray([[1.0, 2.0], [3.0, 4.0]]), np.asarray([[0.5, 2.0], [-1.0, 4.0]])
    hooked = MixtureParams(instances=INSTANCES, context=context, reward_norm=norm)
    obs, states = jax.vmap(lambda k: wide.reset(k, hooked))(keys)
    np.testing.assert_array_equal(np.asarray(obs)[:, 3:], context[picked])
    _, _, reward, *_ = jax.vmap(lambda k, s: wide.step(k, s, 1, hooked))(keys, states)
    want = (np.asarray(REWARDS)[picked, 1] - norm[picked, 0]) / norm[picked, 1]
    np.testing.assert_allclose(np.asarray(reward), want, rtol=1e-6)
    with pytest.raises(ValueError, match="2 columns"):
        wide.reset(keys[0], params)


def test_budget_rule_is_the_whole_batchs_with_the_experts_exploration_curve():
    n = 8
    r = robust_ddqn(CONFIG, n)
    assert r.num_episodes == 300 * n and r.buffer_capacity == 512 * n
    # epsilon after all n * E episodes equals an expert's after its E
    assert r.eps_decay ** (300 * n) == pytest.approx(CONFIG.eps_decay**300, rel=1e-4)
    assert dataclasses.replace(r, num_episodes=300, eps_decay=0.99, buffer_capacity=512) == CONFIG
    steps = dataclasses.replace(CONFIG, num_steps=1000)
    rs = robust_ddqn(steps, n)
    assert rs.num_steps == 8000 and rs.anneal_steps == 4000 and rs.buffer_capacity == 512 * n


@pytest.mark.pipeline
def test_robust_learns_the_mean_q_over_the_batch_and_acts_on_it():
    domain = _domain()
    config = BatchConfig(ddqn=CONFIG)
    stage = train_robust(domain, jax.random.key(3), config)
    q = np.asarray(ddqn.q_values(CONFIG.hidden, stage.q_params, jnp.eye(3)[0]))
    # never told which instance: its Q at the start state is the mean reward over them
    np.testing.assert_allclose(q, MEAN_Q, atol=0.08)
    assert int(np.argmax(q)) == 0
    again = train_robust(domain, jax.random.key(3), config)
    jax.tree_util.tree_map(np.testing.assert_array_equal, again.q_params, stage.q_params)
