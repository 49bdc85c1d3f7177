"""Double DQN (van Hasselt et al. 2016) as pure functions, trained per instance under ``vmap``.

:func:`make_train` returns a :class:`DDQNTrainer`; ``jax.vmap(trainer.train)`` trains one learner
per instance.

Design notes: docs/design_notes/learn.md#dpt_jaxlearnddqnpy
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import chex
import jax
import jax.numpy as jnp
import optax
from flax import struct

from dpt_jax.envs.core import Environment, Trajectory, step_unless_done
from dpt_jax.learn.double_q import (
    DDQNConfig,
    GreedyAct,
    QNetwork,
    double_q_loss,
    double_q_target,
    epsilon_greedy,
    num_units,
    q_values,
    td_loss,
)
from dpt_jax.learn.replay import ReplayBuffer, replay_add, replay_init, replay_sample

__all__ = [
    "DDQNConfig",
    "DDQNState",
    "DDQNTrainer",
    "GreedyAct",
    "QNetwork",
    "SegmentCarry",
    "double_q_loss",
    "double_q_target",
    "epsilon_greedy",
    "make_train",
    "num_units",
    "q_values",
    "td_loss",
]

PyTree = Any


@struct.dataclass
class SegmentCarry:
    """Where the env stands between segments of a budget in transitions (one instance)."""

    obs: jax.Array
    env_state: PyTree
    episode_step: jax.Array  # () int32, steps into the running episode
    episode_return: jax.Array  # () float32, its raw return so far


@struct.dataclass
class DDQNState:
    """Everything a Double-DQN learner carries between episodes."""

    online_params: PyTree
    target_params: PyTree
    opt_state: PyTree
    buffer: ReplayBuffer
    epsilon: jax.Array  # () float32, ε of the next episode
    total_steps: jax.Array  # () int32, valid env steps so far
    episodes: jax.Array  # () int32, episodes done
    num_updates: jax.Array  # () int32, minibatch updates applied
    masked_transitions: jax.Array  # () int32, valid transitions kept out of the buffer (faults)
    segment: SegmentCarry | None = None  # the running episode (budget in transitions), else None


class DDQNTrainer(NamedTuple):
    """The pure functions returned by :func:`make_train` (jit/vmap them as needed)."""

    init: Callable[[jax.Array, PyTree], DDQNState]
    train_units: Callable[..., tuple[DDQNState, jax.Array, Trajectory]]
    train: Callable[[jax.Array, PyTree, jax.Array], tuple[DDQNState, jax.Array, Trajectory]]
    update: Callable[[DDQNState, jax.Array, jax.Array], tuple[DDQNState, jax.Array]]
    act: Callable[[PyTree, jax.Array, jax.Array, jax.Array], jax.Array]
    policy: Callable[..., Callable[[jax.Array, jax.Array], jax.Array]]
    q_values: Callable[[PyTree, jax.Array], jax.Array]


def _select(flag: jax.Array, new: PyTree, old: PyTree) -> PyTree:
    return jax.tree_util.tree_map(lambda a, b: jnp.where(flag, a, b), new, old)



def make_train(config: DDQNConfig, env: Environment) -> DDQNTrainer:
    """Build the Double-DQN functions for ``env`` (any :class:`Environment`)."""
    num_actions = int(env.num_actions)
    obs_dim = int(env.obs_dim)
    max_steps = int(env.max_steps)
    block = config.train_every
    num_blocks = -(-max_steps // block)
    network = QNetwork(config.hidden, num_actions)
    tx = optax.chain(
        optax.clip_by_global_norm(config.max_grad_norm), optax.adam(config.learning_rate)
    )

    def qv(net_params: PyTree, obs: jax.Array) -> jax.Array:
        return network.apply(net_params, obs)

    def act(net_params: PyTree, key: jax.Array, obs: jax.Array, eps: jax.Array) -> jax.Array:
        return epsilon_greedy(key, jnp.argmax(qv(net_params, obs), axis=-1), eps, num_actions)

    def policy(state: DDQNState, eps: Any = 0.0) -> Callable[[jax.Array, jax.Array], jax.Array]:
        """The ``(key, obs) -> action`` policy of ``state``: ε-greedy, greedy by default."""
        return lambda key, obs: act(state.online_params, key, obs, jnp.asarray(eps, jnp.float32))

    def new_episode(key: jax.Array, env_params: PyTree) -> SegmentCarry:
        """A reset env at the start of an episode of a budget in transitions."""
        obs, env_state = env.reset(key, env_params)
        return SegmentCarry(obs, env_state, jnp.asarray(0, jnp.int32), jnp.float32(0.0))

    def init(key: jax.Array, env_params: PyTree) -> DDQNState:
        segment = None
        if config.num_steps:  # the first episode starts here (a budget in episodes: unchanged)
            key, reset_key = jax.random.split(key)
            segment = new_episode(reset_key, env_params)
        params = network.init(key, jnp.zeros((obs_dim,), jnp.float32))
        return DDQNState(
            online_params=params,
            target_params=params,
            opt_state=tx.init(params),
            buffer=replay_init(config.buffer_capacity, obs_dim),
            epsilon=jnp.asarray(config.eps_start, jnp.float32),
            total_steps=jnp.asarray(0, jnp.int32),
            episodes=jnp.asarray(0, jnp.int32),
            num_updates=jnp.asarray(0, jnp.int32),
            masked_transitions=jnp.asarray(0, jnp.int32),
            segment=segment,
        )

    anneal = config.anneal_steps

    def epsilon_at(ls: DDQNState, episode_eps: jax.Array) -> jax.Array:
        """ε of the next step: linear in the valid steps seen, or the episode's own."""
        if not anneal:
            return episode_eps
        frac = jnp.minimum(ls.total_steps.astype(jnp.float32) / anneal, 1.0)
        return jnp.float32(config.eps_start) + frac * (config.eps_min - config.eps_start)

    def store(ls: DDQNState, obs, action, reward, next_obs, terminated, valid, fault):
        """Write one transition (the env's ``fault`` or non-finite ones masked) and count it."""
        fault = jnp.asarray(fault, jnp.bool_)
        finite = jnp.all(jnp.isfinite(obs)) & jnp.all(jnp.isfinite(next_obs)) & jnp.isfinite(reward)
        keep = valid & (~fault) & finite
        ls = ls.replace(
            buffer=replay_add(ls.buffer, obs, action, reward, next_obs, terminated, keep),
            total_steps=ls.total_steps + valid.astype(jnp.int32),
            masked_transitions=ls.masked_transitions + (valid & ~keep).astype(jnp.int32),
        )
        return ls, fault

    def learn_after_block(ls: DDQNState, before: jax.Array, key: jax.Array, reward_norm):
        """``updates_per_block`` updates if the block crossed a multiple of ``train_every``."""
        after = ls.total_steps
        active = (
            (after // block > before // block)
            & (after >= config.learning_starts)
            & (ls.buffer.size > 0)
        )

        def learn(ls_, k):
            new, _ = update(ls_, k, reward_norm)
            return _select(active, new, ls_), None

        ls, _ = jax.lax.scan(learn, ls, jax.random.split(key, config.updates_per_block))
        return ls

    def scan_blocks(env_step: Callable, carry, key: jax.Array, reward_norm):
        """The env steps of one episode or segment, in blocks with updates after each."""

        def run_block(carry, inp):
            b, block_key = inp
            steps_key, update_key = jax.random.split(block_key)
            before = carry[0].total_steps
            ts = b * block + jnp.arange(block)
            carry, traj = jax.lax.scan(env_step, carry, (ts, jax.random.split(steps_key, block)))
            ls = learn_after_block(carry[0], before, update_key, reward_norm)
            return (ls,) + carry[1:], traj

        carry, traj = jax.lax.scan(
            run_block, carry, (jnp.arange(num_blocks), jax.random.split(key, num_blocks))
        )
        traj = jax.tree_util.tree_map(
            lambda x: x.reshape((num_blocks * block,) + x.shape[2:])[:max_steps], traj
        )
        return carry, traj

    def update(
        state: DDQNState, key: jax.Array, reward_norm: jax.Array
    ) -> tuple[DDQNState, jax.Array]:
        """One minibatch Double-DQN update and target update (unconditional)."""
        batch = replay_sample(state.buffer, key, config.batch_size)
        reward = batch.reward
        if config.normalize_rewards:
            reward = (reward - reward_norm[0]) / reward_norm[1]
        if config.reward_transform == "symlog":
            reward = jnp.sign(reward) * jnp.log1p(jnp.abs(reward))
        discount = config.gamma * (1.0 - batch.terminated.astype(jnp.float32))
        q_next_online = qv(state.online_params, batch.next_obs)
        q_next_target = qv(state.target_params, batch.next_obs)

        def loss_fn(params: PyTree) -> jax.Array:
            q = qv(params, batch.obs)
            losses = jax.vmap(double_q_loss, in_axes=(0, 0, 0, 0, 0, 0, None))(
                q, batch.action, reward, discount, q_next_online, q_next_target, config.loss
            )
            return jnp.mean(losses)

        loss, grads = jax.value_and_grad(loss_fn)(state.online_params)
        updates, opt_state = tx.update(grads, state.opt_state, state.online_params)
        online = optax.apply_updates(state.online_params, updates)
        if config.target_every:  # hard copy after every K-th update
            copy = (state.num_updates + 1) % config.target_every == 0
            target = _select(copy, online, state.target_params)
        else:
            target = optax.incremental_update(online, state.target_params, config.tau)
        new_state = state.replace(
            online_params=online,
            target_params=target,
            opt_state=opt_state,
            num_updates=state.num_updates + 1,
        )
        return new_state, loss

    def run_episode(
        state: DDQNState, key: jax.Array, env_params: PyTree, reward_norm: jax.Array
    ) -> tuple[DDQNState, jax.Array, Trajectory]:
        reset_key, blocks_key = jax.random.split(key)
        obs0, env_state0 = env.reset(reset_key, env_params)
        eps = state.epsilon

        def env_step(carry, inp):
            ls, obs, env_state, done = carry
            t, step_key = inp
            act_key, env_key = jax.random.split(step_key)
            action = act(ls.online_params, act_key, obs, epsilon_at(ls, eps))
            next_obs, next_env_state, next_done, row = step_unless_done(
                env, env_key, obs, env_state, done, action, env_params
            )
            valid = row.valid & (t < max_steps)  # the last block's padding steps are masked
            ls, fault = store(
                ls, obs, action, row.reward, row.next_obs, row.terminated, valid, row.fault
            )
            carry = (ls, next_obs, next_env_state, next_done | (t + 1 >= max_steps))
            return carry, row.replace(valid=valid, fault=fault)

        carry0 = (state, obs0, env_state0, jnp.asarray(False))
        (state, *_), traj = scan_blocks(env_step, carry0, blocks_key, reward_norm)
        next_eps = epsilon_at(state, jnp.maximum(state.epsilon * config.eps_decay, config.eps_min))
        state = state.replace(epsilon=next_eps.astype(jnp.float32), episodes=state.episodes + 1)
        episode_return = jnp.sum(jnp.where(traj.valid, traj.reward, 0.0))
        return state, episode_return, traj

    def run_segment(
        state: DDQNState, key: jax.Array, env_params: PyTree, reward_norm: jax.Array
    ) -> tuple[DDQNState, jax.Array, Trajectory]:
        """``max_steps`` transitions of a budget in transitions: episodes end and restart."""

        def env_step(carry, inp):
            ls, seg, ended_sum, ended = carry
            _, step_key = inp
            act_key, env_key, reset_key = jax.random.split(step_key, 3)
            action = act(ls.online_params, act_key, seg.obs, epsilon_at(ls, ls.epsilon))
            next_obs, next_env_state, reward, terminated, truncated, info = env.step(
                env_key, seg.env_state, action, env_params
            )
            valid = ls.total_steps < config.num_steps
            ls, fault = store(
                ls, seg.obs, action, reward, next_obs, terminated, valid, info["fault"]
            )
            time_limit = seg.episode_step + 1 >= max_steps
            ends = valid & (terminated | truncated | time_limit)
            ret = seg.episode_return + reward
            running = SegmentCarry(next_obs, next_env_state, seg.episode_step + 1, ret)
            fresh = new_episode(reset_key, env_params)
            new_seg = _select(valid, _select(ends, fresh, running), seg)
            out = Trajectory(
                obs=seg.obs, action=action, reward=reward, next_obs=next_obs,
                terminated=terminated, truncated=truncated | time_limit, valid=valid, fault=fault,
            )
            ended_sum = ended_sum + jnp.where(ends, ret, 0.0)
            return (ls, new_seg, ended_sum, ended + ends.astype(jnp.int32)), out

        carry0 = (state, state.segment, jnp.asarray(0.0, jnp.float32), jnp.asarray(0, jnp.int32))
        (state, seg, ended_sum, ended), traj = scan_blocks(env_step, carry0, key, reward_norm)
        state = state.replace(
            segment=seg,
            epsilon=epsilon_at(state, state.epsilon).astype(jnp.float32),
            episodes=state.episodes + ended,
        )
        # the mean return of the episodes that ended here; none (a masked tail): the running one's
        segment_return = jnp.where(ended > 0, ended_sum / jnp.maximum(ended, 1), seg.episode_return)
        return state, segment_return, traj

    run_unit = run_segment if config.num_steps else run_episode

    def train_units(
        state: DDQNState, key: jax.Array, env_params: PyTree, reward_norm: jax.Array, num: int
    ) -> tuple[DDQNState, jax.Array, Trajectory]:
        """``num`` (static) training episodes, or segments of ``max_steps`` transitions with a
        budget in transitions: the state, each unit's raw return (a segment's: the mean over the
        episodes that ended in it) and its transitions (leaves ``(num, max_steps, ...)``)."""
        reward_norm = jnp.asarray(reward_norm, jnp.float32)
        chex.assert_shape(reward_norm, (2,))

        def body(s, k):
            s, ret, traj = run_unit(s, k, env_params, reward_norm)
            return s, (ret, traj)

        state, (returns, traj) = jax.lax.scan(body, state, jax.random.split(key, num))
        return state, returns, traj

    def train(
        key: jax.Array, env_params: PyTree, reward_norm: jax.Array
    ) -> tuple[DDQNState, jax.Array, Trajectory]:
        """``init`` then the config's whole budget (:func:`num_units` episodes or segments)."""
        init_key, run_key = jax.random.split(key)
        state = init(init_key, env_params)
        return train_units(state, run_key, env_params, reward_norm, num_units(config, env))

    return DDQNTrainer(
        init=init,
        train_units=train_units,
        train=train,
        update=update,
        act=act,
        policy=policy,
        q_values=qv,
    )
