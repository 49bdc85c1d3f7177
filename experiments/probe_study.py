"""Issue 41's diagnostics of the probe, from a finished HIV run's checkpoints (batch alone).

    python -m experiments.probe_study runs/s41/n10 0,1,2

Per seed: each probe plan's predicted value (DPT-BPR's choice after it, scored on the training
instances, BNN-simulated: the criterion of ``dpt_jax.transfer.probe``), and the same choice
with the true training instance held out (its likelihood and its row of ``S`` removed), which
is what a new instance meets. The prior's choice (no data) is given beside each.
"""

from __future__ import annotations

import sys

import jax
import jax.numpy as jnp
import numpy as np

from dpt_jax.artifacts import StageCache
from dpt_jax.learn import bnn_inference
from dpt_jax.transfer import probe, reuse
from dpt_jax.transfer.batch import train_batch
from dpt_jax.transfer.keys import stage_keys
from experiments import hiv, runner

POWERS = (0.0, 0.05, 1.0, 100.0)


def held_out_values(key, cfg, state, scores, obs0, plan, sims):
    """``(len(POWERS),)``: mean over instances i and simulations of ``S[i, c]``, c chosen by
    the posterior (likelihood ** power) over the other instances with their rows of ``S``."""
    n = state.latents.shape[0]
    sim_key, lik_key = jax.random.split(key)
    keys = jax.random.split(sim_key, (n, sims))
    powers = jnp.asarray(POWERS)

    def one(i, k):
        obs, nxt = probe.simulate(k, cfg, state, obs0, plan, state.latents[i])
        ll = bnn_inference.latent_log_likelihoods(
            lik_key, cfg, state, obs, plan, nxt, jnp.ones(plan.shape[0], bool), state.latents)
        others = jnp.arange(n) != i
        def pick(p):
            post = jnp.where(others, jax.nn.softmax(jnp.where(others, p * ll, -jnp.inf)), 0.0)
            return scores[i, jnp.argmax(post @ jnp.where(others[:, None], scores, 0.0))]
        return jax.vmap(pick)(powers)

    return jnp.mean(jax.vmap(lambda i, k: jax.vmap(lambda kk: one(i, kk))(k))(
        jnp.arange(n), keys), axis=(0, 1))


def main(run_dir: str, seeds: str) -> None:
    args, inst = runner.parse_args(hiv.SPEC, ["--num-test", "20", "--test-seed", "777"])
    dom = runner.build_domain(hiv.SPEC, args, args.num_test, inst, test_seed=args.test_seed)
    cfg = runner.config_for(hiv.SPEC, False, runner.num_train(hiv.SPEC, args), 1)
    values = jax.jit(probe.plan_values, static_argnums=(1, 6, 7))
    held = jax.jit(held_out_values, static_argnums=(1, 6))
    for seed in map(int, seeds.split(",")):
        art = train_batch(dom, cfg.batch, stage_keys(seed).batch,
                          StageCache(f"{run_dir}/seed_{seed}/artifacts", mode="load"))
        obs0, _ = dom.env.reset(jax.random.key(0), jax.tree_util.tree_map(
            lambda x: x[0], dom.test_params))
        scores = reuse.candidate_scores(art.reuse)
        s = np.asarray(scores)
        n = s.shape[0]
        plans = probe.plans(dom.env.num_actions, 10)
        v = np.asarray(values(jax.random.key(1), cfg.batch.bnn, art.bnn_state, scores, obs0,
                              plans, 16, None))
        loo_prior = np.mean([s[i, np.argmax(np.delete(s, i, 0).mean(0))] for i in range(n)])
        best = np.asarray(plans[v.argmax()])
        print(f"seed {seed}: in sample: prior {s.mean(0).max():.3f}, perfect {s.max(1).mean():.3f}"
              f", after a plan {v.min():.3f} to {v.max():.3f} (best {best})")
        rows = [np.asarray(held(jax.random.key(2), cfg.batch.bnn, art.bnn_state, scores, obs0,
                                plans[p], 16)) for p in range(len(plans))]
        rows = np.stack(rows)
        print(f"seed {seed}: held out: prior {loo_prior:.3f} (power 0 below must equal it)")
        for j, p in enumerate(POWERS):
            print(f"  power {p:g}: after a plan {rows[:, j].min():.3f} to {rows[:, j].max():.3f}, "
                  f"mean {rows[:, j].mean():.3f}")


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
