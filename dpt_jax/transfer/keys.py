"""The one derivation of every stage's random key from the pipeline seed.

Design notes: docs/design_notes/transfer.md#dpt_jaxtransferkeyspy
"""

from __future__ import annotations

import jax
from flax import struct

PANEL_STREAM = 1
"""``fold_in`` index of the panel's oracle and test keys (the default test set uses the keys)."""
PREFLIGHT_STREAM = 1
"""``fold_in`` index of the experts' pre-flight check from the experts' key (a branch of its
own: the stages' keys and numbers are those of a run without the check)."""
ROBUST_STREAM = 2
"""``fold_in`` index of the robust baseline's training from the experts' key."""


@struct.dataclass
class BatchKeys:
    """One key per batch-phase stage."""

    experts: jax.Array
    bnn: jax.Array
    rollouts: jax.Array
    distill: jax.Array
    pca: jax.Array


@struct.dataclass
class ExpertKeys:
    """The keys of one :func:`dpt_jax.transfer.experts.train_experts` call."""

    reward_norm: jax.Array
    init: jax.Array
    train: jax.Array
    subsample: jax.Array


@struct.dataclass
class OracleKeys:
    """The keys of one oracle training (:func:`dpt_jax.transfer.oracle.train_oracle`)."""

    train: jax.Array
    """Its DDQNs (split as :func:`expert_keys`)."""
    warm: jax.Array
    """The episodes scoring each expert as a warm start."""
    select: jax.Array
    """The episodes choosing among its starts."""


@struct.dataclass
class EvalKeys:
    """The keys of one test set: its oracle and its test phase (runs and diagnostics)."""

    oracle: jax.Array
    test: jax.Array


@struct.dataclass
class StageKeys:
    """Every key of one pipeline seed."""

    root: jax.Array
    batch: BatchKeys
    default: EvalKeys
    """The default test instances."""
    panel: EvalKeys
    """The panel (other test instances of the same family and batch)."""


def batch_keys(key: jax.Array) -> BatchKeys:
    """The batch phase's stage keys from its key."""
    return BatchKeys(*jax.random.split(key, 5))


def expert_keys(key: jax.Array) -> ExpertKeys:
    """The keys of one experts' (or oracle's) training from its key."""
    return ExpertKeys(*jax.random.split(key, 4))


def oracle_keys(key: jax.Array) -> OracleKeys:
    """The keys of one oracle training from its key."""
    return OracleKeys(*jax.random.split(key, 3))


def stage_keys(seed: int) -> StageKeys:
    """Every stage key of the pipeline seeded with ``seed``."""
    root = jax.random.key(seed)
    batch, oracle, test = jax.random.split(root, 3)
    return StageKeys(
        root=root,
        batch=batch_keys(batch),
        default=EvalKeys(oracle=oracle, test=test),
        panel=EvalKeys(
            oracle=jax.random.fold_in(oracle, PANEL_STREAM),
            test=jax.random.fold_in(test, PANEL_STREAM),
        ),
    )


def preflight_key(batch: BatchKeys) -> jax.Array:
    """The experts' pre-flight check (:mod:`dpt_jax.transfer.preflight`) from the batch keys."""
    return jax.random.fold_in(batch.experts, PREFLIGHT_STREAM)


def robust_key(batch: BatchKeys) -> jax.Array:
    """The robust baseline's training (:mod:`dpt_jax.transfer.robust`) from the batch keys."""
    return jax.random.fold_in(batch.experts, ROBUST_STREAM)


def run_keys(key: jax.Array, num_test: int, runs: int) -> jax.Array:
    """The test phase's ``(num_test, runs)`` episode keys from a test set's key."""
    return jax.random.split(key, num_test * runs).reshape(num_test, runs)


def fidelity_keys(key: jax.Array, num_actions: int, n: int, episodes: int) -> jax.Array:
    """The experts' checks: ``(n, episodes)`` keys of pi's fidelity episodes (the branch
    ``fold_in(key, num_actions)``, kept where it was when the branches below it drew the
    checks' constant-action episodes, so pi's fidelity numbers did not change)."""
    return jax.random.split(jax.random.fold_in(key, num_actions), n * episodes).reshape(
        n, episodes
    )
