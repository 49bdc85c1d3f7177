"""Cost of the batch phase's per-instance stages against the batch size N (HIV, on this machine).

    python -m benchmarks.batch_scaling [--num-train 10,20,40,80] [--episodes 4] [--quick]
           [--out FILE]

* Experts: ``episodes`` training episodes of the default HIV expert DDQN
  (``experiments.hiv.EXPERT_DDQN``) on the first N patients of ``hiv_domain(num_train=N)``, all N
  in one vmapped call, as in ``dpt_jax.transfer.training.train_experts``.
* BNN: one alternation of the default HIV BNN fit (posterior steps on minibatches of the whole
  batch, then latent steps on every instance's own minibatches) on synthetic data of 2,000
  transitions per instance, the budget rule's cap (``TransferConfig.for_batch``).

Each is timed at every N in the same run, compile apart (``benchmarks.timing``); the peer is the
smallest N: ``per_instance_vs_first`` is the cost per instance relative to it (1.0: linear in N).
Prints a table and writes JSON (default ``runs/benchmarks/batch_scaling.json``).
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp

from benchmarks import learners_bnn
from benchmarks.timing import compile_and_time, machine_info
from dpt_jax.artifacts import atomic_write_json
from dpt_jax.learn import bnn, ddqn
from dpt_jax.transfer import families
from experiments import hiv as hiv_experiment
from experiments.runner import versions

DEFAULT_OUT = Path("runs/benchmarks/batch_scaling.json")
TRANSITIONS_PER_INSTANCE = 2_000
"""The BNN's transition cap per training instance under the budget rule."""


def bench_experts(num_train: int, episodes: int, repeats: int, quick: bool) -> dict[str, Any]:
    """Compile and run seconds of ``episodes`` vmapped expert episodes on ``num_train`` patients."""
    domain = families.hiv_domain(num_train=num_train)
    config = hiv_experiment.config(quick).ddqn
    trainer = ddqn.make_train(config, domain.env)
    k_init, k_run = jax.random.split(jax.random.key(0))
    params = domain.train_params
    state = jax.jit(jax.vmap(trainer.init))(jax.random.split(k_init, num_train), params)
    norm = jnp.tile(jnp.asarray([0.0, 1.0], jnp.float32), (num_train, 1))
    keys = jax.random.split(k_run, num_train)
    run = jax.vmap(lambda s, k, p, r: trainer.train_episodes(s, k, p, r, episodes))
    compile_s, run_s = compile_and_time(run, state, keys, params, norm, repeats=repeats)
    return {
        "num_train": num_train,
        "compile_s": compile_s,
        "run_s": run_s,
        "ms_per_instance_episode": 1e3 * run_s / (num_train * episodes),
    }


def bench_bnn(num_train: int, repeats: int, quick: bool) -> dict[str, Any]:
    """Compile and run seconds of one alternation of the HIV BNN fit on ``num_train`` instances."""
    config = hiv_experiment.config(quick).bnn
    k_data, k_init, k_fit = jax.random.split(jax.random.key(1), 3)
    data = learners_bnn.synthetic_transitions(k_data, num_train, TRANSITIONS_PER_INSTANCE)
    state = bnn.init(k_init, config, data, learners_bnn.NUM_ACTIONS, num_train)
    fit = lambda k, s, d: bnn.fit(k, config, s, d, 1)  # noqa: E731
    compile_s, run_s = compile_and_time(fit, k_fit, state, data, repeats=repeats)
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
        "machine": machine_info(),
        "versions": versions(),
    }


def format_table(doc: dict[str, Any]) -> str:
    lines = [
        f"experts: {doc['episodes']} vmapped DDQN episodes | BNN: one alternation, "
        f"{doc['transitions_per_instance']} transitions per instance",
        f"{'N':>4}  {'experts run s':>13}  {'ms/inst-ep':>10}  {'vs first':>8}  "
        f"{'BNN s/alt':>9}  {'vs first':>8}  {'compile s (experts, BNN)':>24}",
    ]
    for e, b in zip(doc["experts"], doc["bnn"], strict=True):
        lines.append(
            f"{e['num_train']:>4}  {e['run_s']:>13.2f}  {e['ms_per_instance_episode']:>10.1f}  "
            f"{e['per_instance_vs_first']:>8.2f}  {b['s_per_alternation']:>9.3f}  "
            f"{b['per_instance_vs_first']:>8.2f}  "
            f"{e['compile_s']:>11.1f}, {b['compile_s']:.1f}"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--num-train", default="10,20,40,80", help="comma-separated batch sizes")
    parser.add_argument("--episodes", type=int, default=4, help="expert episodes timed (>= 1)")
    parser.add_argument("--quick", action="store_true", help="the --quick budgets, one repeat")
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT, help="JSON output file")
    args = parser.parse_args(argv)
    try:
        sizes = tuple(int(s) for s in args.num_train.split(","))
    except ValueError:
        parser.error(f"--num-train must be comma-separated integers, got {args.num_train!r}")
    if not sizes or min(sizes) < 1:
        parser.error(f"--num-train must be integers >= 1, got {args.num_train!r}")
    if args.episodes < 1:
        parser.error(f"--episodes must be >= 1, got {args.episodes}")
    doc = run(sizes, args.episodes, args.quick)
    print(format_table(doc))
    atomic_write_json(args.out, doc)
    print(f"wrote {args.out}")
    return doc


if __name__ == "__main__":
    main()
