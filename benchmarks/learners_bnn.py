"""BB-α BNN timings on HIV-sized data: fit per alternation, infer_latent for 1 and 100 instances.

Design notes: docs/design_notes/benchmarks.md#benchmarkslearners_bnnpy
"""

from __future__ import annotations

import argparse
import json

import jax
import jax.numpy as jnp

from benchmarks.timing import compile_and_time
from dpt_jax.learn import bnn, bnn_inference

OBS_DIM, NUM_ACTIONS, NUM_INSTANCES, STEPS = 6, 4, 10, 200


def synthetic_transitions(
    key: jax.Array, num_instances: int, per_instance: int
) -> bnn.TransitionData:
    """``per_instance`` random HIV-sized transitions (obs_dim 6, 4 actions) of each instance."""
    n = num_instances * per_instance
    k_obs, k_act, k_next = jax.random.split(key, 3)
    obs = jax.random.normal(k_obs, (n, OBS_DIM))
    return bnn.TransitionData(
        obs=obs,
        action=jax.random.randint(k_act, (n,), 0, NUM_ACTIONS),
        next_obs=obs + 0.1 * jax.random.normal(k_next, (n, OBS_DIM)),
        instance=jnp.repeat(jnp.arange(num_instances, dtype=jnp.int32), per_instance),
        valid=jnp.ones(n, bool),
    )


def _data(key: jax.Array, episodes: int) -> bnn.TransitionData:
    return synthetic_transitions(key, NUM_INSTANCES, episodes * STEPS)


def bench_bnn(quick: bool) -> dict:
    """Time ``fit`` per alternation and ``infer_latent`` (1 and 100 instances, vmapped)."""
    config = bnn.BNNConfig(alpha=0.45, batch_size=100)
    episodes = 5 if quick else 20
    chunk = 2 if quick else 5
    repeats = 2 if quick else 3
    infer_steps, infer_rows = 100, STEPS
    key = jax.random.key(0)
    k_data, k_init, k_fit, k_inf, k_obs = jax.random.split(key, 5)
    data = _data(k_data, episodes)
    state = bnn.init(k_init, config, data, NUM_ACTIONS, NUM_INSTANCES)

    def fit_chunk(k, s, d):
        return bnn.fit(k, config, s, d, chunk)

    fit_compile, fit_run = compile_and_time(jax.jit(fit_chunk), k_fit, state, data, repeats=repeats)

    rows = _data(k_obs, 1)  # 10 × 200 rows; reuse instance 0's 200 for the single case
    obs, act, nxt = rows.obs[:infer_rows], rows.action[:infer_rows], rows.next_obs[:infer_rows]
    valid = jnp.ones(infer_rows, bool)
    w0 = bnn.latent_mean(state)

    def infer_one(k, o, a, n, v, w):
        return bnn_inference.infer_latent(k, config, state, o, a, n, v, w, infer_steps)

    one_compile, one_run = compile_and_time(
        jax.jit(infer_one), k_inf, obs, act, nxt, valid, w0, repeats=repeats + 2
    )
    many = 100
    tile = lambda x: jnp.broadcast_to(x, (many,) + x.shape)  # noqa: E731

    def infer_many(k, o, a, n, v, w):
        return bnn_inference.infer_latents(k, config, state, o, a, n, v, w, infer_steps)

    many_compile, many_run = compile_and_time(
        jax.jit(infer_many),
        k_inf,
        tile(obs),
        tile(act),
        tile(nxt),
        tile(valid),
        tile(w0),
        repeats=repeats,
    )
    return {
        "device": str(jax.devices()[0]),
        "transitions": int(data.obs.shape[0]),
        "config": {
            "alpha": config.alpha,
            "batch_size": config.batch_size,
            "num_samples": config.num_samples,
            "hidden": list(config.hidden),
            "posterior_steps": config.posterior_steps,
            "latent_steps": config.latent_steps,
        },
        "fit_chunk_alternations": chunk,
        "fit_compile_s": fit_compile,
        "fit_s_per_alternation": fit_run / chunk,
        "fit_60_alternations_s": 60 * fit_run / chunk,
        "infer_rows": infer_rows,
        "infer_steps": infer_steps,
        "infer_1_compile_s": one_compile,
        "infer_1_s": one_run,
        "infer_100_compile_s": many_compile,
        "infer_100_s": many_run,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--out", default=None, help="optional JSON output path")
    args = parser.parse_args()
    result = bench_bnn(args.quick)
    for name, value in result.items():
        print(f"{name:28s} {value}")
    if args.out:
        with open(args.out, "w") as f:
            json.dump(result, f, indent=2)


if __name__ == "__main__":
    main()
