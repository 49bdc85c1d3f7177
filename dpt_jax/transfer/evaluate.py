"""The test phase on one test set: the oracle, every method's first episodes, and the references
that say where a transfer falls short.

Design notes: docs/design_notes/transfer.md#dpt_jaxtransferevaluatepy
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh

from dpt_jax.artifacts import Stage, StageCache, bundle
from dpt_jax.learn.ddqn import DDQNConfig
from dpt_jax.transfer import diagnostics, methods, scores
from dpt_jax.transfer.batch import BatchArtifacts
from dpt_jax.transfer.config import OracleConfig, TransferConfig
from dpt_jax.transfer.domain import Domain
from dpt_jax.transfer.episode_runs import MethodResults, play
from dpt_jax.transfer.keys import EvalKeys, run_keys
from dpt_jax.transfer.oracle import OracleStage, train_oracle
from dpt_jax.transfer.progress import Progress, null_progress
from dpt_jax.transfer.score_types import PanelScores
from dpt_jax.transfer.stages import oracle_view

PyTree = Any


@dataclasses.dataclass(frozen=True)
class EvalResults:
    """The test phase on one test set."""

    methods: dict[str, MethodResults]
    """By method name, in :data:`dpt_jax.transfer.methods.REGISTRY` order."""
    gap: diagnostics.TransferGap
    """pi held at each training latent and each training expert (numpy arrays)."""
    oracle: OracleStage
    """The oracle's networks and how they were chosen."""
    keys: np.ndarray
    """(n, runs) raw data of the test phase's episode keys."""


def _oracle(
    domain: Domain, oracle: OracleConfig, ddqn: DDQNConfig, key: jax.Array,
    experts: Any, *, progress: Progress, mesh: Mesh | None,
) -> OracleStage:
    return train_oracle(
        domain, oracle, ddqn, key, None if experts is None else experts.q_params, progress, mesh
    )


def oracle_stage(
    cache: StageCache, domain: Domain, config: TransferConfig, key: jax.Array, experts: Stage,
    progress: Progress = null_progress, mesh: Mesh | None = None,
) -> Stage:
    """The oracle on ``domain``'s test instances, a stage of ``cache``; it reads the experts'
    stage (``experts``) only when it may start from an expert."""
    upstream = experts if "expert" in config.oracle.starts else None
    return cache.run(
        "oracle", _oracle, oracle_view(domain), config.oracle, config.batch.ddqn, key, upstream,
        version=4, progress=progress, mesh=mesh,
    )


def evaluate(
    test_set: Domain,
    artifacts: BatchArtifacts,
    config: TransferConfig,
    keys: EvalKeys,
    *,
    batch: dict[str, Stage],
    cache: StageCache | None = None,
    timed: bool = True,
    progress: Progress = null_progress,
    mesh: Mesh | None = None,
    include: tuple[str, ...] | None = None,
    log: Callable[[str], Any] = lambda msg: None,
    oracle: Stage | None = None,
) -> EvalResults:
    """The oracle, every method of ``include`` (default: the registry's default ones) and the
    diagnostics on ``test_set``'s instances.

    ``keys``: the test set's (:func:`dpt_jax.transfer.keys.stage_keys`); ``batch``: the batch
    stages from :func:`~dpt_jax.transfer.batch.train_batch`; ``timed`` and ``mesh``: see
    :func:`test_phase`. ``cache`` keeps the oracle and the test phase as stages; ``oracle``: an
    oracle stage to play instead of training one (e.g. one shared by several batch phases).
    """
    del artifacts  # the test stage reads them through ``batch``
    cache = StageCache(None) if cache is None else cache
    include = methods.names(include)
    if oracle is None:
        log(f"oracle: DDQN on each of {test_set.num_test} test instance(s)")
        oracle = oracle_stage(
            cache, test_set, config, keys.oracle, batch["experts"], progress, mesh
        )
    art = bundle("batch", BatchArtifacts, **batch)
    stage = cache.run(
        "test", _test_stage, test_set, config, keys.test, include, timed, mesh is not None, art,
        oracle, version=2, progress=progress, mesh=mesh, log=log,
    ).value
    episode_keys = run_keys(keys.test, test_set.num_test, config.eval.num_runs)
    return EvalResults(
        methods=stage["methods"],
        gap=diagnostics.TransferGap(*(np.asarray(x) for x in stage["gap"])),
        oracle=jax.device_get(oracle.value),
        keys=np.asarray(jax.random.key_data(episode_keys)),
    )


def _test_stage(
    test_set: Domain, config: TransferConfig, key: jax.Array, include: tuple[str, ...],
    timed: bool, sharded: bool, art: BatchArtifacts, oracle: OracleStage, *,
    progress: Progress, mesh: Mesh | None, log: Callable[[str], Any],
) -> dict[str, Any]:
    """The test stage: every method's first episodes and the transfer gap on ``test_set``
    (``sharded``: over ``mesh``; a vmapped call sharded sums in another order)."""
    if "HiP-MDP" in include:  # its cost is fixed by the schedule: say it before it is spent
        plans, steps = methods.hipmdp_cost(test_set.env, config.eval)
        episodes = test_set.num_test * config.eval.num_runs
        log(f"HiP-MDP: {episodes} first episode(s), each {plans} plans of "
            f"{config.eval.hipmdp_ddqn.num_episodes} simulated episodes ({steps:,} model steps)")
    episode_keys = run_keys(key, test_set.num_test, config.eval.num_runs)
    results = test_phase(
        test_set, art, config, oracle, episode_keys, timed=timed, progress=progress, mesh=mesh,
        include=include,
    )
    log("diagnostics: pi(s, w) held at each training latent; each training expert")
    gap = diagnostics.transfer_gap(
        test_set, art, config.eval.epsilon, config.batch.ddqn, episode_keys
    )
    return {"methods": results, "gap": diagnostics.TransferGap(*(np.asarray(x) for x in gap))}


def test_phase(
    domain: Domain,
    art: BatchArtifacts,
    config: TransferConfig,
    oracle: OracleStage | None,
    keys: jax.Array,
    *,
    timed: bool = True,
    progress: Progress = null_progress,
    mesh: Mesh | None = None,
    include: tuple[str, ...] | None = None,
) -> dict[str, MethodResults]:
    """Every method's first episode on every test instance, ``keys`` ``(num_test, runs)``.

    ``include``: the methods to run (default: the registry's default ones), returned in the
    registry's order (:func:`dpt_jax.transfer.methods.names`). ``timed``:
    each episode timed on its own (Table 1's time column); else one vmapped call per method
    (:func:`~.episode_runs.play`). With ``mesh``, sharded (the same returns). The oracle (one
    network per instance) is vmapped and timed by its training.
    """
    oracle_ddqn = config.oracle.ddqn(config.batch.ddqn)
    n, runs = keys.shape
    results: dict[str, MethodResults] = {}
    for name in methods.names(include):
        bar = progress(n * runs, f"test phase, {name}: {n} instance(s) x {runs} run(s)")
        fn = methods.episode_fn(
            name, domain.env, config.eval, config.batch.bnn, oracle_ddqn, domain.model_reward
        )
        if name == "oracle":  # one network per instance, timed by its training
            out = play(fn, oracle.q_params, keys, domain.test_params, mesh=mesh, shared=False,
                       each=False, bar=bar)
            out = dataclasses.replace(
                out, compute_s=np.full((n, runs), float(oracle.train_seconds) / n)
            )
        else:
            out = play(fn, art, keys, domain.test_params, mesh=mesh, each=timed, bar=bar)
        bar.close()
        results[name] = out
    return results


def _reference_candidates(train_names: tuple[str, ...], gap: diagnostics.TransferGap):
    """The diagnostics' policies as ``R_best`` candidates: ``(returns, faults)`` by name."""
    returns, faults = {}, {}
    for j, name in enumerate([*train_names, "mean"]):
        returns[f"pi at {name}"] = gap.held_returns[:, j]
        faults[f"pi at {name}"] = gap.held_faults[:, j]
    for j, name in enumerate(train_names):
        returns[f"expert {name}"] = gap.expert_returns[:, j]
        faults[f"expert {name}"] = gap.expert_faults[:, j]
    return returns, faults


def score(
    test_set: Domain, results: EvalResults, *, resample_instances: bool = True, seed: int = 0
) -> PanelScores:
    """Scores of one test set's results against the best known policy
    (:func:`dpt_jax.transfer.scores.score_panel`: per-instance scores, means with bootstrap
    intervals, paired differences, the oracle-ratio score; NaN-free, None where undefined;
    :func:`~dpt_jax.transfer.score_types.to_json` of it is results.json's ``"scores"``).
    ``resample_instances=False`` for a fixed set of instances (intervals over runs only)."""
    ref, ref_faults = _reference_candidates(test_set.train_names, results.gap)
    names = list(results.methods)
    returns = {m: np.asarray(results.methods[m].returns, dtype=float) for m in names}
    faults = {
        m: np.broadcast_to(results.methods[m].faults.any(axis=1)[:, None], returns[m].shape)
        for m in names
    }
    return scores.score_panel(
        returns, ref, {**faults, **ref_faults}, methods=methods.scored(names),
        names=test_set.test_names,
        resample_instances=resample_instances, seed=seed,
    )
