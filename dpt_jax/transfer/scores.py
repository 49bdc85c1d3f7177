"""Scores of returns against random and the best known policy, with bootstrap confidence intervals:
:func:`score`, the one scoring over (seeds, instances, runs) that every report reads.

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
    Score,
    ScoreSet,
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
    """Scores ``(R - R_random) / (R_ref - R_random)``, the references' axes leading ``returns``'.

    ``r_random`` and ``r_ref`` are ``returns.shape[:k]`` (e.g. ``(instances,)`` or ``(seeds,
    instances)``); NaN wherever ``R_ref <= R_random`` (the score is undefined there) or a reference
    is not finite.
    """
    returns = np.asarray(returns, dtype=float)
    r_random = np.asarray(r_random, dtype=float)
    span = np.asarray(r_ref, dtype=float) - r_random
    defined = np.isfinite(span) & (span > 0)
    shape = span.shape + (1,) * (returns.ndim - span.ndim)
    safe = np.where(defined, span, 1.0).reshape(shape)
    out = (returns - r_random.reshape(shape)) / safe
    return np.where(defined.reshape(shape), out, np.nan)


def score(
    returns: Mapping[str, np.ndarray],
    r_random: np.ndarray,
    r_best: np.ndarray,
    *,
    pairs: Sequence[tuple[str, str]] = (),
    resample_instances: bool = True,
    seed: int = 0,
) -> ScoreSet:
    """Each policy's score over (seeds, instances, runs) and the paired differences ``pairs``.

    ``returns[name]``: ``(seeds, instances, runs)`` raw returns (NaN: none); ``r_random`` and
    ``r_best``: the references, broadcast to ``(seeds, instances)``. A score is
    :func:`normalize`'s; its mean's interval is the percentile bootstrap over seeds (when there
    are several), instances (unless ``resample_instances`` is False: a fixed set) and runs, NaN
    cells left out. ``(a, b)`` in ``pairs``: ``a - b`` per cell, paired on run means where the
    two have different runs (e.g. a policy measured once per instance against a method's runs).
    """
    first = np.asarray(next(iter(returns.values())))
    seeds, n = first.shape[:2]
    refs = [np.broadcast_to(np.asarray(r, dtype=float), (seeds, n)) for r in (r_random, r_best)]
    cells = {m: normalize(r, *refs) for m, r in returns.items()}
    for m, v in cells.items():
        if v.ndim != 3 or v.shape[:2] != (seeds, n):
            raise ValueError(f"{m}: expected (seeds, instances, runs) = ({seeds}, {n}, runs), "
                             f"got {v.shape}")  # fmt: skip
    kw = dict(resample_instances=resample_instances, seed=seed)
    methods = {}
    for m, v in cells.items():
        ci = _bootstrap(v, **kw)
        methods[m] = Score(
            mean=ci.mean, lo=ci.lo, hi=ci.hi,
            per_seed=tuple(_json_floats(nanmean(v.reshape(seeds, -1), axis=1))),
            per_instance=tuple(_json_floats(nanmean(nanmean(v, axis=2), axis=0))),
            per_run=tuple(tuple(tuple(_json_floats(row)) for row in inst) for inst in v),
            undefined_cells=int((~np.isfinite(v).any(axis=-1)).sum()),
        )
    paired = {f"{a} - {b}": _paired(cells[a], cells[b], **kw) for a, b in pairs}
    over = "instances and runs" if resample_instances else "runs (instances fixed)"
    spec = IntervalSpec(level=LEVEL, resamples=RESAMPLES, over=("seeds, " * (seeds > 1)) + over)
    return ScoreSet(methods=methods, paired=paired, ci=spec)


def _bootstrap(v: np.ndarray, *, resample_instances: bool, seed: int) -> Interval:
    """Mean and percentile-bootstrap interval of ``v`` ``(seeds, instances, runs)`` (see
    :func:`score`); all None when no cell is defined."""
    if not np.isfinite(v).any():
        return Interval(None, None, None)
    s, n, r = v.shape
    rng = np.random.default_rng(seed)
    si = rng.integers(0, s, (RESAMPLES, s)) if s > 1 else np.zeros((RESAMPLES, 1), int)
    if resample_instances:
        ii = rng.integers(0, n, (RESAMPLES, n))
    else:
        ii = np.tile(np.arange(n), (RESAMPLES, 1))
    ri = rng.integers(0, r, (RESAMPLES, s, n, r))
    drawn = v[si[:, :, None, None], ii[:, None, :, None], ri]  # (B, s, n, r)
    means = nanmean(drawn.reshape(RESAMPLES, -1), axis=1)
    means = means[np.isfinite(means)]
    tail = (1.0 - LEVEL) / 2.0
    return Interval(
        mean=float(np.nanmean(v)),
        lo=float(np.quantile(means, tail)),
        hi=float(np.quantile(means, 1.0 - tail)),
    )


def _paired(a: np.ndarray, b: np.ndarray, **kw: Any) -> PairedDifference:
    """``a - b`` per (seed, instance), with the mean's bootstrap interval; ``per_instance``: the
    difference of run means, averaged over seeds."""
    if a.shape[2] != b.shape[2]:
        a, b = nanmean(a, axis=2)[..., None], nanmean(b, axis=2)[..., None]
    diff = a - b
    ci = _bootstrap(diff, **kw)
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
    methods: Sequence[str],
    names: Sequence[str] | None = None,
    resample_instances: bool = True,
    seed: int = 0,
) -> PanelScores:
    """Every score of one test set (one seed): :func:`score` of each method and the oracle, DPT's
    paired differences, the oracle-ratio score and the oracle's check.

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
    pairs = [("DPT", m) for m in methods if m != "DPT"] if "DPT" in methods else []
    kw = dict(resample_instances=resample_instances, seed=seed)
    raw = {m: np.asarray(returns[m], dtype=float)[None] for m in (*methods, "oracle")}
    scored = score(raw, rand, r_best, pairs=pairs, **kw)
    ratio = score({m: raw[m] for m in methods}, rand, r_oracle, **kw) if methods else None
    oracle_score = np.asarray(scored.methods["oracle"].per_instance, dtype=float)
    defined = np.isfinite(r_best) & (r_best > rand)
    near = defined & (oracle_score >= 0.95)
    return PanelScores(
        definition=DEFINITION,
        r_best=tuple(_json_floats(r_best)),
        best_policy=tuple(best_by),
        r_random=tuple(_json_floats(rand)),
        undefined=tuple(names[i] for i in np.flatnonzero(~defined)),
        ci=scored.ci,
        methods={m: MethodScore(s.per_instance, s.per_run[0], s.mean, s.lo, s.hi)
                 for m, s in scored.methods.items()},  # fmt: skip
        paired=dict(scored.paired),
        oracle_ratio={m: OracleRatio(
            per_instance=ratio.methods[m].per_instance, mean=ratio.methods[m].mean,
            undefined=tuple(names[i] for i in np.flatnonzero(~(r_oracle > rand))),
        ) for m in methods},  # fmt: skip
        oracle_check=OracleCheck(
            note=ORACLE_CHECK_NOTE,
            within_5pct=int(near.sum()),
            defined=int(defined.sum()),
            fraction=float(near.sum() / defined.sum()) if defined.any() else None,
        ),
    )


def nanmean(x: np.ndarray, axis: int | None = None) -> np.ndarray:
    """``np.nanmean`` that returns NaN for all-NaN slices without a warning."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return np.nanmean(np.asarray(x, dtype=float), axis=axis)


def _json_floats(x: Any) -> list[float | None]:
    return [None if not np.isfinite(v) else float(v) for v in np.asarray(x, dtype=float).ravel()]
