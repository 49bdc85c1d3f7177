"""Per-instance Double DQNs trained all at once (``vmap``): the batch phase's experts and the
oracle on the test instances.

Design notes: docs/design_notes/transfer.md#dpt_jaxtransferexpertspy
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from jax.sharding import Mesh

from dpt_jax import compile_cache, distributed
from dpt_jax.envs.core import Trajectory
from dpt_jax.learn import ddqn
from dpt_jax.learn.reward_stats import random_policy_reward_stats
from dpt_jax.transfer import play
from dpt_jax.transfer.domain import Domain
from dpt_jax.transfer.keys import ExpertKeys
from dpt_jax.transfer.progress import Progress, null_progress

PyTree = Any
CHUNK_EPISODES = 25
"""Episodes per jitted call (one progress-bar step, one snapshot)."""


@struct.dataclass
class DQNResult:
    """One DDQN per instance: the kept networks and how training went."""

    q_params: PyTree
    """Greedy Q-networks, leading axis n (the last, or the best-scoring snapshot)."""
    episode_returns: jax.Array
    """(n, episodes) training returns (epsilon-greedy); with a budget in transitions, (n,
    segments) each segment's mean over the episodes that ended in it."""
    reward_norm: jax.Array
    """(n, 2) the (mu, sigma) the learner standardized rewards with ((0, 1) when unused)."""
    faults: jax.Array
    """(n,) int32 transitions with a numerical fault."""
    train_seconds: jax.Array
    """() wall seconds of the training loop."""


def reward_normalization(
    domain: Domain, key: jax.Array, params: PyTree, mesh: Mesh | None = None
) -> jax.Array:
    """Per-instance (mu, sigma) of the random policy's step reward, or (0, 1) when unused.

    With ``mesh`` the instances are sharded over its devices (:mod:`dpt_jax.distributed`).
    """
    n = jax.tree_util.tree_leaves(params)[0].shape[0]
    if not domain.normalize_rewards:
        return jnp.tile(jnp.asarray([0.0, 1.0], jnp.float32), (n, 1))
    keys = jax.random.split(key, n)
    stats = _reward_stats_fn(domain.env)
    if mesh is None:
        return stats(keys, params)
    placed, _ = distributed.pad_and_shard((keys, params), mesh)
    return jnp.asarray(distributed.to_host(stats(*placed), n))


@compile_cache.builder
def _reward_stats_fn(env: Any) -> Callable:
    return jax.jit(jax.vmap(lambda k, p: random_policy_reward_stats(env, k, p)))


@compile_cache.builder
def _init_fn(config: ddqn.DDQNConfig, env: Any) -> Callable:
    return jax.jit(jax.vmap(ddqn.make_train(config, env).init))


def init_networks(
    domain: Domain, keys: ExpertKeys, params: PyTree, config: ddqn.DDQNConfig
) -> PyTree:
    """The fresh online networks :func:`train_dqns` starts from with ``keys``."""
    n = jax.tree_util.tree_leaves(params)[0].shape[0]
    return _init_fn(config, domain.env)(jax.random.split(keys.init, n), params).online_params


def snapshot_key(keys: ExpertKeys) -> tuple[jax.Array, jax.Array]:
    """``(subsample, snapshot)``: with snapshots on, the scoring episodes' key is split from
    the subsample key (the subsample then uses the first half)."""
    sub, snap = jax.random.split(keys.subsample)
    return sub, snap


def train_dqns(
    domain: Domain,
    keys: ExpertKeys,
    params: PyTree,
    config: ddqn.DDQNConfig,
    progress: Progress = null_progress,
    desc: str = "experts",
    mesh: Mesh | None = None,
    snapshot_episodes: int = 0,
    init_q_params: PyTree | None = None,
    on_chunk: Callable[[int, Trajectory], None] | None = None,
) -> DQNResult:
    """Train one DDQN per instance in ``params`` (vmapped), in chunks of episodes.

    ``on_chunk(first_episode, trajectory)`` sees every chunk's transitions on the device (leaves
    ``(n, episodes, T, ...)``). ``snapshot_episodes > 0``: keep each instance's best-scoring network
    of the chunks (else the last one); ``init_q_params`` (leading axis n): start from those
    networks; ``mesh``: shard the instance axis (the results are the unsharded ones).
    """
    env = domain.env
    n = jax.tree_util.tree_leaves(params)[0].shape[0]
    reward_norm = reward_normalization(domain, keys.reward_norm, params, mesh)
    if mesh is None:
        place, fetch = (lambda tree: tree), (lambda tree: tree)
    else:
        place = lambda tree: distributed.pad_and_shard(tree, mesh)[0]  # noqa: E731
        fetch = lambda tree: distributed.to_host(tree, n)  # noqa: E731
    run_params, run_norm = place((params, reward_norm))
    state = _init_fn(config, env)(place(jax.random.split(keys.init, n)), run_params)
    if init_q_params is not None:
        warm = place(jax.tree_util.tree_map(jnp.asarray, init_q_params))
        state = state.replace(online_params=warm, target_params=warm)
    units = ddqn.num_units(config, env)  # episodes, or segments of a budget in transitions
    chunk = min(CHUNK_EPISODES, units)
    num_chunks = -(-units // chunk)
    if snapshot_episodes:
        def keep(best, best_score, online, instance_keys):
            return keep_best(env, config.hidden, snapshot_episodes, best, best_score, online,
                             instance_keys, run_params)

        eval_key = snapshot_key(keys)[1]
        eval_keys = jax.random.split(eval_key, num_chunks)
        best_params = state.online_params
        best_score = place(jnp.full((n,), -jnp.inf, jnp.float32))
        if init_q_params is not None:  # a fresh branch of the key: the chunks' keys are unchanged
            best_params, best_score = keep(
                best_params, best_score, state.online_params,
                place(jax.random.split(jax.random.fold_in(eval_key, num_chunks), n)),
            )
    what = f" ({env.max_steps}-step segments)" if config.num_steps else ""
    bar = progress(units, f"{desc}: DDQN x{n}{what}")
    returns, faults = [], jnp.zeros((), jnp.int32)
    start = time.perf_counter()
    done = 0
    for i, chunk_key in enumerate(jax.random.split(keys.train, num_chunks)):
        size = min(chunk, units - done)
        state, chunk_returns, chunk_traj = _train_chunk(config, env, size)(
            state, place(jax.random.split(chunk_key, n)), run_params, run_norm
        )
        if snapshot_episodes:
            best_params, best_score = keep(
                best_params, best_score, state.online_params,
                place(jax.random.split(eval_keys[i], n)),
            )
        returns.append(np.asarray(fetch(chunk_returns)))
        faults = faults + jnp.sum(chunk_traj.fault & chunk_traj.valid, axis=(1, 2))
        if on_chunk is not None:
            on_chunk(done, chunk_traj)
        done += size
        bar.update(size)
    bar.close()
    seconds = time.perf_counter() - start
    q_params = best_params if snapshot_episodes else state.online_params
    if mesh is not None:
        q_params = jax.tree_util.tree_map(jnp.asarray, fetch(q_params))
    return DQNResult(
        q_params=q_params,
        episode_returns=jnp.asarray(np.concatenate(returns, axis=1)),
        reward_norm=reward_norm,
        faults=jnp.asarray(np.asarray(fetch(faults)), jnp.int32),
        train_seconds=jnp.asarray(seconds, jnp.float32),
    )


@compile_cache.builder
def _train_chunk(config: ddqn.DDQNConfig, env: Any, episodes: int) -> Callable:
    """The jitted, vmapped ``train_units`` of ``episodes`` episodes (or segments), built once per
    (configuration, environment, size): later seeds and batches reuse its compilations."""
    trainer = ddqn.make_train(config, env)
    return jax.jit(jax.vmap(lambda s, k, p, r: trainer.train_units(s, k, p, r, episodes)))


def keep_best(
    env: Any, hidden: tuple[int, ...], episodes: int, best: PyTree, best_score: jax.Array,
    online: PyTree, keys: jax.Array, params: PyTree,
) -> tuple[PyTree, jax.Array]:
    """``(best, best_score)`` after scoring ``online`` (leading axis n): each network's mean
    greedy return on its instance over ``episodes`` episodes from its key (``keys`` (n,)), -inf
    where one faulted or is not finite; it replaces the best where it scores at least as well."""
    greedy = play.player(env, ddqn.GreedyAct(hidden, env.num_actions))
    ret, flt = greedy(online, play.episode_keys(keys, episodes), params)
    mean = jnp.mean(ret, axis=-1)
    scores = jnp.where(jnp.isfinite(mean) & ~jnp.any(flt, axis=-1), mean, -jnp.inf)
    better = scores >= best_score
    pick = lambda o, b: jnp.where(better.reshape((-1,) + (1,) * (o.ndim - 1)), o, b)  # noqa: E731
    return jax.tree_util.tree_map(pick, online, best), jnp.maximum(scores, best_score)
