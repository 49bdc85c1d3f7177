"""Test-phase methods on a new instance's first episode: DPT, HiP-MDP, PCA, oracle and random.

Each ``make_*`` returns a pure function ``episode(key, params) -> EpisodeResult`` for one new
instance (vmappable over keys and instances; jit it once and call it for every run). All adaptive
methods share the schedule of :func:`dpt_jax.transfer.episode.adaptive_episode`.

- DPT: ``w_b`` starts at the mean of the training ``w_n``; act with ``pi(s, w_b)``; every
  ``update_every`` transitions re-fit ``w_b`` (posterior fixed), starting from the current ``w_b``
  or, with ``infer_multistart``, from whichever of it and the training ``w_n`` fits the
  transitions best.
- DPT-select (an option, not the paper's): DPT's re-fits, with pi acting at whichever of the
  fitted ``w_b`` and the training ``w_n`` scores the best return of pi in the BNN model.
- HiP-MDP: the same ``w_b`` updates; before the first action and after each update, train a DDQN
  (warm-started, ``hipmdp_ddqn.num_episodes`` simulated BNN episodes) and act with it greedily.
- PCA: after each block, ``psi_b`` from the transitions so far, ``w_PCA = project(psi_b)``; act with
  ``pi_PCA(s, w_PCA)``; starts at the mean training ``w_PCA``.
- Oracle: a DDQN trained on the test instance itself with the batch budget (see
  :func:`dpt_jax.transfer.training.train_experts`), acting greedily.
- Random: uniform actions.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp

from dpt_jax.envs.core import Environment, rollout
from dpt_jax.learn import bnn, ddqn, pca, policy
from dpt_jax.transfer.config import TransferConfig
from dpt_jax.transfer.episode import EpisodeResult, adaptive_episode, epsilon_greedy
from dpt_jax.transfer.model_env import ModelEnv, ModelParams, ModelReward
from dpt_jax.transfer.training import BatchArtifacts

PyTree = Any
EpisodeFn = Callable[[jax.Array, PyTree], EpisodeResult]


def _from_trajectory(traj) -> EpisodeResult:
    return EpisodeResult(
        reward=traj.reward,
        action=traj.action,
        obs=traj.obs,
        valid=traj.valid,
        fault=traj.fault & traj.valid,
    )


def refit_latent(key, cfg: TransferConfig, bnn_state, seen, w) -> jax.Array:
    """One test-phase w_b re-fit on the transitions seen so far (posterior fixed), warm-started at
    ``w`` (or, with ``cfg.infer_multistart``, from the best of it and the training latents)."""
    return bnn.infer_latent(
        key, cfg.bnn, bnn_state, seen.obs, seen.action, seen.next_obs, seen.valid, w,
        cfg.infer_steps, candidates=bnn_state.latents if cfg.infer_multistart else None,
    )


def distilled_act(env: Environment, cfg: TransferConfig, members: policy.PolicyState):
    """``act(w, key, obs)``: the distilled members' greedy action at ``w``, epsilon-greedy."""

    def act(w, key, obs):
        greedy = policy.ensemble_act(members, obs, w)
        return epsilon_greedy(key, greedy, cfg.test_epsilon, env.num_actions)

    return act


def make_dpt(env: Environment, art: BatchArtifacts, cfg: TransferConfig) -> EpisodeFn:
    """DPT: act with the distilled ``pi(s, w_b)``, re-fitting ``w_b`` on schedule."""
    bnn_state, pol = art.bnn_state, art.distill.policy_state

    act = distilled_act(env, cfg, pol)

    def adapt(w, key, seen):
        return refit_latent(key, cfg, bnn_state, seen, w)

    def episode(key, params):
        w0 = bnn.latent_mean(bnn_state)
        result, _ = adaptive_episode(
            env, key, params, w0, act, adapt, cfg.update_every, cfg.max_updates
        )
        return result

    return episode


def model_returns(
    bnn_state: bnn.BNNState,
    members: policy.PolicyState,
    model_reward: ModelReward,
    weights: PyTree,
    obs0: jax.Array,
    w_dyn: jax.Array,
    candidates: jax.Array,
    horizon: int,
) -> jax.Array:
    """Return of ``pi(s, w_c)`` for each row of ``candidates`` over ``horizon`` model steps.

    The model is the mean next observation of the sampled networks ``weights`` (from
    :func:`dpt_jax.learn.bnn.weights_from_noise`) at latent ``w_dyn``, from ``obs0``; an
    episode stops adding reward once the model reward says terminated or a prediction is not
    finite. Returns ``(C,)``.
    """

    def one(w_pol):
        def step(carry, _):
            obs, ret, alive = carry
            a = policy.ensemble_act(members, obs, w_pol)
            out = bnn.forward(weights, bnn.make_inputs(bnn_state, obs, a, w_dyn))
            next_obs = obs + jnp.mean(out * bnn_state.delta_std + bnn_state.delta_mean, axis=0)
            reward, terminated = model_reward(obs, a, next_obs)
            ok = jnp.all(jnp.isfinite(next_obs)) & jnp.isfinite(reward)
            ret = ret + jnp.where(alive & ok, reward, 0.0)
            alive = alive & ok & ~terminated
            return (jnp.where(ok, next_obs, obs), ret, alive), None

        init = (obs0, jnp.asarray(0.0, jnp.float32), jnp.asarray(True))
        (_, ret, _), _ = jax.lax.scan(step, init, None, length=horizon)
        return ret

    return jax.vmap(one)(candidates)


def make_dpt_select(
    env: Environment, art: BatchArtifacts, cfg: TransferConfig, model_reward: ModelReward
) -> EpisodeFn:
    """DPT-select: DPT's ``w_b`` re-fits, but pi acts at the latent with the best model return.

    After each re-fit, every candidate policy latent (the fitted ``w_b`` and each training
    ``w_n``) is scored by the return of ``pi(s, w_c)`` in the BNN model from the current
    observation for ``cfg.select_horizon`` steps (0: the episode's length), the model's
    dynamics held at the fitted ``w_b``; ``cfg.hipmdp_model_samples`` networks drawn once per
    re-fit are shared by every candidate and step (common random numbers). The closest dynamics
    need not give the best policy latent (docs/results.md#scaling-the-batch). Not the paper's
    method: a named option beside DPT.
    """
    bnn_state, pol = art.bnn_state, art.distill.policy_state
    act = lambda astate, key, obs: distilled_act(env, cfg, pol)(astate[1], key, obs)  # noqa: E731
    horizon = cfg.select_horizon or env.max_steps
    k = cfg.hipmdp_model_samples

    def adapt(astate, key, seen):
        w_fit, _ = astate
        fit_key, model_key = jax.random.split(key)
        w_fit = refit_latent(fit_key, cfg, bnn_state, seen, w_fit)
        noise = bnn.sample_noise(model_key, bnn_state.posterior, k)
        weights = bnn.weights_from_noise(cfg.bnn, bnn_state.posterior, noise)
        rows = jnp.arange(seen.valid.shape[0])
        last = jnp.max(jnp.where(seen.valid, rows, 0))  # the newest transition: its next_obs
        candidates = jnp.concatenate([w_fit[None], bnn_state.latents], axis=0)
        returns = model_returns(
            bnn_state, pol, model_reward, weights, seen.next_obs[last], w_fit, candidates,
            horizon,
        )
        return w_fit, candidates[jnp.argmax(returns)]

    def episode(key, params):
        w0 = bnn.latent_mean(bnn_state)
        result, _ = adaptive_episode(
            env, key, params, (w0, w0), act, adapt, cfg.update_every, cfg.max_updates
        )
        return result

    return episode


def make_pca(env: Environment, art: BatchArtifacts, cfg: TransferConfig) -> EpisodeFn:
    """PCA baseline: ``w_PCA`` from the mean state change per action seen so far."""
    emb, pol = art.pca.embedding, art.pca.policy_state

    act = distilled_act(env, cfg, pol)

    def adapt(w, key, seen):
        psi = pca.transition_features(
            seen.obs, seen.action, seen.next_obs, seen.valid, env.num_actions
        )
        return pca.project(emb, psi)

    def episode(key, params):
        w0 = jnp.mean(art.pca.latents, axis=0)
        result, _ = adaptive_episode(
            env, key, params, w0, act, adapt, cfg.update_every, cfg.max_updates
        )
        return result

    return episode


def make_hipmdp(
    env: Environment, art: BatchArtifacts, cfg: TransferConfig, model_reward: ModelReward
) -> EpisodeFn:
    """HiP-MDP baseline: re-train a DDQN on BNN rollouts after every ``w_b`` update."""
    bnn_state = art.bnn_state
    model = ModelEnv(env, cfg.bnn, model_reward, num_samples=cfg.hipmdp_model_samples)
    trainer = ddqn.make_train(cfg.hipmdp_ddqn, model)
    # Rewards on the model are standardized like the experts' (mean of the training instances).
    reward_norm = jnp.mean(art.experts.reward_norm, axis=0)
    sim_episodes = cfg.hipmdp_ddqn.num_episodes

    def plan(q_state, key, w):
        q_state, _, _ = trainer.train_episodes(
            q_state, key, ModelParams(bnn_state=bnn_state, w=w), reward_norm, sim_episodes
        )
        return q_state

    def act(astate, key, obs):
        _, q_state = astate
        greedy = trainer.act(q_state.online_params, key, obs, jnp.asarray(0.0))
        return epsilon_greedy(key, greedy, cfg.test_epsilon, env.num_actions)

    def adapt(astate, key, seen):
        w, q_state = astate
        infer_key, plan_key = jax.random.split(key)
        w = refit_latent(infer_key, cfg, bnn_state, seen, w)
        return w, plan(q_state, plan_key, w)

    def episode(key, params):
        init_key, plan_key, run_key = jax.random.split(key, 3)
        w0 = bnn.latent_mean(bnn_state)
        q_state = trainer.init(init_key, ModelParams(bnn_state=bnn_state, w=w0))
        q_state = plan(q_state, plan_key, w0)
        result, _ = adaptive_episode(
            env, run_key, params, (w0, q_state), act, adapt, cfg.update_every, cfg.max_updates
        )
        return result

    return episode


def make_greedy(env: Environment, config: ddqn.DDQNConfig, q_params: PyTree) -> EpisodeFn:
    """A fixed greedy DDQN (the oracle, with ``q_params`` trained on the test instance)."""
    trainer = ddqn.make_train(config, env)

    def episode(key, params):
        pol = lambda k, obs: trainer.act(q_params, k, obs, jnp.asarray(0.0))  # noqa: E731
        return _from_trajectory(rollout(env, pol, key, params))

    return episode


def make_random(env: Environment) -> EpisodeFn:
    """Uniformly random actions."""

    def episode(key, params):
        pol = lambda k, obs: jax.random.randint(k, (), 0, env.num_actions)  # noqa: E731
        return _from_trajectory(rollout(env, pol, key, params))

    return episode


def make_constant(env: Environment, action: int | jax.Array) -> EpisodeFn:
    """Always the same action (for the best-constant-policy reference); ``action`` may be traced,
    so one compiled call can vmap over every action."""

    def episode(key, params):
        pol = lambda k, obs: jnp.asarray(action, jnp.int32)  # noqa: E731
        return _from_trajectory(rollout(env, pol, key, params))

    return episode
