"""The learners' cost against the batch size N (HIV budgets): the experts' vmapped DDQN episodes
and updates, one BNN fit alternation, and the test phase's latent re-fit.

    python -m benchmarks.learners [--quick] [--num-train 1,10,40,80] [--episodes 4] [--out FILE]

Design notes: docs/design_notes/benchmarks.md#benchmarkslearnerspy
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp

from benchmarks import timing
from dpt_jax.learn import bnn, bnn_inference, ddqn
from dpt_jax.transfer import families
from experiments import cli, shutdown
from experiments import hiv as hiv_experiment
from experiments.runner import config_for

TRANSITIONS_PER_INSTANCE = 2_000
"""The BNN's transition cap per training instance under the budget rule."""
UPDATES = 200
"""Minibatch updates timed per instance, after the episodes."""


def synthetic_transitions(key: jax.Array, n: int, per_instance: int, env) -> bnn.TransitionData:
    """``per_instance`` random transitions of each of ``n`` instances, shaped as ``env``'s."""
    rows, d = n * per_instance, env.obs_dim
    k_obs, k_act, k_next = jax.random.split(key, 3)
    obs = jax.random.normal(k_obs, (rows, d))
    return bnn.TransitionData(
        obs=obs, action=jax.random.randint(k_act, (rows,), 0, env.num_actions),
        next_obs=obs + 0.1 * jax.random.normal(k_next, (rows, d)),
        instance=jnp.repeat(jnp.arange(n, dtype=jnp.int32), per_instance),
        valid=jnp.ones(rows, bool),
    )


def experts(config, n: int, episodes: int, repeats: int) -> dict[str, Any]:
    """``episodes`` vmapped expert episodes on ``n`` patients, then ``UPDATES`` updates each."""
    domain = families.hiv_domain(num_train=n)
    trainer, params = ddqn.make_train(config.batch.ddqn, domain.env), domain.train_params
    k_init, k_run = jax.random.split(jax.random.key(0))
    states = jax.jit(jax.vmap(trainer.init))(jax.random.split(k_init, n), params)
    norm = jnp.tile(jnp.asarray([0.0, 1.0], jnp.float32), (n, 1))
    run = jax.vmap(lambda s, k, p, r: trainer.train_units(s, k, p, r, episodes)[0])
    sets = [(states, jax.random.split(k, n), params, norm)
            for k in jax.random.split(k_run, repeats)]
    ep = timing.timed(run, sets)
    filled = jax.jit(run)(*sets[0])

    def updates(s, key, r):
        return jax.lax.scan(lambda s, k: (trainer.update(s, k, r)[0], None), s,
                            jax.random.split(key, UPDATES))[0]

    up = timing.timed(jax.vmap(updates), [(filled, s[1], norm) for s in sets])
    steps = n * episodes * domain.env.max_steps
    return {"compile_s": ep["compile_s"], "run_s": ep["median_s"],
            "ms_per_instance_episode": 1e3 * ep["median_s"] / (n * episodes),
            "env_steps_per_s": steps / ep["median_s"],
            "updates_per_s": n * UPDATES / up["median_s"], "updates_compile_s": up["compile_s"]}


def bnn_fit(config, env, n: int, repeats: int) -> tuple[dict[str, Any], bnn.BNNState]:
    """One alternation of the BNN fit on ``n`` instances' ``TRANSITIONS_PER_INSTANCE`` each;
    the row and the initial state."""
    cfg = config.batch.bnn
    k_data, k_init, k_fit = jax.random.split(jax.random.key(1), 3)
    data = synthetic_transitions(k_data, n, TRANSITIONS_PER_INSTANCE, env)
    state = bnn.init(k_init, cfg, data, env.num_actions, n)
    r = timing.timed(lambda k, s, d: bnn.fit(k, cfg, s, d),  # one alternation
                     [(k[None], state, data) for k in jax.random.split(k_fit, repeats)])
    return {"compile_s": r["compile_s"], "run_s": r["median_s"]}, state


def infer(config, state, env, n: int, repeats: int) -> dict[str, Any]:
    """The test phase's latent re-fit on one episode's transitions, for ``n`` instances at once."""
    cfg, steps = config.batch.bnn, config.eval.infer_steps
    rows = synthetic_transitions(jax.random.key(2), 1, env.max_steps, env)
    tile = lambda x: jnp.broadcast_to(x, (n, *x.shape))  # noqa: E731
    data = [tile(x) for x in (rows.obs, rows.action, rows.next_obs, rows.valid,
                              bnn.latent_mean(state))]
    fn = lambda k, *d: bnn_inference.infer_latents(k, cfg, state, *d, steps)  # noqa: E731
    r = timing.timed(fn, [(k, *data) for k in jax.random.split(jax.random.key(3), repeats)])
    return {"compile_s": r["compile_s"], "run_s": r["median_s"], "infer_steps": steps}


def run(args: Any) -> dict[str, Any]:
    """Every section at every N; ``per_instance_vs_first``: the cost per instance against the
    smallest N's (1.0: linear in N)."""
    config = config_for(hiv_experiment.SPEC, args.quick, None)
    repeats, rows, env = 1 if args.quick else 3, [], families.hiv_domain(num_train=1).env
    for n in args.num_train:
        fit, state = bnn_fit(config, env, n, repeats)
        rows += [{"section": "experts", "N": n, **experts(config, n, args.episodes, repeats)},
                 {"section": "bnn_fit", "N": n, **fit},
                 {"section": "infer_latent", "N": n, **infer(config, state, env, n, repeats)}]
    for row in rows:
        first = next(r for r in rows if r["section"] == row["section"])
        row["per_instance_vs_first"] = (row["run_s"] / row["N"]) / (first["run_s"] / first["N"])
    return {"episodes": args.episodes, "transitions_per_instance": TRANSITIONS_PER_INSTANCE,
            "updates": UPDATES, "repeats": repeats, "rows": rows}


def main(argv: Sequence[str] | None = None) -> int:
    """The command line."""

    def flags(p) -> None:
        p.add_argument("--num-train", type=cli.int_list(1), default=[1, 10, 40, 80],
                       help="comma-separated batch sizes N")
        p.add_argument("--episodes", type=cli.int_at_least(1), default=4,
                       help="expert episodes timed")

    return timing.main("learners", __doc__, argv, run, flags, "the --quick budgets, one repeat")


if __name__ == "__main__":
    shutdown.run_cli(main)
