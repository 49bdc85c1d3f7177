"""What a run ran on: the processor (XLA's CPU code depends on it,
docs/results.md#numbers-across-machines), the code's git revision, the package versions, and the
persistent compilation cache the runners keep."""

from __future__ import annotations

import os
import platform
import subprocess
from importlib import metadata
from pathlib import Path
from typing import Any

import jax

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


def versions(extra: tuple[str, ...] = ()) -> dict[str, str]:
    """Versions of Python, the numerical stack and the ``extra`` packages."""
    out = {"python": platform.python_version()}
    for pkg in ("jax", "jaxlib", "flax", "optax", "gymnasium", "numpy", "chex", "dpt_jax", *extra):
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            out[pkg] = "not installed"
    return out


NO_COMPILE_CACHE = "DPT_JAX_NO_COMPILE_CACHE"
"""Environment variable: set to 1 to run without the persistent compilation cache."""
COMPILE_CACHE_MIN_SECONDS = 0.1
"""Programs that compile faster than this are not kept (JAX's default: 1 s)."""


def compile_cache_dir(environ: Any, off: bool = False) -> Path | None:
    """Where the runners keep compiled programs: ``$XDG_CACHE_HOME/dpt_jax/jax`` (default
    ``~/.cache``), or None when ``off`` or ``DPT_JAX_NO_COMPILE_CACHE`` is set (not 0)."""
    if off or environ.get(NO_COMPILE_CACHE, "0").strip() not in ("", "0"):
        return None
    base = environ.get("XDG_CACHE_HOME") or str(Path("~/.cache").expanduser())
    return Path(base) / "dpt_jax" / "jax"


def use_compile_cache(directory: Path | None) -> None:
    """Keep compiled programs in ``directory`` (JAX's persistent cache; None: leave it off).
    A loaded program is the one compiled before, so the numbers are the same."""
    if directory is None:
        return
    jax.config.update("jax_compilation_cache_dir", str(directory))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", COMPILE_CACHE_MIN_SECONDS)
