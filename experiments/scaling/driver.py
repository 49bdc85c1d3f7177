"""The study in order: every point's batch phase (each in its own process), the points on the
shared panel, then ``OUT/scaling.json``, ``scaling.md`` and ``scaling_num_train.png``."""

from __future__ import annotations

from typing import Any

from dpt_jax.artifacts import atomic_write_json
from experiments import cli
from experiments.cli import CLIError
from experiments.scaling import batches, report
from experiments.scaling.evaluation import evaluated_points
from experiments.scaling.study import Study, parse_args
from experiments.scaling.summary import summarize

OUTPUTS = ("scaling.json", "scaling.md", "scaling_num_train.png")


def batch_phases(study: Study, log: Any) -> dict[tuple[int, int], dict[str, Any]]:
    """Every point's cost record: its batch phase trained or resumed now, or (with
    ``--available-only``) the points that have one."""
    costs = {}
    for seed in study.seeds:
        for n in study.num_train:
            if not study.available_only:
                log(f"batch phase: N={n}, seed {seed}")
                costs[(n, seed)] = batches.run_batch_phase(study, n, seed)
            elif (cost := batches.read_cost(study, n, seed)) is not None:
                costs[(n, seed)] = cost
    if study.available_only:
        if study.oracle_source not in costs:
            n, seed = study.oracle_source
            raise CLIError(f"--available-only: the oracle's batch N={n} seed {seed} has no "
                           "batch phase yet")
        missing = [f"N={n} seed {s}" for s in study.seeds for n in study.num_train
                   if (n, s) not in costs]
        if missing:
            log("not trained, left out: " + ", ".join(missing))
    return costs


def run_study(study: Study) -> dict[str, Any]:
    """Every point's batch phase and evaluation, then the outputs; returns scaling.json's doc."""
    log = lambda msg: print(f"[scaling] {msg}", flush=True)  # noqa: E731
    for n in study.num_train:  # before any training: a bad count fails in one line
        try:
            study.panel(n)
        except ValueError as err:
            raise CLIError(f"--num-train {n}: {err}") from err
    cli.check_output_dir(study.out)
    costs = batch_phases(study, log)
    if study.batch_only:
        log("batch phases done (--batch-only)")
        return {}
    points = evaluated_points(study, costs, cli.progress_factory(study.progress), log)
    doc = summarize(study, points, costs)
    atomic_write_json(study.out / "scaling.json", doc)
    report.write_table(study.out / "scaling.md", doc)
    report.write_figure(study.out / "scaling_num_train.png", doc)
    log("wrote " + ", ".join(str((study.out / f).resolve()) for f in OUTPUTS))
    print(report.summary(doc), flush=True)
    return doc


def main(argv: list[str] | None = None) -> int:
    """CLI entry point: user errors print one line and exit 2."""
    return cli.exit_status(
        lambda: run_study(parse_args(argv)),
        "interrupted; finished stages and points are kept and will be reused",
        artifact_prefix="error",
        more=(RuntimeError,),  # a failed batch-phase process
    )
