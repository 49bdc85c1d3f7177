"""Each point (N, seed) on the shared panel, from its checkpointed batch phase: the study's methods,
the random policy, the oracle and the diagnostics, in ``OUT/points/N{n}_seed{s}.json``.

Design notes: docs/design_notes/experiments.md#experimentsscalingevaluationpy
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from dpt_jax.artifacts import (
    ArtifactError,
    MissingStage,
    Stage,
    StageCache,
    atomic_write_json,
    config_key,
)
from dpt_jax.transfer import diagnostics
from dpt_jax.transfer.batch import BatchArtifacts, train_batch
from dpt_jax.transfer.config import TransferConfig
from dpt_jax.transfer.domain import Domain
from dpt_jax.transfer.evaluate import oracle_stage, test_phase
from dpt_jax.transfer.keys import StageKeys, run_keys, stage_keys
from dpt_jax.transfer.oracle import OracleStage
from dpt_jax.transfer.progress import Progress
from experiments.scaling.study import Study


def load_batch(
    study: Study, n: int, seed: int
) -> tuple[Domain, TransferConfig, StageKeys, BatchArtifacts, dict[str, Stage]]:
    """The panel, budgets, keys and checkpointed batch phase of (n, seed) with its stages;
    ArtifactError where a stage is not checkpointed."""
    domain, config, keys = study.panel(n), study.config(n), stage_keys(seed)
    try:
        art, stages = train_batch(
            domain, config.batch, keys.batch, StageCache(study.artifacts, mode="load")
        )
    except MissingStage as err:
        raise ArtifactError(f"N={n} seed={seed}: {err}") from err
    return domain, config, keys, art, stages


def shared_oracle(
    study: Study, progress: Progress, log: Callable[[str], Any]
) -> tuple[OracleStage, str]:
    """The oracle on the panel, fine-tuned from one batch's experts (:attr:`Study.oracle_source`),
    trained or loaded from ``--artifacts``; and its stage key."""
    n, seed = study.oracle_source
    domain, config, keys, _, stages = load_batch(study, n, seed)
    log(f"oracle: DDQN on each of {domain.num_test} panel instance(s), from the N={n} experts")
    cache = StageCache(study.artifacts, on_event=log)
    oracle = oracle_stage(
        cache, domain, config, keys.panel.oracle, stages["experts"], progress, study.mesh()
    )
    return oracle.value, oracle.key


def point_key(
    study: Study, n: int, seed: int, oracle_key: str, stages: dict[str, Stage]
) -> dict[str, Any]:
    """What a stored point depends on: the panel, the methods, the test-phase settings, the
    oracle's stage and the batch phase's stages (a retrained stage re-evaluates the point)."""
    config = study.config(n)
    return {
        "domain": study.domain, "n": n, "seed": seed, "num_test": study.num_test,
        "test_seed": study.test_seed, "methods": list(study.methods),
        "eval": config_key(config.eval), "oracle": oracle_key, "sharded": study.shard,
        "stages": {name: stage.key for name, stage in stages.items()},
    }


def evaluate_point(
    study: Study, n: int, seed: int, oracle: OracleStage, progress: Progress,
    loaded: tuple[Domain, TransferConfig, StageKeys, BatchArtifacts, dict[str, Stage]],
) -> dict[str, Any]:
    """Test phase and diagnostics of (n, seed) on the panel (``loaded``: its
    :func:`load_batch`): raw returns and faults."""
    domain, config, keys, art, _ = loaded
    episode_keys = run_keys(keys.panel.test, domain.num_test, config.eval.num_runs)
    start = time.perf_counter()
    results = test_phase(
        domain, art, config, oracle, episode_keys, timed=False, progress=progress,
        mesh=study.mesh(), include=(*study.methods, "random", "oracle"),
    )
    test_s = time.perf_counter() - start
    start = time.perf_counter()
    gap = diagnostics.transfer_gap(
        domain, art, config.eval.epsilon, config.batch.ddqn, episode_keys
    )
    gap = {field: np.asarray(x).tolist() for field, x in gap._asdict().items()}
    return {
        "num_train": n,
        "seed": seed,
        "train_instances": list(domain.train_names),
        "methods": {
            m: {"returns": r.returns.tolist(), "faults": r.faults.tolist()}
            for m, r in results.items()
        },
        **gap,  # held_*: (instances, N + 1, runs); expert_*: (instances, N, runs)
        "test_phase_s": test_s,
        "diagnostics_s": time.perf_counter() - start,
    }


def evaluated_points(
    study: Study, costs: dict[tuple[int, int], Any], progress: Progress,
    log: Callable[[str], Any],
) -> list[dict[str, Any]]:
    """Every point with a batch phase (``costs``' keys), stored or evaluated now."""
    oracle, oracle_key = shared_oracle(study, progress, log)
    points = []
    for seed in study.seeds:
        for n in study.num_train:
            if (n, seed) not in costs:
                continue
            path = study.out / "points" / f"N{n}_seed{seed}.json"
            loaded = load_batch(study, n, seed)
            key = point_key(study, n, seed, oracle_key, loaded[-1])
            point = json.loads(path.read_text()) if path.exists() else None
            if point is None or point.get("key") != key:
                log(f"panel: N={n}, seed {seed}")
                point = {"key": key, **evaluate_point(study, n, seed, oracle, progress, loaded)}
                atomic_write_json(path, point)
            points.append(point)
    return points
