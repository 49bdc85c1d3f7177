"""Keeping each expert's best greedy snapshot (``BatchConfig.expert_snapshot_episodes``)."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import probe_envs as pe
import pytest

from dpt_jax.envs.core import index_tree, rollout, stack_trees
from dpt_jax.learn.ddqn import DDQNConfig, make_train
from dpt_jax.transfer import experts as training
from dpt_jax.transfer.config import BatchConfig
from dpt_jax.transfer.domain import Domain
from dpt_jax.transfer.keys import expert_keys

CONFIG = DDQNConfig(
    hidden=(8,), num_episodes=50, batch_size=4, learning_starts=2, train_every=1,
    updates_per_block=2, buffer_capacity=64,
)
ENV = pe.TabularProbe()
TRAINER = make_train(CONFIG, ENV)


def _preferring(action_values: tuple[float, float, float]):
    """A Q-network whose output is ``action_values`` in every state (kernels zeroed)."""
    params = TRAINER.init(jax.random.key(0), pe.one_step_constant(0.0)).online_params
    leaves, treedef = jax.tree_util.tree_flatten(params)
    # the output bias is the one leaf of shape (num_actions,); hidden layers have 8 units
    new = [
        jnp.asarray(action_values, x.dtype) if x.shape == (pe.NUM_ACTIONS,) else jnp.zeros_like(x)
        for x in leaves
    ]
    return jax.tree_util.tree_unflatten(treedef, new)


def _greedy_return(q_params, params) -> float:
    pol = lambda k, obs: TRAINER.act(q_params, k, obs, jnp.asarray(0.0))  # noqa: E731
    return float(rollout(ENV, pol, jax.random.key(3), params).episode_return)


@pytest.mark.pipeline
def test_keeper_keeps_the_best_scoring_network_per_instance():
    keep = functools.partial(training.keep_best, ENV, CONFIG.hidden, 2)
    rewards = stack_trees([pe.one_step_action_reward((1.0, 0.0, -1.0))] * 2)
    good, bad = _preferring((1.0, 0.0, 0.0)), _preferring((0.0, 0.0, 1.0))
    keys = jax.random.split(jax.random.key(1), 2)
    best, score = stack_trees([bad, bad]), jnp.full((2,), -jnp.inf)
    best, score = keep(best, score, stack_trees([bad, bad]), keys, rewards)
    np.testing.assert_allclose(score, [-1.0, -1.0])
    best, score = keep(best, score, stack_trees([good, bad]), keys, rewards)  # instance 0 improves
    np.testing.assert_allclose(score, [1.0, -1.0])
    best, score = keep(best, score, stack_trees([bad, good]), keys, rewards)  # 0 keeps, 1 improves
    np.testing.assert_allclose(score, [1.0, 1.0])
    for i in range(2):
        assert _greedy_return(index_tree(best, i), index_tree(rewards, i)) == 1.0


def test_faulted_snapshot_never_replaces_a_finite_one():
    keep = functools.partial(training.keep_best, ENV, CONFIG.hidden, 1)
    params = stack_trees([pe.faulty(), pe.one_step_action_reward((1.0, 0.0, -1.0))])
    keys = jax.random.split(jax.random.key(1), 2)
    net = stack_trees([_preferring((1.0, 0.0, 0.0))] * 2)
    _, score = keep(net, jnp.asarray([0.5, 0.5]), net, keys, params)
    np.testing.assert_allclose(score, [0.5, 1.0])  # the faulted episode scored -inf


@pytest.fixture(scope="module")
def probe_experts():
    probes = stack_trees([pe.action_chain(), pe.one_step_action_reward((1.0, 0.0, -1.0))])
    names = ("chain", "bandit")
    dom = Domain("probe", ENV, probes, names, probes, names, None, normalize_rewards=False)
    keys = expert_keys(jax.random.key(0))
    run = lambda snap: training.train_dqns(  # noqa: E731
        dom, keys, probes, CONFIG, snapshot_episodes=snap
    )
    return probes, run(0), run(1)


@pytest.mark.pipeline
def test_snapshot_leaves_training_unchanged_and_never_keeps_a_worse_network(probe_experts):
    probes, last, kept = probe_experts
    np.testing.assert_array_equal(last.episode_returns, kept.episode_returns)
    assert float(np.max(np.abs(last.episode_returns))) > 0  # the probes pay something
    for i in range(2):
        p = index_tree(probes, i)
        got = _greedy_return(index_tree(kept.q_params, i), p)
        assert got >= _greedy_return(index_tree(last.q_params, i), p)


def test_snapshot_setting_is_validated_and_off_by_default():
    with pytest.raises(ValueError, match="batch.expert_snapshot_episodes"):
        BatchConfig(expert_snapshot_episodes=-1)
    assert BatchConfig().expert_snapshot_episodes == 0  # the paper: the last network
