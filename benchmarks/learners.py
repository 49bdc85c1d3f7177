"""Learner throughput: Double DQN (``learners_ddqn``) and the BB-alpha BNN (``learners_bnn``).

    python -m benchmarks.learners [--quick] [--out FILE]

Prints one table per section and saves everything as JSON (default
``runs/benchmarks/learners.json``). A section whose module is missing is reported as skipped.
"""

from __future__ import annotations

import argparse
import importlib
import platform
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import jax

from dpt_jax.artifacts import atomic_write_json

SECTIONS = (
    ("ddqn", "benchmarks.learners_ddqn", "bench_ddqn"),
    ("bnn", "benchmarks.learners_bnn", "bench_bnn"),
)


def _table(rows: list[dict[str, Any]]) -> str:
    keys = list(dict.fromkeys(k for row in rows for k in row))
    cells = [[str(row.get(k, "")) for k in keys] for row in rows]
    widths = [max(len(k), *(len(c[i]) for c in cells)) for i, k in enumerate(keys)]
    line = lambda vals: "  ".join(v.rjust(w) for v, w in zip(vals, widths, strict=True))  # noqa: E731
    return "\n".join([line(keys), *(line(c) for c in cells)])


def run(quick: bool) -> dict[str, Any]:
    """Run every available section: ``{name: result or {"skipped": reason}}``."""
    out: dict[str, Any] = {}
    for name, module, func in SECTIONS:
        try:
            fn = getattr(importlib.import_module(module), func)
        except (ImportError, AttributeError) as err:
            out[name] = {"skipped": f"{module}.{func} not importable: {err}"}
            continue
        out[name] = fn(quick)
    return out


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="fewer updates and repeats")
    p.add_argument("--out", type=Path, default=Path("runs") / "benchmarks" / "learners.json")
    args = p.parse_args(argv)
    sections = run(args.quick)
    for name, result in sections.items():
        print(f"\n## {name}")
        rows = result.get("rows") if isinstance(result, dict) else None
        if isinstance(rows, list) and rows and all(isinstance(r, dict) for r in rows):
            print(_table(rows))
        elif isinstance(result, dict):
            for key, value in result.items():
                print(f"{key:>28}  {value}")
        else:
            print(result)
    doc = {
        "quick": args.quick,
        "device": str(jax.devices()[0]),
        "python": platform.python_version(),
        "jax": jax.__version__,
        "sections": sections,
    }
    atomic_write_json(args.out, doc)
    print(f"\nsaved {args.out}")
    return doc


if __name__ == "__main__":
    main()
