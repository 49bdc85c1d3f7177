"""The scores of one test set as typed values (:func:`dpt_jax.transfer.scores.score_panel`'s
result) and their JSON layout in results.json's ``"scores"``.

Design notes: docs/design_notes/transfer.md#dpt_jaxtransferscore_typespy
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from typing import Any

ORACLE_CHECK_NOTE = "instances where the oracle is within 5% of R_best, i.e. its score >= 0.95"
"""The note results.json keeps beside the oracle's check."""


def _floats(values: Sequence[float | None]) -> tuple[float | None, ...]:
    return tuple(None if v is None else float(v) for v in values)


@dataclasses.dataclass(frozen=True)
class Interval:
    """A mean and its percentile-bootstrap interval; all three None where nothing is defined."""

    mean: float | None
    """The mean over every defined cell."""
    lo: float | None
    """The interval's lower bound."""
    hi: float | None
    """The interval's upper bound."""

    def to_json(self) -> dict[str, Any]:
        """``{"mean", "lo", "hi"}``."""
        return {"mean": self.mean, "lo": self.lo, "hi": self.hi}

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> Interval:
        """The interval of a ``{"mean", "lo", "hi"}`` entry (other keys ignored)."""
        return cls(d["mean"], d["lo"], d["hi"])


@dataclasses.dataclass(frozen=True)
class MethodScore:
    """One method's scores on a test set: per instance, per run, and the mean's interval."""

    per_instance: tuple[float | None, ...]
    """Mean score over runs per instance (None where undefined)."""
    per_run: tuple[tuple[float | None, ...], ...]
    """Score of every run, ``(instances, runs)``."""
    mean: float | None
    """Mean over every defined (instance, run) cell."""
    lo: float | None
    """Lower bound of the mean's bootstrap interval."""
    hi: float | None
    """Upper bound of the mean's bootstrap interval."""

    @property
    def interval(self) -> Interval:
        """The mean with its interval."""
        return Interval(self.mean, self.lo, self.hi)

    def to_json(self) -> dict[str, Any]:
        """results.json's entry of the method under ``scores.methods``."""
        return {"per_instance": list(self.per_instance),
                "per_run": [list(row) for row in self.per_run], **self.interval.to_json()}

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> MethodScore:
        """The inverse of :meth:`to_json`."""
        return cls(_floats(d["per_instance"]), tuple(_floats(row) for row in d["per_run"]),
                   d["mean"], d["lo"], d["hi"])


@dataclasses.dataclass(frozen=True)
class PairedDifference:
    """``a - b`` paired per (seed, instance): the mean's interval and who won where."""

    mean: float | None
    """Mean difference over every defined cell."""
    lo: float | None
    """Lower bound of the mean's bootstrap interval."""
    hi: float | None
    """Upper bound of the mean's bootstrap interval."""
    per_instance: tuple[float | None, ...]
    """Difference of run means per instance, averaged over seeds (None where undefined)."""
    wins: int
    """Instances where ``a`` is ahead."""
    losses: int
    """Instances where ``b`` is ahead."""

    @property
    def interval(self) -> Interval:
        """The mean with its interval."""
        return Interval(self.mean, self.lo, self.hi)

    def to_json(self) -> dict[str, Any]:
        """``{"mean", "lo", "hi", "per_instance", "wins", "losses"}``."""
        return {**self.interval.to_json(), "per_instance": list(self.per_instance),
                "wins": self.wins, "losses": self.losses}

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> PairedDifference:
        """The inverse of :meth:`to_json`."""
        return cls(d["mean"], d["lo"], d["hi"], _floats(d["per_instance"]), int(d["wins"]),
                   int(d["losses"]))


@dataclasses.dataclass(frozen=True)
class OracleRatio:
    """One method's oracle-ratio score, ``(R - R_random) / (R_oracle - R_random)``."""

    per_instance: tuple[float | None, ...]
    """Mean over runs per instance (None where undefined)."""
    mean: float | None
    """Mean over every defined (instance, run) cell."""
    undefined: tuple[str, ...]
    """Names of the instances where the oracle does not beat random."""

    def to_json(self) -> dict[str, Any]:
        """``{"per_instance", "mean", "undefined"}``."""
        return {"per_instance": list(self.per_instance), "mean": self.mean,
                "undefined": list(self.undefined)}

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> OracleRatio:
        """The inverse of :meth:`to_json`."""
        return cls(_floats(d["per_instance"]), d["mean"], tuple(d["undefined"]))


@dataclasses.dataclass(frozen=True)
class OracleCheck:
    """How often the oracle comes within 5% of ``R_best`` (its score >= 0.95)."""

    within_5pct: int
    """Defined instances where the oracle's score is at least 0.95."""
    defined: int
    """Instances with a defined score."""
    fraction: float | None
    """``within_5pct / defined`` (None where no instance is defined)."""
    note: str = ORACLE_CHECK_NOTE
    """What the check counts, as results.json says it."""

    def to_json(self) -> dict[str, Any]:
        """``{"note", "within_5pct", "defined", "fraction"}``."""
        return {"note": self.note, "within_5pct": self.within_5pct, "defined": self.defined,
                "fraction": self.fraction}

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> OracleCheck:
        """The inverse of :meth:`to_json`."""
        return cls(int(d["within_5pct"]), int(d["defined"]), d["fraction"], d["note"])


@dataclasses.dataclass(frozen=True)
class IntervalSpec:
    """How every interval of a test set's scores was drawn."""

    level: float
    """Coverage (0.95)."""
    resamples: int
    """Bootstrap resamples per interval."""
    over: str
    """What is resampled: ``"instances and runs"`` or ``"runs (instances fixed)"``."""

    @property
    def instances_fixed(self) -> bool:
        """Whether only runs were resampled (a fixed set of instances)."""
        return self.over == "runs (instances fixed)"

    def to_json(self) -> dict[str, Any]:
        """``{"level", "resamples", "over"}``."""
        return {"level": self.level, "resamples": self.resamples, "over": self.over}

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> IntervalSpec:
        """The inverse of :meth:`to_json`."""
        return cls(d["level"], int(d["resamples"]), d["over"])


@dataclasses.dataclass(frozen=True)
class PanelScores:
    """Every score of one test set: the references, each method's scores and the comparisons."""

    definition: str
    """The score's formula and what ``R_best`` is, in words."""
    r_best: tuple[float | None, ...]
    """Per instance, the best mean return of any candidate policy (None where none is usable)."""
    best_policy: tuple[str | None, ...]
    """Per instance, the policy that set ``r_best``."""
    r_random: tuple[float | None, ...]
    """Per instance, the random policy's mean return."""
    undefined: tuple[str, ...]
    """Names of the instances where nothing beats random (no score)."""
    ci: IntervalSpec
    """How the intervals were drawn."""
    methods: Mapping[str, MethodScore]
    """Each scored method's scores (and the oracle's), in the scoring order."""
    paired: Mapping[str, PairedDifference]
    """``"DPT - X"``: DPT's paired difference from each other method."""
    oracle_ratio: Mapping[str, OracleRatio]
    """Each method's oracle-ratio score (kept for continuity)."""
    oracle_check: OracleCheck
    """How often the oracle comes near ``R_best``."""

    def to_json(self) -> dict[str, Any]:
        """results.json's ``"scores"``, key for key as it has always been written."""
        return {
            "definition": self.definition,
            "r_best": list(self.r_best),
            "best_policy": list(self.best_policy),
            "r_random": list(self.r_random),
            "undefined": list(self.undefined),
            "ci": self.ci.to_json(),
            "methods": {m: e.to_json() for m, e in self.methods.items()},
            "paired": {n: d.to_json() for n, d in self.paired.items()},
            "oracle_ratio": {m: r.to_json() for m, r in self.oracle_ratio.items()},
            "oracle_check": self.oracle_check.to_json(),
        }

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> PanelScores:
        """The scores of a results.json ``"scores"`` entry (the inverse of :meth:`to_json`)."""
        return cls(
            definition=d["definition"],
            r_best=_floats(d["r_best"]),
            best_policy=tuple(d["best_policy"]),
            r_random=_floats(d["r_random"]),
            undefined=tuple(d["undefined"]),
            ci=IntervalSpec.from_json(d["ci"]),
            methods={m: MethodScore.from_json(e) for m, e in d["methods"].items()},
            paired={n: PairedDifference.from_json(e) for n, e in d["paired"].items()},
            oracle_ratio={m: OracleRatio.from_json(e) for m, e in d["oracle_ratio"].items()},
            oracle_check=OracleCheck.from_json(d["oracle_check"]),
        )


def scores_of(part: Mapping[str, Any]) -> PanelScores:
    """The scores of a results.json document, or of its ``"panel"`` part."""
    return PanelScores.from_json(part["scores"])
