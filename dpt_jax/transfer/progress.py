"""The progress-bar protocol the long stages report through (tqdm's interface)."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

Progress = Callable[[int, str], Any]
"""``(total, description) -> bar`` with ``update(n)`` and ``close()`` (tqdm's interface)."""


class _NullBar:
    def update(self, n: int = 1) -> None:
        pass

    def close(self) -> None:
        pass


def null_progress(total: int, desc: str) -> _NullBar:
    """A bar that shows nothing."""
    del total, desc
    return _NullBar()
