"""Test-phase methods on a new instance's first episode: DPT, HiP-MDP, PCA, the oracle, random.

Design notes: docs/design_notes/transfer.md#dpt_jaxtransfermethodspy
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Iterable
from typing import Any

import jax
import jax.numpy as jnp

from dpt_jax import compile_cache
from dpt_jax.envs.core import Environment, Trajectory
from dpt_jax.learn import bnn, ddqn, pca, policy
from dpt_jax.transfer import play
from dpt_jax.transfer.batch_artifacts import BatchArtifacts
from dpt_jax.transfer.config import EvalConfig
from dpt_jax.transfer.episode import adaptive_episode, refit_latent, schedule_blocks
from dpt_jax.transfer.model_env import ModelEnv, ModelParams, ModelReward

PyTree = Any
EpisodeFn = Callable[[PyTree, jax.Array, PyTree], Trajectory]
"""``episode(artifacts, key, params) -> Trajectory``."""
Builder = Callable[..., EpisodeFn]
"""``build(env, cfg, bnn_cfg, ddqn_cfg, model_reward) -> EpisodeFn`` (:func:`episode_fn`'s
arguments)."""


@dataclasses.dataclass(frozen=True)
class Method:
    """A test-phase method: how its episode is built and how every run treats it."""

    build: Builder
    default: bool = True
    """Played by every run (False: only when named, e.g. ``variants --variant NAME``)."""
    scored: bool = True
    """A transfer method: scored against R_best, paired with DPT, in every table and figure
    (False: a reference, the oracle and random)."""
    color: str | None = None
    """Its colour in every figure (None: one fixed by its name)."""
    line: str = "-"
    """Its line style in the figures."""


def register(name: str, method: Method) -> None:
    """Add ``method`` as ``name`` (a ValueError if the name is taken)."""
    if name in REGISTRY:
        raise ValueError(f"method {name!r} is already registered")
    REGISTRY[name] = method


def names(include: Iterable[str] | None = None) -> tuple[str, ...]:
    """The registered methods of ``include`` (default: every one that plays by default), in the
    registry's order; a ValueError naming any unknown one."""
    if include is None:
        return tuple(m for m, e in REGISTRY.items() if e.default)
    include = tuple(include)
    unknown = sorted(set(include) - set(REGISTRY))
    if unknown:
        raise ValueError(f"unknown method(s) {unknown}; expected one of {tuple(REGISTRY)}")
    return tuple(m for m in REGISTRY if m in include)


def scored(include: Iterable[str]) -> tuple[str, ...]:
    """The scored methods of ``include``, in the registry's order."""
    return tuple(m for m in names(include) if REGISTRY[m].scored)


def _from_trajectory(traj: Trajectory) -> Trajectory:
    """A rollout as a method's episode: faults only on valid steps, as ``adaptive_episode``'s."""
    return traj.replace(fault=traj.fault & traj.valid)


def held_latents(bnn_state: bnn.BNNState) -> jax.Array:
    """The latents pi is held at by the diagnostics: each training ``w_n``, then their mean
    (where ``w_b`` starts), shape (n + 1, k)."""
    return jnp.concatenate([bnn_state.latents, bnn.latent_mean(bnn_state)[None]], axis=0)


def distilled_act(env: Environment, epsilon: float, members: policy.PolicyState):
    """``act(w, key, obs)``: the distilled members' greedy action at ``w``, epsilon-greedy
    (:class:`~dpt_jax.transfer.play.Distilled` with the members fixed)."""
    held = play.Distilled(epsilon, env.num_actions)
    return lambda w, key, obs: held((members, w), key, obs)


def dpt(env: Environment, cfg: EvalConfig, bnn_cfg: bnn.BNNConfig) -> EpisodeFn:
    """DPT: act with the distilled ``pi(s, w_b)``, re-fitting ``w_b`` on schedule."""

    def dpt_episode(art: BatchArtifacts, key, params):
        act = distilled_act(env, cfg.epsilon, art.distill.policy_state)

        def adapt(w, k, seen):
            return refit_latent(k, cfg, bnn_cfg, art.bnn_state, seen, w)

        w0 = bnn.latent_mean(art.bnn_state)
        result, _ = adaptive_episode(
            env, key, params, w0, act, adapt, cfg.update_every, cfg.max_updates
        )
        return result

    return dpt_episode


def robust_method(env: Environment, ddqn_cfg: ddqn.DDQNConfig) -> EpisodeFn:
    """The robust baseline: its one latent-free DDQN (``art.robust``), greedy throughout."""
    greedy_play = play.episode(env, ddqn.GreedyAct(ddqn_cfg.hidden, env.num_actions))

    def robust_episode(art: BatchArtifacts, key, params):
        return _from_trajectory(greedy_play(art.robust.q_params, key, params))

    return robust_episode


def pca_method(env: Environment, cfg: EvalConfig) -> EpisodeFn:
    """PCA baseline: ``w_PCA`` from the mean state change per action seen so far."""

    def pca_episode(art: BatchArtifacts, key, params):
        emb = art.pca.embedding
        act = distilled_act(env, cfg.epsilon, art.pca.policy_state)

        def adapt(w, k, seen):
            psi = pca.transition_features(
                seen.obs, seen.action, seen.next_obs, seen.valid, env.num_actions
            )
            return pca.project(emb, psi)

        w0 = jnp.mean(art.pca.latents, axis=0)
        result, _ = adaptive_episode(env, key, params, w0, act, adapt, *cfg.pca_schedule())
        return result

    return pca_episode


def hipmdp_cost(env: Environment, cfg: EvalConfig) -> tuple[int, int]:
    """``(plans, model_steps)`` of one HiP-MDP first episode, fixed before it runs: a plan before
    the first step and one after every adaptive block, each ``hipmdp_ddqn.num_episodes``
    simulated episodes of ``env.max_steps`` steps on the BNN (a DDQN update per block of them)."""
    blocks, _ = schedule_blocks(env.max_steps, cfg.update_every, cfg.max_updates)
    plans = 1 + blocks
    return plans, plans * cfg.hipmdp_ddqn.num_episodes * env.max_steps


def hipmdp(
    env: Environment, cfg: EvalConfig, bnn_cfg: bnn.BNNConfig, model_reward: ModelReward
) -> EpisodeFn:
    """HiP-MDP baseline: re-train a DDQN on BNN rollouts after every ``w_b`` update."""
    model = ModelEnv(env, bnn_cfg, model_reward, num_samples=cfg.hipmdp_model_samples)
    trainer = ddqn.make_train(cfg.hipmdp_ddqn, model)
    sim_episodes = cfg.hipmdp_ddqn.num_episodes

    def hipmdp_episode(art: BatchArtifacts, key, params):
        bnn_state = art.bnn_state
        # Rewards on the model are standardized like the experts' (mean of the training ones).
        reward_norm = jnp.mean(art.experts.reward_norm, axis=0)

        def plan(q_state, k, w):
            q_state, _, _ = trainer.train_units(
                q_state, k, ModelParams(bnn_state=bnn_state, w=w), reward_norm, sim_episodes
            )
            return q_state

        def act(astate, k, obs):
            _, q_state = astate
            greedy = jnp.argmax(trainer.q_values(q_state.online_params, obs), axis=-1)
            return ddqn.epsilon_greedy(k, greedy, cfg.epsilon, env.num_actions)

        def adapt(astate, k, seen):
            w, q_state = astate
            infer_key, plan_key = jax.random.split(k)
            w = refit_latent(infer_key, cfg, bnn_cfg, bnn_state, seen, w)
            return w, plan(q_state, plan_key, w)

        init_key, plan_key, run_key = jax.random.split(key, 3)
        w0 = bnn.latent_mean(bnn_state)
        q_state = trainer.init(init_key, ModelParams(bnn_state=bnn_state, w=w0))
        q_state = plan(q_state, plan_key, w0)
        result, _ = adaptive_episode(
            env, run_key, params, (w0, q_state), act, adapt, cfg.update_every, cfg.max_updates
        )
        return result

    return hipmdp_episode


def greedy(env: Environment, config: ddqn.DDQNConfig) -> EpisodeFn:
    """A fixed greedy DDQN whose artifacts are its Q-network (the oracle, the experts)."""
    greedy_play = play.episode(env, ddqn.GreedyAct(config.hidden, env.num_actions))

    def greedy_episode(q_params, key, params):
        return _from_trajectory(greedy_play(q_params, key, params))

    return greedy_episode


def random_method(env: Environment) -> EpisodeFn:
    """Uniformly random actions (its artifacts are ignored)."""

    random_play = play.episode(env, play.Uniform(env.num_actions))

    def random_episode(art, key, params):
        return _from_trajectory(random_play(art, key, params))

    return random_episode


def episode_fn(
    method: str,
    env: Environment,
    cfg: EvalConfig,
    bnn_cfg: bnn.BNNConfig,
    ddqn_cfg: ddqn.DDQNConfig,
    model_reward: ModelReward,
) -> EpisodeFn:
    """The episode function of ``method``, built once per (method, environment, settings): the
    same object serves every seed, batch and panel, so its jitted forms compile once per shape.
    ``ddqn_cfg`` is the oracle's (its networks' shape, the experts' and the robust DDQN's too)."""
    if method not in REGISTRY:
        raise ValueError(f"unknown method {method!r}; expected one of {tuple(REGISTRY)}")
    return _built(REGISTRY[method], env, cfg, bnn_cfg, ddqn_cfg, model_reward)


@compile_cache.builder
def _built(method: Method, *args: Any) -> EpisodeFn:
    return method.build(*args)


REGISTRY: dict[str, Method] = {
    "DPT": Method(lambda env, cfg, bnn_cfg, ddqn_cfg, reward: dpt(env, cfg, bnn_cfg),
                  color="#2ca02c"),
    "HiP-MDP": Method(lambda env, cfg, bnn_cfg, ddqn_cfg, reward: hipmdp(env, cfg, bnn_cfg, reward),
                      color="#ff7f0e"),
    "PCA": Method(lambda env, cfg, bnn_cfg, ddqn_cfg, reward: pca_method(env, cfg),
                  color="#1f77b4"),
    "robust": Method(lambda env, cfg, bnn_cfg, ddqn_cfg, reward: robust_method(env, ddqn_cfg),
                     color="#9467bd"),
    "oracle": Method(lambda env, cfg, bnn_cfg, ddqn_cfg, reward: greedy(env, ddqn_cfg),
                     scored=False, color="#000000", line="--"),
    "random": Method(lambda env, cfg, bnn_cfg, ddqn_cfg, reward: random_method(env),
                     scored=False, color="#7f7f7f", line=":"),
}
"""Every test-phase method by name, in results.json's order (:func:`register` adds one): the one
table the test phase, the scores, the reports, the figures and ``variants`` read."""

