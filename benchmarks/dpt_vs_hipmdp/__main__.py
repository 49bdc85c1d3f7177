"""``python -m benchmarks.dpt_vs_hipmdp``: the command line, every domain's measurements, the
JSON document and the printed report (what is timed: docs/design_notes/benchmarks.md)."""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import benchmarks.dpt_vs_hipmdp as package
from benchmarks.dpt_vs_hipmdp import measure, report
from benchmarks.dpt_vs_hipmdp.artifacts import HIPMDP_ORIGINAL_EPISODES, prepare
from benchmarks.timing import machine_info, write_report
from dpt_jax.transfer.config import TransferConfig
from dpt_jax.transfer.keys import run_keys, stage_keys
from experiments import cli, overrides, shutdown
from experiments.machine import versions

DOMAINS = ("hiv", "acrobot", "navigation")


def domain_list(text: str) -> list[str]:
    """An argparse type: distinct comma-separated names of :data:`DOMAINS`."""
    names = list(dict.fromkeys(d.strip() for d in text.split(",") if d.strip()))
    bad = [d for d in names if d not in DOMAINS]
    if not names or bad:
        raise argparse.ArgumentTypeError(f"unknown {bad or 'empty'}; choose from {list(DOMAINS)}")
    return names


def build_parser() -> argparse.ArgumentParser:
    """The command-line interface (the shared flags of :mod:`experiments.cli`)."""
    p = cli.parser("python -m benchmarks.dpt_vs_hipmdp", package.__doc__.split("\n")[0])
    cli.add_quick(p)
    overrides.add_set(p, aliases=("--hipmdp-episodes",))
    p.add_argument("--domains", type=domain_list, default=list(DOMAINS),
                   help="comma-separated domains")
    p.add_argument("--repeats", type=cli.int_at_least(1), default=3,
                   help="timed runs per measurement (median)")
    p.add_argument("--out", type=Path, default=Path("runs") / "benchmarks" / "dpt_vs_hipmdp.json",
                   help="JSON output file")
    p.add_argument("--seed", type=cli.int_at_least(0), default=0,
                   help="the experiments' --seed (artifact keys)")
    p.add_argument("--hipmdp-repeats", type=cli.int_at_least(1), default=None,
                   help="timed runs of the HiP-MDP episode and its pieces (default --repeats)")
    p.add_argument("--scaling", type=cli.int_list(1), default=None,
                   help="numbers of new instances, vmapped (default 1,10,100; 1,10 with --quick)")
    p.add_argument("--artifacts-root", type=Path, default=Path("runs"),
                   help="artifacts are read from and written to ROOT/<domain>/artifacts "
                   "(ROOT/<domain>-quick/artifacts for the quick budgets)")
    p.add_argument("--train-full", action="store_true",
                   help="without --quick: train the default budgets' artifacts when absent (slow)")
    p.epilog = (f"--hipmdp-episodes defaults to {HIPMDP_ORIGINAL_EPISODES} (the original's), "
                "the quick configuration's with --quick")
    return p


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    """Parse the command line; fill the defaults that depend on other flags."""
    args = build_parser().parse_args(argv)
    overrides.apply(TransferConfig(), args.overrides)  # a bad leaf: one line before any work
    if args.hipmdp_repeats is None:
        args.hipmdp_repeats = args.repeats
    if args.scaling is None:
        args.scaling = [1, 10] if args.quick else [1, 10, 100]
    return args


def run_domain(name: str, args: argparse.Namespace, log: Callable[[str], None]) -> dict[str, Any]:
    """Every measurement of one domain: its entry of the JSON document."""
    p = prepare(name, args, log)
    domain, e = p.domain, p.config.eval
    test_key = stage_keys(args.seed).default.test  # the test phase's keys, first instance
    keys = list(run_keys(test_key, 1, args.repeats)[0])
    hip_keys = list(run_keys(test_key, 1, args.hipmdp_repeats)[0])
    blocks = measure.blocks_of(p)
    log(f"{domain.test_names[0]}: {blocks} updates every {e.update_every} steps, "
        f"HiP-MDP {e.hipmdp_ddqn.num_episodes} simulated episodes per plan")
    log("timing whole first episodes (DPT, PCA, HiP-MDP, robust) and their pieces")
    whole, parts = measure.measure(p, keys, hip_keys)
    log(", ".join(f"{m} {r['median_s']:.3g} s" for m, r in whole.items()))
    log(f"timing DPT and PCA on {args.scaling} instances at once")
    scale = measure.scaling(p, args.scaling, args.repeats)
    compile_s = parts.pop("compile_s")
    for m, per in scale.items():
        compile_s.update({f"scaling.{m}.{n}": r["compile_s"] for n, r in per.items()})
    dpt_s, hip_s = whole["DPT"]["median_s"], whole["HiP-MDP"]["median_s"]
    return {
        "DPT_s": dpt_s,
        "HiP-MDP_s": hip_s,
        "PCA_s": whole["PCA"]["median_s"],
        "robust_s": whole["robust"]["median_s"],
        "HiP-MDP_over_DPT": hip_s / dpt_s,
        "runs_s": {m: r["runs_s"] for m, r in whole.items()},
        "compile_s": compile_s,
        "breakdown": parts,
        "scaling": scale,
        "test_instance": domain.test_names[0],
        "schedule": {
            "max_steps": domain.env.max_steps,
            "update_every": e.update_every,
            "num_updates": blocks,
            "infer_steps": e.infer_steps,
            "bnn_num_samples": p.config.batch.bnn.num_samples,
            "hipmdp_simulated_episodes": e.hipmdp_ddqn.num_episodes,
            "hipmdp_model_samples": e.hipmdp_model_samples,
            "hipmdp_ddqn_hidden": list(e.hipmdp_ddqn.hidden),
        },
        "artifacts": p.info,
        "paper_s": report.PAPER,
    }


def run(argv: Sequence[str] | None = None) -> dict[str, Any]:
    """Run the benchmark; write the JSON to ``--out`` and return it."""
    args = parse_args(argv)
    load_start = machine_info()["load_average_1_5_15"]
    started = time.perf_counter()
    domains = {}
    for name in args.domains:
        log = lambda msg, name=name: print(f"[{name}] {msg}", flush=True)  # noqa: E731
        domains[name] = run_domain(name, args, log)
    m = machine_info()
    m["load_average_at_start"] = load_start
    m["note"] = ("a shared machine: other processes (tests, trainings) may have run "
                 "concurrently; see the load averages")
    doc: dict[str, Any] = {
        "domains": domains,
        "quick": bool(args.quick),
        "repeats": args.repeats,
        "hipmdp_repeats": args.hipmdp_repeats,
        "seed": args.seed,
        "machine": m,
        "versions": versions(),
        "paper": {"table1_s": report.PAPER, "note": report.PAPER_NOTE},
        "command": "python -m benchmarks.dpt_vs_hipmdp "
        + " ".join(sys.argv[1:] if argv is None else argv),
        "total_s": time.perf_counter() - started,
    }
    doc["targets"] = report.check_targets(doc)
    write_report(args.out, doc, report.format_table(doc))
    return doc


def main(argv: Sequence[str] | None = None) -> int:
    """CLI entry point: 0, or the shared exit statuses (2: a user error, one line on stderr)."""
    return cli.exit_status(lambda: run(argv))


if __name__ == "__main__":
    shutdown.run_cli(main)
