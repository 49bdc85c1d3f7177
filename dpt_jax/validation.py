"""Validation helpers shared by configs and parameter pytrees.

Every check raises ``ValueError`` naming the offending field and the allowed range. Checks are
skipped for JAX tracers, so validated constructors stay usable inside ``jit`` and ``vmap``.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import jax
import numpy as np


def is_concrete(value: Any) -> bool:
    """True when ``value`` holds concrete numbers this process can read (not a JAX tracer, not
    a multi-host array with shards on other processes)."""
    return not any(
        isinstance(leaf, jax.core.Tracer)
        or (isinstance(leaf, jax.Array) and not leaf.is_fully_addressable)
        for leaf in jax.tree_util.tree_leaves(value)
    )


def as_numbers(value: Any) -> np.ndarray | None:
    """``value`` as a float64 array, or ``None`` for tracers and non-numeric placeholders
    (so validation in a pytree's constructor is skipped under ``jit``, ``vmap`` and tree ops)."""
    if not is_concrete(value):
        return None
    try:
        arr = np.asarray(value)
    except (TypeError, ValueError):
        return None
    return arr.astype(np.float64) if arr.dtype.kind in "biuf" else None


def check_finite(name: str, value: Any) -> None:
    """Raise if any element of ``value`` is NaN or infinite."""
    if not is_concrete(value):
        return
    arr = np.asarray(value, dtype=np.float64)
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite, got {value!r}")


def check_range(
    name: str,
    value: Any,
    low: float = -math.inf,
    high: float = math.inf,
    *,
    low_inclusive: bool = True,
    high_inclusive: bool = True,
) -> None:
    """Raise if any element of ``value`` lies outside the interval ``[low, high]``.

    Open ends are chosen with ``low_inclusive`` / ``high_inclusive``.
    """
    if not is_concrete(value):
        return
    check_finite(name, value)
    arr = np.asarray(value, dtype=np.float64)
    bad_low = arr < low if low_inclusive else arr <= low
    bad_high = arr > high if high_inclusive else arr >= high
    if np.any(bad_low) or np.any(bad_high):
        lo = "[" if low_inclusive else "("
        hi = "]" if high_inclusive else ")"
        raise ValueError(f"{name} must be in {lo}{low}, {high}{hi}, got {value!r}")


def check_int(name: str, value: Any, low: int = 0, high: float = math.inf) -> None:
    """Raise unless ``value`` is an integer in ``[low, high]``."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise ValueError(f"{name} must be an integer in [{low}, {high}], got {value!r}")
    if value < low or value > high:
        raise ValueError(f"{name} must be an integer in [{low}, {high}], got {value!r}")


def check_fields(obj: Any, prefix: str, ranges: dict[str, tuple]) -> None:
    """Check the fields of a config against its table ``{field: (kind, *bounds)}``: ``int``
    with ``(low[, high])`` (:func:`check_int`), ``float`` with ``(low, high[, low_inclusive])``
    (:func:`check_range`), ``bool``. Errors name ``prefix.field``; a field whose default is
    None may be None."""
    defaults = {f.name: f.default for f in dataclasses.fields(obj)}
    for field, (kind, *bounds) in ranges.items():
        value, name = getattr(obj, field), f"{prefix}.{field}"
        if value is None and defaults[field] is None:
            continue
        if kind is int:
            check_int(name, value, *bounds)
        elif kind is float:
            check_range(name, value, *bounds[:2], low_inclusive=bounds[2] if bounds[2:] else True)
        elif not isinstance(value, bool):
            raise ValueError(f"{name} must be a bool, got {value!r}")


def check_widths(name: str, value: Any) -> tuple[int, ...]:
    """``value`` as a tuple of layer widths, or raise unless it is a non-empty list or tuple of
    integers >= 1 (a config's ``hidden``)."""
    if not isinstance(value, (list, tuple)) or not value:
        raise ValueError(f"{name} must be a non-empty tuple of integers >= 1, got {value!r}")
    for i, width in enumerate(value):
        check_int(f"{name}[{i}]", width, 1)
    return tuple(value)


def check_choice(name: str, value: Any, choices: tuple) -> None:
    """Raise unless ``value`` is one of ``choices``."""
    if value not in choices:
        raise ValueError(f"{name} must be one of {choices}, got {value!r}")


def check_positive_fields(obj: Any, names: tuple[str, ...]) -> None:
    """Raise unless every concrete field ``names`` of ``obj`` is finite and > 0 (tracers pass)."""
    for name in names:
        arr = as_numbers(getattr(obj, name))
        if arr is not None and not (np.all(np.isfinite(arr)) and np.all(arr > 0)):
            raise ValueError(f"{name} must be positive and finite, got {getattr(obj, name)!r}")


def perturbed_fields(
    obj: Any, names: tuple[str, ...], deltas: Any, signed: tuple[str, ...] = ()
) -> dict[str, Any]:
    """``{name: value * (1 + delta)}`` for a mapping of fractional perturbations ``deltas``.

    Raises naming the field for an unknown name, a non-number, a non-finite delta or delta <= -1
    (for the ``signed`` fields, whose sign may flip: delta == -1, a zero value).
    """
    updates = {}
    for name, delta in deltas.items():
        if name not in names:
            raise ValueError(f"unknown parameter {name!r}; expected one of {names}")
        try:
            d = float(delta)
        except (TypeError, ValueError) as err:
            raise ValueError(f"delta for {name} must be a number, got {delta!r}") from err
        if name in signed:
            if not np.isfinite(d) or d == -1.0:
                raise ValueError(f"delta for {name} must be finite and != -1, got {delta!r}")
        elif not np.isfinite(d) or d <= -1.0:
            raise ValueError(f"delta for {name} must be finite and > -1, got {delta!r}")
        updates[name] = getattr(obj, name) * (1.0 + d)
    return updates
