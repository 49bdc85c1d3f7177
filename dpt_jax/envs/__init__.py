"""Pure-JAX HiP-MDP environment families: HIV treatment, Acrobot, 2D navigation.

``gymnax_family`` and ``GymnaxFamily`` (gymnax environments as families) resolve lazily, so
importing this package never imports gymnax, an optional extra (``pip install -e ".[gymnax]"``).
"""

from __future__ import annotations

import importlib
from typing import Any

_LAZY = dict.fromkeys(("gymnax_family", "GymnaxFamily"), "dpt_jax.envs.gymnax_adapter")


def __getattr__(name: str) -> Any:
    if name not in _LAZY:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(_LAZY[name]), name)
    globals()[name] = value
    return value
