"""What each stage reads: the batch stages' slices of the configuration and the domain's views.

Design notes: docs/design_notes/transfer.md#dpt_jaxtransferstagespy
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax

from dpt_jax.transfer.config import BatchConfig
from dpt_jax.transfer.domain import Domain

BATCH_STAGES = ("experts", "bnn", "distill", "pca", "robust")
"""The batch phase's stages, in training order."""

STAGE_FIELDS = {
    "experts": ("ddqn", "expert_snapshot_episodes", "bnn_max_transitions"),
    "bnn": ("bnn",),
    "distill": (
        "ddqn", "bnn", "policy", "expert_rollout_episodes", "expert_rollout_epsilon",
        "distill_members", "dagger_rounds", "dagger_episodes", "dagger_steps", "dagger_epsilon",
    ),
    "pca": (
        "ddqn", "policy", "expert_rollout_episodes", "expert_rollout_epsilon", "distill_members",
        "dagger_rounds", "dagger_episodes", "dagger_steps", "dagger_epsilon", "pca_components",
    ),
    "robust": ("ddqn", "expert_snapshot_episodes"),
}
"""What each batch stage reads of :class:`BatchConfig`: its compute is handed a
:class:`ConfigSlice` of exactly these fields, and its key hashes that slice."""


class ConfigSlice:
    """A stage's view of a configuration: the named fields and nothing else, so a stage cannot
    read a field its key omits (an AttributeError names the stage and the field)."""

    def __init__(self, stage: str, source: Any, names: tuple[str, ...]) -> None:
        self._stage = stage
        self._values = {n: getattr(source, n) for n in names}

    def __getattr__(self, name: str) -> Any:
        values = self.__dict__.get("_values", {})
        if name in values:
            return values[name]
        raise AttributeError(
            f"stage {self.__dict__.get('_stage')!r} does not read {name!r}: add it to "
            "STAGE_FIELDS in dpt_jax/transfer/stages.py (its key then hashes it too)"
        )

    def cache_identity(self) -> dict[str, Any]:
        """The fields it holds: what the stage's key hashes."""
        return dict(self._values)


def stage_slices(config: BatchConfig) -> dict[str, ConfigSlice]:
    """Each batch stage's slice of ``config`` (:data:`STAGE_FIELDS`)."""
    return {stage: ConfigSlice(stage, config, names) for stage, names in STAGE_FIELDS.items()}


def batch_view(domain: Domain) -> Domain:
    """``domain`` as the batch phase sees it: the training instances, no test instance and no
    model reward (a batch stage cannot read what its key does not hash)."""
    empty = jax.tree_util.tree_map(lambda x: x[:0], domain.test_params)
    return dataclasses.replace(
        domain, test_params=empty, test_names=(), model_reward=None, model_reward_id=None
    )


def oracle_view(domain: Domain) -> Domain:
    """``domain`` as the oracle sees it: the family and both sides, no model reward."""
    return dataclasses.replace(domain, model_reward=None, model_reward_id=None)
