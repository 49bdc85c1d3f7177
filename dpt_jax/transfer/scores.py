"""Scores of test-phase returns against the best known policy, with bootstrap confidence intervals.

Design notes: docs/design_notes/transfer.md#dpt_jaxtransferscorespy
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from dpt_jax.transfer.score_types import (
    ORACLE_CHECK_NOTE,
    Interval,
    IntervalSpec,
    MethodScore,
    OracleCheck,
    OracleRatio,
    PairedDifference,
    PanelScores,
)

LEVEL = 0.95
"""Coverage of every reported interval."""
RESAMPLES = 2000
"""Bootstrap resamples per interval."""
DEFINITION = (
    "(R - R_random) / (R_best - R_random); R_best: the best mean return of any policy evaluated "
    "on the instance (oracle, training experts, pi held at each training latent, the methods)"
)
"""The score's definition, as results.json states it."""


def best_reference(
    candidates: Mapping[str, np.ndarray], faults: Mapping[str, np.ndarray] | None = None
) -> tuple[np.ndarray, list[str | None]]:
    """Per instance, the best mean return over the candidate policies and the policy's name.

    ``candidates[name]``: ``(instances, runs)`` raw returns; ``faults[name]`` (same shape, bool):
    a candidate with a faulted run on an instance does not count there. Returns
    ``(R_best (instances,), names)``, ``-inf`` and ``None`` where no candidate is usable.
    """
    faults = faults or {}
    names = list(candidates)
    if not names:
        raise ValueError("best_reference needs at least one candidate policy")
    means = []
    for name in names:
        r = np.asarray(candidates[name], dtype=float)
        if r.ndim != 2:
            raise ValueError(f"candidate {name!r}: expected (instances, runs), got {r.shape}")
        bad = np.asarray(faults.get(name, np.zeros(r.shape, bool))).any(axis=-1)
        m = r.mean(axis=-1)
        means.append(np.where(bad | ~np.isfinite(m), -np.inf, m))
    stacked = np.stack(means)  # (candidates, instances)
    best = stacked.max(axis=0)
    which = stacked.argmax(axis=0)
    labels = [names[j] if np.isfinite(b) else None for j, b in zip(which, best, strict=True)]
    return best, labels


def normalize(returns: np.ndarray, r_random: np.ndarray, r_ref: np.ndarray) -> np.ndarray:
    """Per-run scores ``(R - R_random) / (R_ref - R_random)`` over a leading instance axis.

    ``returns`` is ``(instances, ...)``; NaN on every instance where ``R_ref <= R_random`` (the
    score is undefined there) or a reference is not finite.
    """
    returns = np.asarray(returns, dtype=float)
    r_random = np.asarray(r_random, dtype=float)
    span = np.asarray(r_ref, dtype=float) - r_random
    defined = np.isfinite(span) & (span > 0)
    shape = (-1,) + (1,) * (returns.ndim - 1)
    safe = np.where(defined, span, 1.0).reshape(shape)
    out = (returns - r_random.reshape(shape)) / safe
    return np.where(defined.reshape(shape), out, np.nan)


def bootstrap_mean(
    values: np.ndarray,
    *,
    resample_instances: bool = True,
    seed: int = 0,
    resamples: int = RESAMPLES,
    level: float = LEVEL,
) -> Interval:
    """Mean and percentile-bootstrap interval of ``values`` ``(seeds, instances, runs)``.

    NaN cells (undefined instances) are left out. Seeds are resampled when there are several,
    instances when ``resample_instances`` (False for a fixed set, e.g. navigation's two classes),
    runs always. Returns an :class:`Interval`, all None when no cell is defined.
    """
    v = np.asarray(values, dtype=float)
    if v.ndim != 3:
        raise ValueError(f"values must be (seeds, instances, runs), got shape {v.shape}")
    if not np.isfinite(v).any():
        return Interval(None, None, None)
    s, n, r = v.shape
    rng = np.random.default_rng(seed)
    si = rng.integers(0, s, (resamples, s)) if s > 1 else np.zeros((resamples, 1), int)
    if resample_instances:
        ii = rng.integers(0, n, (resamples, n))
    else:
        ii = np.tile(np.arange(n), (resamples, 1))
    ri = rng.integers(0, r, (resamples, s, n, r))
    cells = v[si[:, :, None, None], ii[:, None, :, None], ri]  # (B, s, n, r)
    means = nanmean(cells.reshape(resamples, -1), axis=1)
    means = means[np.isfinite(means)]
    tail = (1.0 - level) / 2.0
    return Interval(
        mean=float(np.nanmean(v)),
        lo=float(np.quantile(means, tail)),
        hi=float(np.quantile(means, 1.0 - tail)),
    )


def paired_difference(
    a: np.ndarray, b: np.ndarray, *, resample_instances: bool = True, seed: int = 0
) -> PairedDifference:
    """``a - b`` per (seed, instance), paired, with the mean's bootstrap interval.

    ``a`` and ``b`` are ``(seeds, instances, runs)`` scores of two methods on the same instances
    and run keys; an instance undefined for either is left out. ``per_instance`` is the
    difference of run means, averaged over seeds.
    """
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    if a.shape != b.shape:
        raise ValueError(f"paired scores must have the same shape, got {a.shape} and {b.shape}")
    diff = a - b
    ci = bootstrap_mean(diff, resample_instances=resample_instances, seed=seed)
    per = nanmean(nanmean(diff, axis=2), axis=0) if np.isfinite(diff).any() else None
    return PairedDifference(
        mean=ci.mean, lo=ci.lo, hi=ci.hi,
        per_instance=tuple(_json_floats(per)) if per is not None else (None,) * a.shape[1],
        wins=int(np.sum(per > 0)) if per is not None else 0,
        losses=int(np.sum(per < 0)) if per is not None else 0,
    )


def score_panel(
    returns: Mapping[str, np.ndarray],
    reference: Mapping[str, np.ndarray],
    faults: Mapping[str, np.ndarray] | None = None,
    *,
    methods: Sequence[str] = ("DPT", "HiP-MDP", "PCA"),
    names: Sequence[str] | None = None,
    resample_instances: bool = True,
    seed: int = 0,
) -> PanelScores:
    """Both scores of every method on one panel, with intervals and paired differences.

    ``returns`` holds ``(instances, runs)`` returns of the methods, ``"oracle"`` and ``"random"``;
    ``reference`` further candidate policies for ``R_best`` (e.g. ``"expert: patient_0"``); the
    methods and the oracle are candidates too. ``faults`` as in :func:`best_reference`.
    """
    faults = dict(faults or {})
    rand = np.asarray(returns["random"], dtype=float).mean(axis=-1)
    candidates = {**{m: returns[m] for m in (*methods, "oracle")}, **dict(reference)}
    r_best, best_by = best_reference(candidates, faults)
    r_oracle = np.asarray(returns["oracle"], dtype=float).mean(axis=-1)
    n = r_best.shape[0]
    names = list(names) if names is not None else [str(i) for i in range(n)]
    defined = np.isfinite(r_best) & (r_best > rand)
    oracle_defined = r_oracle > rand
    per_run = {m: normalize(returns[m], rand, r_best) for m in (*methods, "oracle")}
    scored = {}
    for m, s in per_run.items():
        ci = bootstrap_mean(s[None], resample_instances=resample_instances, seed=seed)
        scored[m] = MethodScore(
            per_instance=tuple(_json_floats(nanmean(s, axis=-1))),
            per_run=tuple(tuple(_json_floats(row)) for row in s),
            mean=ci.mean, lo=ci.lo, hi=ci.hi,
        )
    ratios = {}
    for m in methods:
        ratio = normalize(returns[m], rand, r_oracle)
        ratios[m] = OracleRatio(
            per_instance=tuple(_json_floats(nanmean(ratio, axis=-1))),
            mean=_nanmean(ratio),
            undefined=tuple(names[i] for i in np.flatnonzero(~oracle_defined)),
        )
    paired = {}
    if "DPT" in methods:
        for other in methods:
            if other != "DPT":
                paired[f"DPT - {other}"] = paired_difference(
                    per_run["DPT"][None], per_run[other][None],
                    resample_instances=resample_instances, seed=seed,
                )
    oracle_score = nanmean(per_run["oracle"], axis=-1)
    near = defined & (oracle_score >= 0.95)
    return PanelScores(
        definition=DEFINITION,
        r_best=tuple(_json_floats(np.where(np.isfinite(r_best), r_best, np.nan))),
        best_policy=tuple(best_by),
        r_random=tuple(_json_floats(rand)),
        undefined=tuple(names[i] for i in np.flatnonzero(~defined)),
        ci=IntervalSpec(level=LEVEL, resamples=RESAMPLES, over=_over(resample_instances)),
        methods=scored,
        paired=paired,
        oracle_ratio=ratios,
        oracle_check=OracleCheck(
            within_5pct=int(near.sum()),
            defined=int(defined.sum()),
            fraction=float(near.sum() / defined.sum()) if defined.any() else None,
            note=ORACLE_CHECK_NOTE,
        ),
    )


def _over(resample_instances: bool) -> str:
    return "instances and runs" if resample_instances else "runs (instances fixed)"


def nanmean(x: np.ndarray, axis: int | None = None) -> np.ndarray:
    """``np.nanmean`` that returns NaN for all-NaN slices without a warning."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return np.nanmean(np.asarray(x, dtype=float), axis=axis)


def _nanmean(x: np.ndarray) -> float | None:
    x = np.asarray(x, dtype=float)
    return float(np.nanmean(x)) if np.isfinite(x).any() else None


def _json_floats(x: Any) -> list[float | None]:
    return [None if not np.isfinite(v) else float(v) for v in np.asarray(x, dtype=float).ravel()]
