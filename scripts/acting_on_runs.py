"""Test-phase variants on a finished ``--seeds`` run's checkpoints, on any test set: the way to
choose how a family acts on a validation panel without retraining anything.

    python scripts/acting_on_runs.py runs/cp --variant DPT \
        --variant refit=DPT,eval.infer_steps=100 --variant DPT-BPR --variant robust \
        --json runs/cp_val.json -- --env CartPole-v1 --vary length=0.3,masspole=0.3 \
        --num-test 10 --test-seed 777

Each ``--variant`` is ``[LABEL=]METHOD[,FIELD=VALUE...]``: a test-phase method
(``dpt_jax.transfer.methods``: DPT, PCA, robust, DPT-BPR, DPT-select, ...) and overrides of the
run's ``TransferConfig`` as dotted fields (``eval.infer_steps=0``). After ``--`` come the
experiment's own flags (``experiments.gymnax``'s; ``--experiment NAME`` first for
``experiments.NAME``), with the test set to use: ``--num-test N --test-seed S`` for a validation
panel. For every finished ``DIR/seed_N`` (or a single-seed ``DIR``) the batch phase is loaded
(nothing retrains) and each variant plays its first episodes with the seed's default test keys.
The yardstick is this study's own: ``R_best`` per instance is the best mean return of every
variant, pi held at each training latent and each training expert (no oracle is trained);
``R_random`` the random policy's.
Printed and saved (``--json``): each variant's score over seeds x instances x runs with its 95%
interval, per seed, and its paired difference from the first variant.
"""

from __future__ import annotations

import argparse
import ast
import importlib
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from dpt_jax.artifacts import StageCache  # noqa: E402
from dpt_jax.transfer import diagnostics, methods, scores  # noqa: E402
from dpt_jax.transfer.batch import train_batch  # noqa: E402
from dpt_jax.transfer.evaluate import _reference_candidates, test_phase  # noqa: E402
from dpt_jax.transfer.keys import run_keys, stage_keys  # noqa: E402
from experiments import runner  # noqa: E402


def spec_and_args(flags: list[str]):
    """The experiment's spec and parsed flags (``--experiment NAME`` first: not gymnax)."""
    name = "gymnax"
    if flags[:1] == ["--experiment"]:
        name, flags = flags[1], flags[2:]
    module = importlib.import_module(f"experiments.{name}")
    spec = module.spec_from_argv(flags) if name == "gymnax" else module.SPEC
    args, _ = runner.parse_args(spec, flags)
    return spec, args


def parse_variant(text: str) -> tuple[str, str, dict]:
    """``"snap=DPT,eval.infer_steps=0"`` as ``("snap", "DPT", {"eval.infer_steps": 0})``."""
    head, *pairs = [part.strip() for part in text.split(",")]
    label, _, method = head.rpartition("=")
    label = label or method
    known = methods.METHODS + methods.OPTIONS
    if method not in known:
        raise SystemExit(f"--variant {text!r}: unknown method {method!r}; expected one of {known}")
    changes = {}
    for pair in pairs:
        field, sep, value = pair.partition("=")
        if not sep:
            raise SystemExit(f"--variant {text!r}: expected FIELD=VALUE, got {pair!r}")
        try:
            changes[field] = ast.literal_eval(value)
        except (ValueError, SyntaxError):
            raise SystemExit(f"--variant {text!r}: {value!r} is not a Python literal") from None
    return label, method, changes


def seed_dirs(run_dir: Path) -> dict[int, Path]:
    """The finished runs in ``run_dir`` by seed: a ``--seeds`` run's ``seed_N/`` with a
    results.json, or a single-seed run's directory itself."""
    found = {int(d.name.split("_")[1]): d for d in run_dir.glob("seed_*")
             if (d / "results.json").exists()}  # fmt: skip
    if not found and (run_dir / "results.json").exists():
        found = {int(json.loads((run_dir / "results.json").read_text())["seed"]): run_dir}
    return dict(sorted(found.items()))


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    cut = argv.index("--") if "--" in argv else len(argv)
    p = argparse.ArgumentParser(prog="python scripts/acting_on_runs.py")
    p.add_argument("run_dir", type=Path)
    p.add_argument("--variant", action="append", required=True,
                   help="[LABEL=]METHOD[,FIELD=VALUE...]; the first is the one others pair with")
    p.add_argument("--json", type=Path, default=None, help="write the table here too")
    p.add_argument("--only-seeds", default=None, help="e.g. 0,1: these finished seeds only")
    opts = p.parse_args(argv[:cut])
    variants = [parse_variant(v) for v in opts.variant]
    labels = [v[0] for v in variants]
    if len(set(labels)) != len(labels):
        raise SystemExit(f"--variant: labels must differ, got {labels}")
    spec, args = spec_and_args(argv[cut + 1:])
    dirs = seed_dirs(opts.run_dir)
    if opts.only_seeds:
        keep = {int(x) for x in opts.only_seeds.split(",")}
        dirs = {seed: d for seed, d in dirs.items() if seed in keep}
    if not dirs:
        raise SystemExit(f"{opts.run_dir}: no finished run (results.json, or seed_N/results.json)")
    seeds = list(dirs)
    base = runner.config_for(spec, args.quick, runner.num_train(spec, args), args.runs,
                             args.hipmdp_episodes, args.expert_episodes, args.expert_steps,
                             args.overrides)
    configs = {label: base.replace(**changes) for label, _, changes in variants}
    test_set = runner.build_domain(spec, args, args.num_test, None, test_seed=args.test_seed)
    per_seed: dict[str, list[np.ndarray]] = {label: [] for label in labels}
    raw: dict[str, list[list]] = {label: [] for label in labels}
    for seed in seeds:
        keys = stage_keys(seed)
        cache = StageCache(dirs[seed] / "artifacts", mode="load")
        art = train_batch(test_set, base.batch, keys.batch, cache)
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
        row = {"mean": float(m["mean"]), "lo": float(m["lo"]), "hi": float(m["hi"]),
               "per_seed": [float(x) for x in np.nanmean(s, axis=(1, 2))],
               "returns": raw[label]}  # fmt: skip
        if label != labels[0]:
            d = scores.paired_difference(s, first)
            row["minus_first"] = {k: float(d[k]) for k in ("mean", "lo", "hi")}
            row["minus_first"].update(wins=int(d["wins"]), losses=int(d["losses"]))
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
    if opts.json is not None:
        opts.json.write_text(json.dumps({
            "run_dir": str(opts.run_dir), "seeds": seeds, "flags": argv[cut + 1:],
            "variants": opts.variant, "table": table,
        }, indent=2) + "\n")


if __name__ == "__main__":
    main()
