"""A DDQN budget counted in transitions (``DDQNConfig.num_steps``): episodes that end early
consume fewer transitions, the env carries over from one segment to the next, ε follows the
transitions seen rather than the episodes, and configs that count episodes keep their identity."""

from __future__ import annotations

import dataclasses

import chex
import jax
import numpy as np
import probe_envs as pe
import pytest

from dpt_jax.artifacts import config_key
from dpt_jax.envs.core import stack_trees
from dpt_jax.learn import ddqn
from dpt_jax.transfer.config import OracleConfig, TransferConfig

ENV = pe.TabularProbe()  # episodes of at most 3 steps
# learning_starts past the budget: no update, so the runs below are the env's and the schedule's
CFG = ddqn.DDQNConfig(hidden=(8,), num_steps=7, batch_size=4, learning_starts=100,
                      train_every=1, updates_per_block=1, buffer_capacity=64, eps_min=0.1)
# one step, two steps (reward 1 on the second) and three steps (the time limit: reward 1 each)
PROBES = (pe.one_step_constant(1.0), pe.two_step_chain(1.0),
          pe._tables(pe._all_actions(0, (1.0, 0, False, False, False))))


def _train(cfg: ddqn.DDQNConfig):
    trainer = ddqn.make_train(cfg, ENV)
    keys = jax.random.split(jax.random.key(0), len(PROBES))
    norm = np.tile(np.asarray([0.0, 1.0], np.float32), (len(PROBES), 1))
    return jax.jit(jax.vmap(trainer.train))(keys, stack_trees(list(PROBES)), norm)


@pytest.mark.pipeline
def test_an_episode_that_ends_early_consumes_fewer_transitions():
    state, returns, traj = _train(CFG)
    # 7 transitions in segments of 3, the last one masked
    np.testing.assert_array_equal(traj.valid.reshape(3, 9).sum(-1), [7, 7, 7])
    np.testing.assert_array_equal(traj.valid[:, -1], [[True, False, False]] * 3)
    np.testing.assert_array_equal(state.total_steps, [7, 7, 7])
    np.testing.assert_array_equal(state.buffer.size, [7, 7, 7])
    # episodes that ended: 7 of one step, 3 of two (the fourth runs on), 2 of three
    np.testing.assert_array_equal(state.episodes, [7, 3, 2])
    # the env carries over between segments: the two-step chain's states run 0, 1, 0, 1, ...
    states = np.argmax(np.asarray(traj.obs).reshape(3, 9, 3), axis=-1)[:, :7]
    np.testing.assert_array_equal(states[1], [0, 1, 0, 1, 0, 1, 0])
    np.testing.assert_array_equal(states[2], [0, 0, 0, 0, 0, 0, 0])
    ends = (np.asarray(traj.terminated) | np.asarray(traj.truncated)).reshape(3, 9)[:, :7]
    np.testing.assert_array_equal(ends[2], [0, 0, 1, 0, 0, 1, 0])  # the time limit truncates
    assert not np.asarray(traj.terminated)[2].any()
    # a segment's return: the mean over the episodes that ended in it; none: the running one's
    np.testing.assert_allclose(returns, [[1, 1, 1], [1, 1, 0], [3, 3, 1]])


@pytest.mark.pipeline
@pytest.mark.parametrize("anneal, expected", [  # the annealed case in -m slow
    (0, 0.1), pytest.param(10, 1.0 - 0.9 * 0.7, marks=pytest.mark.slow)])
def test_epsilon_follows_the_transitions_not_the_episodes(anneal, expected):
    # 0: over half the budget (3 of 7 transitions), floored at eps_min
    state, _, _ = _train(dataclasses.replace(CFG, eps_anneal_steps=anneal))
    np.testing.assert_allclose(state.epsilon, [expected] * 3, rtol=1e-6)  # 7, 3 or 2 episodes
    # with a budget in episodes, the same linear schedule counts their transitions (1, 2, 3 each)
    episodes = dataclasses.replace(CFG, num_steps=0, num_episodes=2, eps_anneal_steps=10)
    state, _, _ = _train(episodes)
    np.testing.assert_allclose(state.epsilon, [0.82, 0.64, 0.46], rtol=1e-6)
    np.testing.assert_array_equal(state.total_steps, [2, 4, 6])


@pytest.mark.pipeline
def test_segments_one_at_a_time_trace_once_and_a_budget_in_episodes_has_no_carry():
    trainer = ddqn.make_train(CFG, ENV)
    @chex.assert_max_traces(n=1)
    def one(state, key, params, norm):
        return trainer.train_units(state, key, params, norm, num=1)

    step = jax.jit(jax.vmap(one))
    params = stack_trees(list(PROBES))
    state = jax.vmap(trainer.init)(jax.random.split(jax.random.key(1), 3), params)
    norm = np.tile(np.asarray([0.0, 1.0], np.float32), (3, 1))
    for i in range(3):
        state, _, _ = step(state, jax.random.split(jax.random.key(i), 3), params, norm)
    np.testing.assert_array_equal(state.total_steps, [7, 7, 7])
    episodes = ddqn.make_train(dataclasses.replace(CFG, num_steps=0), ENV)
    assert episodes.init(jax.random.key(0), PROBES[0]).segment is None


def test_a_budget_in_transitions_is_part_of_the_identity():
    assert config_key(TransferConfig()) != config_key(TransferConfig().replace(
        **{"batch.ddqn": CFG}))


def test_oracle_and_quick_budgets_follow_the_experts_unit():
    assert OracleConfig(steps=500).ddqn(CFG).num_steps == 500
    assert OracleConfig(episodes=4).ddqn(CFG) == dataclasses.replace(CFG, num_episodes=4,
                                                                     num_steps=0)
    assert OracleConfig().ddqn(CFG) == CFG
    with pytest.raises(ValueError, match="oracle.episodes .* and oracle.steps"):
        OracleConfig(episodes=3, steps=3)
    big = dataclasses.replace(CFG, num_steps=50_000)
    quick = TransferConfig().replace(**{"batch.ddqn": big}).quick()
    assert quick.batch.ddqn.num_steps == 2_000 and quick.oracle.steps == 2_000
    assert quick.oracle.ddqn(quick.batch.ddqn).num_steps == 2_000
    with pytest.raises(ValueError, match="hipmdp_ddqn.num_steps must be 0"):
        TransferConfig().replace(**{"eval.hipmdp_ddqn": big})


def test_hipmdp_cost_is_a_plan_before_the_first_step_and_after_every_block():
    from dpt_jax.envs import hiv
    from dpt_jax.transfer import methods
    from dpt_jax.transfer.config import EvalConfig

    cfg = EvalConfig(update_every=5, max_updates=10, hipmdp_ddqn=ddqn.DDQNConfig(num_episodes=3))
    # HIV: 200 steps, re-fits at 5, 10, ..., 50, then none: 1 + 10 plans of 3 x 200 model steps
    assert methods.hipmdp_cost(hiv.HIV(), cfg) == (11, 11 * 3 * 200)
    # the probe's 3 steps hold no block of 5: the one plan before the first step
    assert methods.hipmdp_cost(ENV, cfg) == (1, 3 * 3)
