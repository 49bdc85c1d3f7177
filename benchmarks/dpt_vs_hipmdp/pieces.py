"""The pieces of DPT's and HiP-MDP's first episodes, each a pure function timed on its own.

Design notes: docs/design_notes/benchmarks.md#benchmarksdpt_vs_hipmdppiecespy
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp

from dpt_jax.envs.core import Environment, Trajectory, rollout
from dpt_jax.learn import bnn, ddqn, policy
from dpt_jax.transfer import methods
from dpt_jax.transfer.batch import BatchArtifacts
from dpt_jax.transfer.config import TransferConfig
from dpt_jax.transfer.domain import Domain
from dpt_jax.transfer.episode import SeenTransitions
from dpt_jax.transfer.model_env import ModelEnv, ModelParams


def seen_masks(valid: jax.Array, update_every: int, blocks: int) -> jax.Array:
    """``(blocks, rows)``: the rows ``SeenTransitions.valid`` holds at each update."""
    t = jnp.arange(valid.shape[0])
    limits = (jnp.arange(blocks) + 1) * update_every
    return (t[None, :] < limits[:, None]) & valid[None, :]


def pi_episode(env: Environment, art: BatchArtifacts, key: jax.Array, params: Any) -> Trajectory:
    """Realistic transitions: one episode of ``pi(s, w0)`` (greedy) in the instance ``params``."""
    w0 = bnn.latent_mean(art.bnn_state)
    act = lambda k, o: policy.ensemble_act(art.distill.policy_state, o, w0)  # noqa: E731
    return jax.jit(lambda a, k: rollout(env, act, k, params))(art, key)


def dpt_pieces(env: Environment, cfg: TransferConfig, params: Any) -> dict[str, Callable]:
    """``latent_inference(art, key, obs, action, next_obs, masks)`` (one re-fit per mask row,
    warm started, as the episode's), ``acting(art, key, obs)`` (pi epsilon-greedy at ``w0`` on
    each observation in turn) and ``environment(key, actions)`` (the instance stepped)."""
    e, bnn_cfg = cfg.eval, cfg.batch.bnn

    def latent_inference(art, key, obs, action, next_obs, masks):
        def one(w, inp):
            k, m = inp
            seen = SeenTransitions(obs=obs, action=action, next_obs=next_obs, valid=m)
            return methods.refit_latent(k, e, bnn_cfg, art.bnn_state, seen, w), None

        w0 = bnn.latent_mean(art.bnn_state)
        return jax.lax.scan(one, w0, (jax.random.split(key, masks.shape[0]), masks))[0]

    def acting(art, key, obs):
        act = methods.distilled_act(env, e.epsilon, art.distill.policy_state)
        w0 = bnn.latent_mean(art.bnn_state)

        def one(_, inp):
            return None, act(w0, *inp)

        return jax.lax.scan(one, None, (jax.random.split(key, obs.shape[0]), obs))[1]

    def environment(key, actions):
        reset_key, step_key = jax.random.split(key)
        obs, state = env.reset(reset_key, params)

        def one(carry, inp):
            obs, state, reward, *_ = env.step(inp[0], carry[1], inp[1], params)
            return (obs, state), reward

        steps = jax.random.split(step_key, actions.shape[0])
        return jax.lax.scan(one, (obs, state), (steps, actions))[1]

    return {"latent_inference": latent_inference, "acting": acting, "environment": environment}


class HipmdpPieces:
    """One HiP-MDP plan and its pieces on the BNN model at ``w0``, as in
    :func:`dpt_jax.transfer.methods.hipmdp`."""

    def __init__(self, domain: Domain, cfg: TransferConfig):
        e = cfg.eval
        self.ddqn_cfg = e.hipmdp_ddqn
        model = ModelEnv(
            domain.env, cfg.batch.bnn, domain.model_reward, num_samples=e.hipmdp_model_samples
        )
        self.trainer = ddqn.make_train(e.hipmdp_ddqn, model)
        self.episodes = e.hipmdp_ddqn.num_episodes
        blocks_per_episode = -(-model.max_steps // e.hipmdp_ddqn.train_every)
        self.num_updates = self.episodes * blocks_per_episode * e.hipmdp_ddqn.updates_per_block
        """The plan's DDQN updates: every block's are computed (masked when inactive)."""
        self.model = model

    @staticmethod
    def _model(art: BatchArtifacts) -> tuple[ModelParams, jax.Array]:
        w0 = bnn.latent_mean(art.bnn_state)
        return ModelParams(bnn_state=art.bnn_state, w=w0), jnp.mean(art.experts.reward_norm, 0)

    def init(self, art: BatchArtifacts, key: jax.Array):
        """A fresh Q-network state on the model (the episode's before its first plan)."""
        return jax.jit(self.trainer.init)(key, self._model(art)[0])

    def plan(self, art, q_state, key):
        """``trainer.train_units`` for the plan's simulated-episode count."""
        mparams, norm = self._model(art)
        return self.trainer.train_units(q_state, key, mparams, norm, self.episodes)[0]

    def bnn_rollouts(self, art, q_params, key):
        """The plan's simulated episodes, epsilon-greedy at ``eps_min``, without learning."""
        mparams, _ = self._model(art)
        eps = jnp.float32(self.ddqn_cfg.eps_min)
        act = lambda k, o: self.trainer.act(q_params, k, o, eps)  # noqa: E731

        def one(_, k):
            return None, rollout(self.model, act, k, mparams).reward.sum()

        return jax.lax.scan(one, None, jax.random.split(key, self.episodes))[1]

    def ddqn_updates(self, art, q_state, key):
        """The plan's minibatch updates alone, on a buffer a plan filled."""
        _, norm = self._model(art)

        def one(s, k):
            return self.trainer.update(s, k, norm)[0], None

        return jax.lax.scan(one, q_state, jax.random.split(key, self.num_updates))[0]
