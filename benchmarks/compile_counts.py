"""How much of a multi-seed run is compilation: XLA compiles, by function, and their seconds.

    python -m benchmarks.compile_counts [--quick] [--domain hiv] [--seeds 0,1,2] [--baseline REV]

Design notes: docs/design_notes/benchmarks.md#benchmarkscompile_countspy
"""

from __future__ import annotations

import collections
import os
import re
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from benchmarks import timing
from experiments import cli, shutdown

ROOT = Path(__file__).resolve().parents[1]
COMPILED = re.compile(r"Finished XLA compilation of (?:jit\()?(.+?)\)? in ([0-9.e-]+) sec")
METHOD_FUNCTIONS = ("dpt_episode", "hipmdp_episode", "pca_episode", "greedy_episode",
                    "random_episode")
"""The test-phase methods' compiled functions (a revision before they were named has none)."""


def count(repo: Path, module: str, argv: list[str]) -> dict[str, Any]:
    """Compiles of ``python -m module *argv`` run on ``repo``'s code (JAX's compile log, no
    persistent compilation cache): by function, and in total."""
    env = {**os.environ, "PYTHONPATH": str(repo), "JAX_LOG_COMPILES": "1",
           "DPT_JAX_NO_COMPILE_CACHE": "1"}
    start = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", module, *argv], cwd=repo, env=env,
                          capture_output=True, text=True)
    wall = time.perf_counter() - start
    if proc.returncode != 0:
        tail = proc.stderr.strip().splitlines()[-1:] or ["no output"]
        raise cli.CLIError(f"the run in {repo} failed (status {proc.returncode}): {tail[0]}")
    by_name: dict[str, list[float]] = collections.defaultdict(list)
    for match in COMPILED.finditer(proc.stderr):
        by_name[match.group(1)].append(float(match.group(2)))
    return {
        "compiles": sum(len(v) for v in by_name.values()),
        "compile_s": sum(sum(v) for v in by_name.values()), "wall_s": wall,
        **{m: len(by_name.get(m, [])) for m in METHOD_FUNCTIONS},
        "by_function": {k: {"count": len(v), "seconds": sum(v)}
                        for k, v in sorted(by_name.items(), key=lambda kv: -sum(kv[1]))},
    }


def run(args: Any) -> dict[str, Any]:
    """The quick multi-seed run of this tree, and of ``--baseline`` (a temporary worktree)."""
    seeds = ",".join(map(str, [0] if args.quick else args.seeds))
    with tempfile.TemporaryDirectory() as tmp:
        argv = ["--quick", "--no-progress", "--seeds", seeds, "--out", f"{tmp}/run"]
        targets = {"current": ROOT}
        if args.baseline is not None:
            targets[f"baseline {args.baseline}"] = Path(tmp) / "baseline"
            added = subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach",
                                    f"{tmp}/baseline", args.baseline],
                                   capture_output=True, text=True)
            if added.returncode != 0:
                raise cli.CLIError(f"--baseline {args.baseline}: {added.stderr.strip()}")
        try:
            rows = []
            for label, repo in targets.items():
                print(f"[compile_counts] {label}: experiments.{args.domain} {' '.join(argv)}")
                rows.append({"run": label, **count(repo, f"experiments.{args.domain}", argv)})
                argv[-1] += "_"  # the next run writes elsewhere
        finally:
            if args.baseline is not None:
                subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force",
                                f"{tmp}/baseline"], capture_output=True)
    by_function = {r["run"]: r.pop("by_function") for r in rows}
    return {"domain": args.domain, "seeds": seeds, "rows": rows, "by_function": by_function}


def main(argv: Sequence[str] | None = None) -> int:
    """The command line."""

    def flags(p) -> None:
        p.add_argument("--domain", choices=("hiv", "acrobot", "navigation"), default="hiv")
        p.add_argument("--seeds", type=cli.int_list(0), default=[0, 1, 2],
                       help="pipeline seeds of the quick run (default 0,1,2)")
        p.add_argument("--baseline", default=None,
                       help="a git revision to count too, in the same invocation (e.g. HEAD~5)")

    return timing.main("compile_counts", __doc__, argv, run, flags, "one seed (0)")


if __name__ == "__main__":
    shutdown.run_cli(main)
