"""The one harness of every benchmark: compile apart, the median of repeated runs (round-robin
where times are compared), and one command line (``--quick``, ``--out FILE``) that prints the
rows and writes the JSON with the machine it ran on.

Design notes: docs/design_notes/benchmarks.md#benchmarkstimingpy
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import jax

from dpt_jax.artifacts import atomic_write_json
from experiments import cli, machine


def timed_together(entries: dict[str, tuple[Callable, Sequence[tuple]]]) -> dict[str, Any]:
    """``{name: (fn, arg_sets)}``: each ``fn`` (jitted here unless it is already) compiled ahead
    of time for its first argument set, then run round-robin (call ``i`` of every entry before
    call ``i + 1`` of any, so that a change in the machine's load falls on all alike).
    ``{name: {"compile_s", "median_s", "runs_s"}}``."""
    counts = {len(sets) for _, sets in entries.values()}
    if len(counts) != 1:
        raise ValueError(f"entries need equally many argument sets, got {sorted(counts)}")
    out: dict[str, Any] = {}
    compiled = {}
    for name, (fn, sets) in entries.items():
        start = time.perf_counter()
        compiled[name] = (fn if hasattr(fn, "lower") else jax.jit(fn)).lower(*sets[0]).compile()
        out[name] = {"compile_s": time.perf_counter() - start, "runs_s": []}
    for i in range(counts.pop()):
        for name, (_, sets) in entries.items():
            start = time.perf_counter()
            jax.block_until_ready(compiled[name](*sets[i]))
            out[name]["runs_s"].append(time.perf_counter() - start)
    for r in out.values():
        r["median_s"] = statistics.median(r["runs_s"])
    return out


def timed(fn: Callable, arg_sets: Sequence[tuple]) -> dict[str, Any]:
    """:func:`timed_together` of one function."""
    return timed_together({"fn": (fn, arg_sets)})["fn"]


def machine_info() -> dict[str, Any]:
    """Platform, processor, CPU count, JAX backend and devices, and the load averages (on a shared
    machine, other processes inflate the numbers)."""
    import platform

    return {
        "platform": platform.platform(),
        "processor": machine.processor(),
        "cpu_count": os.cpu_count(),
        "jax_backend": jax.default_backend(),
        "jax_devices": [str(d) for d in jax.devices()],
        "load_average_1_5_15": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
    }


def table(rows: list[dict[str, Any]]) -> str:
    """``rows`` as aligned columns (floats to 4 significant digits, None as ``-``)."""
    keys = list(dict.fromkeys(k for row in rows for k in row))
    text = lambda v: "-" if v is None else f"{v:.4g}" if isinstance(v, float) else str(v)  # noqa: E731
    cells = [[text(row.get(k)) for k in keys] for row in rows]
    widths = [max(len(k), *(len(c[i]) for c in cells)) for i, k in enumerate(keys)]
    line = lambda vals: "  ".join(v.rjust(w) for v, w in zip(vals, widths, strict=True))  # noqa: E731
    return "\n".join([line(keys), *(line(c) for c in cells)])


def main(
    name: str,
    doc: str,
    argv: Sequence[str] | None,
    run: Callable[[argparse.Namespace], dict[str, Any]],
    add_args: Callable[[argparse.ArgumentParser], None] = lambda p: None,
    quick: str = "a seconds-long smoke run",
) -> int:
    """The command ``python -m benchmarks.<name> [--quick] [--out FILE] ...``: ``run(args)``
    returns the document's fields with ``rows`` (the printed table); the JSON at ``--out`` adds
    the command, the machine (load before and after) and the versions. The exit status of
    :func:`experiments.cli.exit_status` (2 and one line on stderr for a user error)."""
    p = cli.parser(f"python -m benchmarks.{name}", doc.splitlines()[0])
    p.add_argument("--quick", action="store_true", help=quick)
    p.add_argument("--out", type=Path, default=Path("runs/benchmarks") / f"{name}.json",
                   help="JSON output file (default runs/benchmarks/NAME.json)")
    add_args(p)
    argv = sys.argv[1:] if argv is None else list(argv)

    def go() -> None:
        args = p.parse_args(argv)
        info, started = machine_info(), time.perf_counter()
        out = {"benchmark": name, "command": " ".join([p.prog, *argv]), "quick": args.quick,
               **run(args)}
        info["load_average_at_end"] = machine_info()["load_average_1_5_15"]
        out.update(machine=info, versions=machine.versions(("scipy",)),
                   total_s=time.perf_counter() - started)
        print(table(out["rows"]), flush=True)
        atomic_write_json(args.out, out)
        print(f"wrote {args.out}", flush=True)

    return cli.exit_status(go)
