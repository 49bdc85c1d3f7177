"""Test-phase variants on a finished run's checkpoints, on any test set: the way to choose how a
family acts on a validation panel without retraining anything.

    python -m experiments.variants DIR --variant DPT --variant robust [--json FILE] -- FLAGS

Design notes: docs/design_notes/experiments.md#experimentsvariantspy
"""

from __future__ import annotations

import importlib
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

from dpt_jax.artifacts import StageCache, atomic_write_bytes
from dpt_jax.transfer import diagnostics, methods, scores
from dpt_jax.transfer.batch import train_batch
from dpt_jax.transfer.config import TransferConfig
from dpt_jax.transfer.domain import Domain
from dpt_jax.transfer.evaluate import _reference_candidates, test_phase
from dpt_jax.transfer.keys import run_keys, stage_keys
from experiments import cli, overrides, runner, shutdown
from experiments.cli import CLIError
from experiments.document import check_results_format

PROG = "python -m experiments.variants"
EXPERIMENTS = ("gymnax", "hiv", "acrobot", "navigation")
"""The experiments whose flags may follow ``--`` (``--experiment NAME``; gymnax by default)."""
VARIANT_METHODS = tuple(m for m in methods.METHODS + methods.OPTIONS if m != "oracle")
"""The methods a variant may play (the oracle is not trained from the checkpoints)."""


def experiment(flags: list[str]) -> tuple[runner.ExperimentSpec, Any, Domain]:
    """The experiment's spec, its parsed flags and the test set they ask for (the default one,
    ``--num-test N [--test-seed S]`` or ``--test-instances FILE``), from the flags after ``--``
    (``--experiment NAME`` first: not gymnax)."""
    name = "gymnax"
    if flags[:1] == ["--experiment"]:
        if len(flags) < 2 or flags[1] not in EXPERIMENTS:
            got = repr(flags[1]) if len(flags) > 1 else "nothing"
            raise CLIError(f"--experiment: expected one of {', '.join(EXPERIMENTS)}, got {got}")
        name, flags = flags[1], flags[2:]
    module = importlib.import_module(f"experiments.{name}")
    spec = module.spec_from_argv(flags) if name == "gymnax" else module.SPEC
    args, instances = runner.parse_args(spec, flags)
    test_set = runner.build_domain(spec, args, args.num_test, instances, test_seed=args.test_seed)
    return spec, args, test_set


def parse_variant(text: str) -> tuple[str, str, dict]:
    """``"snap=DPT,eval.infer_steps=0"`` as ``("snap", "DPT", {"eval.infer_steps": 0})``."""
    head, *pairs = [part.strip() for part in text.split(",")]
    label, _, method = head.rpartition("=")
    label = label or method
    if method not in VARIANT_METHODS:
        raise CLIError(f"--variant {text!r}: unknown method {method!r}; expected one of "
                       f"{', '.join(VARIANT_METHODS)}")  # fmt: skip
    changes = {}
    for pair in pairs:
        field, sep, value = pair.partition("=")
        if not sep:
            raise CLIError(f"--variant {text!r}: expected FIELD=VALUE, got {pair!r}")
        changes[field.strip()] = value.strip()  # parsed by the leaf's type (experiments.overrides)
    return label, method, changes


def seed_dirs(run_dir: Path) -> dict[int, Path]:
    """The finished runs in ``run_dir`` by seed: a ``--seeds`` run's ``seed_N/`` with a
    results.json, or a single-seed run's directory itself (a CLIError if its results.json is of
    another format: :func:`experiments.document.check_results_format`)."""
    found = {int(d.name.split("_")[1]): d for d in run_dir.glob("seed_*")
             if (d / "results.json").exists()}  # fmt: skip
    if not found and (run_dir / "results.json").exists():
        path = run_dir / "results.json"
        doc = json.loads(path.read_text())
        check_results_format(doc, path)
        found = {int(doc["seed"]): run_dir}
    return dict(sorted(found.items()))


def build_parser() -> cli.Parser:
    """The options before ``--`` (the experiment's own flags come after it)."""
    p = cli.parser(PROG, "Test-phase variants played from a finished run's checkpoints on any "
                   "test set, each paired against the first; nothing retrains. After --: the "
                   "experiment's own flags (--experiment NAME first; gymnax's by default) with "
                   "the test set (--num-test N --test-seed S, or --test-instances FILE).")
    p.add_argument("run_dir", type=Path, help="a finished run's --out (one seed or --seeds)")
    p.add_argument("--variant", action="append", required=True,
                   help="[LABEL=]METHOD[,FIELD=VALUE...]; the first is the one others pair with")
    p.add_argument("--json", type=Path, default=None, help="write the table here too")
    p.add_argument("--only-seeds", type=cli.int_list(0), default=None,
                   help="e.g. 0,1: these finished seeds only")
    return p


def _config_with(base: TransferConfig, text: str, changes: dict) -> TransferConfig:
    """``base`` with a variant's leaves set (as ``--set`` sets them), or a CLIError naming the
    variant."""
    return overrides.apply(base, list(changes.items()), where=f"--variant {text!r}:")


def run(argv: list[str]) -> dict[str, Any]:
    """Parse ``argv``, play every variant on every finished seed, print the table and return the
    ``--json`` document."""
    cut = argv.index("--") if "--" in argv else len(argv)
    opts = build_parser().parse_args(argv[:cut])
    variants = [parse_variant(v) for v in opts.variant]
    labels = [v[0] for v in variants]
    if len(set(labels)) != len(labels):
        raise CLIError(f"--variant: labels must differ, got {labels}")
    if opts.json is not None and not opts.json.parent.is_dir():
        raise CLIError(f"--json: {opts.json.parent} is not a directory")
    flags = argv[cut + 1:]
    spec, args, test_set = experiment(flags)
    dirs = seed_dirs(opts.run_dir)
    if not dirs:
        raise CLIError(f"{opts.run_dir}: no finished run (results.json, or seed_N/results.json)")
    if opts.only_seeds is not None:
        missing = sorted(set(opts.only_seeds) - set(dirs))
        if missing:
            raise CLIError(f"--only-seeds: no finished run of seed(s) {missing} in "
                           f"{opts.run_dir} (finished: {list(dirs)})")  # fmt: skip
        dirs = {seed: d for seed, d in dirs.items() if seed in opts.only_seeds}
    seeds = list(dirs)
    base = args.config  # the experiment's configuration, as parse_args built it
    configs = {label: _config_with(base, text, changes)
               for text, (label, _, changes) in zip(opts.variant, variants, strict=True)}
    per_seed: dict[str, list[np.ndarray]] = {label: [] for label in labels}
    raw: dict[str, list[list]] = {label: [] for label in labels}
    for seed in seeds:
        keys = stage_keys(seed)
        cache = StageCache(dirs[seed] / "artifacts", mode="load")
        art, _ = train_batch(test_set, base.batch, keys.batch, cache)
        episode_keys = run_keys(keys.default.test, test_set.num_test, base.eval.num_runs)
        returns = {}
        for label, method, _ in variants:
            res = test_phase(test_set, art, configs[label], None, episode_keys, timed=False,
                             include=(method,))  # fmt: skip
            returns[label] = np.asarray(res[method].returns, float)
        rand = test_phase(test_set, art, base, None, episode_keys, timed=False,
                          include=("random",))["random"]  # fmt: skip
        gap = diagnostics.transfer_gap(test_set, art, base.eval.epsilon, base.batch.ddqn,
                                       episode_keys)  # fmt: skip
        ref, ref_faults = _reference_candidates(test_set.train_names, gap)
        r_best, _ = scores.best_reference({**ref, **returns}, ref_faults)
        r_random = np.asarray(rand.returns, float).mean(axis=1)
        for label in labels:
            per_seed[label].append(scores.normalize(returns[label], r_random, r_best))
            raw[label].append(returns[label].tolist())
        print(f"seed {seed}: " + ", ".join(
            f"{label} {np.nanmean(per_seed[label][-1]):.3f}" for label in labels), flush=True)
    table = {}
    first = np.stack(per_seed[labels[0]])
    for label in labels:
        s = np.stack(per_seed[label])  # (seeds, instances, runs)
        m = scores.bootstrap_mean(s)
        row = {"mean": float(m.mean), "lo": float(m.lo), "hi": float(m.hi),
               "per_seed": [float(x) for x in np.nanmean(s, axis=(1, 2))],
               "returns": raw[label], "scores": s.tolist()}  # fmt: skip
        if label != labels[0]:
            d = scores.paired_difference(s, first)
            row["minus_first"] = {"mean": float(d.mean), "lo": float(d.lo), "hi": float(d.hi),
                                  "wins": d.wins, "losses": d.losses}
        table[label] = row
    print(f"\n{test_set.num_test} instances x {base.eval.num_runs} runs, seeds {seeds}; "
          f"R_best: the best of every variant, pi at each training latent, each expert")
    for label, row in table.items():
        per = " · ".join(f"{x:.3f}" for x in row["per_seed"])
        line = f"  {label:12} {row['mean']:.3f} [{row['lo']:.3f}, {row['hi']:.3f}]  seeds {per}"
        if "minus_first" in row:
            d = row["minus_first"]
            line += (f"  - {labels[0]}: {d['mean']:+.3f} [{d['lo']:+.3f}, {d['hi']:+.3f}] "
                     f"({d['wins']} / {d['losses']})")
        print(line)
    doc = {"run_dir": str(opts.run_dir), "seeds": seeds, "flags": flags,
           "test_names": list(test_set.test_names), "variants": opts.variant, "table": table}
    if opts.json is not None:
        atomic_write_bytes(opts.json, (json.dumps(doc, indent=2) + "\n").encode())
    return doc


def main(argv: list[str] | None = None) -> int:
    """CLI entry point: returns the exit status (user errors: one line on stderr, status 2)."""
    return cli.exit_status(lambda: run(sys.argv[1:] if argv is None else list(argv)))


if __name__ == "__main__":
    shutdown.run_cli(main)
