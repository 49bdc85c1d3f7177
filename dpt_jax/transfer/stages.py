"""The identity of every checkpointed stage: what its cache key is a hash of.

Design notes: docs/design_notes/transfer.md#dpt_jaxtransferstagespy
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import numpy as np
from flax import struct

from dpt_jax.artifacts import config_key
from dpt_jax.transfer.config import BatchConfig, EvalConfig, OracleConfig
from dpt_jax.transfer.domain import Domain
from dpt_jax.transfer.keys import BatchKeys, robust_key

FORMAT = {
    "experts": 4, "bnn": 4, "distill": 4, "pca": 4, "robust": 2, "oracle": 3,
    "preflight": 3, "test": 1, "checks": 2,
}
"""Cache format version of each stage (4: the stage slices of :data:`STAGE_FIELDS`; preflight 3
and checks 2: the best constant action is the pre-flight check's alone)."""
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

    def fields(self) -> dict[str, Any]:
        """The fields it holds: what the stage's key hashes."""
        return dict(self._values)


def stage_slices(config: BatchConfig) -> dict[str, ConfigSlice]:
    """Each batch stage's slice of ``config`` (:data:`STAGE_FIELDS`)."""
    return {stage: ConfigSlice(stage, config, names) for stage, names in STAGE_FIELDS.items()}


def batch_view(domain: Domain) -> Domain:
    """``domain`` as the batch phase sees it: the training instances, no test instance (a batch
    stage cannot read what its key does not hash)."""
    empty = jax.tree_util.tree_map(lambda x: x[:0], domain.test_params)
    return dataclasses.replace(domain, test_params=empty, test_names=())


def key_data(key: jax.Array) -> list[int]:
    """A random key's raw bits, for an identity."""
    return np.asarray(jax.random.key_data(key)).tolist()


def _identity(name: str, **parts: Any) -> dict[str, Any]:
    return {"stage": name, "format": FORMAT[name], **parts}


def _batch_domain(domain: Domain) -> dict[str, Any]:
    """What the batch stages read of ``domain``: the family and its training instances."""
    return {"env": domain.env.spec, "train_params": domain.train_params,
            "normalize_rewards": domain.normalize_rewards}


def _test_domain(domain: Domain) -> dict[str, Any]:
    """What the oracle and the test phase read of ``domain``: the family and its test instances."""
    return {"env": domain.env.spec, "test_params": domain.test_params,
            "normalize_rewards": domain.normalize_rewards}


@struct.dataclass
class BatchIdentities:
    """The identities of the batch-phase stages of one (domain, config, key)."""

    experts: dict = struct.field(pytree_node=False)
    bnn: dict = struct.field(pytree_node=False)
    distill: dict = struct.field(pytree_node=False)
    pca: dict = struct.field(pytree_node=False)
    robust: dict = struct.field(pytree_node=False)

    def keys(self) -> dict[str, str]:
        """Each stage's cache key."""
        return {s: config_key(getattr(self, s)) for s in BATCH_STAGES}


def batch_identities(domain: Domain, config: BatchConfig, keys: BatchKeys) -> BatchIdentities:
    """The batch-phase stages' identities: each hashes its :func:`stage_slices` slice, the
    training side of ``domain``, its keys and its upstream stages' keys."""
    sl = {stage: cut.fields() for stage, cut in stage_slices(config).items()}
    batch_domain = _batch_domain(domain)
    experts = _identity(
        "experts", config=sl["experts"], domain=batch_domain, key=key_data(keys.experts),
    )
    upstream = {"experts": config_key(experts)}
    bnn = _identity("bnn", config=sl["bnn"], key=key_data(keys.bnn), upstream=upstream)
    distill = _identity(
        "distill", config=sl["distill"],
        key={"rollouts": key_data(keys.rollouts), "distill": key_data(keys.distill)},
        upstream={**upstream, "bnn": config_key(bnn)},
    )
    pca = _identity(
        "pca", config=sl["pca"],
        key={"rollouts": key_data(keys.rollouts), "pca": key_data(keys.pca)},
        upstream=upstream,
    )
    robust = _identity(
        "robust", config=sl["robust"], domain=batch_domain, key=key_data(robust_key(keys)),
    )
    return BatchIdentities(experts=experts, bnn=bnn, distill=distill, pca=pca, robust=robust)


def oracle_identity(
    domain: Domain, batch: BatchConfig, oracle: OracleConfig, key: jax.Array, experts: dict
) -> dict[str, Any]:
    """The oracle's identity on ``domain``'s test instances; it reads the experts' stage
    (``experts``, its identity) only when it may start from an expert."""
    upstream = {"experts": config_key(experts)} if "expert" in oracle.starts else {}
    return _identity(
        "oracle",
        config={"oracle": oracle, "ddqn": oracle.ddqn(batch.ddqn)},
        domain=_test_domain(domain),
        key=key_data(key),
        upstream=upstream,
    )




def preflight_identity(
    domain: Domain, batch: BatchConfig, episodes: int, key: jax.Array, experts: dict
) -> dict[str, Any]:
    """The experts' pre-flight check (:mod:`~dpt_jax.transfer.preflight`): ``episodes`` per
    policy on the training instances, the experts' DDQN, its key and the experts' stage."""
    return _identity(
        "preflight", config={"ddqn": batch.ddqn, "episodes": episodes},
        domain=_batch_domain(domain), key=key_data(key),
        upstream={"experts": config_key(experts)},
    )


def evaluation_identity(
    domain: Domain, config: EvalConfig, key: jax.Array, batch: BatchIdentities, oracle: dict,
    *, methods: tuple[str, ...], timed: bool, sharded: bool,
) -> dict[str, Any]:
    """The test phase on ``domain``'s test instances: the methods' first episodes and the
    transfer gap (:func:`dpt_jax.transfer.evaluate.evaluate`). It reads the test-phase settings
    (``config``), the test instances, the test set's key, every batch stage (the methods act with
    their state) and the oracle (``oracle``, its identity); ``timed`` and ``sharded`` choose how
    the episodes are called (one at a time or batched, one device or a mesh)."""
    return _identity(
        "test",
        config={"eval": config, "methods": list(methods), "timed": timed, "sharded": sharded},
        domain=_test_domain(domain),
        key=key_data(key),
        upstream={**batch.keys(), "oracle": config_key(oracle)},
    )


def checks_identity(
    domain: Domain, config: EvalConfig, episodes: int, key: jax.Array, batch: BatchIdentities
) -> dict[str, Any]:
    """The experts' checks on the training instances (``pipeline.expert_checks``): pi at its own
    and the mean latent, ``episodes`` each with ``config.epsilon``."""
    return _identity(
        "checks", config={"epsilon": config.epsilon, "episodes": episodes},
        domain=_batch_domain(domain), key=key_data(key),
        upstream={s: config_key(getattr(batch, s)) for s in ("experts", "bnn", "distill")},
    )
