"""Return-aware choice over the batch's policies (DPT-BPR), in the spirit of Bayesian Policy Reuse
(Rosman et al. 2016) with the BNN as its signal model (Liu et al. 2023's transition variant).

Design notes: docs/design_notes/transfer.md#dpt_jaxtransferreusepy
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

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


def reuse_template(num_train: int) -> ReuseStage:
    """The structure and shapes of :func:`measure`'s output."""
    n = num_train
    f32 = lambda *shape: jax.ShapeDtypeStruct(shape, jnp.float32)  # noqa: E731
    return ReuseStage(
        held=f32(n, n + 1), expert=f32(n, n), random=f32(n),
        faults=jax.ShapeDtypeStruct((n, 2 * n + 1), jnp.bool_),
    )
