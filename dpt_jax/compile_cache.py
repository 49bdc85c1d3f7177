"""The one cache of the package's compiled functions.

Design notes: docs/design_notes/infrastructure.md#dpt_jaxcompile_cachepy
"""

from __future__ import annotations

import functools
import time
from collections.abc import Callable
from typing import Any, TypeVar

import jax
import numpy as np
from jax.sharding import NamedSharding

F = TypeVar("F", bound=Callable[..., Any])

MAX_ENTRIES = 128
"""Compiled functions kept per builder; the least recently used one past it is rebuilt on demand."""

_BUILDERS: list[Any] = []
_EXECUTABLES: dict[tuple, Any] = {}


def builder(fn: F) -> F:
    """Memoize ``fn`` on its (hashable) arguments: every builder of jitted functions uses it."""
    cached = functools.lru_cache(maxsize=MAX_ENTRIES)(fn)
    _BUILDERS.append(cached)
    return cached  # type: ignore[return-value]


def executable(fn: Callable, *args: Any) -> tuple[Any, float]:
    """``fn`` (a jitted function) compiled for the shapes of ``args``, and the seconds it took
    (0.0 when an earlier call compiled it: keyed by ``fn`` and the arguments' abstract shapes and
    mesh shardings, so every seed and panel of one shape reuses one executable)."""
    sig = jax.tree_util.tree_map(lambda x: jax.ShapeDtypeStruct(np.shape(x), x.dtype), args)
    flat, tree = jax.tree_util.tree_flatten(sig)
    sharding = tuple(  # sharded (mesh) inputs compile apart; host and device arrays do not
        str(x.sharding)
        for x in jax.tree_util.tree_leaves(args)
        if isinstance(getattr(x, "sharding", None), NamedSharding)
    )
    key = (fn, tree, tuple((s.shape, str(s.dtype)) for s in flat), sharding)
    if key in _EXECUTABLES:
        return _EXECUTABLES[key], 0.0
    start = time.perf_counter()
    exe = fn.lower(*args).compile()
    _EXECUTABLES[key] = exe
    return exe, time.perf_counter() - start


def clear() -> None:
    """Forget every cached builder result and executable, and JAX's own caches (module-level
    jits with static arguments included): the next call traces and compiles again."""
    for cached in _BUILDERS:
        cached.cache_clear()
    _EXECUTABLES.clear()
    jax.clear_caches()
