"""The shared experiment runner: CLI, batch phase, test phase, results, table and figures.

Each domain module (``experiments.hiv``, ``.acrobot``, ``.navigation``) supplies an
:class:`ExperimentSpec`; :func:`main` does the rest:

    python -m experiments.hiv [--quick] [--out DIR] [--seed N] [--runs N]
                              [--num-test N [--test-seed S] | --test-instances FILE] [--shard]
                              [--coordinator HOST:PORT --num-processes N --process-id I]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import sys
import time
from collections.abc import Callable
from importlib import metadata
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from dpt_jax import distributed
from dpt_jax.artifacts import ArtifactError, StageCache, atomic_write_json
from dpt_jax.envs.core import index_tree
from dpt_jax.transfer import diagnostics, methods
from dpt_jax.transfer.config import TransferConfig
from dpt_jax.transfer.domain import Domain
from dpt_jax.transfer.training import (
    NumericalFault,
    expert_snapshot_fields,
    expert_stage_template,
    train_batch,
    train_experts,
)

PyTree = Any
METHODS = ("DPT", "HiP-MDP", "PCA", "oracle", "random")

# Three DAgger rounds in every domain: cloning never shows pi(s, w) the states a transfer episode
# reaches; chosen on HIV validation patients (docs/results.md#relabelling-dagger-rounds).
DAGGER = {"dagger_rounds": 3}
QUICK_DAGGER = {"dagger_rounds": 1, "dagger_episodes": 2, "dagger_steps": 100}
"""The smallest relabelling that still runs every code path, for ``--quick``."""


@dataclasses.dataclass(frozen=True)
class ExperimentSpec:
    """What a domain module supplies to the runner."""

    name: str
    """Domain name (``hiv``, ``acrobot``, ``navigation``)."""
    build_domain: Callable[..., Domain]
    """``(num_test, test_instances, test_seed=None) -> Domain``; instances from --test-instances."""
    config: Callable[[bool], TransferConfig]
    """``quick -> TransferConfig``."""
    paper: dict[str, Any]
    """The paper's Table 1 figures for this domain, for the report."""
    parse_instances: Callable[[Any], list[dict]]
    """Validate a --test-instances JSON document; raises ValueError naming the bad entry."""
    extra_figures: Callable[..., list[str]] | None = None
    """Optional ``(out_dir, domain, artifacts, results) -> [png names]`` for domain figures."""


class CLIError(Exception):
    """A user error reported as one line and exit status 2."""


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, no usage dump
        raise CLIError(message)


def build_parser(spec: ExperimentSpec) -> argparse.ArgumentParser:
    """The command-line interface of ``python -m experiments.<domain>``."""
    p = _Parser(
        prog=f"python -m experiments.{spec.name}",
        description=f"DPT vs HiP-MDP vs PCA on the {spec.name} HiP-MDP (Table 1 and Figure 2).",
    )
    p.add_argument(
        "--out",
        type=Path,
        default=Path("runs") / spec.name,
        help="output directory: results.json, table.md, figures, artifacts/",
    )
    p.add_argument("--seed", type=int, default=0, help="seed of all learning randomness")
    p.add_argument(
        "--runs",
        type=int,
        default=None,
        help="test-phase runs per test instance (default 5; 2 with --quick)",
    )
    p.add_argument(
        "--quick",
        action="store_true",
        help="tiny budgets: the whole pipeline in about two minutes (smoke test)",
    )
    g = p.add_mutually_exclusive_group()
    g.add_argument(
        "--num-test",
        type=int,
        default=None,
        help="draw this many new test instances from the prior instead of the defaults",
    )
    g.add_argument(
        "--test-instances",
        type=Path,
        default=None,
        help="JSON file of test instances; reuses trained artifacts in --out",
    )
    p.add_argument(
        "--test-seed",
        type=int,
        default=None,
        help="seed of the --num-test draw (default: the domain's fixed seed), e.g. for a "
        "validation set apart from the reported one",
    )
    p.add_argument("--no-progress", action="store_true", help="hide progress bars")
    p.add_argument(
        "--shard",
        action="store_true",
        help="shard the instance axis over all devices (implied with several processes)",
    )
    distributed.add_cli_flags(p)
    return p


def parse_args(spec: ExperimentSpec, argv: list[str] | None) -> tuple[argparse.Namespace, Any]:
    """Parse and validate the CLI; returns (args, parsed test instances or None)."""
    args = build_parser(spec).parse_args(argv)
    if args.runs is not None and args.runs < 1:
        raise CLIError(f"--runs must be >= 1, got {args.runs}")
    if args.num_test is not None and args.num_test < 1:
        raise CLIError(f"--num-test must be >= 1, got {args.num_test}")
    if args.seed < 0:
        raise CLIError(f"--seed must be >= 0, got {args.seed}")
    if args.test_seed is not None:
        if args.num_test is None:
            raise CLIError("--test-seed needs --num-test (it seeds that draw)")
        if args.test_seed < 0:
            raise CLIError(f"--test-seed must be >= 0, got {args.test_seed}")
    instances = None
    if args.test_instances is not None:
        path = args.test_instances
        try:
            doc = json.loads(path.read_text())
        except FileNotFoundError as err:
            raise CLIError(f"--test-instances: {path} does not exist") from err
        except (json.JSONDecodeError, UnicodeDecodeError) as err:
            raise CLIError(f"--test-instances: {path} is not valid JSON ({err})") from err
        try:
            instances = spec.parse_instances(doc)
        except ValueError as err:
            raise CLIError(f"--test-instances: {path}: {err}") from err
    return args, instances


def _progress_factory(enabled: bool):
    from tqdm.auto import tqdm

    def make(total: int, desc: str):
        return tqdm(total=total, desc=desc, disable=not enabled, leave=False, dynamic_ncols=True)

    return make


def versions(extra: tuple[str, ...] = ()) -> dict[str, str]:
    """Versions of Python, the numerical stack and the ``extra`` packages."""
    out = {"python": platform.python_version()}
    for pkg in ("jax", "jaxlib", "flax", "optax", "gymnasium", "numpy", "chex", "dpt_jax", *extra):
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            out[pkg] = "not installed"
    return out


def _time_episodes(
    fn: methods.EpisodeFn, keys: jax.Array, domain: Domain, runs: int
) -> tuple[float, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Compile once, then time each (instance, run) episode; returns compile s, returns, seconds,
    per-step rewards and validity masks, and fault flags."""
    jitted = jax.jit(fn)
    p0 = domain.test_instance(0)
    t0 = time.perf_counter()
    compiled = jitted.lower(keys[0, 0], p0).compile()
    compile_s = time.perf_counter() - t0
    n = domain.num_test
    T = domain.env.max_steps
    returns = np.zeros((n, runs))
    seconds = np.zeros((n, runs))
    rewards = np.zeros((n, runs, T))
    faults = np.zeros((n, runs), bool)
    paths = []
    for i in range(n):
        params = domain.test_instance(i)
        for r in range(runs):
            t = time.perf_counter()
            res = jax.block_until_ready(compiled(keys[i, r], params))
            seconds[i, r] = time.perf_counter() - t
            valid = np.asarray(res.valid)
            step_rewards = np.where(valid, np.asarray(res.reward), 0.0)
            rewards[i, r] = step_rewards
            returns[i, r] = float(step_rewards.sum())
            faults[i, r] = bool(np.any(np.asarray(res.fault)))
            if r == 0:
                paths.append(_path(res))
    return compile_s, returns, seconds, rewards, faults, paths


def _time_episodes_sharded(
    fn: methods.EpisodeFn, keys: jax.Array, domain: Domain, runs: int, mesh: Any
) -> tuple[float, np.ndarray, np.ndarray, np.ndarray, np.ndarray, list]:
    """:func:`_time_episodes` with all (instance, run) episodes in one vmapped call sharded over
    ``mesh``; each episode's seconds are the call's wall time divided by the episode count."""
    n, T = domain.num_test, domain.env.max_steps
    params = jax.tree_util.tree_map(
        lambda x: np.repeat(np.asarray(x), runs, axis=0), domain.test_params
    )
    placed, total = distributed.pad_and_shard((keys.reshape(n * runs), params), mesh)
    t0 = time.perf_counter()
    compiled = jax.jit(jax.vmap(fn)).lower(*placed).compile()
    compile_s = time.perf_counter() - t0
    t = time.perf_counter()
    res = distributed.to_host(jax.block_until_ready(compiled(*placed)), total)
    seconds = np.full((n, runs), (time.perf_counter() - t) / total)
    valid = res.valid.reshape(n, runs, T)
    rewards = np.where(valid, res.reward.reshape(n, runs, T), 0.0)
    faults = res.fault.reshape(n, runs, T).any(axis=-1)
    first = jax.tree_util.tree_map(lambda x: x.reshape((n, runs) + x.shape[1:])[:, 0], res)
    paths = [_path(jax.tree_util.tree_map(lambda x, i=i: x[i], first)) for i in range(n)]
    return compile_s, rewards.sum(axis=-1), seconds, rewards, faults, paths


def _path(res) -> list[list[float]] | None:
    """The visited observations of one episode, kept only for 2-D observations (navigation)."""
    obs = np.asarray(res.obs)
    if obs.shape[-1] > 2:
        return None
    return obs[np.asarray(res.valid)].tolist()


def run_experiment(spec: ExperimentSpec, argv: list[str] | None = None) -> dict[str, Any]:
    """Parse ``argv``, run the whole pipeline, write the outputs, and return results.json's dict."""
    args, instances = parse_args(spec, argv)
    try:
        distributed.initialize(args.coordinator, args.num_processes, args.process_id)
    except (ValueError, RuntimeError) as err:
        raise CLIError(str(err)) from err
    mesh = distributed.make_mesh() if args.shard or jax.process_count() > 1 else None
    primary = distributed.is_primary()
    config = spec.config(args.quick)
    if args.runs is not None:
        config = config.replace(num_runs=args.runs)
    elif args.quick:
        config = config.replace(num_runs=2)
    domain = spec.build_domain(args.num_test, instances, test_seed=args.test_seed)
    out: Path = args.out
    if primary:
        out.mkdir(parents=True, exist_ok=True)
    progress = _progress_factory(not args.no_progress and primary)
    log = lambda msg: primary and print(f"[{spec.name}] {msg}", flush=True)  # noqa: E731
    cache = StageCache(out / "artifacts", on_event=log)
    if jax.process_count() > 1:
        cache = distributed.PrimaryWritesCache(cache)
    key = jax.random.key(args.seed)
    batch_key, oracle_key, test_key = jax.random.split(key, 3)
    started = time.perf_counter()

    log(f"batch phase: {domain.num_train} training instances ({', '.join(domain.train_names)})")
    art = train_batch(domain, batch_key, config, cache, progress, mesh)
    batch_s = time.perf_counter() - started

    log(f"oracle: DDQN on each of {domain.num_test} test instances with the batch budget")
    oracle_cfg = {
        "domain": domain.name,
        "env": domain.env.spec,
        "test_params": domain.test_params,
        "ddqn": config.ddqn,
        "seed": args.seed,
        **expert_snapshot_fields(config),
    }
    oracle = cache.run(
        "oracle",
        oracle_cfg,
        lambda: train_experts(
            domain, oracle_key, domain.test_params, config.ddqn, 1, progress, "oracle", mesh,
            config.expert_snapshot_episodes,
        ),
        lambda: expert_stage_template(domain, domain.test_params, config.ddqn, 1),
    )

    runs = config.num_runs
    keys = jax.random.split(test_key, domain.num_test * runs).reshape(domain.num_test, runs)
    env = domain.env
    results: dict[str, Any] = {}
    oracle_fns = [
        methods.make_greedy(env, config.ddqn, index_tree(oracle.q_params, i))
        for i in range(domain.num_test)
    ]
    method_fns = {
        "DPT": methods.make_dpt(env, art, config),
        "HiP-MDP": methods.make_hipmdp(env, art, config, domain.model_reward),
        "PCA": methods.make_pca(env, art, config),
        "random": methods.make_random(env),
    }
    for name in ("DPT", "PCA", "random", "HiP-MDP"):
        log(f"test phase: {name}, {domain.num_test} instance(s) x {runs} run(s)")
        timed = (
            _time_episodes(method_fns[name], keys, domain, runs)
            if mesh is None
            else _time_episodes_sharded(method_fns[name], keys, domain, runs, mesh)
        )
        results[name] = _method_entry(*timed)
    log("test phase: oracle")
    entry = _oracle_entry(oracle_fns, keys, domain, runs, oracle)
    results["oracle"] = entry

    log("diagnostics: pi(s, w) held at each training latent; each training expert")
    experts = _expert_entries(domain, art, test_key, config)
    gap = _gap_entry(domain, diagnostics.transfer_gap(domain, art, config, keys), results)
    doc = {
        "domain": spec.name,
        "seed": args.seed,
        "test_seed": args.test_seed,
        "quick": bool(args.quick),
        "config": dataclasses.asdict(config),
        "versions": versions(),
        "devices": [str(d) for d in jax.devices()],
        "process_count": jax.process_count(),
        "sharded": mesh is not None,
        "test_instances": _instance_docs(domain),
        "train_instances": list(domain.train_names),
        "methods": {m: results[m] for m in METHODS},
        "scores": _scores(results),
        "experts": experts,
        "transfer_gap": gap,
        "batch_phase_s": batch_s,
        "total_s": time.perf_counter() - started,
        "units": "raw environment returns (sum of per-step rewards of the first episode)",
    }
    if not primary:
        return doc
    atomic_write_json(out / "results.json", doc)
    from experiments import report

    report.write_table(out / "table.md", doc, spec.paper)
    figures = report.write_curves(out, doc)
    if spec.extra_figures is not None:
        figures += spec.extra_figures(out, domain, art, doc)
    log(f"wrote {out / 'results.json'}, {out / 'table.md'}, " + ", ".join(figures))
    print(report.summary(doc), flush=True)
    for m in METHODS:
        if any(results[m]["faults"]):
            log(f"WARNING: {m} hit numerical faults in some runs (see results.json 'faults')")
    return doc


def _method_entry(compile_s, returns, seconds, rewards, faults, paths) -> dict[str, Any]:
    entry = {
        "returns": returns.tolist(),
        "compute_s": seconds.tolist(),
        "curves": np.cumsum(rewards, axis=-1).mean(axis=1).tolist(),
        "curves_std": np.cumsum(rewards, axis=-1).std(axis=1).tolist(),
        "compile_s": compile_s,
        "faults": faults.any(axis=1).tolist(),
    }
    if any(p is not None for p in paths):
        entry["paths"] = paths
    return entry


def _oracle_entry(fns, keys, domain, runs, oracle) -> dict[str, Any]:
    n = domain.num_test
    T = domain.env.max_steps
    returns, seconds = np.zeros((n, runs)), np.zeros((n, runs))
    rewards, faults = np.zeros((n, runs, T)), np.zeros((n, runs), bool)
    compile_s = 0.0
    train_s = float(oracle.train_seconds) / n
    paths = []
    for i, fn in enumerate(fns):
        c, ret, _, rew, flt, path = _single(fn, keys[i], domain.test_instance(i), runs, T)
        compile_s = max(compile_s, c)
        returns[i], rewards[i], faults[i] = ret, rew, flt
        seconds[i] = train_s
        paths.append(path)
    entry = _method_entry(compile_s, returns, seconds, rewards, faults, paths)
    entry["note"] = "compute_s is the DDQN training time on the test instance (amortized)"
    return entry


def _single(fn, keys, params, runs, T):
    jitted = jax.jit(fn)
    t0 = time.perf_counter()
    compiled = jitted.lower(keys[0], params).compile()
    compile_s = time.perf_counter() - t0
    returns, seconds = np.zeros(runs), np.zeros(runs)
    rewards, faults = np.zeros((runs, T)), np.zeros(runs, bool)
    path = None
    for r in range(runs):
        t = time.perf_counter()
        res = jax.block_until_ready(compiled(keys[r], params))
        seconds[r] = time.perf_counter() - t
        step = np.where(np.asarray(res.valid), np.asarray(res.reward), 0.0)
        rewards[r], returns[r] = step, step.sum()
        faults[r] = bool(np.any(np.asarray(res.fault)))
        if r == 0:
            path = _path(res)
    return compile_s, returns, seconds, rewards, faults, path


def _score_bounds(results: dict[str, Any]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per test instance: random's mean return, the oracle's margin over it, and margin > 0."""
    rand = np.mean(results["random"]["returns"], axis=1)
    span = np.mean(results["oracle"]["returns"], axis=1) - rand
    return rand, span, span > 0


def _normalize(
    mean_returns: np.ndarray, rand: np.ndarray, span: np.ndarray, defined: np.ndarray
) -> np.ndarray:
    """(R - R_random) / (R_oracle - R_random) over a leading instance axis; NaN where undefined."""
    shape = (-1,) + (1,) * (np.ndim(mean_returns) - 1)
    safe = np.where(defined, span, 1.0).reshape(shape)
    return np.where(defined.reshape(shape), (mean_returns - rand.reshape(shape)) / safe, np.nan)


def _scores(results: dict[str, Any]) -> dict[str, Any]:
    """(R - R_random) / (R_oracle - R_random) per method, per test instance (means over runs).

    An instance whose oracle is no better than random has no meaningful score (the ratio's sign
    flips): its score is NaN (``null`` in JSON), it is listed under ``"undefined"`` and left out
    of the mean.
    """
    bounds = _score_bounds(results)
    defined = bounds[2]
    out: dict[str, Any] = {}
    for m in ("DPT", "HiP-MDP", "PCA"):
        per = _normalize(np.mean(results[m]["returns"], axis=1), *bounds)
        mean = float(np.mean(per[defined])) if defined.any() else None
        out[m] = {
            "per_instance": [None if np.isnan(v) else float(v) for v in per],
            "mean": mean,
            "undefined": [int(i) for i in np.flatnonzero(~defined)],
        }
    return out


def _gap_entry(domain: Domain, gap: diagnostics.TransferGap, results: dict) -> dict[str, Any]:
    """results.json's ``transfer_gap``: the references of :mod:`dpt_jax.transfer.diagnostics`,
    as mean raw returns over runs and scores against this run's oracle and random."""
    bounds = _score_bounds(results)
    defined = bounds[2]

    def scored(returns, faults):
        mean, bad = np.asarray(returns).mean(axis=-1), np.asarray(faults).any(axis=-1)
        return mean, bad, np.where(bad, np.nan, _normalize(mean, *bounds))

    held, held_bad, held_score = scored(gap.held_returns, gap.held_faults)
    expert, expert_bad, expert_score = scored(gap.expert_returns, gap.expert_faults)

    def mean_of(per: np.ndarray) -> float | None:
        per = per[defined & np.isfinite(per)]
        return float(per.mean()) if per.size else None

    best = lambda score: np.fmax.reduce(score, axis=1)  # noqa: E731  (NaN only if all are)
    json_scores = lambda a: [[None if np.isnan(v) else float(v) for v in row] for row in a]  # noqa: E731
    dpt = _normalize(np.mean(results["DPT"]["returns"], axis=1), *bounds)
    return {
        "note": (
            "pi(s, w) held for the whole first episode at each training latent (last: their mean, "
            "where w_b starts), acting as DPT acts; and each training expert acting greedily. "
            "Returns are means over the test phase's runs (same keys); scores as in 'scores', "
            "null where the oracle is no better than random or an episode faulted."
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
            "DPT": mean_of(dpt),
            "held_at_mean": mean_of(held_score[:, -1]),
            "held_at_best_latent": mean_of(best(held_score[:, :-1])),
            "best_expert": mean_of(best(expert_score)),
        },
    }


def _expert_entries(domain: Domain, art, key, config: TransferConfig) -> list[dict[str, Any]]:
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


def _instance_docs(domain: Domain) -> list[dict[str, Any]]:
    docs = []
    for i, name in enumerate(domain.test_names):
        p = domain.test_instance(i)
        fields = {f.name: float(np.asarray(getattr(p, f.name))) for f in dataclasses.fields(p)}
        docs.append({"name": name, "params": fields})
    return docs


def main(spec: ExperimentSpec, argv: list[str] | None = None) -> int:
    """CLI entry point: returns the exit status (user errors: one line on stderr, status 2)."""
    try:
        run_experiment(spec, argv)
    except CLIError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except NumericalFault as err:
        print(f"numerical fault: {err}", file=sys.stderr)
        return 3
    except ArtifactError as err:
        print(f"artifact error: {err}", file=sys.stderr)
        return 4
    except KeyboardInterrupt:
        print("interrupted; finished stages are checkpointed and will be reused", file=sys.stderr)
        return 130
    return 0
