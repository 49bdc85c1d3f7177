"""Double DQN's settings and pure pieces: the Q-network, the Double-Q loss, ε-greedy and the
network's acting (:class:`GreedyAct`); ``ddqn.make_train`` composes them into a trainer.

Design notes: docs/design_notes/learn.md#dpt_jaxlearndouble_qpy
"""

from __future__ import annotations

import dataclasses
from typing import Any

import chex
import flax.linen as nn
import jax
import jax.numpy as jnp

from dpt_jax.envs.core import Environment
from dpt_jax.validation import check_choice, check_int, check_range, check_widths

PyTree = Any



@dataclasses.dataclass(frozen=True)
class DDQNConfig:
    """Hyperparameters of Double DQN (defaults: the DPT paper / HiP-MDP code)."""

    hidden: tuple[int, ...] = (256, 512)
    """Hidden layer widths of the ReLU Q-network (each >= 1)."""
    gamma: float = 0.99
    """Discount factor in [0, 1]."""
    learning_rate: float = 5e-4
    """Adam learning rate (> 0)."""
    max_grad_norm: float = 2.5
    """Global gradient-norm clip (> 0)."""
    tau: float = 0.005
    """Soft target update rate in (0, 1] (1 copies the online network; unused with
    ``target_every``)."""
    batch_size: int = 50
    """Minibatch size of one update (>= 1)."""
    updates_per_block: int = 5
    """Minibatch updates after every block of ``train_every`` env steps (>= 1)."""
    train_every: int = 10
    """Env steps per block (>= 1)."""
    learning_starts: int = 50
    """Valid env steps collected before updates start (>= 0; default one minibatch's worth)."""
    eps_start: float = 1.0
    """Initial exploration rate in [0, 1]."""
    eps_decay: float = 0.995
    """Multiplicative ε decay per episode in (0, 1]."""
    eps_min: float = 0.15
    """Floor of ε in [0, eps_start]."""
    num_episodes: int = 500
    """Episodes per instance run by ``train`` (>= 1; unused when ``num_steps > 0``)."""
    num_steps: int = 0
    """Env transitions per instance run by ``train`` (>= 0; 0: count ``num_episodes``)."""
    eps_anneal_steps: int = 0
    """Valid env steps over which ε falls linearly to ``eps_min`` (>= 0; 0: half of
    ``num_steps`` with a budget in transitions, else ε decays by ``eps_decay`` per episode)."""
    target_every: int = 0
    """Copy the online network to the target after every K-th update (>= 0; 0: soft ``tau``)."""
    buffer_capacity: int = 100_000
    """Replay capacity in transitions (>= 1; 500 HIV episodes of 200 steps fit exactly)."""
    normalize_rewards: bool = False
    """Learn from ``(r - mu)/sigma`` with the per-instance ``reward_norm``; raw rewards if False."""
    loss: str = "huber"
    """TD loss: "huber" (delta 1) or "mse" (half squared error)."""
    reward_transform: str = "none"
    """Applied to the (normalized) learning reward: "none", or "symlog" = sign(r)·log(1 + |r|)."""

    @property
    def anneal_steps(self) -> int:
        """The linear ε schedule's length in transitions (0: ε decays per episode)."""
        return self.eps_anneal_steps or self.num_steps // 2

    def __post_init__(self) -> None:
        object.__setattr__(self, "hidden", check_widths("hidden", self.hidden))
        check_range("gamma", self.gamma, 0.0, 1.0)
        check_range("learning_rate", self.learning_rate, 0.0, low_inclusive=False)
        check_range("max_grad_norm", self.max_grad_norm, 0.0, low_inclusive=False)
        check_range("tau", self.tau, 0.0, 1.0, low_inclusive=False)
        check_int("batch_size", self.batch_size, low=1)
        check_int("updates_per_block", self.updates_per_block, low=1)
        check_int("train_every", self.train_every, low=1)
        check_int("learning_starts", self.learning_starts, low=0)
        check_range("eps_start", self.eps_start, 0.0, 1.0)
        check_range("eps_decay", self.eps_decay, 0.0, 1.0, low_inclusive=False)
        check_range("eps_min", self.eps_min, 0.0, self.eps_start)
        check_int("num_episodes", self.num_episodes, low=1)
        check_int("num_steps", self.num_steps, low=0)
        check_int("eps_anneal_steps", self.eps_anneal_steps, low=0)
        check_int("target_every", self.target_every, low=0)
        check_int("buffer_capacity", self.buffer_capacity, low=1)
        if not isinstance(self.normalize_rewards, bool):
            raise ValueError(f"normalize_rewards must be a bool, got {self.normalize_rewards!r}")
        check_choice("reward_transform", self.reward_transform, ("none", "symlog"))
        check_choice("loss", self.loss, ("huber", "mse"))


class QNetwork(nn.Module):
    """ReLU MLP from the observation to one Q-value per action."""

    hidden: tuple[int, ...]
    num_actions: int

    @nn.compact
    def __call__(self, obs: jax.Array) -> jax.Array:
        x = obs.astype(jnp.float32)
        for i, width in enumerate(self.hidden):
            x = nn.relu(nn.Dense(width, name=f"hidden_{i}")(x))
        return nn.Dense(self.num_actions, name="q_head")(x)


def q_values(hidden: tuple[int, ...], net_params: PyTree, obs: jax.Array) -> jax.Array:
    """Q-values ``(..., num_actions)`` for observations ``(..., obs_dim)`` of a network of
    ``hidden`` widths."""
    num_actions = net_params["params"]["q_head"]["bias"].shape[-1]
    return QNetwork(tuple(hidden), num_actions).apply(net_params, obs)


def double_q_target(
    reward: jax.Array, discount: jax.Array, q_next_online: jax.Array, q_next_target: jax.Array
) -> jax.Array:
    """``r + discount·Q_target(s′, argmax_a Q_online(s′, a))`` for one transition."""
    chex.assert_rank([reward, discount, q_next_online, q_next_target], [0, 0, 1, 1])
    best = jnp.argmax(q_next_online)
    return reward + discount * q_next_target[best]


def td_loss(td: jax.Array, kind: str = "huber") -> jax.Array:
    """Huber (delta 1) or half squared error of a TD error."""
    if kind == "mse":
        return 0.5 * td**2
    abs_td = jnp.abs(td)
    quad = jnp.minimum(abs_td, 1.0)
    return 0.5 * quad**2 + (abs_td - quad)


def double_q_loss(
    q: jax.Array,
    action: jax.Array,
    reward: jax.Array,
    discount: jax.Array,
    q_next_online: jax.Array,
    q_next_target: jax.Array,
    kind: str = "huber",
) -> jax.Array:
    """Double-DQN loss of one transition; ``discount = γ·(1 − terminated)``. No gradient into the
    target."""
    chex.assert_rank([q, action], [1, 0])
    target = jax.lax.stop_gradient(double_q_target(reward, discount, q_next_online, q_next_target))
    return td_loss(target - q[action], kind)


def num_units(config: DDQNConfig, env: Environment) -> int:
    """Scan units ``train`` runs: episodes, or segments of ``env.max_steps`` transitions
    (rounded up) when the budget is in transitions."""
    if config.num_steps:
        return -(-config.num_steps // int(env.max_steps))
    return config.num_episodes


def epsilon_greedy(key: jax.Array, greedy_action: jax.Array, epsilon: Any, num_actions: int):
    """With probability ``epsilon`` a uniform action, else ``greedy_action`` (any shape, each
    entry drawn apart): every epsilon-greedy choice of the package."""
    explore_key, action_key = jax.random.split(key)
    random_action = jax.random.randint(action_key, jnp.shape(greedy_action), 0, num_actions)
    explore = jax.random.uniform(explore_key, jnp.shape(greedy_action)) < epsilon
    return jnp.where(explore, random_action, greedy_action).astype(jnp.int32)


@dataclasses.dataclass(frozen=True)
class GreedyAct:
    """``act(q_params, key, obs)``: a Q-network's (``hidden`` widths) greedy action,
    ``epsilon``-greedy; a value, so equal acts share one compiled player
    (:func:`dpt_jax.transfer.play.player`)."""

    hidden: tuple[int, ...]
    num_actions: int
    epsilon: float = 0.0

    def __call__(self, q_params: PyTree, key: jax.Array, obs: jax.Array) -> jax.Array:
        greedy = jnp.argmax(q_values(self.hidden, q_params, obs), axis=-1)
        return epsilon_greedy(key, greedy, self.epsilon, self.num_actions)
