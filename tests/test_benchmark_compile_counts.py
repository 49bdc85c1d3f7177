"""benchmarks.compile_counts: the compile log is read by function name, and one real child run
counts what it compiled."""

from __future__ import annotations

from pathlib import Path

import pytest

from benchmarks import compile_counts

ROOT = Path(__file__).resolve().parents[1]


def test_log_lines_are_read_by_function_and_seconds():
    lines = [
        "Finished XLA compilation of jit(dpt_episode) in 0.5 sec",
        "Finished XLA compilation of jit(dpt_episode) in 1.5e-01 sec",
        "Finished XLA compilation of jit(convert_element_type) in 0.01 sec",
        "Finished tracing dpt_episode for jit in 0.02 sec",
    ]
    found = [compile_counts.COMPILED.search(x) for x in lines]
    assert [m.group(1) if m else None for m in found] == [
        "dpt_episode", "dpt_episode", "convert_element_type", None
    ]
    assert float(found[1].group(2)) == 0.15


@pytest.mark.pipeline
def test_the_worker_counts_a_child_programs_compiles(tmp_path):
    """The worker wraps any module: a tiny one that compiles one named function twice."""
    pkg = tmp_path / "experiments"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "tiny.py").write_text(
        "import jax, jax.numpy as jnp\n"
        "def dpt_episode(x):\n    return x * 2\n"
        "f = jax.jit(dpt_episode)\n"
        "f(jnp.ones(2)); f(jnp.ones(3)); f(jnp.ones(3))\n"  # two shapes: two compiles
    )
    out = compile_counts.count(tmp_path, "tiny", [0], tmp_path)
    assert out["methods"]["dpt_episode"] == 2
    assert out["compiles"] >= 2 and out["compile_s"] > 0
