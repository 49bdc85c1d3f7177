"""The reference instances shipped with the package (``dpt_jax/data/hipmdp_presets.json``).

The public HiP-MDP code's presets (Killian et al. 2017, MIT licence) converted to JSON.

Design notes: docs/design_notes/envs.md#dpt_jaxenvspresetspy
"""

from __future__ import annotations

import functools
import json
from importlib import resources
from typing import Any


@functools.lru_cache(maxsize=1)
def load_presets() -> dict[str, Any]:
    """The parsed presets file (cached; treat as read-only)."""
    text = resources.files("dpt_jax").joinpath("data/hipmdp_presets.json").read_text()
    return json.loads(text)
