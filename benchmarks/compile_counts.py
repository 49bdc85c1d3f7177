"""How much of a multi-seed run is compilation: XLA compiles, by function, and their seconds.

    python -m benchmarks.compile_counts [--domain hiv] [--seeds 0,1,2] [--baseline REV]

Design notes: docs/design_notes/benchmarks.md#benchmarkscompile_countspy
"""

from __future__ import annotations

import collections
import json
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from benchmarks.timing import machine_info
from experiments import cli
from experiments.machine import versions

ROOT = Path(__file__).resolve().parents[1]
DOMAINS = ("hiv", "acrobot", "navigation")
COMPILED = re.compile(r"Finished XLA compilation of (?:jit\()?(.+?)\)? in ([0-9.e-]+) sec")
METHOD_FUNCTIONS = ("dpt_episode", "hipmdp_episode", "pca_episode", "greedy_episode",
                    "random_episode")
"""The test-phase methods' compiled functions (a revision before they were named has none)."""

_WORKER = r"""
import logging, runpy, sys
import jax
records = []
class Handler(logging.Handler):
    def emit(self, record):
        msg = record.getMessage()
        if msg.startswith("Finished XLA compilation"):
            records.append(msg)
jax.config.update("jax_log_compiles", True)
logger = logging.getLogger("jax")
logger.addHandler(Handler())
logger.propagate = False  # the counts go to the file, not the console
module = sys.argv[1]
sys.argv = [module, *sys.argv[2:]]
try:
    runpy.run_module(module, run_name="__main__", alter_sys=True)
except SystemExit as stop:
    if stop.code not in (0, None):
        raise
finally:
    with open(OUT, "w") as fh:
        fh.write("\n".join(records))
"""


def build_parser():
    """The command-line interface."""
    p = cli.parser("python -m benchmarks.compile_counts", __doc__.split("\n")[0])
    p.add_argument("--domain", choices=DOMAINS, default="hiv", help="the experiment (default hiv)")
    p.add_argument("--seeds", type=cli.int_list(0), default=[0, 1, 2],
                   help="pipeline seeds of the quick run (default 0,1,2)")
    p.add_argument("--baseline", default=None,
                   help="a git revision to count too, in the same invocation (e.g. HEAD~5)")
    p.add_argument("--out", type=Path, default=Path("runs/benchmarks/compile_counts.json"),
                   help="the JSON written")
    return p


def count(repo: Path, domain: str, seeds: list[int], work: Path) -> dict[str, Any]:
    """Compiles of the quick multi-seed run of ``repo``'s code: by function, and in total."""
    log = work / "compiles.log"
    code = _WORKER.replace("OUT", repr(str(log)))
    argv = [sys.executable, "-c", code, f"experiments.{domain}", "--quick", "--no-progress",
            "--seeds", ",".join(map(str, seeds)), "--out", str(work / "run")]
    env = {**os.environ, "PYTHONPATH": str(repo)}
    start = time.perf_counter()
    proc = subprocess.run(argv, cwd=repo, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - start
    if proc.returncode != 0:
        raise RuntimeError(f"the run in {repo} failed: {proc.stderr.strip()[-2000:]}")
    by_name: dict[str, list[float]] = collections.defaultdict(list)
    for line in log.read_text().splitlines():
        match = COMPILED.search(line)
        if match:
            by_name[match.group(1)].append(float(match.group(2)))
    return {
        "compiles": sum(len(v) for v in by_name.values()),
        "compile_s": sum(sum(v) for v in by_name.values()),
        "wall_s": wall,
        "methods": {m: len(by_name.get(m, [])) for m in METHOD_FUNCTIONS},
        "by_function": {k: {"count": len(v), "seconds": sum(v)}
                        for k, v in sorted(by_name.items(), key=lambda kv: -sum(kv[1]))},
    }


def run(argv: list[str] | None = None) -> dict[str, Any]:
    """Count, print and save."""
    args = build_parser().parse_args(argv)
    doc: dict[str, Any] = {
        "command": f"python -m experiments.{args.domain} --quick --seeds "
                   + ",".join(map(str, args.seeds)),
        "machine": machine_info(), "versions": versions(), "runs": {},
    }
    with tempfile.TemporaryDirectory() as tmp:
        targets = {"current": ROOT}
        if args.baseline is not None:
            where = Path(tmp) / "baseline"
            subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", str(where),
                            args.baseline], check=True, capture_output=True)
            targets[f"baseline {args.baseline}"] = where
        try:
            for label, repo in targets.items():
                work = Path(tmp) / label.replace(" ", "_")
                work.mkdir()
                print(f"[compile_counts] {label}: {doc['command']}", flush=True)
                doc["runs"][label] = count(repo, args.domain, args.seeds, work)
        finally:
            if args.baseline is not None:
                subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force",
                                str(Path(tmp) / "baseline")], capture_output=True)
    print(format_table(doc), flush=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(doc, indent=1) + "\n")
    print(f"[compile_counts] wrote {args.out}")
    return doc


def format_table(doc: dict[str, Any]) -> str:
    """One row per run: compiles, compile seconds, wall seconds, each method's compiles."""
    head = "| run | compiles | compile s | wall s | " + " | ".join(METHOD_FUNCTIONS) + " |"
    lines = [head, "|" + "---|" * (4 + len(METHOD_FUNCTIONS))]
    for label, r in doc["runs"].items():
        cells = [str(r["methods"][m]) for m in METHOD_FUNCTIONS]
        lines.append(f"| {label} | {r['compiles']} | {r['compile_s']:.1f} | {r['wall_s']:.1f} | "
                     + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """CLI entry point."""
    return cli.exit_status(lambda: run(argv), more=(RuntimeError,))


if __name__ == "__main__":
    sys.exit(main())
