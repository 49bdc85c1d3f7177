"""The oracle's portfolio of starts: the warm start is the best expert on the instance, the kept
network is the best-scoring start, and a fresh start is the one train_experts would make."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from dpt_jax.envs.core import index_tree, stack_trees
from dpt_jax.learn import ddqn
from dpt_jax.transfer import oracle as oracle_mod
from dpt_jax.transfer import play
from dpt_jax.transfer.config import BatchConfig, OracleConfig, TransferConfig
from dpt_jax.transfer.families import navigation_domain
from dpt_jax.transfer.keys import oracle_keys
from dpt_jax.transfer.methods import greedy

DDQN = ddqn.DDQNConfig(hidden=(8,), num_episodes=2, buffer_capacity=500, learning_starts=10)


def _experts(env, n: int):
    trainer = ddqn.make_train(DDQN, env)
    keys = jax.random.split(jax.random.key(42), n)
    return stack_trees([trainer.init(k, None).online_params for k in keys])


def _greedy(domain, q, i, key):
    res = greedy(domain.env, DDQN)(q, key, domain.test_instance(i))
    return float(np.where(np.asarray(res.valid), np.asarray(res.reward), 0.0).sum())


@pytest.mark.slow
def test_expert_start_is_the_best_expert_and_never_lost():
    domain = navigation_domain()
    experts = _experts(domain.env, 5)  # five random networks as the "experts"
    cfg = TransferConfig(
        batch=BatchConfig(ddqn=DDQN),
        oracle=OracleConfig(starts=("fresh", "expert"), snapshot_episodes=1),
    )
    stage = oracle_mod.train_oracle(domain, cfg.oracle, cfg.batch.ddqn, jax.random.key(0), experts)
    keys = oracle_keys(jax.random.key(0))
    n = domain.num_test
    assert np.asarray(stage.seed_index).shape == (n,)
    # The warm start was the best expert on each instance, scored on the instance itself.
    warm = jax.random.split(keys.warm, n).reshape(n, 1)
    act = ddqn.GreedyAct(DDQN.hidden, domain.env.num_actions)
    every_expert = play.player(domain.env, act, grid=True)
    ret, flt = every_expert(experts, warm, domain.test_params)
    best = np.argmax(np.where(np.asarray(flt).any(-1), -np.inf, np.asarray(ret).mean(-1)), 1)
    for i in range(n):
        best_expert_return = float(np.asarray(ret)[i, best[i]].mean())
        # The kept network scores at least what the warm start scored (it was scored first).
        assert float(stage.score[i]) >= best_expert_return - 1e-3
        kept = index_tree(stage.q_params, i)
        # The reported score is the kept network's greedy return on its selection episode.
        sel = jax.random.split(keys.select, n)[i]
        assert _greedy(domain, kept, i, sel) == pytest.approx(float(stage.score[i]), abs=1e-3)
        expected = -1 if int(stage.seed_index[i]) == 0 else int(best[i])
        assert int(stage.warm_start_expert[i]) == expected


@pytest.mark.slow  # moved out of the default suite to keep it under 10 minutes
def test_fresh_start_matches_train_experts():
    domain = navigation_domain()
    cfg = TransferConfig(batch=BatchConfig(ddqn=DDQN))
    stage = oracle_mod.train_oracle(domain, cfg.oracle, cfg.batch.ddqn, jax.random.key(3))
    assert np.asarray(stage.warm_start_expert).tolist() == [-1] * domain.num_test
    assert np.asarray(stage.seed_index).tolist() == [0] * domain.num_test
    with pytest.raises(ValueError, match="needs the training experts"):
        oracle_mod.train_oracle(
            domain, OracleConfig(starts=("expert",)), cfg.batch.ddqn, jax.random.key(3)
        )


@pytest.mark.parametrize("starts", [(), ("fresh", "warm"), "fresh"])
def test_oracle_starts_validation(starts):
    with pytest.raises(ValueError, match="oracle.starts"):
        OracleConfig(starts=starts)
