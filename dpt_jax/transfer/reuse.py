"""Return-aware choice over the batch's policies (DPT-BPR), in the spirit of Bayesian Policy Reuse
(Rosman et al. 2016) with the BNN as its signal model (Liu et al. 2023's transition variant).

The batch phase already holds candidate policies: pi held at each training latent ``w_j`` (and
at their mean) and each expert. The ``reuse`` stage measures the performance matrix: each
candidate's greedy return on each training instance (:class:`ReuseStage`). At test time
(:func:`dpt_jax.transfer.methods.dpt_bpr`) the BNN's likelihood of the transitions seen so far
at each training latent gives a posterior over the training instances, and the agent acts with
the candidate of the highest expected score ``sum_i p(i | data) S[i, c]``, re-chosen at every
re-fit. The latent that best fits the dynamics need not have the best policy
(docs/results.md#scaling-the-batch); the expectation over ``S`` asks which policy did well on
the instances like this one.

Scores ``S`` are per training instance, ``(R - R_random) / (R_best - R_random)`` with ``R_best``
the best candidate there: the scale the test phase is scored on, so an instance with large
returns (HIV spans 1e5 to 7e10) does not outweigh the others.
"""

from __future__ import annotations

import functools
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from dpt_jax.envs.core import Environment, rollout
from dpt_jax.learn import bnn, ddqn, policy
from dpt_jax.transfer.domain import Domain

PyTree = Any
FAULT_SCORE = -1.0
"""Score of a candidate whose episodes faulted on an instance: below the random policy's 0."""


@struct.dataclass
class ReuseStage:
    """Mean greedy returns of the batch's candidate policies on each training instance."""

    held: jax.Array
    """(N, N + 1): pi held at training latent ``w_j`` (the last column: their mean) on instance
    ``i``, acting greedily."""
    expert: jax.Array
    """(N, N): expert ``j`` acting greedily on instance ``i``."""
    random: jax.Array
    """(N,): the uniformly random policy on instance ``i``."""
    faults: jax.Array
    """(N, 2N + 1) bool: a candidate's episode on instance ``i`` faulted (held, then experts)."""


def candidate_returns(stage: ReuseStage) -> jax.Array:
    """``(N, 2N + 1)``: the held policies' returns, then the experts'."""
    return jnp.concatenate([stage.held, stage.expert], axis=1)


def candidate_scores(stage: ReuseStage) -> jax.Array:
    """``(N, 2N + 1)`` scores ``S[i, c]`` against the best candidate and random on instance
    ``i``, as the test phase scores (:func:`dpt_jax.transfer.scores.normalize`); a faulted pair
    scores :data:`FAULT_SCORE`. Where no candidate beats random the score is undefined and the
    row is 0: that instance does not tell the candidates apart."""
    returns = candidate_returns(stage)
    ok = ~stage.faults & jnp.isfinite(returns)
    best = jnp.max(jnp.where(ok, returns, -jnp.inf), axis=1, keepdims=True)
    span = best - stage.random[:, None]
    defined = jnp.isfinite(span) & (span > 0)
    scores = (returns - stage.random[:, None]) / jnp.where(defined, span, 1.0)
    return jnp.where(defined, jnp.where(ok, scores, FAULT_SCORE), 0.0)


def choose(log_lik: jax.Array, scores: jax.Array) -> jax.Array:
    """The candidate maximizing the expected score under the posterior ``softmax(log_lik)``
    over the training instances (uniform prior): ``argmax_c sum_i p(i) S[i, c]``."""
    posterior = jax.nn.softmax(log_lik)
    return jnp.argmax(posterior @ scores)


def measure(
    domain: Domain, key: jax.Array, art: Any, ddqn_cfg: ddqn.DDQNConfig, episodes: int
) -> ReuseStage:
    """The ``reuse`` stage: every candidate of ``art`` (a :class:`BatchArtifacts` with experts,
    BNN and distilled pi) on every training instance, ``episodes`` greedy episodes each, and
    the random policy's; one compiled call."""
    n = domain.num_train
    keys = jax.random.split(key, n * episodes).reshape(n, episodes)
    latents = art.bnn_state.latents
    ws = jnp.concatenate([latents, bnn.latent_mean(art.bnn_state)[None]], axis=0)
    held, expert, rand = _measure_fn(domain.env, ddqn_cfg)(
        art.distill.policy_state, ws, art.experts.q_params, keys, domain.train_params
    )
    (hr, hf), (er, ef), rr = held, expert, rand
    return ReuseStage(
        held=hr, expert=er, random=rr, faults=jnp.concatenate([hf, ef], axis=1)
    )


@functools.lru_cache(maxsize=16)
def _measure_fn(env: Environment, ddqn_cfg: ddqn.DDQNConfig):
    trainer = ddqn.make_train(ddqn_cfg, env)

    def mean_return(traj_return, fault):
        return jnp.mean(traj_return), jnp.any(fault)

    def per_instance(members, ws, q_params, keys, params):
        def held(w):
            act = lambda k, obs: policy.ensemble_act(members, obs, w)  # noqa: E731
            traj = jax.vmap(lambda k: rollout(env, act, k, params))(keys)
            return mean_return(traj.episode_return, traj.any_fault)

        def expert(qp):
            act = lambda k, obs: trainer.act(qp, k, obs, jnp.asarray(0.0))  # noqa: E731
            traj = jax.vmap(lambda k: rollout(env, act, k, params))(keys)
            return mean_return(traj.episode_return, traj.any_fault)

        def rand(k):
            pol = lambda kk, obs: jax.random.randint(kk, (), 0, env.num_actions)  # noqa: E731
            return rollout(env, pol, k, params).episode_return

        return jax.vmap(held)(ws), jax.vmap(expert)(q_params), jnp.mean(jax.vmap(rand)(keys))

    return jax.jit(jax.vmap(per_instance, in_axes=(None, None, None, 0, 0)))


def reuse_template(num_train: int) -> ReuseStage:
    """The structure and shapes of :func:`measure`'s output."""
    n = num_train
    f32 = lambda *shape: jax.ShapeDtypeStruct(shape, jnp.float32)  # noqa: E731
    return ReuseStage(
        held=f32(n, n + 1), expert=f32(n, n), random=f32(n),
        faults=jax.ShapeDtypeStruct((n, 2 * n + 1), jnp.bool_),
    )
