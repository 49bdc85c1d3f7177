"""Typed scores (:func:`dpt_jax.transfer.scores.score`'s and ``score_panel``'s results) and the one
serialiser of frozen dataclasses to JSON and back by their field types (:func:`to_json`,
:func:`from_json`): results.json's ``"scores"``, aggregate.json, scaling.json's rows.

Design notes: docs/design_notes/transfer.md#dpt_jaxtransferscore_typespy
"""

from __future__ import annotations

import dataclasses
import functools
import types
import typing
from collections.abc import Mapping
from typing import Any, TypeVar

T = TypeVar("T")

ORACLE_CHECK_NOTE = "instances where the oracle is within 5% of R_best, i.e. its score >= 0.95"
"""The note results.json keeps beside the oracle's check."""


def to_json(value: Any) -> Any:
    """A frozen dataclass (fields in order), mapping, tuple or scalar as JSON values."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: to_json(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, Mapping):
        return {k: to_json(v) for k, v in value.items()}
    if isinstance(value, tuple | list):
        return [to_json(v) for v in value]
    return value


def from_json(tp: type[T], doc: Any) -> T:
    """The value of type ``tp`` (a dataclass, ``tuple[X, ...]``, ``Mapping[str, X]``, ``X | None``,
    a scalar) that :func:`to_json` wrote as ``doc``; a dataclass ignores other keys, takes its
    defaults for missing ones and raises KeyError for a missing field without one."""
    if dataclasses.is_dataclass(tp):
        hints = _hints(tp)
        return tp(**{f.name: from_json(hints[f.name], doc[f.name])  # KeyError: a field lacks
                     for f in dataclasses.fields(tp) if f.name in doc or _required(f)})
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin in (types.UnionType, typing.Union):
        if doc is None and type(None) in args:
            return None  # type: ignore[return-value]
        (inner,) = (a for a in args if a is not type(None))
        return from_json(inner, doc)
    if origin is tuple:
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(from_json(args[0], v) for v in doc)  # type: ignore[return-value]
        return tuple(from_json(a, v) for a, v in zip(args, doc, strict=True))  # type: ignore
    if origin in (Mapping, dict):
        return {k: from_json(args[1], v) for k, v in doc.items()}  # type: ignore[return-value]
    if tp in (float, int, str, bool):
        return tp(doc)  # type: ignore[call-arg]
    return doc


def _required(f: dataclasses.Field) -> bool:
    return f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING


@functools.cache
def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


@dataclasses.dataclass(frozen=True)
class Interval:
    """A mean and its percentile-bootstrap interval; all three None where nothing is defined."""

    mean: float | None
    lo: float | None
    hi: float | None


@dataclasses.dataclass(frozen=True)
class IntervalSpec:
    """How every interval of a set of scores was drawn."""

    level: float
    """Coverage (0.95)."""
    resamples: int
    """Bootstrap resamples per interval."""
    over: str
    """What is resampled: ``"[seeds, ]instances and runs"`` or ``"[seeds, ]runs (instances
    fixed)"``."""

    @property
    def instances_fixed(self) -> bool:
        """Whether only runs (and seeds) were resampled (a fixed set of instances)."""
        return self.over.endswith("(instances fixed)")


@dataclasses.dataclass(frozen=True)
class Score:
    """A policy's score over (seeds, instances, runs): the mean with its interval, by seed, by
    instance and by cell (None where undefined)."""

    mean: float | None
    lo: float | None
    hi: float | None
    per_seed: tuple[float | None, ...]
    per_instance: tuple[float | None, ...]
    """Mean over runs per instance, averaged over seeds."""
    per_run: tuple[tuple[tuple[float | None, ...], ...], ...]
    """Every cell's score, ``(seeds, instances, runs)``."""
    undefined_cells: int
    """(seed, instance) cells without a score: nothing beat random, or no finite return."""


@dataclasses.dataclass(frozen=True)
class PairedDifference:
    """``a - b`` paired per (seed, instance): the mean's interval and who won where."""

    mean: float | None
    lo: float | None
    hi: float | None
    per_instance: tuple[float | None, ...]
    """Difference of run means per instance, averaged over seeds (None where undefined)."""
    wins: int
    """Instances where ``a`` is ahead."""
    losses: int
    """Instances where ``b`` is ahead."""


@dataclasses.dataclass(frozen=True)
class ScoreSet:
    """:func:`dpt_jax.transfer.scores.score`'s result: each policy's score and the paired
    differences asked for (``"a - b"``), with how their intervals were drawn."""

    methods: Mapping[str, Score]
    paired: Mapping[str, PairedDifference]
    ci: IntervalSpec


@dataclasses.dataclass(frozen=True)
class MethodScore:
    """One method's scores on one test set (results.json's ``scores.methods`` entry)."""

    per_instance: tuple[float | None, ...]
    """Mean score over runs per instance (None where undefined)."""
    per_run: tuple[tuple[float | None, ...], ...]
    """Score of every run, ``(instances, runs)``."""
    mean: float | None
    lo: float | None
    hi: float | None


@dataclasses.dataclass(frozen=True)
class OracleRatio:
    """One method's oracle-ratio score, ``(R - R_random) / (R_oracle - R_random)``."""

    per_instance: tuple[float | None, ...]
    mean: float | None
    undefined: tuple[str, ...]
    """Names of the instances where the oracle does not beat random."""


@dataclasses.dataclass(frozen=True)
class OracleCheck:
    """How often the oracle comes within 5% of ``R_best`` (its score >= 0.95)."""

    note: str
    within_5pct: int
    defined: int
    """Instances with a defined score."""
    fraction: float | None
    """``within_5pct / defined`` (None where no instance is defined)."""


@dataclasses.dataclass(frozen=True)
class PanelScores:
    """Every score of one test set (results.json's ``"scores"``): the references, each method's
    scores and the comparisons."""

    definition: str
    """The score's formula and what ``R_best`` is, in words."""
    r_best: tuple[float | None, ...]
    """Per instance, the best mean return of any candidate policy (None where none is usable)."""
    best_policy: tuple[str | None, ...]
    """Per instance, the policy that set ``r_best``."""
    r_random: tuple[float | None, ...]
    undefined: tuple[str, ...]
    """Names of the instances where nothing beats random (no score)."""
    ci: IntervalSpec
    methods: Mapping[str, MethodScore]
    """Each scored method's scores (and the oracle's), in the registry's order."""
    paired: Mapping[str, PairedDifference]
    """``"DPT - X"``: DPT's paired difference from each other scored method."""
    oracle_ratio: Mapping[str, OracleRatio]
    oracle_check: OracleCheck


def scores_of(part: Mapping[str, Any]) -> PanelScores:
    """The scores of a results.json document, or of its ``"panel"`` part."""
    return from_json(PanelScores, part["scores"])
