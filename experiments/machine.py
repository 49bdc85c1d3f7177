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


def git_state(where: Path | None = None) -> dict[str, Any]:
    """The code's git revision (``git rev-parse HEAD``) and whether tracked files differ from it
    (``git status --porcelain --untracked-files=no`` prints anything), run in ``where`` (default:
    this package's directory); both None outside a git checkout or without git."""
    cwd = Path(__file__).parent if where is None else Path(where)

    def git(*args: str) -> str | None:
        try:
            out = subprocess.run(["git", *args], cwd=cwd, capture_output=True, text=True,
                                 check=True, timeout=30)  # fmt: skip
        except (OSError, subprocess.SubprocessError):
            return None
        return out.stdout

    rev = git("rev-parse", "HEAD")
    status = None if rev is None else git("status", "--porcelain", "--untracked-files=no")
    return {
        "revision": None if rev is None else rev.strip(),
        "dirty": None if status is None else bool(status.strip()),
    }
