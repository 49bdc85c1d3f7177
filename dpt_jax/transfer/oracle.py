"""The oracle: the best DDQN policy we can find on a test instance with access to its true dynamics.

Design notes: docs/design_notes/transfer.md#dpt_jaxtransferoraclepy
"""

from __future__ import annotations

import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from jax.sharding import Mesh

from dpt_jax.learn import ddqn
from dpt_jax.transfer import play
from dpt_jax.transfer.config import OracleConfig
from dpt_jax.transfer.domain import Domain
from dpt_jax.transfer.experts import init_networks, train_dqns
from dpt_jax.transfer.keys import expert_keys, oracle_keys
from dpt_jax.transfer.progress import Progress, null_progress

PyTree = Any


@struct.dataclass
class OracleStage:
    """The oracle's networks on each test instance and how they were chosen."""

    q_params: PyTree
    """Greedy Q-networks, leading axis num_test."""
    score: jax.Array
    """(num_test,) mean greedy return of the kept network on its selection episodes."""
    seed_index: jax.Array
    """(num_test,) int32: which entry of ``oracle_starts`` was kept."""
    warm_start_expert: jax.Array
    """(num_test,) int32: index of the training expert the kept DDQN started from (-1: fresh)."""
    train_seconds: jax.Array
    """() wall seconds of all the oracle's DDQN training (warm-start scoring included)."""


def _scores(returns: jax.Array, faults: jax.Array) -> np.ndarray:
    """Mean over the last axis, ``-inf`` where an episode faulted or is not finite."""
    r, f = np.asarray(returns, dtype=float), np.asarray(faults)
    mean = r.mean(axis=-1)
    return np.where(f.any(axis=-1) | ~np.isfinite(mean), -np.inf, mean)


def train_oracle(
    domain: Domain,
    oracle: OracleConfig,
    experts_ddqn: ddqn.DDQNConfig,
    key: jax.Array,
    expert_q_params: PyTree | None = None,
    progress: Progress = null_progress,
    mesh: Mesh | None = None,
) -> OracleStage:
    """Train the oracle on every test instance of ``domain`` (all in one vmapped call), with
    ``oracle`` and the experts' DDQN settings ``experts_ddqn``.

    ``expert_q_params`` (leading axis num_train) are the batch phase's experts; needed when
    ``oracle.starts`` has an ``"expert"`` entry.
    """
    starts = oracle.starts
    n, seeds = domain.num_test, len(starts)
    cfg = oracle.ddqn(experts_ddqn)
    greedy = ddqn.GreedyAct(cfg.hidden, domain.env.num_actions)  # the experts' widths too
    select_episodes = max(1, oracle.snapshot_episodes)
    okeys = oracle_keys(key)
    train_key, warm_key, select_key = okeys.train, okeys.warm, okeys.select
    started = time.perf_counter()
    params = jax.tree_util.tree_map(lambda x: jnp.repeat(x, seeds, axis=0), domain.test_params)
    start_expert = np.full((n, seeds), -1, np.int32)
    init = None
    if "expert" in starts:
        if expert_q_params is None:
            raise ValueError("oracle_starts 'expert' needs the training experts' q_params")
        keys = jax.random.split(warm_key, n * select_episodes).reshape(n, select_episodes)
        ret, flt = play.player(domain.env, greedy, grid=True)(  # every expert everywhere
            expert_q_params, keys, domain.test_params
        )
        best = np.argmax(_scores(ret, flt), axis=1).astype(np.int32)
        start_expert[:, [i for i, s in enumerate(starts) if s == "expert"]] = best[:, None]
        # fresh entries are overwritten by their own fresh network: take it from a fresh init
        fresh = init_networks(domain, expert_keys(train_key), params, cfg)
        pick = jnp.asarray(start_expert.reshape(-1))
        init = jax.tree_util.tree_map(
            lambda e, f: jnp.where(
                (pick >= 0).reshape((-1,) + (1,) * (f.ndim - 1)), jnp.asarray(e)[pick], f
            ),
            expert_q_params,
            fresh,
        )
    stage = train_dqns(
        domain, expert_keys(train_key), params, cfg, progress,
        f"oracle x{seeds}" if seeds > 1 else "oracle", mesh, oracle.snapshot_episodes, init,
    )
    # choose among seeds on fresh greedy episodes of the true instance (every seed the same keys)
    keys = jax.random.split(select_key, n * select_episodes).reshape(n, select_episodes)
    keys = jnp.repeat(keys, seeds, axis=0)
    ret, flt = play.player(domain.env, greedy)(stage.q_params, keys, params)
    scores = _scores(ret, flt).reshape(n, seeds)
    pick = np.argmax(scores, axis=1).astype(np.int32)
    warm_index = start_expert[np.arange(n), pick]
    per_seed = jax.tree_util.tree_map(lambda x: x.reshape((n, seeds) + x.shape[1:]), stage.q_params)
    chosen = jax.tree_util.tree_map(lambda x: x[np.arange(n), pick], per_seed)
    return OracleStage(
        q_params=chosen,
        score=jnp.asarray(scores[np.arange(n), pick], jnp.float32),
        seed_index=jnp.asarray(pick),
        warm_start_expert=jnp.asarray(warm_index),
        train_seconds=jnp.asarray(time.perf_counter() - started, jnp.float32),
    )
