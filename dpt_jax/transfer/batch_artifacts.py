"""What the batch phase hands the test phase: each stage's output and :class:`BatchArtifacts`,
a pytree of arrays (a module of its own, so the test-phase code imports it without the batch
phase's training code)."""

from __future__ import annotations

from typing import Any

import jax
from flax import struct

from dpt_jax.learn import bnn, pca, policy
from dpt_jax.transfer.robust import RobustStage

PyTree = Any


@struct.dataclass
class ExpertStage:
    """Stage 1's output: the experts and what the later stages need of the batch D."""

    q_params: PyTree
    episode_returns: jax.Array
    reward_norm: jax.Array
    bnn_data: bnn.TransitionData
    psi: jax.Array
    faults: jax.Array
    train_seconds: jax.Array


@struct.dataclass
class DistillStage:
    """Stage 3's output."""

    policy_state: policy.PolicyState
    """The distilled members, stacked (leading axis ``distill_members``; ``stack_trees``)."""
    accuracy: jax.Array


@struct.dataclass
class PCAStage:
    """Stage 4's output."""

    embedding: pca.PCAEmbedding
    latents: jax.Array
    policy_state: policy.PolicyState
    """The distilled members of pi_PCA, stacked like :attr:`DistillStage.policy_state`."""
    accuracy: jax.Array


@struct.dataclass
class BatchArtifacts:
    """Everything the test phase needs from the batch phase: a pytree of arrays, passed to the
    test-phase methods as an argument (:mod:`dpt_jax.transfer.methods`)."""

    experts: ExpertStage
    bnn_state: bnn.BNNState
    distill: DistillStage
    pca: PCAStage
    robust: RobustStage
