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

from dpt_jax.artifacts import StageCache
from dpt_jax.transfer import diagnostics, preflight
from dpt_jax.transfer.batch import BatchArtifacts, ExpertStage, train_batch
from dpt_jax.transfer.config import TransferConfig
from dpt_jax.transfer.domain import Domain
from dpt_jax.transfer.evaluate import EvalResults, evaluate
from dpt_jax.transfer.keys import BatchKeys, fidelity_keys, preflight_key, stage_keys
from dpt_jax.transfer.progress import Progress, null_progress
from dpt_jax.transfer.stages import BatchIdentities, checks_identity, preflight_identity

PyTree = Any
CHECK_EPISODES = 5
"""Episodes per training instance of the experts' checks (pi's fidelity)."""


@struct.dataclass
class ExpertChecks:
    """On each training instance: pi's fidelity to the expert (the best constant action is the
    pre-flight check's, :class:`~.preflight.ExpertPreflight`)."""

    fidelity: diagnostics.DistillFidelity
    """pi at the instance's own latent and at the mean latent (numpy arrays)."""
    greedy_returns: np.ndarray
    """(n_train,) each expert's greedy return in its instance."""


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
    checked: list[preflight.ExpertPreflight] = []

    def check(experts: ExpertStage, ids: BatchIdentities) -> None:
        report = preflight_stage(
            domain, config, keys.batch, experts, ids.experts, cache, batch_cache
        )
        checked.append(report)
        log(f"pre-flight: {report.summary()}")
        if force and not report.learned.any():
            log("WARNING: no expert learned; going on as asked (force), the scores mean little")
        elif not force:
            budget = "num_steps" if config.batch.ddqn.num_steps else "num_episodes"
            preflight.require_learned(
                report, what_to_change or f"the experts' budget (config.batch.ddqn.{budget})"
            )

    art, ids = train_batch(
        domain, config.batch, keys.batch, cache if batch_cache is None else batch_cache,
        progress, mesh, check,
    )
    batch_s = time.perf_counter() - started
    common = dict(batch_ids=ids, cache=cache, progress=progress, mesh=mesh, log=log)
    default = evaluate(domain, art, config, keys.default, timed=True, **common)
    log("diagnostics: experts against the best constant action; pi on the training instances")
    checks = _stage(
        cache, batch_cache, "checks",
        checks_identity(domain, config.eval, CHECK_EPISODES, keys.default.test, ids),
        lambda: expert_checks(domain, art, config, keys.default.test),
        lambda: checks_template(domain),
    )
    panel_results = None
    if panel is not None:
        log(f"panel: {panel.num_test} more test instances, every episode of a method in one call")
        runs = config.eval.num_runs if panel_runs is None else panel_runs
        rates = {m: float(np.mean(r.compute_s)) for m, r in default.methods.items()}
        panel_results = evaluate(  # its bars: each call's time against the default set's rate
            panel, art, config.replace(**{"eval.num_runs": runs}), keys.panel, timed=False,
            per_episode_s=rates, **common,
        )
    return RunResult(
        domain=domain, config=config, seed=seed, artifacts=art, default=default,
        experts=checks, panel_domain=panel, panel=panel_results, batch_s=batch_s,
        total_s=time.perf_counter() - started, preflight=checked[0],
    )


def expert_checks(
    domain: Domain, art: BatchArtifacts, config: TransferConfig, key: jax.Array
) -> ExpertChecks:
    """pi held at each training instance's own latent and at the mean latent (acting as DPT
    acts), ``CHECK_EPISODES`` keys each (:func:`~dpt_jax.transfer.keys.fidelity_keys`)."""
    env, n = domain.env, domain.num_train
    fid = diagnostics.distillation_fidelity(
        domain, art, config.eval.epsilon, fidelity_keys(key, env.num_actions, n, CHECK_EPISODES)
    )
    return ExpertChecks(
        fidelity=diagnostics.DistillFidelity(*(np.asarray(x) for x in fid)),
        greedy_returns=np.asarray(art.distill.greedy_returns),
    )


def _stage(
    cache: StageCache, source: StageCache | None, name: str, identity: dict,
    compute: Callable[[], Any], template: Callable[[], Any],
) -> Any:
    """A check of the batch phase: from ``source`` (another run's batch phase) where it holds
    it, else a stage of ``cache``."""
    loaded = None if source is None else source.try_load(name, identity, template)
    return cache.run(name, identity, compute, template) if loaded is None else loaded


def checks_template(domain: Domain) -> ExpertChecks:
    """The structure, shapes and dtypes of :func:`expert_checks`' output."""
    n, e = domain.num_train, CHECK_EPISODES
    sds = jax.ShapeDtypeStruct
    pair = lambda: (sds((n, e), np.float32), sds((n, e), np.bool_))  # noqa: E731
    (own_r, own_f), (mean_r, mean_f) = pair(), pair()
    return ExpertChecks(
        fidelity=diagnostics.DistillFidelity(own_r, own_f, mean_r, mean_f),
        greedy_returns=sds((n,), np.float32),
    )


@struct.dataclass
class _PreflightStage:
    """:class:`~.preflight.ExpertPreflight`'s arrays (its names are the domain's)."""

    greedy: np.ndarray
    random: np.ndarray
    best_constant: np.ndarray
    best_constant_action: np.ndarray
    greedy_se: np.ndarray
    random_se: np.ndarray
    best_constant_se: np.ndarray
    constant_faulted: np.ndarray


def preflight_stage(
    domain: Domain, config: TransferConfig, keys: BatchKeys, experts: ExpertStage,
    experts_identity: dict, cache: StageCache, source: StageCache | None = None,
) -> preflight.ExpertPreflight:
    """The experts' pre-flight check (:func:`~.preflight.check_experts`), a stage of ``cache``
    (or loaded from ``source``, the batch phase's cache, where it holds it)."""

    def compute() -> _PreflightStage:
        r = preflight.check_experts(
            domain, experts.q_params, config.batch.ddqn, preflight_key(keys)
        )
        return _PreflightStage(
            r.greedy, r.random, r.best_constant, r.best_constant_action.astype(np.int32),
            *(np.asarray(x, np.float64) for x in (r.greedy_se, r.random_se, r.best_constant_se)),
            np.asarray(r.constant_faulted, np.bool_),
        )

    n, sds = domain.num_train, jax.ShapeDtypeStruct
    stage = _stage(
        cache, source, "preflight",
        preflight_identity(
            domain, config.batch, preflight.EPISODES, preflight_key(keys), experts_identity
        ),
        compute,
        lambda: _PreflightStage(
            sds((n,), np.float32), sds((n,), np.float32), sds((n,), np.float64),
            sds((n,), np.int32), *(sds((n,), np.float64) for _ in range(3)),
            sds((n, domain.env.num_actions), np.bool_),
        ),
    )
    return preflight.ExpertPreflight(
        names=tuple(domain.train_names),
        greedy=np.asarray(stage.greedy),
        random=np.asarray(stage.random),
        best_constant=np.asarray(stage.best_constant),
        best_constant_action=np.asarray(stage.best_constant_action).astype(np.int64),
        greedy_se=np.asarray(stage.greedy_se),
        random_se=np.asarray(stage.random_se),
        best_constant_se=np.asarray(stage.best_constant_se),
        constant_faulted=np.asarray(stage.constant_faulted),
        episodes=preflight.EPISODES,
    )
