"""Every command the README names runs as a program (``python -m ...`` in a subprocess), so a
module that breaks only under ``python -m`` fails the suite."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _is_main_guard(node: ast.stmt) -> bool:
    return (
        isinstance(node, ast.If)
        and isinstance(node.test, ast.Compare)
        and isinstance(node.test.left, ast.Name)
        and node.test.left.id == "__name__"
        and any(isinstance(c, ast.Constant) and c.value == "__main__"
                for c in node.test.comparators)
    )


def test_no_module_has_code_after_its_main_block():
    """``python -m`` runs the ``__main__`` block before any definition below it is made."""
    late = []
    for package in ("dpt_jax", "experiments", "benchmarks", "examples"):
        for path in sorted((ROOT / package).rglob("*.py")):
            body = ast.parse(path.read_text()).body
            guards = [i for i, node in enumerate(body) if _is_main_guard(node)]
            if guards and guards[0] != len(body) - 1:
                late.append(f"{path.relative_to(ROOT)}:{body[guards[0] + 1].lineno}")
    assert not late, f"code after the __main__ block: {late}"
