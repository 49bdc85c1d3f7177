"""results.json from a :class:`~dpt_jax.transfer.pipeline.RunResult`: returns, scores, the transfer
gap and the experts' checks, and the check of its format version (:data:`RESULTS_FORMAT`).

Design notes: docs/design_notes/experiments.md#experimentsdocumentpy
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import jax
import numpy as np

from dpt_jax.artifacts import config_document
from dpt_jax.transfer import scores
from dpt_jax.transfer.diagnostics import TransferGap
from dpt_jax.transfer.domain import Domain
from dpt_jax.transfer.evaluate import EvalResults, MethodResults, score
from dpt_jax.transfer.pipeline import ExpertChecks, RunResult
from dpt_jax.transfer.score_types import PanelScores, to_json
from experiments import machine
from experiments.cli import CLIError

RESULTS_FORMAT = 3
"""results.json's format version (its ``results_format``); bump it when its layout changes (2:
the best constant action only in ``preflight``, no longer in ``experts``; 3: so is each expert's
greedy return)."""
READABLE_FORMATS = (0, 1, 2, RESULTS_FORMAT)
"""The formats this revision reads: 0 (no ``results_format``: written before the key existed)
to 3; their scores and methods share one layout, which is all the readers use (table.md reads
an expert's greedy return from ``experts`` up to format 2)."""

UNITS = "raw environment returns (sum of per-step rewards of the first episode)"
ORACLE_NOTE = "compute_s is the oracle's DDQN training time per test instance (amortized)"
GAP_NOTE = (
    "pi(s, w) held for the whole first episode at each training latent (last: their mean, "
    "where w_b starts), acting as DPT acts; and each training expert acting greedily. "
    "Returns are means over the test phase's runs (same keys); scores as in 'scores' "
    "(against R_best), null where undefined or an episode faulted."
)


def _floats_or_null(a: np.ndarray) -> list:
    """A nested list with NaN as None."""
    return [_floats_or_null(x) for x in a] if np.ndim(a) > 1 else [
        None if np.isnan(v) else float(v) for v in np.asarray(a, dtype=float)
    ]


def method_entry(res: MethodResults) -> dict[str, Any]:
    """One method's results.json entry: returns, seconds, mean cumulative curves, faults."""
    cumulative = np.cumsum(res.rewards, axis=-1)
    entry = {
        "returns": res.returns.tolist(),
        "compute_s": res.compute_s.tolist(),
        "curves": cumulative.mean(axis=1).tolist(),
        "curves_std": cumulative.std(axis=1).tolist(),
        "compile_s": res.compile_s,
        "faults": res.faults.any(axis=1).tolist(),
    }
    if any(p is not None for p in res.paths):
        entry["paths"] = [None if p is None else p.tolist() for p in res.paths]
    return entry


def gap_entry(domain: Domain, gap: TransferGap, panel_scores: PanelScores) -> dict[str, Any]:
    """results.json's ``transfer_gap``: the diagnostics' references as mean raw returns over
    runs, scored like the methods (against the panel's ``R_best`` and ``R_random``; null where
    undefined or faulted)."""
    rand, r_best = (np.asarray(r, float) for r in (panel_scores.r_random, panel_scores.r_best))

    def scored(returns, faults):
        mean, bad = np.asarray(returns).mean(axis=-1), np.asarray(faults).any(axis=-1)
        return mean, bad, np.where(bad, np.nan, scores.normalize(mean, rand, r_best))

    held, held_bad, held_score = scored(gap.held_returns, gap.held_faults)
    expert, expert_bad, expert_score = scored(gap.expert_returns, gap.expert_faults)

    def mean_of(per: np.ndarray) -> float | None:
        per = per[np.isfinite(per)]
        return float(per.mean()) if per.size else None

    def best(score: np.ndarray) -> np.ndarray:  # NaN only where every entry is
        finite = np.isfinite(score).any(axis=1)
        return np.where(finite, np.nanmax(np.where(np.isfinite(score), score, -np.inf), axis=1),
                        np.nan)

    return {
        "note": GAP_NOTE,
        "held_latents": [*domain.train_names, "mean"],
        "held_returns": held.tolist(),
        "held_scores": _floats_or_null(held_score),
        "held_faults": held_bad.tolist(),
        "experts": list(domain.train_names),
        "expert_returns": expert.tolist(),
        "expert_scores": _floats_or_null(expert_score),
        "expert_faults": expert_bad.tolist(),
        "summary": {
            "DPT": panel_scores.methods["DPT"].mean,
            "held_at_mean": mean_of(held_score[:, -1]),
            "held_at_best_latent": mean_of(best(held_score[:, :-1])),
            "best_expert": mean_of(best(expert_score)),
        },
    }


def expert_entries(domain: Domain, checks: ExpertChecks) -> list[dict[str, Any]]:
    """results.json's ``experts``: pi held at each training instance's own latent and at the
    mean latent (``null`` where an episode faulted), each a mean over the checks' episodes; the
    expert's greedy return and the best constant action are in ``preflight``."""
    fid = checks.fidelity

    def mean_or_null(returns, faults) -> list[float | None]:
        mean, bad = np.asarray(returns).mean(axis=1), np.asarray(faults).any(axis=1)
        return [None if b else float(m) for m, b in zip(mean, bad, strict=True)]

    own = mean_or_null(fid.own_returns, fid.own_faults)
    at_mean = mean_or_null(fid.mean_returns, fid.mean_faults)
    entries = []
    for i, name in enumerate(domain.train_names):
        entries.append({
            "name": name,
            "distilled_return": own[i],
            "distilled_at_mean_return": at_mean[i],
        })
    return entries


def instance_docs(domain: Domain) -> list[dict[str, Any]]:
    """Name and hidden parameters of every test instance."""
    docs = []
    for i, name in enumerate(domain.test_names):
        p = domain.test_instance(i)
        if dataclasses.is_dataclass(p):
            fields = {f.name: _scalar(getattr(p, f.name)) for f in dataclasses.fields(p)}
        else:
            leaves = jax.tree_util.tree_leaves_with_path(p)
            fields = {jax.tree_util.keystr(k): _scalar(v) for k, v in leaves}
        docs.append({"name": name, "params": fields})
    return docs


def _scalar(x: Any) -> Any:
    a = np.asarray(x)
    return float(a) if a.ndim == 0 else a.tolist()


def evaluation_document(
    domain: Domain, results: EvalResults, *, resample_instances: bool
) -> dict[str, Any]:
    """One test set's part of results.json."""
    entries = {m: method_entry(r) for m, r in results.methods.items()}
    if "oracle" in entries:
        entries["oracle"]["note"] = ORACLE_NOTE
    panel_scores = score(domain, results, resample_instances=resample_instances)
    oracle = results.oracle
    return {
        "test_instances": instance_docs(domain),
        "methods": entries,
        "scores": to_json(panel_scores),
        "transfer_gap": gap_entry(domain, results.gap, panel_scores),
        "oracle": {
            "train_s": float(oracle.train_seconds),
            "selection_score": np.asarray(oracle.score).tolist(),
            "seed_index": np.asarray(oracle.seed_index).tolist(),
            "warm_start_expert": [
                domain.train_names[i] if i >= 0 else None
                for i in np.asarray(oracle.warm_start_expert)
            ],
        },
    }


def results_document(
    run: RunResult, *, fixed_instances: bool = False, sharded: bool = False,
    git: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """results.json's content of one pipeline run (``fixed_instances``: the default test
    instances are a fixed set, so their intervals resample runs only; ``git``: the code's
    :func:`experiments.machine.git_state`, by default read now)."""
    domain = run.domain
    doc = {
        "results_format": RESULTS_FORMAT,
        "domain": domain.name,
        "env": domain.env.spec,  # what defines the family besides its params (gymnax: --vary)
        "seed": run.seed,
        "config": config_document(run.config),
        "git": machine.git_state() if git is None else git,
        "devices": [str(d) for d in jax.devices()],
        "process_count": jax.process_count(),
        "sharded": sharded,
        "train_instances": list(domain.train_names),
        **evaluation_document(domain, run.default, resample_instances=not fixed_instances),
        "experts": expert_entries(domain, run.experts),
        "preflight": None if run.preflight is None else run.preflight.to_json(),
        "batch_phase_s": run.batch_s,
        "units": UNITS,
    }
    if run.panel is not None:
        doc["panel"] = evaluation_document(run.panel_domain, run.panel, resample_instances=True)
    doc["total_s"] = run.total_s
    return doc


def check_results_format(doc: Any, path: Path | str) -> None:
    """A one-line CLIError naming ``path`` unless ``doc`` is a results document of a format in
    :data:`READABLE_FORMATS`; one without ``results_format`` is format 0 and is read."""
    if not isinstance(doc, Mapping):
        raise CLIError(f"{path}: not a results document (a JSON object)")
    found = doc.get("results_format", 0)
    if type(found) is int and found in READABLE_FORMATS:
        return
    shown = "none" if found is None else repr(found)
    raise CLIError(f"{path}: results format {shown}, expected {RESULTS_FORMAT} (written by "
                   "another revision: rerun it with this one, or read it with its own)")
