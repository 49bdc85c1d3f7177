"""Algorithm 1 end to end on any :class:`~dpt_jax.transfer.domain.Domain`: the public entry point.

Design notes: docs/design_notes/transfer.md#dpt_jaxtransferpipelinepy
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from typing import Any

import jax
import numpy as np
from flax import struct
from jax.sharding import Mesh

from dpt_jax.artifacts import Stage, StageCache
from dpt_jax.learn import bnn
from dpt_jax.transfer import diagnostics, preflight
from dpt_jax.transfer.batch import BatchArtifacts, DistillStage, ExpertStage, train_batch
from dpt_jax.transfer.config import TransferConfig
from dpt_jax.transfer.domain import Domain
from dpt_jax.transfer.evaluate import EvalResults, evaluate
from dpt_jax.transfer.keys import fidelity_keys, preflight_key, stage_keys
from dpt_jax.transfer.progress import Progress, null_progress
from dpt_jax.transfer.stages import batch_view

PyTree = Any
CHECK_EPISODES = 5
"""Episodes per training instance of the experts' checks (pi's fidelity)."""


@struct.dataclass
class ExpertChecks:
    """On each training instance: pi's fidelity to the expert (the expert's greedy return and the
    best constant action are the pre-flight check's, :class:`~.preflight.ExpertPreflight`)."""

    fidelity: diagnostics.DistillFidelity
    """pi at the instance's own latent and at the mean latent (numpy arrays)."""


@dataclasses.dataclass(frozen=True)
class RunResult:
    """What :func:`run` returns: the trained artifacts and the evaluations."""

    domain: Domain
    config: TransferConfig
    seed: int
    artifacts: BatchArtifacts
    """The batch phase's trained state (a pytree of arrays)."""
    default: EvalResults
    """The domain's test instances."""
    experts: ExpertChecks
    """The experts' checks on the training instances."""
    panel_domain: Domain | None
    panel: EvalResults | None
    """The panel's test instances, or None."""
    batch_s: float
    """Wall seconds of the batch phase (loading checkpoints included)."""
    total_s: float
    """Wall seconds of the whole run."""
    preflight: preflight.ExpertPreflight | None = None
    """The experts against random and the best constant action on their own instances."""


def run(
    domain: Domain,
    config: TransferConfig,
    *,
    seed: int = 0,
    cache: StageCache | None = None,
    panel: Domain | None = None,
    panel_runs: int | None = None,
    progress: Progress = null_progress,
    mesh: Mesh | None = None,
    log: Callable[[str], Any] = lambda msg: None,
    force: bool = False,
    what_to_change: str | None = None,
    batch_cache: StageCache | None = None,
) -> RunResult:
    """The whole of Algorithm 1 on ``domain`` (and ``panel``).

    ``panel_runs``: runs per panel instance (default ``config.eval.num_runs``). ``cache``: where the
    stages are checkpointed (None: nothing kept); ``batch_cache``: where the batch stages come from
    instead (e.g. another run's, read-only). Raises :class:`~.preflight.ExpertsDidNotLearn` when no
    expert beats random and the best constant action, unless ``force``; ``what_to_change``: the
    field its message names (default: the experts' budget).
    """
    cache = StageCache(None) if cache is None else cache
    if panel is not None and panel.train_names != domain.train_names:
        raise ValueError("the panel must share the domain's training instances")
    keys = stage_keys(seed)
    started = time.perf_counter()
    log(f"batch phase: {domain.num_train} training instances ({', '.join(domain.train_names)})")
    checks_cache = cache.reading(batch_cache)  # the batch phase's checks: from there if kept
    checked: list[preflight.ExpertPreflight] = []

    def check(experts: Stage) -> None:
        report = checks_cache.run(
            "preflight", _preflight, batch_view(domain), experts, config.batch.ddqn,
            preflight_key(keys.batch),
        ).value
        checked.append(report)
        log(f"pre-flight: {report.summary()}")
        if force and not report.learned.any():
            log("WARNING: no expert learned; going on as asked (force), the scores mean little")
        elif not force:
            budget = "num_steps" if config.batch.ddqn.num_steps else "num_episodes"
            preflight.require_learned(
                report, what_to_change or f"the experts' budget (config.batch.ddqn.{budget})"
            )

    art, stages = train_batch(
        domain, config.batch, keys.batch, cache if batch_cache is None else batch_cache,
        progress, mesh, check,
    )
    batch_s = time.perf_counter() - started
    common = dict(batch=stages, cache=cache, progress=progress, mesh=mesh, log=log)
    default = evaluate(domain, art, config, keys.default, timed=True, **common)
    log("diagnostics: experts against the best constant action; pi on the training instances")
    checks = checks_cache.run(
        "checks", expert_checks, batch_view(domain), config.eval.epsilon, keys.default.test,
        stages["experts"], stages["bnn_state"], stages["distill"], version=2,
    ).value
    panel_results = None
    if panel is not None:
        log(f"panel: {panel.num_test} more test instances, every episode of a method in one call")
        runs = config.eval.num_runs if panel_runs is None else panel_runs
        panel_results = evaluate(
            panel, art, config.replace(**{"eval.num_runs": runs}), keys.panel, timed=False,
            **common,
        )
    return RunResult(
        domain=domain, config=config, seed=seed, artifacts=art, default=default,
        experts=checks, panel_domain=panel, panel=panel_results, batch_s=batch_s,
        total_s=time.perf_counter() - started, preflight=checked[0],
    )


def _preflight(
    domain: Domain, experts: ExpertStage, ddqn_cfg: Any, key: jax.Array
) -> preflight.ExpertPreflight:
    return preflight.check_experts(domain, experts.q_params, ddqn_cfg, key)


def expert_checks(
    domain: Domain, epsilon: float, key: jax.Array, experts: ExpertStage,
    bnn_state: bnn.BNNState, distilled: DistillStage,
) -> ExpertChecks:
    """pi held at each training instance's own latent and at the mean latent (acting as DPT
    acts, ``epsilon``), ``CHECK_EPISODES`` keys each
    (:func:`~dpt_jax.transfer.keys.fidelity_keys`)."""
    env, n = domain.env, domain.num_train
    art = BatchArtifacts(experts, bnn_state, distilled, None, None)
    fid = diagnostics.distillation_fidelity(
        domain, art, epsilon, fidelity_keys(key, env.num_actions, n, CHECK_EPISODES)
    )
    return ExpertChecks(fidelity=diagnostics.DistillFidelity(*(np.asarray(x) for x in fid)))
