"""Test-session settings.

Three tiers (README, "Set up and run"): the unit tier (``-m "not slow and not pipeline"``), the
default suite (``-m "not slow"``: the unit tier and the ``pipeline`` tests, which run whole quick
pipelines, programs or several processes; CI runs it) and ``-m slow``.

The default suite is ~95% XLA compilation (hundreds of small programs, each compiled once), so
any selection that leaves out the slow tests compiles with LLVM's optimizations off
(``--xla_backend_optimization_level=0``): about a third less time, the same programs, other
float rounding. No such test pins bits computed by the optimized code; any other selection
(``-m slow``: ``test_regression`` compares with the README's numbers) compiles as the
experiments do. A user's ``XLA_FLAGS`` that sets the level wins. Measured in
docs/results.md#test-suite-time. The runners' persistent compilation cache
(``experiments.machine.compile_cache_dir``) is off in every test.
"""

from __future__ import annotations

import os

_LEVEL = "--xla_backend_optimization_level"


def pytest_configure(config) -> None:
    """Set the compile level before JAX starts its CPU backend (subprocesses inherit it), and
    keep the experiment runners' persistent compilation cache off: tests never write to the
    user's home."""
    os.environ["DPT_JAX_NO_COMPILE_CACHE"] = "1"
    if "not slow" not in config.getoption("markexpr", ""):
        return  # any other selection may hold the slow tests: compile as the experiments do
    flags = os.environ.get("XLA_FLAGS", "")
    if _LEVEL not in flags:
        os.environ["XLA_FLAGS"] = f"{flags} {_LEVEL}=0".strip()
