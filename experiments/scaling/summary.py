"""Scores over the whole study: scaling.json's document.

Design notes: docs/design_notes/experiments.md#experimentsscalingsummarypy
"""

from __future__ import annotations

from typing import Any

import numpy as np

from dpt_jax.transfer import scores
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
    f = np.asarray(faults, dtype=bool)
    if f.ndim == r.ndim - 1:
        f = np.broadcast_to(f[..., None], r.shape)
    return np.where(f | ~np.isfinite(r), np.nan, r)


def _policy_means(point: dict[str, Any]) -> dict[str, np.ndarray]:
    """Every policy of a point as per-instance mean returns (NaN where a run faulted)."""
    means = {
        m: np.mean(_masked(e["returns"], e["faults"]), axis=-1)
        for m, e in point["methods"].items() if m != "random"
    }
    means["held"] = np.mean(_masked(point["held_returns"], point["held_faults"]), axis=-1)
    means["expert"] = np.mean(_masked(point["expert_returns"], point["expert_faults"]), axis=-1)
    return means  # held: (instances, N + 1); expert: (instances, N)


def _row_max(x: np.ndarray) -> np.ndarray:
    """Per row, the largest finite entry (NaN where a row has none)."""
    finite = np.isfinite(x)
    return np.where(finite.any(axis=1), np.where(finite, x, -np.inf).max(axis=1), np.nan)


def _floats(x: Any) -> list[float | None]:
    return [None if not np.isfinite(v) else float(v) for v in np.asarray(x, float).ravel()]


def _paired(a: np.ndarray, b: np.ndarray) -> dict[str, Any]:
    """scaling.json's paired difference: :func:`scores.paired_difference` without per instance."""
    out = scores.paired_difference(a, b).to_json()
    out.pop("per_instance")
    return out


def _row(study: Study, n: int, pts: list[dict], r_random, r_best, costs: dict) -> dict:
    """One N's scores (seeds, instances, runs), paired differences and cost."""
    score = lambda returns: scores.normalize(returns, r_random, r_best)  # noqa: E731
    per_run = {
        m: np.stack([score(_masked(p["methods"][m]["returns"], p["methods"][m]["faults"]))
                     for p in pts])
        for m in (*study.methods, "oracle")
    }
    means = [_policy_means(p) for p in pts]
    diag = {  # the training latents only (held's last column is their mean)
        "best_expert": np.stack([score(_row_max(m["expert"])[:, None]) for m in means]),
        "pi_at_best_latent": np.stack([score(_row_max(m["held"][:, :-1])[:, None])
                                       for m in means]),
    }
    paired = {f"DPT - {m}": _paired(per_run["DPT"], per_run[m])
              for m in study.methods if m != "DPT"}
    # pi at the best training latent (hindsight) against DPT, which picks a latent
    gap = _paired(diag["pi_at_best_latent"], np.nanmean(per_run["DPT"], axis=-1, keepdims=True))
    seeds = [p["seed"] for p in pts]
    return {
        "num_train": n,
        "seeds": seeds,
        "scores": {
            m: {**scores.bootstrap_mean(v).to_json(),
                "per_seed": _floats(scores.nanmean(v.reshape(v.shape[0], -1), axis=1))}
            for m, v in {**per_run, **diag}.items()
        },
        "paired": paired,
        "inference_gap": gap,
        "cost": {s: costs[(n, s)] for s in seeds},
        "test_phase_s": {p["seed"]: p["test_phase_s"] for p in pts},
    }


def summarize(study: Study, points: list[dict[str, Any]], costs: dict) -> dict[str, Any]:
    """scaling.json's document: per N, scores with intervals, paired differences, diagnostics,
    the batch phases' cost."""
    by_key = {(p["num_train"], p["seed"]): p for p in points}
    columns = [v.reshape(v.shape[0], -1) for p in points for v in _policy_means(p).values()]
    r_best = _row_max(np.concatenate(columns, axis=1))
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
