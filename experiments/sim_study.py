"""DPT-sim's signal from the batch alone: on each HIV training patient, every candidate's return
simulated on the BNN at the patient's own latent, against its true return there.

    python -m experiments.sim_study RUN_DIR SEEDS [HORIZONS]   e.g. runs/s41/n10 0,1,2 10,30,200

In sample (the BNN was fitted on these patients), so an upper bound on what DPT-sim's ranking
can do on a new patient. Record: docs/results.md, "A choice by simulated returns".
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from scipy.stats import spearmanr

from dpt_jax.artifacts import StageCache
from dpt_jax.envs.core import index_tree
from dpt_jax.learn import ddqn, policy
from dpt_jax.transfer import diagnostics, methods, sim_choice
from dpt_jax.transfer.batch import train_batch
from dpt_jax.transfer.keys import run_keys, stage_keys
from experiments import hiv, runner


def study(run_dir: Path, seed: int, horizons: list[int]) -> dict[int, np.ndarray]:
    """``{horizon: (n, 6)}``: per training patient, the score of the candidate of the highest
    simulated return, of pi at the patient's own latent, of the mean candidate, the Spearman
    correlation of simulated with true returns, then the choice and the correlation among pi's
    candidates only (no experts)."""
    args, inst = runner.parse_args(hiv.SPEC, ["--panel", "0"])
    dom = runner.build_domain(hiv.SPEC, args, None, inst)
    cfg, env, n = args.config, dom.env, dom.num_train
    keys = stage_keys(seed)
    cache = StageCache(run_dir / f"seed_{seed}" / "artifacts", mode="load")
    art, _ = train_batch(dom, cfg.batch, keys.batch, cache)
    on_train = dataclasses.replace(dom, test_params=dom.train_params, test_names=dom.train_names)
    gap = diagnostics.transfer_gap(on_train, art, 0.0, cfg.batch.ddqn,
                                   run_keys(keys.default.test, n, 1))
    true = np.concatenate([gap.held_returns[:, :, 0], gap.expert_returns[:, :, 0]], axis=1)
    rand = jax.jit(methods.random_method(env))
    r_random = np.array([[float(rand(None, k, index_tree(dom.train_params, i)).reward.sum())
                          for k in jax.random.split(jax.random.key(1), 3)] for i in range(n)])
    r_random = r_random.mean(axis=1)
    trainer = ddqn.make_train(cfg.batch.ddqn, env)
    held, members = methods.held_latents(art.bnn_state), art.distill.policy_state
    expert_act = jax.vmap(lambda q, o: trainer.act(q, jax.random.key(0), o, jnp.asarray(0.0)))

    def act_all(obs):
        from_pi = policy.ensemble_act(members, obs[: n + 1], held)
        return jnp.concatenate([from_pi, expert_act(art.experts.q_params, obs[n + 1:])])

    @jax.jit
    def simulate(w, obs, steps):
        return sim_choice.simulated_returns(
            jax.random.key(2), cfg.batch.bnn, art.bnn_state, w, obs, steps, env.max_steps,
            act_all, 2 * n + 1, dom.model_reward, cfg.eval.sim_model_samples)

    out = {}
    for h in horizons:
        rows = []
        for i in range(n):
            obs0, _ = env.reset(jax.random.key(0), index_tree(dom.train_params, i))
            sim = np.asarray(simulate(art.bnn_state.latents[i], obs0, jnp.asarray(h)))
            score = (true[i] - r_random[i]) / (true[i].max() - r_random[i])
            rows.append((score[int(np.argmax(sim))], score[i], score.mean(),
                         spearmanr(sim, true[i]).statistic, score[int(np.argmax(sim[: n + 1]))],
                         spearmanr(sim[: n + 1], true[i, : n + 1]).statistic))
        out[h] = np.array(rows)
    return out


def main(argv: list[str]) -> None:
    run_dir, seeds = Path(argv[0]), [int(s) for s in argv[1].split(",")]
    horizons = [int(h) for h in argv[2].split(",")] if len(argv) > 2 else [200]
    print("seed | horizon | simulated choice | pi at the own latent | mean candidate | Spearman "
          "| choice among pi only | its Spearman")
    for seed in seeds:
        for h, rows in study(run_dir, seed, horizons).items():
            m = rows.mean(axis=0)
            print(f"{seed} | {h} | {m[0]:.3f} | {m[1]:.3f} | {m[2]:.3f} | {m[3]:.2f} | "
                  f"{m[4]:.3f} | {m[5]:.2f}", flush=True)


if __name__ == "__main__":
    main(sys.argv[1:])
