"""Cost of the batch phase's per-instance stages against the batch size N (HIV, on this machine).

    python -m benchmarks.batch_scaling [--num-train 10,20,40,80] [--episodes 4] [--quick]
           [--out FILE]

Design notes: docs/design_notes/benchmarks.md#benchmarksbatch_scalingpy
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp

from benchmarks import learners_bnn, timing
from dpt_jax.learn import bnn, ddqn
from dpt_jax.transfer import families
from dpt_jax.transfer.config import BatchConfig
from experiments import cli
from experiments import hiv as hiv_experiment
from experiments.machine import versions
from experiments.runner import config_for

DEFAULT_OUT = Path("runs/benchmarks/batch_scaling.json")
TRANSITIONS_PER_INSTANCE = 2_000
"""The BNN's transition cap per training instance under the budget rule."""


def hiv_batch(quick: bool) -> BatchConfig:
    """HIV's batch-phase settings (``--quick``: the quick budgets')."""
    return config_for(hiv_experiment.SPEC, quick, None).batch


def bench_experts(num_train: int, episodes: int, repeats: int, quick: bool) -> dict[str, Any]:
    """Compile and run seconds of ``episodes`` vmapped expert episodes on ``num_train`` patients."""
    domain = families.hiv_domain(num_train=num_train)
    config = hiv_batch(quick).ddqn
    trainer = ddqn.make_train(config, domain.env)
    k_init, k_run = jax.random.split(jax.random.key(0))
    params = domain.train_params
    state = jax.jit(jax.vmap(trainer.init))(jax.random.split(k_init, num_train), params)
    norm = jnp.tile(jnp.asarray([0.0, 1.0], jnp.float32), (num_train, 1))
    keys = jax.random.split(k_run, num_train)
    run = jax.vmap(lambda s, k, p, r: trainer.train_units(s, k, p, r, episodes))
    compile_s, run_s = timing.compile_and_time(run, state, keys, params, norm, repeats=repeats)
    return {
        "num_train": num_train,
        "compile_s": compile_s,
        "run_s": run_s,
        "ms_per_instance_episode": 1e3 * run_s / (num_train * episodes),
    }


def bench_bnn(num_train: int, repeats: int, quick: bool) -> dict[str, Any]:
    """Compile and run seconds of one alternation of the HIV BNN fit on ``num_train`` instances."""
    config = hiv_batch(quick).bnn
    k_data, k_init, k_fit = jax.random.split(jax.random.key(1), 3)
    data = learners_bnn.synthetic_transitions(k_data, num_train, TRANSITIONS_PER_INSTANCE)
    state = bnn.init(k_init, config, data, learners_bnn.NUM_ACTIONS, num_train)
    fit = lambda k, s, d: bnn.fit(k, config, s, d, 1)  # noqa: E731
    compile_s, run_s = timing.compile_and_time(fit, k_fit, state, data, repeats=repeats)
    return {"num_train": num_train, "compile_s": compile_s, "s_per_alternation": run_s}


def _relative(rows: list[dict[str, Any]], field: str) -> None:
    first = rows[0][field] / rows[0]["num_train"]
    for row in rows:
        row["per_instance_vs_first"] = (row[field] / row["num_train"]) / first


def run(sizes: tuple[int, ...], episodes: int, quick: bool) -> dict[str, Any]:
    """Both sections at every size; the JSON document."""
    repeats = 1 if quick else 2
    experts = [bench_experts(n, episodes, repeats, quick) for n in sizes]
    _relative(experts, "run_s")
    bnn_rows = [bench_bnn(n, repeats, quick) for n in sizes]
    _relative(bnn_rows, "s_per_alternation")
    return {
        "benchmark": "batch_scaling",
        "quick": quick,
        "episodes": episodes,
        "transitions_per_instance": TRANSITIONS_PER_INSTANCE,
        "experts": experts,
        "bnn": bnn_rows,
        "device": str(jax.devices()[0]),
        "machine": timing.machine_info(),
        "versions": versions(),
    }


def format_table(doc: dict[str, Any]) -> str:
    """The printed table: one row per batch size."""
    rows = [
        f"{e['num_train']:>4}  {e['run_s']:>13.2f}  {e['ms_per_instance_episode']:>10.1f}  "
        f"{e['per_instance_vs_first']:>8.2f}  {b['s_per_alternation']:>9.3f}  "
        f"{b['per_instance_vs_first']:>8.2f}  {e['compile_s']:>11.1f}, {b['compile_s']:.1f}"
        for e, b in zip(doc["experts"], doc["bnn"], strict=True)
    ]
    return "\n".join([
        f"experts: {doc['episodes']} vmapped DDQN episodes | BNN: one alternation, "
        f"{doc['transitions_per_instance']} transitions per instance",
        f"{'N':>4}  {'experts run s':>13}  {'ms/inst-ep':>10}  {'vs first':>8}  "
        f"{'BNN s/alt':>9}  {'vs first':>8}  {'compile s (experts, BNN)':>24}",
        *rows,
    ])


def main(argv: Sequence[str] | None = None) -> int:
    """CLI entry point: 0, or 2 with one line on stderr for a user error."""
    p = timing.parser("python -m benchmarks.batch_scaling", __doc__.splitlines()[0], DEFAULT_OUT,
                      "the --quick budgets, one repeat")
    p.add_argument("--num-train", type=cli.int_list(1), default=[10, 20, 40, 80],
                   help="comma-separated batch sizes")
    p.add_argument("--episodes", type=cli.int_at_least(1), default=4,
                   help="expert episodes timed")
    return timing.command(
        p, argv, lambda a: run(tuple(a.num_train), a.episodes, a.quick), format_table
    )


if __name__ == "__main__":
    sys.exit(main())
