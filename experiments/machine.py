"""The processor a run's numbers came from: XLA's CPU code depends on it
(docs/results.md#numbers-across-machines); and the code's git revision."""

from __future__ import annotations

import os
import platform
import subprocess
from pathlib import Path
from typing import Any

# The instruction sets XLA's CPU code generation can target (--xla_cpu_max_isa caps them).
ISA_FLAGS = ("sse4_2", "avx", "avx2", "fma", "avx512f", "avx512_vnni", "avx512_bf16", "amx_tile")


def _cpuinfo() -> dict[str, str]:
    path = Path("/proc/cpuinfo")
    if not path.exists():
        return {}
    first: dict[str, str] = {}
    for line in path.read_text().splitlines():
        if not line.strip():
            break  # the first processor's block describes them all
        key, _, value = line.partition(":")
        first[key.strip()] = value.strip()
    return first


def processor() -> dict[str, Any]:
    """The CPU's model, its vector instruction sets and the ``XLA_FLAGS`` in force."""
    info = _cpuinfo()
    flags = set(info.get("flags", "").split())
    return {
        "model": info.get("model name") or platform.processor() or platform.machine(),
        "machine": platform.machine(),
        "isa": [f for f in ISA_FLAGS if f in flags] if flags else None,
        "cores": os.cpu_count(),
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
    }


ROOT = Path(__file__).resolve().parents[1]


def revision(where: Path = ROOT) -> str | None:
    """The short hash of the git checkout holding ``where``, with ``+dirty`` when its tracked
    or unignored files differ from that commit; None outside a git checkout (or without git)."""
    def git(*args: str) -> str:
        return subprocess.run(["git", *args], capture_output=True, text=True, check=True,
                              cwd=where, timeout=30).stdout.strip()

    try:
        rev = git("rev-parse", "--short", "HEAD")
        dirty = git("status", "--porcelain")
    except (OSError, subprocess.SubprocessError):
        return None
    return rev + ("+dirty" if dirty else "")
