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
from flax import struct
from jax.sharding import Mesh

from dpt_jax.artifacts import StageCache
from dpt_jax.transfer import diagnostics, methods, scores
from dpt_jax.transfer.batch import BatchArtifacts
from dpt_jax.transfer.config import TransferConfig
from dpt_jax.transfer.domain import Domain
from dpt_jax.transfer.episode_runs import (
    MethodResults,
    batched_episodes,
    time_episodes,
    with_clock,
)
from dpt_jax.transfer.keys import EvalKeys, run_keys
from dpt_jax.transfer.oracle import OracleStage, oracle_template, train_oracle
from dpt_jax.transfer.progress import Progress, null_progress
from dpt_jax.transfer.score_types import PanelScores
from dpt_jax.transfer.stages import BatchIdentities, evaluation_identity, oracle_identity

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


def cached_oracle(
    domain: Domain,
    art: BatchArtifacts,
    config: TransferConfig,
    key: jax.Array,
    experts_id: dict,
    cache: StageCache,
    progress: Progress = null_progress,
    mesh: Mesh | None = None,
) -> tuple[OracleStage, dict]:
    """The oracle on ``domain``'s test instances (trained, or loaded from ``cache``), warm-started
    from ``art``'s experts, and its identity; ``experts_id``: the experts' identity."""
    identity = oracle_identity(domain, config.batch, config.oracle, key, experts_id)
    oracle = cache.run(
        "oracle", identity,
        lambda: train_oracle(domain, config, key, art.experts.q_params, progress, mesh),
        lambda: oracle_template(domain, config),
    )
    return oracle, identity


def evaluate(
    test_set: Domain,
    artifacts: BatchArtifacts,
    config: TransferConfig,
    keys: EvalKeys,
    *,
    batch_ids: BatchIdentities,
    cache: StageCache | None = None,
    timed: bool = True,
    progress: Progress = null_progress,
    mesh: Mesh | None = None,
    include: tuple[str, ...] | None = None,
    log: Callable[[str], Any] = lambda msg: None,
    per_episode_s: dict[str, float] | None = None,
) -> EvalResults:
    """The oracle, every method of ``include`` (default: the registry's default ones) and the
    diagnostics on ``test_set``'s instances.

    ``keys``: the test set's (:func:`dpt_jax.transfer.keys.stage_keys`); ``batch_ids``: the batch
    stages' identities from :func:`~dpt_jax.transfer.batch.train_batch`; ``timed``, ``mesh`` and
    ``per_episode_s``: see :func:`test_phase`. ``cache`` keeps the oracle and the test phase as
    stages; a read-only one (``mode="load"``) computes a missing test phase and keeps nothing.
    """
    cache = StageCache(None) if cache is None else cache
    include = methods.names(include)
    log(f"oracle: DDQN on each of {test_set.num_test} test instance(s)")
    oracle, oracle_id = cached_oracle(
        test_set, artifacts, config, keys.oracle, batch_ids.experts, cache, progress, mesh
    )
    episode_keys = run_keys(keys.test, test_set.num_test, config.eval.num_runs)

    def compute() -> EvaluationStage:
        if "HiP-MDP" in include:  # its cost is fixed by the schedule: say it before it is spent
            plans, steps = methods.hipmdp_cost(test_set.env, config.eval)
            episodes = test_set.num_test * config.eval.num_runs
            log(f"HiP-MDP: {episodes} first episode(s), each {plans} plans of "
                f"{config.eval.hipmdp_ddqn.num_episodes} simulated episodes ({steps:,} model "
                "steps)")
        results = test_phase(
            test_set, artifacts, config, oracle, episode_keys, timed=timed, progress=progress,
            mesh=mesh, include=include, per_episode_s=per_episode_s,
        )
        log("diagnostics: pi(s, w) held at each training latent; each training expert")
        gap = diagnostics.transfer_gap(
            test_set, artifacts, config.eval.epsilon, config.batch.ddqn, episode_keys
        )
        return evaluation_stage(test_set.env.obs_dim, results, gap)

    identity = evaluation_identity(
        test_set, config.eval, keys.test, batch_ids, oracle_id, methods=include, timed=timed,
        sharded=mesh is not None,
    )
    template = lambda: evaluation_template(test_set, config, include, timed, mesh)  # noqa: E731
    stage = _stage(cache, identity, compute, template)
    return EvalResults(
        methods=method_results(stage),
        gap=diagnostics.TransferGap(*(np.asarray(x) for x in stage.gap)),
        oracle=jax.device_get(oracle),
        keys=np.asarray(jax.random.key_data(episode_keys)),
    )


def _stage(
    cache: StageCache, identity: dict, compute: Callable[[], EvaluationStage],
    template: Callable[[], EvaluationStage],
) -> EvaluationStage:
    """The test stage from ``cache``: a read-only cache (``load``) computes it and keeps nothing
    when it lacks it (the test phase is not a trained stage a caller must have)."""
    if getattr(cache, "mode", "compute") == "load":
        stage = cache.try_load("test", identity, template)
        return compute() if stage is None else stage
    return cache.run("test", identity, compute, template)


@struct.dataclass
class EvaluationStage:
    """The test phase's checkpoint on one test set: per method (by name) the arrays of its
    :class:`MethodResults`, and the transfer gap. Paths are stored padded: the first
    ``path_len[i]`` rows of ``path_obs[i]`` (no rows where observations are not 2-D)."""

    returns: dict
    compute_s: dict
    rewards: dict
    faults: dict
    compile_s: dict
    """0-d float64 arrays."""
    path_obs: dict
    path_len: dict
    has_paths: dict
    """0-d bool: the method's paths are kept (2-D observations)."""
    gap: diagnostics.TransferGap


def evaluation_stage(
    obs_dim: int, results: dict[str, MethodResults], gap: diagnostics.TransferGap
) -> EvaluationStage:
    """``results`` and ``gap`` as the test stage's arrays (lossless: :func:`method_results`)."""
    fields: dict[str, dict] = {f: {} for f in (
        "returns", "compute_s", "rewards", "faults", "compile_s", "path_obs", "path_len",
        "has_paths",
    )}  # fmt: skip
    for name, res in results.items():
        n, _, T = res.rewards.shape
        keep = all(p is not None for p in res.paths)
        obs = np.zeros((n, T if keep else 0, obs_dim), np.float32)
        lens = np.zeros((n,), np.int32)
        for i, p in enumerate(res.paths if keep else ()):
            obs[i, : len(p)], lens[i] = p, len(p)
        for f, v in (("returns", res.returns), ("compute_s", res.compute_s),
                     ("rewards", res.rewards), ("faults", res.faults),
                     ("compile_s", np.float64(res.compile_s)), ("path_obs", obs),
                     ("path_len", lens), ("has_paths", np.bool_(keep))):  # fmt: skip
            fields[f][name] = np.asarray(v)
    return EvaluationStage(**fields, gap=diagnostics.TransferGap(*(np.asarray(x) for x in gap)))


def method_results(stage: EvaluationStage) -> dict[str, MethodResults]:
    """The test stage's :class:`MethodResults` by method, in :data:`methods.REGISTRY` order."""
    out = {}
    for name in (m for m in methods.REGISTRY if m in stage.returns):
        obs, lens = np.asarray(stage.path_obs[name]), np.asarray(stage.path_len[name])
        paths = tuple(
            obs[i, : lens[i]] if bool(stage.has_paths[name]) else None for i in range(len(lens))
        )
        out[name] = MethodResults(
            returns=np.asarray(stage.returns[name]),
            compute_s=np.asarray(stage.compute_s[name]),
            rewards=np.asarray(stage.rewards[name]),
            faults=np.asarray(stage.faults[name]),
            compile_s=float(stage.compile_s[name]),
            paths=paths,
        )
    return out


def evaluation_template(
    domain: Domain, config: TransferConfig, include: tuple[str, ...], timed: bool,
    mesh: Mesh | None,
) -> EvaluationStage:
    """The structure, shapes and dtypes of :func:`evaluation_stage`'s output, computed without
    running (returns of episodes timed one at a time are float64; batched, float32)."""
    sds = jax.ShapeDtypeStruct
    n, runs, T = domain.num_test, config.eval.num_runs, domain.env.max_steps
    d, n_train = domain.env.obs_dim, domain.num_train
    keep = d <= 2
    one = lambda shape, dtype: {m: sds(shape, dtype) for m in include}  # noqa: E731
    returns = {
        m: sds((n, runs), np.float64 if timed and mesh is None and m != "oracle" else np.float32)
        for m in include
    }
    return EvaluationStage(
        returns=returns,
        compute_s=one((n, runs), np.float64),
        rewards=one((n, runs, T), np.float64),
        faults=one((n, runs), np.bool_),
        compile_s=one((), np.float64),
        path_obs=one((n, T if keep else 0, d), np.float32),
        path_len=one((n,), np.int32),
        has_paths=one((), np.bool_),
        gap=diagnostics.TransferGap(
            held_returns=sds((n, n_train + 1, runs), np.float32),
            held_faults=sds((n, n_train + 1, runs), np.bool_),
            expert_returns=sds((n, n_train, runs), np.float32),
            expert_faults=sds((n, n_train, runs), np.bool_),
        ),
    )


def test_phase(
    domain: Domain,
    art: BatchArtifacts,
    config: TransferConfig,
    oracle: OracleStage,
    keys: jax.Array,
    *,
    timed: bool = True,
    progress: Progress = null_progress,
    mesh: Mesh | None = None,
    include: tuple[str, ...] | None = None,
    per_episode_s: dict[str, float] | None = None,
) -> dict[str, MethodResults]:
    """Every method's first episode on every test instance, ``keys`` ``(num_test, runs)``.

    ``include``: the methods to run (default: the registry's default ones), returned in the
    registry's order (:func:`dpt_jax.transfer.methods.names`). ``timed``: each
    episode timed on its own (with ``mesh``: one sharded call, bit for bit the unsharded returns);
    else one vmapped call per method. ``per_episode_s[name]``: the seconds per episode a batched
    call's bar predicts its time with.
    """
    oracle_ddqn = config.oracle.ddqn(config.batch.ddqn)
    n, runs = keys.shape
    results: dict[str, MethodResults] = {}
    for name in methods.names(include):
        # one bar per method: its rate and time left are HiP-MDP's cost, measured as it goes
        bar = progress(n * runs, f"test phase, {name}: {n} instance(s) x {runs} run(s)")
        fn = methods.episode_fn(
            name, domain.env, config.eval, config.batch.bnn, oracle_ddqn, domain.model_reward
        )
        if name == "oracle":  # one network per instance: its artifacts are batched too
            out = batched_episodes(fn, oracle.q_params, keys, domain.test_params, mesh,
                                    shared=False)
            seconds = np.full((n, runs), float(oracle.train_seconds) / n)
            out = dataclasses.replace(out, compute_s=seconds)
            bar.update(n * runs)
        elif timed and mesh is None:
            out = time_episodes(fn, art, keys, domain, bar)
        else:
            rate = (per_episode_s or {}).get(name)
            out = with_clock(
                bar, None if rate is None else (rate, n * runs), batched_episodes,
                fn, art, keys, domain.test_params, mesh, one_at_a_time=timed,
            )
            bar.update(n * runs)
        results[name] = out
        bar.close()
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
