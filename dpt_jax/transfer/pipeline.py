"""Algorithm 1 end to end on any :class:`~dpt_jax.transfer.domain.Domain`: the public entry point.

    doc = run(domain, config, seed=0, cache=StageCache(out / "artifacts"))

runs (or resumes, stage by stage) the batch phase, the oracle on the test instances, the test
phase of DPT, HiP-MDP, PCA, the oracle and random, and the diagnostics, and returns the results
document (``results.json``'s content): raw returns, scores against the best known policy with
bootstrap intervals and paired differences (:mod:`dpt_jax.transfer.scores`), the oracle-ratio
score beside them, the transfer gap and the experts' checks. With ``panel`` (the same family and
training instances, other test instances) the whole test phase is repeated on that panel, all
episodes of a method in one vmapped call, under ``doc["panel"]``. Writing files and figures is the
caller's business (``experiments.runner`` does it for the CLI).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh

from dpt_jax import distributed
from dpt_jax.artifacts import StageCache
from dpt_jax.transfer import diagnostics, methods, scores
from dpt_jax.transfer.config import TransferConfig
from dpt_jax.transfer.domain import Domain
from dpt_jax.transfer.oracle import (
    OracleStage,
    oracle_key_fields,
    oracle_template,
    train_oracle,
)
from dpt_jax.transfer.training import BatchArtifacts, Progress, _null_progress, train_batch

PyTree = Any
METHODS = ("DPT", "HiP-MDP", "PCA", "oracle", "random")
"""Every policy of the test phase, in results.json's order."""
SCORED = ("DPT", "HiP-MDP", "PCA")
"""The transfer methods that are scored and compared."""
OPTIONS = ("DPT-select",)
"""Methods :func:`test_phase` runs only when asked (``include``): not the paper's."""
PANEL_STREAM = 1
"""``fold_in`` index of the panel's oracle and test keys (the default instances use the keys)."""


def run(
    domain: Domain,
    config: TransferConfig,
    *,
    seed: int = 0,
    cache: StageCache | None = None,
    panel: Domain | None = None,
    panel_runs: int | None = None,
    progress: Progress = _null_progress,
    mesh: Mesh | None = None,
    log: Callable[[str], Any] = lambda msg: None,
    fixed_instances: bool = False,
) -> dict[str, Any]:
    """The whole of Algorithm 1 on ``domain`` (and ``panel``); returns the results document.

    ``panel_runs``: test-phase runs per panel instance (default ``config.num_runs``).
    ``cache``: where the stages are checkpointed and resumed from (``StageCache(dir)``); None
    trains every stage and keeps nothing. ``fixed_instances``: the test instances are a fixed set
    (navigation's two classes), so the intervals resample runs only, not instances.
    """
    cache = NoCache() if cache is None else cache
    if panel is not None and panel.train_names != domain.train_names:
        raise ValueError("the panel must share the domain's training instances")
    key = jax.random.key(seed)
    batch_key, oracle_key, test_key = jax.random.split(key, 3)
    started = time.perf_counter()
    log(f"batch phase: {domain.num_train} training instances ({', '.join(domain.train_names)})")
    art = train_batch(domain, batch_key, config, cache, progress, mesh)
    batch_s = time.perf_counter() - started

    evaluation = _evaluate_set(
        domain, art, config, cache, oracle_key, test_key, seed, timed=True, progress=progress,
        mesh=mesh, log=log, resample_instances=not fixed_instances,
    )
    log("diagnostics: experts against the best constant action; pi on the training instances")
    experts = expert_entries(domain, art, test_key, config)
    doc = {
        "domain": domain.name,
        "env": domain.env.spec,  # what defines the family besides its params (gymnax: --vary)
        "seed": seed,
        "config": dataclasses.asdict(config),
        "devices": [str(d) for d in jax.devices()],
        "process_count": jax.process_count(),
        "sharded": mesh is not None,
        "train_instances": list(domain.train_names),
        **evaluation,
        "experts": experts,
        "batch_phase_s": batch_s,
        "units": "raw environment returns (sum of per-step rewards of the first episode)",
    }
    if panel is not None:
        log(f"panel: {panel.num_test} more test instances, every episode of a method in one call")
        runs = config.num_runs if panel_runs is None else panel_runs
        doc["panel"] = _evaluate_set(
            panel, art, config.replace(num_runs=runs), cache,
            jax.random.fold_in(oracle_key, PANEL_STREAM),
            jax.random.fold_in(test_key, PANEL_STREAM), seed, timed=False, progress=progress,
            mesh=mesh, log=log, resample_instances=True,
        )
    doc["total_s"] = time.perf_counter() - started
    return doc


class NoCache:
    """A stand-in for :class:`~dpt_jax.artifacts.StageCache` that always computes."""

    def run(self, name: str, config: Any, compute: Callable[[], PyTree], template: Any) -> PyTree:
        del name, config, template
        return compute()


def _evaluate_set(
    domain: Domain,
    art: BatchArtifacts,
    config: TransferConfig,
    cache: StageCache,
    oracle_key: jax.Array,
    test_key: jax.Array,
    seed: int,
    *,
    timed: bool,
    progress: Progress,
    mesh: Mesh | None,
    log: Callable[[str], Any],
    resample_instances: bool,
) -> dict[str, Any]:
    """Oracle, test phase, transfer gap and scores on ``domain``'s test instances."""
    log(f"oracle: DDQN on each of {domain.num_test} test instance(s)")
    oracle = cached_oracle(domain, art, config, cache, oracle_key, seed, progress, mesh)
    runs = config.num_runs
    keys = jax.random.split(test_key, domain.num_test * runs).reshape(domain.num_test, runs)
    results = test_phase(
        domain, art, config, oracle, keys, timed=timed, progress=progress, mesh=mesh
    )
    log("diagnostics: pi(s, w) held at each training latent; each training expert")
    gap = diagnostics.transfer_gap(domain, art, config, keys)
    panel_scores = score_results(domain, results, gap, resample_instances=resample_instances)
    return {
        "test_instances": instance_docs(domain),
        "methods": results,
        "scores": panel_scores,
        "transfer_gap": gap_entry(domain, gap, results, panel_scores),
        "oracle": {
            "train_s": float(oracle.train_seconds),
            "selection_score": np.asarray(oracle.score).tolist(),
            "seed_index": np.asarray(oracle.seed_index).tolist(),
            "warm_start_expert": [
                domain.train_names[i] if i >= 0 else None
                for i in np.asarray(oracle.warm_start_expert)
            ],
        },
    }


def cached_oracle(
    domain: Domain,
    art: BatchArtifacts,
    config: TransferConfig,
    cache: StageCache,
    key: jax.Array,
    seed: int,
    progress: Progress = _null_progress,
    mesh: Mesh | None = None,
) -> OracleStage:
    """The oracle on ``domain``'s test instances, warm-started from ``art``'s experts (trained,
    or loaded from ``cache``: keyed by the test instances, the seed and the experts)."""
    return cache.run(
        "oracle",
        {
            "domain": domain.name,
            "env": domain.env.spec,
            "test_params": domain.test_params,
            "seed": seed,
            "experts": np.asarray(art.experts.episode_returns),  # which experts it may start from
            **oracle_key_fields(config),
        },
        lambda: train_oracle(domain, key, config, art.experts.q_params, progress, mesh),
        lambda: oracle_template(domain, config),
    )


# ---------------------------------------------------------------------------------------------
# Test phase


def test_phase(
    domain: Domain,
    art: BatchArtifacts,
    config: TransferConfig,
    oracle: OracleStage,
    keys: jax.Array,
    *,
    timed: bool = True,
    progress: Progress = _null_progress,
    mesh: Mesh | None = None,
    include: tuple[str, ...] = METHODS,
) -> dict[str, dict[str, Any]]:
    """Every method's first episode on every test instance, ``keys`` ``(num_test, runs)``.

    ``include``: the methods to run (default all of :data:`METHODS`; :data:`OPTIONS` too when
    named), returned in that order.

    ``timed``: each episode is its own call, timed after one compilation (Table 1's time column);
    with ``mesh`` too, all episodes run in one call sharded over it, each device looping over its
    share one episode at a time (:func:`dpt_jax.distributed.map_sharded`), so the returns are bit
    for bit the unsharded ones. Otherwise (a panel) all episodes of a method run in one vmapped
    call, sharded over ``mesh`` when given; batched code sums in another order than one episode's,
    so HiP-MDP's DDQN planning can turn the last bits into other actions (docs/architecture.md).
    Episodes of the batched paths get the call's time divided by the episode count.
    """
    env = domain.env
    unknown = set(include) - set(METHODS) - set(OPTIONS)
    if unknown:
        raise ValueError(
            f"include: unknown method(s) {sorted(unknown)}; expected {METHODS + OPTIONS}"
        )
    makers = {
        "DPT": lambda: methods.make_dpt(env, art, config),
        "DPT-select": lambda: methods.make_dpt_select(env, art, config, domain.model_reward),
        "PCA": lambda: methods.make_pca(env, art, config),
        "random": lambda: methods.make_random(env),
        "HiP-MDP": lambda: methods.make_hipmdp(env, art, config, domain.model_reward),
    }
    fns = {m: make() for m, make in makers.items() if m in include}
    n, runs = keys.shape
    bar = progress(len(include) * n * runs, f"test phase: {n} instance(s) x {runs} run(s)")
    results: dict[str, dict[str, Any]] = {}
    for name, fn in fns.items():
        if timed and mesh is None:
            timed_out = _time_episodes(fn, keys, domain, bar)
        else:
            timed_out = _batched_episodes(
                fn, keys, domain.test_params, mesh, one_at_a_time=timed
            )
            bar.update(n * runs)
        results[name] = _method_entry(*timed_out)
    if "oracle" in include:
        results["oracle"] = oracle_entry(domain, config, oracle, keys, mesh)
        bar.update(n * runs)
    bar.close()
    return {m: results[m] for m in METHODS + OPTIONS if m in include}


def _time_episodes(fn: methods.EpisodeFn, keys: jax.Array, domain: Domain, bar: Any):
    """Compile once, then time each (instance, run) episode on its own."""
    compiled = jax.jit(fn).lower(keys[0, 0], domain.test_instance(0))
    t0 = time.perf_counter()
    compiled = compiled.compile()
    compile_s = time.perf_counter() - t0
    n, runs = keys.shape
    T = domain.env.max_steps
    returns, seconds = np.zeros((n, runs)), np.zeros((n, runs))
    rewards, faults = np.zeros((n, runs, T)), np.zeros((n, runs), bool)
    paths = []
    for i in range(n):
        params = domain.test_instance(i)
        for r in range(runs):
            t = time.perf_counter()
            res = jax.block_until_ready(compiled(keys[i, r], params))
            seconds[i, r] = time.perf_counter() - t
            step_rewards = np.where(np.asarray(res.valid), np.asarray(res.reward), 0.0)
            rewards[i, r], returns[i, r] = step_rewards, step_rewards.sum()
            faults[i, r] = bool(np.any(np.asarray(res.fault)))
            if r == 0:
                paths.append(_path(res))
            bar.update(1)
    return compile_s, returns, seconds, rewards, faults, paths


def _batched_episodes(
    fn: Callable, keys: jax.Array, test_params: PyTree, mesh: Mesh | None, *extra: PyTree,
    one_at_a_time: bool = False,
):
    """All (instance, run) episodes of ``fn(key, params, *extra)`` in one call: vmapped, or with
    ``one_at_a_time`` (needs ``mesh``) each device mapping over its share; sharded over ``mesh``
    when given. ``extra`` per-instance inputs are repeated over runs like the params."""
    n, runs = keys.shape
    rep = lambda tree: jax.tree_util.tree_map(  # noqa: E731
        lambda x: np.repeat(np.asarray(x), runs, axis=0), tree
    )
    args = (keys.reshape(n * runs), rep(test_params), *(rep(e) for e in extra))
    total = n * runs
    if mesh is not None:
        args, total = distributed.pad_and_shard(args, mesh)
    run = distributed.map_sharded(fn, mesh) if one_at_a_time else jax.jit(jax.vmap(fn))
    t0 = time.perf_counter()
    compiled = run.lower(*args).compile()
    compile_s = time.perf_counter() - t0
    t = time.perf_counter()
    res = jax.block_until_ready(compiled(*args))
    elapsed = time.perf_counter() - t
    res = distributed.to_host(res, total) if mesh is not None else jax.device_get(res)
    T = res.reward.shape[-1]
    seconds = np.full((n, runs), elapsed / (n * runs))
    valid = np.asarray(res.valid).reshape(n, runs, T)
    step = np.where(valid, np.asarray(res.reward).reshape(n, runs, T), 0.0)  # as _time_episodes:
    returns = step.sum(axis=-1)  # summed in float32, curves accumulated in float64
    rewards = step.astype(np.float64)
    faults = np.asarray(res.fault).reshape(n, runs, T).any(axis=-1)
    first = jax.tree_util.tree_map(
        lambda x: np.asarray(x).reshape((n, runs) + x.shape[1:])[:, 0], res
    )
    paths = [_path(jax.tree_util.tree_map(lambda x, i=i: x[i], first)) for i in range(n)]
    return compile_s, returns, seconds, rewards, faults, paths


def _path(res) -> list[list[float]] | None:
    """The visited observations of one episode, kept only for 2-D observations (navigation)."""
    obs = np.asarray(res.obs)
    if obs.shape[-1] > 2:
        return None
    return obs[np.asarray(res.valid)].tolist()


def _method_entry(compile_s, returns, seconds, rewards, faults, paths) -> dict[str, Any]:
    cumulative = np.cumsum(rewards, axis=-1)
    entry = {
        "returns": returns.tolist(),
        "compute_s": seconds.tolist(),
        "curves": cumulative.mean(axis=1).tolist(),
        "curves_std": cumulative.std(axis=1).tolist(),
        "compile_s": compile_s,
        "faults": faults.any(axis=1).tolist(),
    }
    if any(p is not None for p in paths):
        entry["paths"] = paths
    return entry


def oracle_entry(
    domain: Domain, config: TransferConfig, oracle: OracleStage, keys: jax.Array,
    mesh: Mesh | None = None,
) -> dict[str, Any]:
    """The oracle's greedy episodes (all in one call); its compute_s is its training time."""
    from dpt_jax.transfer.oracle import oracle_ddqn

    cfg = oracle_ddqn(config)
    env = domain.env

    def episode(key, params, q_params):
        return methods.make_greedy(env, cfg, q_params)(key, params)

    c, returns, _, rewards, faults, paths = _batched_episodes(
        episode, keys, domain.test_params, mesh, oracle.q_params
    )
    n, runs = keys.shape
    seconds = np.full((n, runs), float(oracle.train_seconds) / n)
    entry = _method_entry(c, returns, seconds, rewards, faults, paths)
    entry["note"] = "compute_s is the oracle's DDQN training time per test instance (amortized)"
    return entry


# ---------------------------------------------------------------------------------------------
# Scores and diagnostics


def _reference_candidates(domain: Domain, gap: diagnostics.TransferGap):
    """The diagnostics' policies as ``R_best`` candidates: ``(returns, faults)`` by name."""
    held_r, held_f = np.asarray(gap.held_returns), np.asarray(gap.held_faults)
    exp_r, exp_f = np.asarray(gap.expert_returns), np.asarray(gap.expert_faults)
    returns, faults = {}, {}
    for j, name in enumerate([*domain.train_names, "mean"]):
        returns[f"pi at {name}"], faults[f"pi at {name}"] = held_r[:, j], held_f[:, j]
    for j, name in enumerate(domain.train_names):
        returns[f"expert {name}"], faults[f"expert {name}"] = exp_r[:, j], exp_f[:, j]
    return returns, faults


def score_results(
    domain: Domain,
    results: dict[str, dict[str, Any]],
    gap: diagnostics.TransferGap,
    *,
    resample_instances: bool = True,
    seed: int = 0,
) -> dict[str, Any]:
    """:func:`dpt_jax.transfer.scores.score_panel` of one test set's results."""
    ref, ref_faults = _reference_candidates(domain, gap)
    returns = {m: np.asarray(results[m]["returns"], dtype=float) for m in METHODS}
    faults = {
        m: np.broadcast_to(np.asarray(results[m]["faults"])[:, None], returns[m].shape)
        for m in METHODS
    }
    return scores.score_panel(
        returns, ref, {**faults, **ref_faults}, methods=SCORED, names=domain.test_names,
        resample_instances=resample_instances, seed=seed,
    )


def gap_entry(
    domain: Domain,
    gap: diagnostics.TransferGap,
    results: dict[str, dict[str, Any]],
    panel_scores: dict[str, Any],
) -> dict[str, Any]:
    """results.json's ``transfer_gap``: the diagnostics' references as mean raw returns over
    runs, scored like the methods (against ``R_best``; null where undefined or faulted)."""
    rand = np.asarray(results["random"]["returns"], dtype=float).mean(axis=1)
    r_best = np.asarray(
        [np.nan if v is None else v for v in panel_scores["r_best"]], dtype=float
    )

    def scored(returns, faults):
        mean, bad = np.asarray(returns).mean(axis=-1), np.asarray(faults).any(axis=-1)
        return mean, bad, np.where(bad, np.nan, scores.normalize(mean, rand, r_best))

    held, held_bad, held_score = scored(gap.held_returns, gap.held_faults)
    expert, expert_bad, expert_score = scored(gap.expert_returns, gap.expert_faults)

    def mean_of(per: np.ndarray) -> float | None:
        per = per[np.isfinite(per)]
        return float(per.mean()) if per.size else None

    def best(score: np.ndarray) -> np.ndarray:  # NaN only where every entry is
        finite = np.isfinite(score).any(axis=1)
        return np.where(finite, np.nanmax(np.where(np.isfinite(score), score, -np.inf), axis=1),
                        np.nan)

    json_scores = lambda a: [[None if np.isnan(v) else float(v) for v in row] for row in a]  # noqa: E731
    return {
        "note": (
            "pi(s, w) held for the whole first episode at each training latent (last: their mean, "
            "where w_b starts), acting as DPT acts; and each training expert acting greedily. "
            "Returns are means over the test phase's runs (same keys); scores as in 'scores' "
            "(against R_best), null where undefined or an episode faulted."
        ),
        "held_latents": [*domain.train_names, "mean"],
        "held_returns": held.tolist(),
        "held_scores": json_scores(held_score),
        "held_faults": held_bad.tolist(),
        "experts": list(domain.train_names),
        "expert_returns": expert.tolist(),
        "expert_scores": json_scores(expert_score),
        "expert_faults": expert_bad.tolist(),
        "summary": {
            "DPT": panel_scores["methods"]["DPT"]["mean"],
            "held_at_mean": mean_of(held_score[:, -1]),
            "held_at_best_latent": mean_of(best(held_score[:, :-1])),
            "best_expert": mean_of(best(expert_score)),
        },
    }


def expert_entries(
    domain: Domain, art: BatchArtifacts, key: jax.Array, config: TransferConfig
) -> list[dict[str, Any]]:
    """results.json's ``experts``: each training expert's greedy return, the best constant-action
    policy's, and pi held at the instance's own latent and at the mean latent (acting as DPT
    acts; ``null`` where an episode faulted), each a mean over ``episodes`` keys."""
    env = domain.env
    episodes = 5
    actions = jnp.arange(env.num_actions, dtype=jnp.int32)
    const_keys = jax.vmap(
        lambda a: jax.random.split(jax.random.fold_in(key, a), domain.num_train * episodes)
    )(actions).reshape(env.num_actions, domain.num_train, episodes)

    def per_action(keys, a):  # (n_train, episodes) returns and faults of always-``a``
        episode = methods.make_constant(env, a)
        res = jax.vmap(jax.vmap(episode, in_axes=(0, None)), in_axes=(0, 0))(
            keys, domain.train_params
        )
        return res.episode_return, jnp.any(res.fault, axis=-1)

    const_returns, const_faults = (
        np.asarray(x).swapaxes(0, 1)  # (n_train, A, episodes)
        for x in jax.jit(jax.vmap(per_action))(const_keys, actions)
    )
    # fold_in(key, a) for a < num_actions keyed the constants: num_actions is a fresh branch
    fid_keys = jax.random.split(
        jax.random.fold_in(key, env.num_actions), domain.num_train * episodes
    )
    fid = diagnostics.distillation_fidelity(
        domain, art, config, fid_keys.reshape(domain.num_train, episodes)
    )

    def mean_or_null(returns, faults) -> list[float | None]:
        mean, bad = np.asarray(returns).mean(axis=1), np.asarray(faults).any(axis=1)
        return [None if b else float(m) for m, b in zip(mean, bad, strict=True)]

    own = mean_or_null(fid.own_returns, fid.own_faults)
    at_mean = mean_or_null(fid.mean_returns, fid.mean_faults)
    entries = []
    for i, name in enumerate(domain.train_names):
        const, const_action, faulted = best_constant(const_returns[i], const_faults[i])
        entries.append({
            "name": name,
            "greedy_return": float(art.distill.greedy_returns[i]),
            "best_constant_return": const,
            "best_constant_action": const_action,
            "constant_faulted_actions": faulted,
            "distilled_return": own[i],
            "distilled_at_mean_return": at_mean[i],
        })
    return entries


def best_constant(
    returns: np.ndarray, faults: np.ndarray
) -> tuple[float | None, int | None, list[int]]:
    """Of the constant-action policies, ``returns`` and ``faults`` (actions, episodes): the best
    mean return and its action among those whose episodes never faulted, and the faulted actions
    (a faulted episode's return is NaN and says nothing; (None, None, all) if every one faulted)."""
    faulted = np.asarray(faults).any(axis=1)
    means = np.where(faulted, -np.inf, np.asarray(returns).mean(axis=1))
    bad = [int(a) for a in np.flatnonzero(faulted)]
    if faulted.all():
        return None, None, bad
    a = int(np.argmax(means))
    return float(means[a]), a, bad


def instance_docs(domain: Domain) -> list[dict[str, Any]]:
    """Name and hidden parameters of every test instance."""
    docs = []
    for i, name in enumerate(domain.test_names):
        p = domain.test_instance(i)
        if dataclasses.is_dataclass(p):
            fields = {f.name: _scalar(getattr(p, f.name)) for f in dataclasses.fields(p)}
        else:
            leaves = jax.tree_util.tree_leaves_with_path(p)
            fields = {jax.tree_util.keystr(k): _scalar(v) for k, v in leaves}
        docs.append({"name": name, "params": fields})
    return docs


def _scalar(x: Any) -> Any:
    a = np.asarray(x)
    return float(a) if a.ndim == 0 else a.tolist()


__all__ = [
    "METHODS",
    "NoCache",
    "OPTIONS",
    "SCORED",
    "best_constant",
    "cached_oracle",
    "expert_entries",
    "gap_entry",
    "instance_docs",
    "oracle_entry",
    "run",
    "score_results",
    "test_phase",
]
