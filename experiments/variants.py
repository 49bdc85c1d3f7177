"""Test-phase variants on a finished run's checkpoints, on any test set: the way to choose how a
family acts on a validation panel without retraining anything. The run's experiment, settings
and test set come from its results.json; flags after ``--`` change them.

    python -m experiments.variants RUN --variant DPT --variant snap=DPT --set eval.infer_steps=0
        [--json FILE] [-- --num-test 20 --test-seed 777]

Design notes: docs/design_notes/experiments.md#experimentsvariantspy
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import importlib.util
import json
import sys
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np

from dpt_jax.artifacts import MissingStage, StageCache, atomic_write_bytes, config_document
from dpt_jax.transfer import diagnostics, methods, scores
from dpt_jax.transfer.batch import train_batch
from dpt_jax.transfer.domain import Domain
from dpt_jax.transfer.evaluate import _reference_candidates, test_phase
from dpt_jax.transfer.keys import run_keys, stage_keys
from dpt_jax.transfer.score_types import to_json
from experiments import cli, outputs, overrides, runner, shutdown
from experiments.cli import CLIError
from experiments.document import check_results_format

PROG = "python -m experiments.variants"
TEST_SET_FLAGS = ("--num-test", "--test-seed", "--test-instances")
"""Flags after ``--`` that replace the run's test set as a whole."""


@dataclasses.dataclass
class Variant:
    """``--variant [LABEL=]METHOD`` and the ``--set`` leaves that follow it."""

    label: str
    method: str
    typed: str
    sets: list[overrides.Override] = dataclasses.field(default_factory=list)


def parse_variant(text: str) -> Variant:
    """``"snap=DPT"`` as a variant labelled ``snap`` playing DPT, or a CLIError."""
    label, _, method = text.strip().rpartition("=")
    playable = [m for m in methods.REGISTRY if m != "oracle"]  # not trained from checkpoints
    if method not in playable:
        raise CLIError(f"--variant {text}: unknown method {method!r}; expected one of "
                       f"{', '.join(playable)}")  # fmt: skip
    return Variant(label or method, method, f"--variant {text}")


class _Variant(argparse.Action):
    def __call__(self, parser, namespace, values, option_string=None):  # noqa: D102
        namespace.variants = [*(namespace.variants or []), parse_variant(values)]


class _VariantSet(argparse.Action):
    def __call__(self, parser, namespace, values, option_string=None):  # noqa: D102
        if not namespace.variants:
            raise CLIError(f"--set {values}: give it after the --variant it changes (the run's "
                           "own settings change after --)")
        item = overrides.pair(values, f"{namespace.variants[-1].typed} --set {values}")
        if not item.path.startswith("eval."):
            raise CLIError(f"{item.typed}: a variant changes the test phase (eval.*) only; the "
                           "batch phase is the checkpoints'")
        namespace.variants[-1].sets.append(item)


def build_parser() -> cli.Parser:
    """The options before ``--`` (after it: the run's own flags to change)."""
    p = cli.parser(PROG, "Test-phase variants played from a finished run's checkpoints, each "
                   "paired against the first; nothing retrains. The run's experiment, settings "
                   "and test set are its results.json's; after --, its experiment's flags change "
                   "them (e.g. a validation set: -- --num-test 20 --test-seed 777).")
    p.add_argument("run_dir", type=Path, help="a finished run's --out (one seed or --seeds)")
    p.add_argument("--variant", action=_Variant, dest="variants", default=[], required=True,
                   metavar="[LABEL=]METHOD", help="a method to play; the first is the one "
                   "others pair with")
    p.add_argument("--set", action=_VariantSet, metavar="PATH=VALUE", dest="variants",
                   help="an eval.* leaf of the --variant before it (as experiments' --set)")
    p.add_argument("--json", type=Path, default=None, help="write the table here too")
    p.add_argument("--only-seeds", type=cli.int_list(0), default=None,
                   help="e.g. 0,1: these finished seeds only")
    return p


def finished_runs(run_dir: Path) -> dict[int, tuple[Path, dict[str, Any]]]:
    """The finished runs in ``run_dir`` by seed, with their results documents: a ``--seeds``
    run's ``seed_N/``, or a single-seed run's directory itself (a CLIError if a results.json is
    of another format: :func:`experiments.document.check_results_format`)."""
    paths = sorted(run_dir.glob("seed_*/results.json")) or sorted(run_dir.glob("results.json"))
    found = {}
    for path in paths:
        doc = json.loads(path.read_text())
        check_results_format(doc, path)
        found[int(doc["seed"])] = (path.parent, doc)
    return dict(sorted(found.items()))


def _module(name: str) -> ModuleType:
    """The experiment module (a dotted name, or a .py file run as a program)."""
    try:
        if name.endswith(".py"):
            found = importlib.util.spec_from_file_location(Path(name).stem, name)
            module = importlib.util.module_from_spec(found)
            found.loader.exec_module(module)
            return module
        return importlib.import_module(name)
    except (ImportError, OSError) as err:
        raise CLIError(f"the run's experiment {name!r} cannot be imported: {err}") from None


def experiment(
    doc: dict[str, Any], where: Path, changes: list[str]
) -> tuple[runner.ExperimentSpec, argparse.Namespace, Domain]:
    """The run's experiment spec, its flags (``changes`` applied) and the test set they ask for,
    from results.json's ``command`` (``where``: the file, for errors)."""
    command = doc.get("command") or {}
    if not command.get("module"):
        raise CLIError(f"{where} does not name the command that made it: run that command again "
                       "(it reuses every checkpoint) and retry")
    module = _module(command["module"])
    if hasattr(module, "spec_from_argv"):  # a family built from its flags (gymnax)
        spec = module.spec_from_argv([*command["argv"], *changes])
    elif isinstance(getattr(module, "SPEC", None), runner.ExperimentSpec):
        spec = module.SPEC
    else:
        raise CLIError(f"{command['module']}: defines no SPEC (an ExperimentSpec) and no "
                       "spec_from_argv(argv)")
    base = runner.build_parser(spec).parse_args(command["argv"])
    new_test_set = any(c.partition("=")[0] in TEST_SET_FLAGS for c in changes)
    if new_test_set:
        base.num_test = base.test_seed = base.test_instances = None
    args, instances = runner.parse_args(spec, changes, base)
    test_set = runner.build_domain(spec, args, args.num_test, instances, test_seed=args.test_seed)
    ran = [e["name"] for e in doc["test_instances"]]
    if not new_test_set and list(test_set.test_names) != ran:
        raise CLIError(f"{where}: its test set ({', '.join(ran)}) is not what its command builds "
                       f"now ({', '.join(test_set.test_names)})")
    return spec, args, test_set


def differences(doc: dict[str, Any], args: argparse.Namespace, domain: Domain) -> list[str]:
    """What the batch phase asked for now differs in from the run's (``doc``: its results)."""
    out = []
    if bool(doc.get("quick")) != bool(args.quick):
        out.append("the run was --quick, these settings are not" if doc.get("quick")
                   else "these settings are --quick, the run was not")
    trained = list(doc.get("train_instances", []))
    if list(domain.train_names) != trained:
        out.append(f"{domain.num_train} training instances (the run's: {len(trained)})")
    ran, now = _leaves(doc["config"]["batch"], "batch"), _leaves(
        json.loads(json.dumps(config_document(args.config.batch))), "batch")
    changed = [f"{k}={now.get(k)} (the run's: {ran.get(k)})" for k in sorted(set(ran) | set(now))
               if ran.get(k) != now.get(k)]  # fmt: skip
    return out + changed[:4] + ([f"{len(changed) - 4} more leaves"] if len(changed) > 4 else [])


def _leaves(tree: Any, prefix: str) -> dict[str, Any]:
    if not isinstance(tree, dict):
        return {prefix: tree}
    return {k: v for name, sub in tree.items() for k, v in _leaves(sub, f"{prefix}.{name}").items()}


def _batch(
    doc: dict[str, Any], args: argparse.Namespace, test_set: Domain, run_dir: Path, seed: int
) -> Any:
    """The batch phase's artifacts of ``seed``, loaded from the run's checkpoints (its
    ``--artifacts`` where it had one), or a CLIError naming the settings that differ."""
    cache = outputs.source_cache(args.artifacts, seed, lambda _: None) or StageCache(
        run_dir / "artifacts", mode="load")
    try:
        return train_batch(test_set, args.config.batch, stage_keys(seed).batch, cache)[0]
    except MissingStage as err:
        differ = differences(doc, args, test_set)
        if differ:
            raise CLIError(f"{run_dir}: no checkpoint of stage {err.name!r} for these settings, "
                           "which differ from the run's: " + "; ".join(differ)) from None
        raise CLIError(f"{run_dir}: no valid checkpoint of stage {err.name!r} for the run's own "
                       "settings: removed, or written by another revision of the code") from None


def run(argv: list[str]) -> dict[str, Any]:
    """Parse ``argv``, play every variant on every finished seed, print the table and return the
    ``--json`` document."""
    cut = argv.index("--") if "--" in argv else len(argv)
    opts = build_parser().parse_args(argv[:cut])
    variants = opts.variants
    labels = [v.label for v in variants]
    if len(set(labels)) != len(labels):
        raise CLIError(f"--variant: labels must differ, got {labels}")
    if opts.json is not None and not opts.json.parent.is_dir():
        raise CLIError(f"--json: {opts.json.parent} is not a directory")
    changes = argv[cut + 1:]
    runs = finished_runs(opts.run_dir)
    if not runs:
        raise CLIError(f"{opts.run_dir}: no finished run (results.json, or seed_N/results.json)")
    if opts.only_seeds is not None:
        missing = sorted(set(opts.only_seeds) - set(runs))
        if missing:
            raise CLIError(f"--only-seeds: no finished run of seed(s) {missing} in "
                           f"{opts.run_dir} (finished: {list(runs)})")  # fmt: skip
        runs = {seed: r for seed, r in runs.items() if seed in opts.only_seeds}
    seeds = list(runs)
    first_dir, first_doc = runs[seeds[0]]
    _, args, test_set = experiment(first_doc, first_dir / "results.json", changes)
    base = args.config  # the run's configuration, changed by the flags after --
    configs = {v.label: overrides.apply(base, v.sets) for v in variants}
    raw: dict[str, list[np.ndarray]] = {label: [] for label in labels}
    r_random, r_best = [], []
    for seed in seeds:
        keys = stage_keys(seed)
        run_dir, ran = runs[seed]
        art = _batch(ran, args, test_set, run_dir, seed)
        episode_keys = run_keys(keys.default.test, test_set.num_test, base.eval.num_runs)
        returns = {}
        for v in variants:
            res = test_phase(test_set, art, configs[v.label], None, episode_keys, timed=False,
                             include=(v.method,))  # fmt: skip
            returns[v.label] = np.asarray(res[v.method].returns, float)
            raw[v.label].append(returns[v.label])
        rand = test_phase(test_set, art, base, None, episode_keys, timed=False,
                          include=("random",))["random"]  # fmt: skip
        gap = diagnostics.transfer_gap(test_set, art, base.eval.epsilon, base.batch.ddqn,
                                       episode_keys)  # fmt: skip
        ref, ref_faults = _reference_candidates(test_set.train_names, gap)
        r_best.append(scores.best_reference({**ref, **returns}, ref_faults)[0])
        r_random.append(np.asarray(rand.returns, float).mean(axis=1))
        this = scores.score({k: v[None] for k, v in returns.items()}, r_random[-1], r_best[-1])
        print(f"seed {seed}: " + ", ".join(
            f"{label} {_num(this.methods[label].mean)}" for label in labels), flush=True)
    sc = scores.score({label: np.stack(raw[label]) for label in labels}, np.stack(r_random),
                      np.stack(r_best), pairs=[(label, labels[0]) for label in labels[1:]])
    print(f"\n{test_set.num_test} instances x {base.eval.num_runs} runs, seeds {seeds}; "
          f"R_best: the best of every variant, pi at each training latent, each expert")
    table = {}
    for label in labels:
        e = sc.methods[label]
        per = " · ".join(_num(x) for x in e.per_seed)
        line = f"  {label:12} {_num(e.mean)} [{_num(e.lo)}, {_num(e.hi)}]  seeds {per}"
        table[label] = {"mean": e.mean, "lo": e.lo, "hi": e.hi, "per_seed": list(e.per_seed),
                        "returns": np.stack(raw[label]).tolist(), "scores": to_json(e.per_run)}
        d = sc.paired.get(f"{label} - {labels[0]}")
        if d is not None:
            table[label]["minus_first"] = to_json(d)
            line += (f"  - {labels[0]}: {_num(d.mean, '+.3f')} [{_num(d.lo, '+.3f')}, "
                     f"{_num(d.hi, '+.3f')}] "
                     f"({d.wins} / {d.losses})")
        print(line)
    doc = {"run_dir": str(opts.run_dir), "seeds": seeds, "changes": changes,
           "test_names": list(test_set.test_names),
           "variants": [v.typed + "".join(f" --set {o.path}={o.text}" for o in v.sets)
                        for v in variants],
           "table": table}
    if opts.json is not None:
        atomic_write_bytes(opts.json, (json.dumps(doc, indent=2) + "\n").encode())
    return doc


def _num(x: float | None, spec: str = ".3f") -> str:
    """A score as printed; ``undefined`` where no policy beat random on an instance."""
    return "undefined" if x is None else format(x, spec)


def main(argv: list[str] | None = None) -> int:
    """CLI entry point: returns the exit status (user errors: one line on stderr, status 2)."""
    return cli.exit_status(lambda: run(sys.argv[1:] if argv is None else list(argv)))


if __name__ == "__main__":
    shutdown.run_cli(main)
