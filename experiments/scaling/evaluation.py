"""Each point (N, seed) on the shared panel, from its checkpointed batch phase: the study's methods,
the random policy, the oracle and the diagnostics (the pipeline's own test stage, with one oracle
shared across N), in ``OUT/points/N{n}_seed{s}.json``.

Design notes: docs/design_notes/experiments.md#experimentsscalingevaluationpy
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from dpt_jax.artifacts import ArtifactError, MissingStage, Stage, StageCache, atomic_write_json
from dpt_jax.transfer.batch import BatchArtifacts, train_batch
from dpt_jax.transfer.config import TransferConfig
from dpt_jax.transfer.domain import Domain
from dpt_jax.transfer.evaluate import evaluate, oracle_stage
from dpt_jax.transfer.keys import StageKeys, stage_keys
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


def shared_oracle(study: Study, progress: Progress, log: Callable[[str], Any]) -> Stage:
    """The oracle on the panel, fine-tuned from one batch's experts (:attr:`Study.oracle_source`),
    trained or loaded from ``--artifacts``."""
    n, seed = study.oracle_source
    domain, config, keys, _, stages = load_batch(study, n, seed)
    log(f"oracle: DDQN on each of {domain.num_test} panel instance(s), from the N={n} experts")
    cache = StageCache(study.artifacts, on_event=log)
    return oracle_stage(
        cache, domain, config, keys.panel.oracle, stages["experts"], progress, study.mesh()
    )


def evaluate_point(
    study: Study, n: int, seed: int, oracle: Stage, progress: Progress,
    log: Callable[[str], Any],
) -> dict[str, Any]:
    """The test phase and diagnostics of (n, seed) on the panel (a stage of ``--artifacts``:
    evaluated once per batch phase, oracle and settings): raw returns and faults."""
    domain, config, keys, art, stages = load_batch(study, n, seed)
    res = evaluate(
        domain, art, config, keys.panel, batch=stages, oracle=oracle,
        cache=StageCache(study.artifacts, on_event=log), timed=False, progress=progress,
        mesh=study.mesh(), include=(*study.methods, "random", "oracle"), log=log,
    )
    return {
        "num_train": n,
        "seed": seed,
        "train_instances": list(domain.train_names),
        "methods": {
            m: {"returns": r.returns.tolist(), "faults": r.faults.tolist()}
            for m, r in res.methods.items()
        },
        # held_*: (instances, N + 1, runs); expert_*: (instances, N, runs)
        **{field: np.asarray(x).tolist() for field, x in res.gap._asdict().items()},
        "test_phase_s": float(sum(r.compute_s.sum() for m, r in res.methods.items()
                                  if m != "oracle")),
    }


def evaluated_points(
    study: Study, costs: dict[tuple[int, int], Any], progress: Progress,
    log: Callable[[str], Any],
) -> list[dict[str, Any]]:
    """Every point with a batch phase (``costs``' keys), evaluated or loaded, and written."""
    oracle = shared_oracle(study, progress, log)
    points = []
    for seed in study.seeds:
        for n in study.num_train:
            if (n, seed) in costs:
                log(f"panel: N={n}, seed {seed}")
                point = evaluate_point(study, n, seed, oracle, progress, log)
                atomic_write_json(study.out / "points" / f"N{n}_seed{seed}.json", point)
                points.append(point)
    return points
