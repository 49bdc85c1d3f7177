"""Timing helpers shared by the benchmarks: compile apart, then the median of repeated runs; the
machine the numbers come from; the command line, JSON and table every benchmark has."""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import jax

from dpt_jax.artifacts import atomic_write_json
from experiments import cli, machine


def compile_fn(fn: Callable, *example: Any) -> tuple[Callable, float]:
    """``fn`` (jitted here unless it is already) compiled ahead of time for ``example``:
    (executable, compile seconds)."""
    jitted = fn if hasattr(fn, "lower") else jax.jit(fn)
    start = time.perf_counter()
    compiled = jitted.lower(*example).compile()
    return compiled, time.perf_counter() - start


def time_runs(compiled: Callable, arg_sets: Sequence[tuple]) -> list[float]:
    """Seconds of each call ``compiled(*args)``, waiting for the result."""
    out = []
    for args in arg_sets:
        start = time.perf_counter()
        jax.block_until_ready(compiled(*args))
        out.append(time.perf_counter() - start)
    return out


def _summary(compile_s: float, runs: list[float]) -> dict[str, Any]:
    return {"compile_s": compile_s, "median_s": statistics.median(runs), "runs_s": runs}


def timed(fn: Callable, arg_sets: Sequence[tuple]) -> dict[str, Any]:
    """Compile ``fn`` for ``arg_sets[0]``, run every set: compile, median and all run seconds."""
    compiled, compile_s = compile_fn(fn, *arg_sets[0])
    return _summary(compile_s, time_runs(compiled, arg_sets))


def timed_together(entries: dict[str, tuple[Callable, Sequence[tuple]]]) -> dict[str, Any]:
    """:func:`timed` for several functions whose times are compared, run round-robin.

    Each ``fn`` is compiled for its first argument set; then call ``i`` of every entry runs
    before call ``i + 1`` of any, so that a change in the machine's load falls on all alike.
    Every entry needs the same number of argument sets.
    """
    counts = {len(sets) for _, sets in entries.values()}
    if len(counts) != 1:
        raise ValueError(f"entries need equally many argument sets, got {sorted(counts)}")
    compiled = {name: compile_fn(fn, *sets[0]) for name, (fn, sets) in entries.items()}
    runs: dict[str, list[float]] = {name: [] for name in entries}
    for i in range(counts.pop()):
        for name, (_, sets) in entries.items():
            runs[name] += time_runs(compiled[name][0], [sets[i]])
    return {name: _summary(compiled[name][1], runs[name]) for name in entries}


def compile_and_time(fn: Callable, *args, repeats: int) -> tuple[float, float]:
    """(compile seconds, median run seconds) of ``fn`` compiled for ``args``, run ``repeats``
    times on them."""
    r = timed(fn, [args] * repeats)
    return r["compile_s"], float(r["median_s"])


def machine_info() -> dict[str, Any]:
    """The machine a benchmark ran on: platform, processor, CPU count, JAX backend and devices,
    and the load averages (on a shared machine, other processes inflate the numbers)."""
    load = os.getloadavg() if hasattr(os, "getloadavg") else None
    return {
        "platform": platform.platform(),
        "processor": machine.processor(),
        "cpu_count": os.cpu_count(),
        "jax_backend": jax.default_backend(),
        "jax_devices": [str(d) for d in jax.devices()],
        "load_average_1_5_15": list(load) if load else None,
    }


def write_report(out: Path, doc: dict[str, Any], table: str) -> None:
    """Print ``table``, write ``doc`` as JSON at ``out`` (atomically) and say where."""
    print(table, flush=True)
    atomic_write_json(out, doc)
    print(f"wrote {out}", flush=True)


def parser(prog: str, description: str, default_out: Path, quick_help: str) -> cli.Parser:
    """A benchmark's parser (:func:`experiments.cli.parser`) with ``--quick`` and ``--out FILE``."""
    p = cli.parser(prog, description)
    p.add_argument("--quick", action="store_true", help=quick_help)
    p.add_argument("--out", type=Path, default=default_out, help="JSON output file")
    return p


def command(
    p: argparse.ArgumentParser,
    argv: Sequence[str] | None,
    run: Callable[[argparse.Namespace], dict[str, Any]],
    table: Callable[[dict[str, Any]], str],
) -> int:
    """Parse ``argv``, run, print the table and write the JSON at ``--out``: the exit status
    (:func:`experiments.cli.exit_status`: 2 and one line on stderr for a user error)."""

    def go() -> None:
        args = p.parse_args(argv)
        doc = run(args)
        write_report(args.out, doc, table(doc))

    return cli.exit_status(go)
