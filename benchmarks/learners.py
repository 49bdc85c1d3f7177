"""Learner throughput: Double DQN (``learners_ddqn``) and the BB-alpha BNN (``learners_bnn``).

    python -m benchmarks.learners [--quick] [--out FILE]

Design notes: docs/design_notes/benchmarks.md#benchmarkslearnerspy
"""

from __future__ import annotations

import importlib
import platform
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import jax

from benchmarks import timing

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


def format_sections(doc: dict[str, Any]) -> str:
    """Each section's rows as a table, or its fields one a line."""
    out = []
    for name, result in doc["sections"].items():
        out.append(f"\n## {name}")
        rows = result.get("rows") if isinstance(result, dict) else None
        if isinstance(rows, list) and rows and all(isinstance(r, dict) for r in rows):
            out.append(_table(rows))
        elif isinstance(result, dict):
            out += [f"{key:>28}  {value}" for key, value in result.items()]
        else:
            out.append(str(result))
    return "\n".join(out)


def document(quick: bool) -> dict[str, Any]:
    """Every section and where it ran: the JSON document."""
    return {
        "quick": quick,
        "device": str(jax.devices()[0]),
        "python": platform.python_version(),
        "jax": jax.__version__,
        "sections": run(quick),
    }


def main(argv: Sequence[str] | None = None) -> int:
    """CLI entry point: 0, or 2 with one line on stderr for a user error."""
    p = timing.parser("python -m benchmarks.learners", __doc__.splitlines()[0],
                      Path("runs") / "benchmarks" / "learners.json", "fewer updates and repeats")
    return timing.command(p, argv, lambda a: document(a.quick), format_sections)


if __name__ == "__main__":
    sys.exit(main())
