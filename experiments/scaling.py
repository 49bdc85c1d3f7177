"""How DPT's transfer grows with the training batch: score against the number of training instances.

    python -m experiments.scaling --domain hiv --num-train 10,20,40,80 [--seeds 0,1,2]
           [--num-test 20] [--test-seed S] [--out DIR] [--quick] [--with-hipmdp]

For every seed and every N, the batch phase on the first N training instances (the presets, then
nested draws from the prior: see ``dpt_jax.transfer.families.training_batch``), with the budgets
counted over the batch grown by ``TransferConfig.for_batch``. Each batch phase runs in its own
process, so its seconds per stage and its peak memory are its own; its stages are checkpointed
under ``--artifacts`` and resumed like every run's. Then, on one shared panel of test instances,
DPT and PCA (HiP-MDP with ``--with-hipmdp``), the random policy, and the diagnostics (each training
expert; pi(s, w) held at each training latent). The oracle is trained once per panel instance,
fine-tuned from the best expert of the largest batch (first seed), and shared across N.

Scores are against the best known policy *of the whole study* (the best mean return on the
instance of any policy evaluated at any N and seed), so points at different N share one yardstick.
Outputs in ``--out``: ``scaling.json``, ``scaling.md``, ``scaling_num_train.png``; per point
``points/N{n}_seed{s}.json`` (reused when present). Each batch phase's cost record is
``ARTIFACTS/cost/N{n}_seed{s}.json``, beside its checkpoints.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import json
import multiprocessing
import resource
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from dpt_jax.artifacts import ArtifactError, StageCache, atomic_write_json
from dpt_jax.transfer import scores
from dpt_jax.transfer.families import VALIDATION_TEST_SEED
from dpt_jax.transfer.training import NumericalFault
from experiments.runner import (
    CLIError,
    ExperimentSpec,
    _Parser,
    _progress_factory,
    _seed_list,
    exit_status,
    versions,
)

DOMAINS = ("hiv", "acrobot")
"""Domains with a prior to grow the batch from."""
STAGES = ("experts", "bnn", "distill", "pca")
"""The batch phase's stages, in order (dpt_jax.transfer.training)."""
DEFAULT_NUM_TEST = 20
"""Panel size by default (2 with --quick)."""
DEFAULT_RUNS = 1
"""Test-phase runs per panel instance: the spread is across instances (see ExperimentSpec)."""


def _count_list(text: str) -> list[int]:
    try:
        counts = [int(part) for part in text.split(",") if part.strip()]
    except ValueError as err:
        raise argparse.ArgumentTypeError(
            f"expected comma-separated integers, got {text!r}"
        ) from err
    if not counts or min(counts) < 1 or len(set(counts)) != len(counts):
        raise argparse.ArgumentTypeError(f"expected distinct counts >= 1, got {text!r}")
    return sorted(counts)


def build_parser() -> argparse.ArgumentParser:
    """The command-line interface of ``python -m experiments.scaling``."""
    p = _Parser(
        prog="python -m experiments.scaling",
        description="DPT's transfer against the number of training instances N: one batch "
        "phase per N and seed, DPT and PCA on one shared panel, scores against the best known "
        "policy with 95%% bootstrap intervals; scaling.json, scaling.md, scaling_num_train.png.",
    )
    p.add_argument("--domain", choices=DOMAINS, default="hiv", help="the family (default hiv)")
    p.add_argument(
        "--num-train",
        type=_count_list,
        required=True,
        help="comma-separated training batch sizes, e.g. 10,20,40,80",
    )
    p.add_argument("--seed", type=int, default=0, help="the pipeline seed (one seed)")
    p.add_argument(
        "--seeds", type=_seed_list, default=None, help="comma-separated pipeline seeds, e.g. 0,1,2"
    )
    p.add_argument(
        "--num-test",
        type=int,
        default=None,
        help=f"panel size (default {DEFAULT_NUM_TEST}; 2 with --quick)",
    )
    p.add_argument(
        "--test-seed",
        type=int,
        default=None,
        help="seed of the panel's draw (default: the domain's reported panel seed; "
        f"{VALIDATION_TEST_SEED} is the validation panel settings are chosen on)",
    )
    p.add_argument(
        "--runs",
        type=int,
        default=DEFAULT_RUNS,
        help=f"test-phase runs per panel instance (default {DEFAULT_RUNS})",
    )
    p.add_argument(
        "--out", type=Path, default=None, help="output directory (default runs/scaling_<domain>)"
    )
    p.add_argument(
        "--artifacts",
        type=Path,
        default=None,
        help="checkpoint directory of the batch phases (default OUT/artifacts); share it "
        "between a validation and a reported panel to train each batch once",
    )
    p.add_argument("--quick", action="store_true", help="tiny budgets (smoke test)")
    p.add_argument("--with-hipmdp", action="store_true", help="run the HiP-MDP baseline too")
    p.add_argument(
        "--with-select",
        action="store_true",
        help="run DPT-select too: pi acts at the candidate latent with the best return in the "
        "BNN model (an option beside the paper's DPT; dpt_jax.transfer.methods)",
    )
    p.add_argument(
        "--fixed-policy-steps",
        action="store_true",
        help="keep the paper batch's distillation steps (policy.num_steps, dagger_steps) at "
        "every N, the rest of TransferConfig.for_batch applied (a lever to measure; experts "
        "and BNN are shared with the default's checkpoints)",
    )
    p.add_argument(
        "--batch-only",
        action="store_true",
        help="train (or resume) the batch phases and stop: e.g. one seed per process sharing "
        "--artifacts and --out, then one run with every seed evaluates",
    )
    p.add_argument(
        "--available-only",
        action="store_true",
        help="train nothing: evaluate the (N, seed) points whose batch phase is checkpointed "
        "and list the others in scaling.json as missing",
    )
    p.add_argument(
        "--oracle-num-train",
        type=int,
        default=None,
        help="the batch whose experts (first seed) the oracle is fine-tuned from (default the "
        "largest N); fix it to add N later without re-evaluating the points",
    )
    p.add_argument("--no-progress", action="store_true", help="hide progress bars")
    return p


@dataclasses.dataclass(frozen=True)
class Study:
    """A scaling study's settings, validated from the CLI."""

    domain: str
    num_train: tuple[int, ...]
    seeds: tuple[int, ...]
    num_test: int
    test_seed: int
    role: str
    runs: int
    out: Path
    artifacts: Path
    quick: bool
    with_hipmdp: bool
    progress: bool
    batch_only: bool = False
    with_select: bool = False
    fixed_policy_steps: bool = False
    available_only: bool = False
    oracle_num_train: int | None = None


def parse_args(argv: list[str] | None) -> Study:
    """Parse and validate the CLI (one-line CLIError on bad input)."""
    args = build_parser().parse_args(argv)
    spec = load_spec(args.domain)
    if args.seed < 0:
        raise CLIError(f"--seed must be >= 0, got {args.seed}")
    if args.runs < 1:
        raise CLIError(f"--runs must be >= 1, got {args.runs}")
    num_test = args.num_test
    if num_test is None:
        num_test = 2 if args.quick else DEFAULT_NUM_TEST
    if num_test < 1:
        raise CLIError(f"--num-test must be >= 1, got {num_test}")
    test_seed = spec.panel_seed if args.test_seed is None else args.test_seed
    if test_seed < 0:
        raise CLIError(f"--test-seed must be >= 0, got {test_seed}")
    role = (
        "validation" if test_seed == VALIDATION_TEST_SEED
        else "reported" if test_seed == spec.panel_seed else "other"
    )
    if args.oracle_num_train is not None and args.oracle_num_train not in args.num_train:
        raise CLIError(
            f"--oracle-num-train must be one of --num-train, got {args.oracle_num_train}"
        )
    if args.batch_only and args.available_only:
        raise CLIError("--batch-only and --available-only exclude each other")
    out = args.out or Path("runs") / f"scaling_{args.domain}"
    return Study(
        domain=args.domain,
        num_train=tuple(args.num_train),
        seeds=tuple(args.seeds) if args.seeds is not None else (args.seed,),
        num_test=num_test,
        test_seed=test_seed,
        role=role,
        runs=args.runs,
        out=out,
        artifacts=args.artifacts or out / "artifacts",
        quick=args.quick,
        with_hipmdp=args.with_hipmdp,
        progress=not args.no_progress,
        batch_only=args.batch_only,
        with_select=args.with_select,
        fixed_policy_steps=args.fixed_policy_steps,
        available_only=args.available_only,
        oracle_num_train=args.oracle_num_train,
    )


def load_spec(domain: str) -> ExperimentSpec:
    """The experiment module's spec of ``domain`` (``experiments.hiv.SPEC``, ...)."""
    return importlib.import_module(f"experiments.{domain}").SPEC


def study_config(study: Study, n: int):
    """The TransferConfig of batch size ``n``: the domain's budgets, grown for the batch."""
    spec = load_spec(study.domain)
    base = spec.config(study.quick).replace(num_runs=study.runs)
    config = base.for_batch(n, spec.num_train)
    if study.fixed_policy_steps:
        config = config.replace(policy=base.policy, dagger_steps=base.dagger_steps)
    return config


def panel_domain(study: Study, n: int):
    """The shared panel with the first ``n`` training instances (names ``panel_i``)."""
    spec = load_spec(study.domain)
    domain = spec.build_domain(study.num_test, None, test_seed=study.test_seed, num_train=n)
    return dataclasses.replace(
        domain, test_names=tuple(f"panel_{i}" for i in range(study.num_test))
    )


# ---------------------------------------------------------------------------------------------
# The batch phase of one point, in its own process


class TimedCache:
    """A StageCache that records each stage's seconds (None where it was loaded)."""

    def __init__(self, cache: StageCache):
        self.cache = cache
        self.seconds: dict[str, float | None] = {}

    def run(self, name: str, config: Any, compute: Any, template: Any) -> Any:
        computed = []

        def timed():
            computed.append(True)
            return compute()

        start = time.perf_counter()
        out = self.cache.run(name, config, timed, template)
        self.seconds[name] = time.perf_counter() - start if computed else None
        return out


def _batch_worker(study: Study, n: int, seed: int, errors: Any) -> None:
    """Child process: the batch phase of (n, seed); writes its cost record (:func:`cost_path`)."""
    import jax

    from dpt_jax.transfer.training import train_batch

    try:
        domain = panel_domain(study, n)
        config = study_config(study, n)
        log = lambda msg: print(f"[scaling N={n} seed={seed}] {msg}", flush=True)  # noqa: E731
        cache = TimedCache(StageCache(study.artifacts, on_event=log))
        batch_key = jax.random.split(jax.random.key(seed), 3)[0]  # as pipeline.run's
        start = time.perf_counter()
        train_batch(domain, batch_key, config, cache, _progress_factory(study.progress))
        total = time.perf_counter() - start
        usage = resource.getrusage(resource.RUSAGE_SELF)
        peak_mb = usage.ru_maxrss / 1024.0  # KiB on Linux
        _write_cost(study, n, seed, cache.seconds, total, peak_mb, usage.ru_utime + usage.ru_stime)
    except (NumericalFault, ArtifactError) as err:
        errors.put(f"{type(err).__name__}: {err}")
        sys.exit(3)


def cost_path(study: Study, n: int, seed: int) -> Path:
    """The batch phase's cost record, beside its checkpoints (shared by studies that share
    ``--artifacts``, e.g. a validation and a reported panel)."""
    return study.artifacts / "cost" / f"N{n}_seed{seed}.json"


def _write_cost(
    study: Study, n: int, seed: int, seconds: dict[str, float | None], total: float,
    peak_mb: float, cpu_s: float,
) -> None:
    """Merge this process's stage seconds into the point's cost file (loaded stages keep the
    seconds of the run that trained them)."""
    path = cost_path(study, n, seed)
    old = json.loads(path.read_text()) if path.exists() else {}
    stages = dict(old.get("stage_s", {}))
    fresh = {k: v for k, v in seconds.items() if v is not None}
    if not fresh and old:
        return  # everything loaded: the record of the run that trained it stands
    stages.update(fresh)
    doc = {
        "num_train": n,
        "seed": seed,
        "stage_s": {s: stages.get(s) for s in STAGES},
        "batch_phase_s": (
            None if any(stages.get(st) is None for st in STAGES)
            else sum(stages[st] for st in STAGES)
        ),
        "process_s": total,
        "process_cpu_s": cpu_s if fresh.keys() >= set(STAGES) else None,
        "peak_rss_mb": max(peak_mb, old.get("peak_rss_mb", 0.0)),
        "note": "seconds each stage took when it was trained (checkpoint writes included); "
        "process_cpu_s: the CPU seconds of the process that trained every stage (null when "
        "resumed), a measure other jobs on the machine inflate less than wall seconds; "
        "peak_rss_mb: the batch-phase process's peak resident memory",
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(path, doc)


def run_batch_phase(study: Study, n: int, seed: int) -> dict[str, Any]:
    """The batch phase of (n, seed) in a spawned process; returns its cost record."""
    ctx = multiprocessing.get_context("spawn")
    errors = ctx.Queue()
    proc = ctx.Process(target=_batch_worker, args=(study, n, seed, errors))
    proc.start()
    proc.join()
    if proc.exitcode != 0:
        message = errors.get() if not errors.empty() else f"exit status {proc.exitcode}"
        if message.startswith("NumericalFault"):
            raise NumericalFault(f"N={n} seed={seed}: {message}")
        raise RuntimeError(f"the batch phase of N={n} seed={seed} failed: {message}")
    return json.loads(cost_path(study, n, seed).read_text())


# ---------------------------------------------------------------------------------------------
# Evaluation of one point on the shared panel


def _load_batch(study: Study, n: int, seed: int):
    import jax

    from dpt_jax.transfer.training import train_batch

    def refuse():
        raise ArtifactError(f"N={n} seed={seed}: a batch-phase stage is missing from the cache")

    class LoadOnly:
        def __init__(self, cache):
            self.cache = cache

        def run(self, name, config, compute, template):
            del compute
            return self.cache.run(name, config, refuse, template)

    domain = panel_domain(study, n)
    config = study_config(study, n)
    batch_key = jax.random.split(jax.random.key(seed), 3)[0]
    art = train_batch(domain, batch_key, config, LoadOnly(StageCache(study.artifacts)))
    return domain, config, art


def shared_oracle(study: Study, progress: Any, log: Any):
    """The oracle on the panel, fine-tuned from the largest batch's experts (first seed)."""
    import jax

    from dpt_jax.transfer.pipeline import PANEL_STREAM, cached_oracle

    n, seed = _oracle_source(study)
    domain, config, art = _load_batch(study, n, seed)
    log(f"oracle: DDQN on each of {domain.num_test} panel instance(s), from the N={n} experts")
    key = jax.random.fold_in(jax.random.split(jax.random.key(seed), 3)[1], PANEL_STREAM)
    cache = StageCache(study.artifacts, on_event=log)
    return cached_oracle(domain, art, config, cache, key, seed, progress)


def _oracle_source(study: Study) -> tuple[int, int]:
    """(N, seed) of the batch whose experts the oracle starts from."""
    n = study.oracle_num_train if study.oracle_num_train is not None else max(study.num_train)
    return n, study.seeds[0]


def evaluate_point(study: Study, n: int, seed: int, oracle: Any, progress: Any) -> dict[str, Any]:
    """Test phase and diagnostics of (n, seed) on the panel: raw returns and faults."""
    import jax

    from dpt_jax.transfer import diagnostics
    from dpt_jax.transfer.pipeline import PANEL_STREAM, test_phase

    domain, config, art = _load_batch(study, n, seed)
    test_key = jax.random.fold_in(jax.random.split(jax.random.key(seed), 3)[2], PANEL_STREAM)
    keys = jax.random.split(test_key, domain.num_test * study.runs).reshape(
        domain.num_test, study.runs
    )
    include = ("DPT", "PCA", "random", "oracle") + (("HiP-MDP",) if study.with_hipmdp else ())
    include += ("DPT-select",) if study.with_select else ()
    start = time.perf_counter()
    results = test_phase(
        domain, art, config, oracle, keys, timed=False, progress=progress,
        include=include,
    )
    test_s = time.perf_counter() - start
    start = time.perf_counter()
    gap = diagnostics.transfer_gap(domain, art, config, keys)
    gap_s = time.perf_counter() - start
    return {
        "num_train": n,
        "seed": seed,
        "train_instances": list(domain.train_names),
        "methods": {
            m: {"returns": r["returns"], "faults": r["faults"]} for m, r in results.items()
        },
        "held_returns": np.asarray(gap.held_returns).tolist(),  # (instances, N + 1, runs)
        "held_faults": np.asarray(gap.held_faults).tolist(),
        "expert_returns": np.asarray(gap.expert_returns).tolist(),  # (instances, N, runs)
        "expert_faults": np.asarray(gap.expert_faults).tolist(),
        "test_phase_s": test_s,
        "diagnostics_s": gap_s,
    }


# ---------------------------------------------------------------------------------------------
# Scores over the whole study


def _masked(returns: Any, faults: Any) -> np.ndarray:
    """(instances, runs) returns with faulted runs as NaN."""
    r = np.asarray(returns, dtype=float)
    f = np.asarray(faults, dtype=bool)
    if f.ndim == r.ndim - 1:
        f = np.broadcast_to(f[..., None], r.shape)
    return np.where(f | ~np.isfinite(r), np.nan, r)


def _policy_means(point: dict[str, Any]) -> dict[str, np.ndarray]:
    """Every policy of a point as per-instance mean returns (NaN where a run faulted)."""
    means = {}
    for m, entry in point["methods"].items():
        if m != "random":
            means[m] = np.mean(_masked(entry["returns"], entry["faults"]), axis=-1)
    held = _masked(point["held_returns"], point["held_faults"])  # (instances, N + 1, runs)
    expert = _masked(point["expert_returns"], point["expert_faults"])
    means["held"] = np.mean(held, axis=-1)  # (instances, N + 1)
    means["expert"] = np.mean(expert, axis=-1)  # (instances, N)
    return means


def _row_max(x: np.ndarray) -> np.ndarray:
    """Per row, the largest finite entry (NaN where a row has none)."""
    finite = np.isfinite(x)
    return np.where(finite.any(axis=1), np.where(finite, x, -np.inf).max(axis=1), np.nan)


def summarize(study: Study, points: list[dict[str, Any]], costs: dict) -> dict[str, Any]:
    """scaling.json's document: per N, scores with intervals, paired differences, diagnostics."""
    methods = _methods(study)
    by_key = {(p["num_train"], p["seed"]): p for p in points}
    columns = []  # every candidate's per-instance means, across the study
    for p in points:
        for v in _policy_means(p).values():
            columns.append(v.reshape(v.shape[0], -1))
    stacked = np.concatenate(columns, axis=1)
    r_best = _row_max(stacked)
    r_random = np.mean(
        [np.mean(np.asarray(p["methods"]["random"]["returns"], float), axis=-1) for p in points],
        axis=0,
    )
    defined = np.isfinite(r_best) & (r_best > r_random)
    rows = []
    for n in study.num_train:
        seeds = [s for s in study.seeds if (n, s) in by_key]
        if not seeds:
            continue
        pts = [by_key[(n, s)] for s in seeds]
        per_run = {
            m: np.stack([
                scores.normalize(_masked(p["methods"][m]["returns"], p["methods"][m]["faults"]),
                                 r_random, r_best)
                for p in pts
            ])
            for m in methods
        }  # (seeds, instances, runs)
        diag = {}
        for name, field in (("best_expert", "expert"), ("pi_at_best_latent", "held")):
            vals = []
            for p in pts:
                m = _policy_means(p)[field]
                if field == "held":
                    m = m[:, :-1]  # the training latents (the last column is their mean)
                vals.append(scores.normalize(_row_max(m)[:, None], r_random, r_best))
            diag[name] = np.stack(vals)  # (seeds, instances, 1)
        oracle = np.stack([
            scores.normalize(_masked(p["methods"]["oracle"]["returns"],
                                     p["methods"]["oracle"]["faults"]), r_random, r_best)
            for p in pts
        ])
        row = {
            "num_train": n,
            "seeds": seeds,
            "scores": {
                m: {**scores.bootstrap_mean(v), "per_seed": _seed_means(v)}
                for m, v in {**per_run, **diag, "oracle": oracle}.items()
            },
            "paired": {
                **{f"DPT - {m}": _paired(per_run["DPT"], per_run[m])
                   for m in methods if m not in ("DPT", "DPT-select")},
                **({"DPT-select - DPT": _paired(per_run["DPT-select"], per_run["DPT"])}
                   if "DPT-select" in methods else {}),
            },
            "inference_gap": _paired(diag["pi_at_best_latent"],
                                     np.nanmean(per_run["DPT"], axis=-1, keepdims=True)),
            "cost": {s: costs[(n, s)] for s in seeds},
            "test_phase_s": {s: by_key[(n, s)]["test_phase_s"] for s in seeds},
        }
        rows.append(row)
    spec = load_spec(study.domain)
    return {
        "domain": study.domain,
        "num_train": list(study.num_train),
        "seeds": list(study.seeds),
        "panel": {
            "num_test": study.num_test,
            "test_seed": study.test_seed,
            "role": study.role,
            "runs": study.runs,
        },
        "paper_num_train": spec.num_train,
        "budget_rule": "TransferConfig.for_batch: budgets counted over the batch grow as N / "
        f"{spec.num_train} past {spec.num_train}"
        + ("; the distillation steps kept at the paper batch's" if study.fixed_policy_steps
           else ""),
        "quick": study.quick,
        "score": "(R - R_random) / (R_best - R_random); R_best: the best mean return on the "
        "instance of any policy evaluated in the study (every N and seed: the methods, the "
        "oracle, every training expert, pi held at every training latent)",
        "ci": {"level": scores.LEVEL, "resamples": scores.RESAMPLES,
               "over": "seeds, instances and runs"},
        "r_best": _floats(r_best),
        "r_random": _floats(r_random),
        "undefined": [f"panel_{i}" for i in np.flatnonzero(~defined)],
        "missing": [{"num_train": n, "seed": s} for n in study.num_train for s in study.seeds
                    if (n, s) not in by_key],
        "oracle_from": dict(zip(("num_train", "seed"), _oracle_source(study), strict=True)),
        "rows": rows,
        "versions": versions(),
    }


def _methods(study: Study) -> tuple[str, ...]:
    """The scored methods of a study, in table order."""
    return (
        ("DPT", "PCA")
        + (("HiP-MDP",) if study.with_hipmdp else ())
        + (("DPT-select",) if study.with_select else ())
    )


def _seed_means(v: np.ndarray) -> list[float | None]:
    return _floats(scores.nanmean(v.reshape(v.shape[0], -1), axis=1))


def _paired(a: np.ndarray, b: np.ndarray) -> dict[str, Any]:
    out = scores.paired_difference(a, b)
    out.pop("per_instance")
    return out


def _floats(x: Any) -> list[float | None]:
    return [None if not np.isfinite(v) else float(v) for v in np.asarray(x, float).ravel()]


# ---------------------------------------------------------------------------------------------
# Outputs


def _fmt(entry: dict[str, Any]) -> str:
    if entry.get("mean") is None:
        return "n/a"
    return f"{entry['mean']:.3f} [{entry['lo']:.3f}, {entry['hi']:.3f}]"


def _fmt_s(seconds: float | None) -> str:
    if seconds is None:
        return "n/a"
    return f"{seconds / 60:.1f} min" if seconds >= 60 else f"{seconds:.0f} s"


def write_table(path: Path, doc: dict[str, Any]) -> None:
    """scaling.md: the curve as a table, then the cost per N."""
    methods = [m for m in ("DPT", "PCA", "HiP-MDP", "DPT-select") if m in doc["rows"][0]["scores"]]
    panel = doc["panel"]
    lines = [
        f"# {doc['domain']}: transfer against the number of training instances N",
        "",
        f"Panel: {panel['num_test']} instances drawn with test seed {panel['test_seed']} "
        f"({panel['role']}), {panel['runs']} run(s) each; pipeline seeds "
        f"{', '.join(map(str, doc['seeds']))}. Score against the best known policy of the "
        "study, mean [95% bootstrap CI over seeds, instances and runs]. Budgets: "
        f"{doc['budget_rule']}.",
        "",
        "| N | seeds | " + " | ".join(methods) + " | best training expert | pi at best latent | "
        "oracle | DPT - PCA |",
        "|---|---|" + "---|" * (len(methods) + 4),
    ]
    for row in doc["rows"]:
        s = row["scores"]
        d = row["paired"].get("DPT - PCA")
        lines.append(
            f"| {row['num_train']} | {len(row['seeds'])} | "
            + " | ".join(_fmt(s[m]) for m in methods)
            + f" | {_fmt(s['best_expert'])} | {_fmt(s['pi_at_best_latent'])} | "
            f"{_fmt(s['oracle'])} | {_fmt(d) if d else 'n/a'} |"
        )
    lines += [
        "",
        "Cost of the batch phase per N (each stage: the mean over seeds of the runs that trained "
        "it; the batch phase: their sum; peak resident memory of its process, max over seeds):",
        "",
        "| N | experts | BNN | distill | PCA | batch phase | peak memory |",
        "|---|---|---|---|---|---|---|",
    ]
    for row in doc["rows"]:
        costs = list(row["cost"].values())
        mean = lambda xs: float(np.mean(xs)) if xs else None  # noqa: E731
        stage = {
            st: mean([c["stage_s"][st] for c in costs if c["stage_s"].get(st) is not None])
            for st in STAGES
        }
        total = None if None in stage.values() else sum(stage.values())  # resumed runs too
        peak = max(c["peak_rss_mb"] for c in costs)
        lines.append(
            f"| {row['num_train']} | " + " | ".join(_fmt_s(stage[st]) for st in STAGES)
            + f" | {_fmt_s(total)} | {peak / 1024:.1f} GiB |"
        )
    path.write_text("\n".join(lines) + "\n")


def write_figure(path: Path, doc: dict[str, Any]) -> None:
    """scaling_num_train.png: score against N with 95% CI bands."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ns = [row["num_train"] for row in doc["rows"]]
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    series = [
        ("DPT", "DPT", "-", "o"),
        ("PCA", "PCA", "-", "s"),
        ("HiP-MDP", "HiP-MDP", "-", "^"),
        ("DPT-select", "DPT-select (latent by model return)", "-.", "x"),
        ("pi_at_best_latent", "pi at the best training latent (hindsight)", "--", "d"),
        ("best_expert", "best training expert (hindsight)", ":", "v"),
    ]
    for key, label, style, marker in series:
        if key not in doc["rows"][0]["scores"]:
            continue
        entries = [row["scores"][key] for row in doc["rows"]]
        if any(e["mean"] is None for e in entries):
            continue
        mean = [e["mean"] for e in entries]
        ax.plot(ns, mean, style, marker=marker, label=label)
        ax.fill_between(ns, [e["lo"] for e in entries], [e["hi"] for e in entries], alpha=0.15)
    ax.set_xscale("log", base=2)
    ax.set_xticks(ns, [str(n) for n in ns])
    ax.set_xlabel("training instances N")
    ax.set_ylabel("score against the best known policy")
    panel = doc["panel"]
    ax.set_title(
        f"{doc['domain']}: {panel['num_test']} {panel['role']} instances, "
        f"seeds per N: {'/'.join(str(len(r['seeds'])) for r in doc['rows'])}, 95% CI"
    )
    ax.grid(alpha=0.3)
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.16), ncol=2, fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def summary(doc: dict[str, Any]) -> str:
    """The console summary: one line per N."""
    lines = [f"{doc['domain']} scaling ({doc['panel']['role']} panel of "
             f"{doc['panel']['num_test']}, seeds {doc['seeds']}):"]
    for row in doc["rows"]:
        s = row["scores"]
        lines.append(
            f"  N={row['num_train']:>3} ({len(row['seeds'])} seed(s)): DPT {_fmt(s['DPT'])}  "
            f"PCA {_fmt(s['PCA'])}  "
            f"pi at best latent {_fmt(s['pi_at_best_latent'])}  best expert "
            f"{_fmt(s['best_expert'])}"
        )
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------
# Driver


def run_study(study: Study) -> dict[str, Any]:
    """Every point's batch phase and evaluation, then the outputs; returns scaling.json's doc."""
    log = lambda msg: print(f"[scaling] {msg}", flush=True)  # noqa: E731
    progress = _progress_factory(study.progress)
    study.out.mkdir(parents=True, exist_ok=True)
    for n in study.num_train:  # before any training: a bad count fails in one line
        try:
            panel_domain(study, n)
        except ValueError as err:
            raise CLIError(f"--num-train {n}: {err}") from err
    costs = {}
    for seed in study.seeds:
        for n in study.num_train:
            if study.available_only:
                path = cost_path(study, n, seed)
                if path.exists():
                    costs[(n, seed)] = json.loads(path.read_text())
                continue
            log(f"batch phase: N={n}, seed {seed}")
            costs[(n, seed)] = run_batch_phase(study, n, seed)
    if study.available_only:
        missing = [f"N={n} seed {s}" for s in study.seeds for n in study.num_train
                   if (n, s) not in costs]
        if _oracle_source(study) not in costs:
            raise CLIError(f"--available-only: the oracle's batch N={_oracle_source(study)[0]} "
                           f"seed {study.seeds[0]} has no batch phase yet")
        if missing:
            log("not trained, left out: " + ", ".join(missing))
    if study.batch_only:
        log("batch phases done (--batch-only)")
        return {}
    oracle = shared_oracle(study, progress, log)
    points = []
    for seed in study.seeds:
        for n in study.num_train:
            if (n, seed) not in costs:
                continue
            path = study.out / "points" / f"N{n}_seed{seed}.json"
            point = json.loads(path.read_text()) if path.exists() else None
            if point is None or point.get("key") != _point_key(study, n, seed):
                log(f"panel: N={n}, seed {seed}")
                point = {"key": _point_key(study, n, seed),
                         **evaluate_point(study, n, seed, oracle, progress)}
                path.parent.mkdir(parents=True, exist_ok=True)
                atomic_write_json(path, point)
            points.append(point)
    doc = summarize(study, points, costs)
    atomic_write_json(study.out / "scaling.json", doc)
    write_table(study.out / "scaling.md", doc)
    write_figure(study.out / "scaling_num_train.png", doc)
    names = ("scaling.json", "scaling.md", "scaling_num_train.png")
    log("wrote " + ", ".join(str((study.out / f).resolve()) for f in names))
    print(summary(doc), flush=True)
    return doc


def _point_key(study: Study, n: int, seed: int) -> dict[str, Any]:
    """What a stored point depends on besides its checkpoints (a changed panel re-evaluates)."""
    return {
        "domain": study.domain, "n": n, "seed": seed, "num_test": study.num_test,
        "test_seed": study.test_seed, "runs": study.runs, "quick": study.quick,
        "with_hipmdp": study.with_hipmdp, "fixed_policy_steps": study.fixed_policy_steps,
        "with_select": study.with_select,
        "oracle_from": list(_oracle_source(study)),
        "score_version": 1,
    }


def main(argv: list[str] | None = None) -> int:
    """CLI entry point: user errors print one line and exit 2."""
    return exit_status(
        lambda: run_study(parse_args(argv)),
        "interrupted; finished stages and points are kept and will be reused",
        artifact_prefix="error",
        more=(RuntimeError,),  # a failed batch-phase process
    )


if __name__ == "__main__":
    sys.exit(main())
