"""Scores over the whole study: scaling.json's document.

Design notes: docs/design_notes/experiments.md#experimentsscalingsummarypy
"""

from __future__ import annotations

from typing import Any

import numpy as np

from dpt_jax.transfer import scores
from dpt_jax.transfer.score_types import PairedDifference, Score, to_json
from experiments.machine import versions
from experiments.scaling.study import Study

SCORE = (
    "(R - R_random) / (R_best - R_random); R_best: the best mean return on the instance of any "
    "policy evaluated in the study (every N and seed: the methods, the oracle, every training "
    "expert, pi held at every training latent)"
)


def _masked(returns: Any, faults: Any) -> np.ndarray:
    """Returns with faulted (or non-finite) runs as NaN."""
    r = np.asarray(returns, dtype=float)
    f = _faults(faults, r)
    return np.where(f | ~np.isfinite(r), np.nan, r)


def _faults(faults: Any, r: np.ndarray) -> np.ndarray:
    """``faults`` (per run, or per instance) broadcast to the returns' shape."""
    f = np.asarray(faults, dtype=bool)
    return np.broadcast_to(f[..., None] if f.ndim == r.ndim - 1 else f, r.shape)


def _best(returns: Any, faults: Any) -> np.ndarray:
    """Per instance, the best mean return over the columns of ``returns`` ``(instances, policies,
    runs)`` (:func:`scores.best_reference`; NaN where none is usable)."""
    r = np.asarray(returns, dtype=float)
    f = _faults(faults, r)
    best, _ = scores.best_reference({j: r[:, j] for j in range(r.shape[1])},
                                    {j: f[:, j] for j in range(r.shape[1])})  # fmt: skip
    return np.where(np.isfinite(best), best, np.nan)


def _policies(point: dict[str, Any]) -> tuple[np.ndarray, np.ndarray]:
    """Every policy of a point but random, ``(instances, policies, runs)`` returns and faults:
    the methods, then pi held at each training latent and their mean, then each expert."""
    r, f = [], []
    for m, e in point["methods"].items():
        if m != "random":
            r.append(np.asarray(e["returns"], float)[:, None])
            f.append(_faults(e["faults"], r[-1][:, 0])[:, None])
    for what in ("held", "expert"):
        r.append(np.asarray(point[f"{what}_returns"], float))
        f.append(_faults(point[f"{what}_faults"], r[-1]))
    return np.concatenate(r, axis=1), np.concatenate(f, axis=1)


def _floats(x: Any) -> list[float | None]:
    return [None if not np.isfinite(v) else float(v) for v in np.asarray(x, float).ravel()]


def _row(study: Study, n: int, pts: list[dict], r_random, r_best, costs: dict) -> dict:
    """One N's scores (seeds, instances, runs), paired differences and cost."""
    returns = {
        m: np.stack([_masked(p["methods"][m]["returns"], p["methods"][m]["faults"]) for p in pts])
        for m in (*study.methods, "oracle")
    }
    # the training latents only (held's last column is their mean); one value per instance
    returns["best_expert"] = np.stack(
        [_best(p["expert_returns"], p["expert_faults"]) for p in pts])[..., None]
    returns["pi_at_best_latent"] = np.stack(
        [_best(np.asarray(p["held_returns"])[:, :-1], np.asarray(p["held_faults"])[:, :-1])
         for p in pts])[..., None]  # fmt: skip
    pairs = [("DPT", m) for m in study.methods if m != "DPT"]
    # pi at the best training latent (hindsight) against DPT, which picks a latent
    sc = scores.score(returns, r_random, r_best, pairs=[*pairs, ("pi_at_best_latent", "DPT")])
    seeds = [p["seed"] for p in pts]
    return {
        "num_train": n,
        "seeds": seeds,
        "scores": {m: _lean(e) for m, e in sc.methods.items()},
        "paired": {f"{a} - {b}": _lean(sc.paired[f"{a} - {b}"]) for a, b in pairs},
        "inference_gap": _lean(sc.paired["pi_at_best_latent - DPT"]),
        "cost": {s: costs[(n, s)] for s in seeds},
        "test_phase_s": {p["seed"]: p["test_phase_s"] for p in pts},
    }


def _lean(e: Score | PairedDifference) -> dict[str, Any]:
    """scaling.json's entry of a score or a difference: without its cells and instances."""
    return {k: v for k, v in to_json(e).items() if k not in ("per_run", "per_instance")}


def summarize(study: Study, points: list[dict[str, Any]], costs: dict) -> dict[str, Any]:
    """scaling.json's document: per N, scores with intervals, paired differences, diagnostics,
    the batch phases' cost."""
    by_key = {(p["num_train"], p["seed"]): p for p in points}
    r_best = _best(*(np.concatenate(x, axis=1) for x in zip(*map(_policies, points), strict=True)))
    r_random = np.mean(
        [np.mean(np.asarray(p["methods"]["random"]["returns"], float), axis=-1) for p in points],
        axis=0,
    )
    rows = []
    for n in study.num_train:
        pts = [by_key[(n, s)] for s in study.seeds if (n, s) in by_key]
        if pts:
            rows.append(_row(study, n, pts, r_random, r_best, costs))
    paper_n = study.spec.num_train
    defined = np.isfinite(r_best) & (r_best > r_random)
    return {
        "domain": study.domain,
        "num_train": list(study.num_train),
        "seeds": list(study.seeds),
        "panel": {"num_test": study.num_test, "test_seed": study.test_seed, "role": study.role,
                  "runs": study.runs},
        "paper_num_train": paper_n,
        "budget_rule": "TransferConfig.for_batch: budgets counted over the batch grow as N / "
        f"{paper_n} past {paper_n}"
        + ("; the distillation steps kept at the paper batch's" if study.fixed_policy_steps
           else ""),
        "quick": study.quick,
        "score": SCORE,
        "ci": {"level": scores.LEVEL, "resamples": scores.RESAMPLES,
               "over": "seeds, instances and runs"},
        "r_best": _floats(r_best),
        "r_random": _floats(r_random),
        "undefined": [f"panel_{i}" for i in np.flatnonzero(~defined)],
        "missing": [{"num_train": n, "seed": s} for n in study.num_train for s in study.seeds
                    if (n, s) not in by_key],
        "oracle_from": dict(zip(("num_train", "seed"), study.oracle_source, strict=True)),
        "rows": rows,
        "versions": versions(),
    }
