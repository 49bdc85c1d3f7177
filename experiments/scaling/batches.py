"""The batch phase of each point (N, seed), each in a spawned process of its own, so that its
seconds per stage and its peak memory are its own; its stages checkpointed under ``--artifacts``.

Design notes: docs/design_notes/experiments.md#experimentsscalingbatchespy
"""

from __future__ import annotations

import json
import multiprocessing
import resource
import sys
import time
from pathlib import Path
from typing import Any

from dpt_jax.artifacts import ArtifactError, StageCache, StageRecord, atomic_write_json
from dpt_jax.transfer.batch import NumericalFault, train_batch
from dpt_jax.transfer.keys import stage_keys
from dpt_jax.transfer.stages import BATCH_STAGES
from experiments import cli
from experiments.scaling.study import Study

COST_NOTE = (
    "seconds each stage took when it was trained (checkpoint writes included); process_cpu_s: "
    "the CPU seconds of the process that trained every stage (null when resumed), a measure "
    "other jobs on the machine inflate less than wall seconds; peak_rss_mb: the batch-phase "
    "process's peak resident memory"
)


def cost_path(study: Study, n: int, seed: int) -> Path:
    """The cost record of the batch phase of (n, seed)."""
    return study.artifacts / "cost" / f"N{n}_seed{seed}.json"


def read_cost(study: Study, n: int, seed: int) -> dict[str, Any] | None:
    """The cost record of (n, seed), or None where its batch phase never ran."""
    path = cost_path(study, n, seed)
    return json.loads(path.read_text()) if path.exists() else None


def run_batch_phase(study: Study, n: int, seed: int) -> dict[str, Any]:
    """The batch phase of (n, seed) in a spawned process; returns its cost record."""
    ctx = multiprocessing.get_context("spawn")
    errors = ctx.Queue()
    proc = ctx.Process(target=_worker, args=(study, n, seed, errors))
    proc.start()
    proc.join()
    if proc.exitcode != 0:
        message = errors.get() if not errors.empty() else f"exit status {proc.exitcode}"
        if message.startswith("NumericalFault"):
            raise NumericalFault(f"N={n} seed={seed}: {message}")
        raise RuntimeError(f"the batch phase of N={n} seed={seed} failed: {message}")
    return read_cost(study, n, seed)


def _worker(study: Study, n: int, seed: int, errors: Any) -> None:
    """Child process: the batch phase of (n, seed), timed stage by stage; writes its cost."""
    seconds: dict[str, float] = {}

    def timed(record: StageRecord) -> None:
        if record.status == "computed":  # a loaded stage keeps the seconds that trained it
            seconds[record.name] = record.seconds

    try:
        log = lambda msg: print(f"[scaling N={n} seed={seed}] {msg}", flush=True)  # noqa: E731
        cache = StageCache(study.artifacts, on_event=log, on_stage=timed)
        start = time.perf_counter()
        train_batch(study.panel(n), study.config(n).batch, stage_keys(seed).batch, cache,
                    cli.progress_factory(study.progress), study.mesh())
        usage = resource.getrusage(resource.RUSAGE_SELF)
        _write_cost(study, n, seed, seconds, time.perf_counter() - start,
                    peak_mb=usage.ru_maxrss / 1024.0,  # KiB on Linux
                    cpu_s=usage.ru_utime + usage.ru_stime)
    except (NumericalFault, ArtifactError) as err:
        errors.put(f"{type(err).__name__}: {err}")
        sys.exit(3)


def _write_cost(
    study: Study, n: int, seed: int, fresh: dict[str, float], total: float, *, peak_mb: float,
    cpu_s: float,
) -> None:
    """Merge this process's stage seconds into the point's cost record (loaded stages keep the
    seconds of the run that trained them)."""
    old = read_cost(study, n, seed) or {}
    if not fresh and old:
        return  # everything loaded: the record of the run that trained it stands
    stages = {**old.get("stage_s", {}), **fresh}
    trained = all(stages.get(s) is not None for s in BATCH_STAGES)
    atomic_write_json(cost_path(study, n, seed), {
        "num_train": n,
        "seed": seed,
        "stage_s": {s: stages.get(s) for s in BATCH_STAGES},
        "batch_phase_s": sum(stages[s] for s in BATCH_STAGES) if trained else None,
        "process_s": total,
        "process_cpu_s": cpu_s if fresh.keys() >= set(BATCH_STAGES) else None,
        "peak_rss_mb": max(peak_mb, old.get("peak_rss_mb", 0.0)),
        "note": COST_NOTE,
    })
