"""Two signals about returns on a patient, checked on HIV's training patients from the batch alone.

    python -m experiments.sim_study RUN_DIR SEEDS [HORIZONS]   e.g. runs/s41/n10 0,1,2 10,200

- **simulated**: every candidate's return simulated on the BNN at the patient's own latent
  (DPT-sim's ranking, in sample: the BNN was fitted on these patients) against its true return;
- **residual**: each expert's Bellman residual on the patient's first 20 transitions (DPT's own
  first episode) as a posterior over the *other* training patients (held out), then DPT-BPR's
  choice over the performance matrix.

Record: docs/results.md, "A choice by simulated returns, and by the experts' residuals".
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

FIRST = 20
"""Transitions the residual sees: DPT's 10 re-fits every 2 transitions on HIV."""


def setup(run_dir: Path, seed: int):
    """The domain, config, batch artifacts, test keys on the training patients and the scores
    ``S[i, c]`` of the candidates (pi held at each latent and the mean, then each expert)."""
    args, inst = runner.parse_args(hiv.SPEC, ["--panel", "0"])
    dom = runner.build_domain(hiv.SPEC, args, None, inst)
    cfg, n = args.config, dom.num_train
    keys = stage_keys(seed)
    cache = StageCache(run_dir / f"seed_{seed}" / "artifacts", mode="load")
    art, _ = train_batch(dom, cfg.batch, keys.batch, cache)
    on_train = dataclasses.replace(dom, test_params=dom.train_params, test_names=dom.train_names)
    ek = run_keys(keys.default.test, n, 1)
    gap = diagnostics.transfer_gap(on_train, art, 0.0, cfg.batch.ddqn, ek)
    true = np.concatenate([gap.held_returns[:, :, 0], gap.expert_returns[:, :, 0]], axis=1)
    rand = jax.jit(methods.random_method(dom.env))
    r_random = np.array([[float(rand(None, k, index_tree(dom.train_params, i)).reward.sum())
                          for k in jax.random.split(jax.random.key(1), 3)] for i in range(n)])
    r_random = r_random.mean(axis=1)[:, None]
    scores = (true - r_random) / (true.max(axis=1, keepdims=True) - r_random)
    return dom, cfg, art, ek, true, scores


def simulated(run_dir: Path, seed: int, horizons: list[int]) -> dict[int, np.ndarray]:
    """``{horizon: (n, 6)}``: per training patient, the score of the candidate of the highest
    simulated return, of pi at the own latent, of the mean candidate, the Spearman correlation
    of simulated with true returns, then the choice and correlation among pi's candidates."""
    dom, cfg, art, _, true, scores = setup(run_dir, seed)
    env, n = dom.env, dom.num_train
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
            s = scores[i]
            rows.append((s[int(np.argmax(sim))], s[i], s.mean(),
                         spearmanr(sim, true[i]).statistic, s[int(np.argmax(sim[: n + 1]))],
                         spearmanr(sim[: n + 1], true[i, : n + 1]).statistic))
        out[h] = np.array(rows)
    return out


def residual(run_dir: Path, seed: int) -> dict[str, float]:
    """Held-out scores of the choice from the experts' Bellman residuals (see the module)."""
    dom, cfg, art, ek, _, scores = setup(run_dir, seed)
    env, n, dcfg = dom.env, dom.num_train, cfg.batch.ddqn
    trainer = ddqn.make_train(dcfg, env)
    first_episode = jax.jit(methods.dpt(env, cfg.eval, cfg.batch.bnn))

    @jax.jit
    def residuals(traj):  # (n,): each expert's mean squared Bellman residual, its own reward scale
        o, a, r, o2 = (x[:FIRST] for x in (traj.obs, traj.action, traj.reward, traj.next_obs))

        def one(q, norm):
            rt = (r - norm[0]) / norm[1] if dcfg.normalize_rewards else r
            if dcfg.reward_transform == "symlog":
                rt = jnp.sign(rt) * jnp.log1p(jnp.abs(rt))
            q_sa = trainer.q_values(q, o)[jnp.arange(FIRST), a]
            target = rt + dcfg.gamma * jnp.max(trainer.q_values(q, o2), axis=-1)
            return jnp.mean((q_sa - target) ** 2)

        return jax.vmap(one)(art.experts.q_params, art.experts.reward_norm)

    res = np.stack([np.asarray(residuals(first_episode(art, ek[i, 0],
                                                       index_tree(dom.train_params, i))))
                    for i in range(n)])  # fmt: skip
    out = {"own expert least": float(np.mean(np.argmin(res, axis=1) == np.arange(n)))}
    rows: dict[str, list[float]] = {"prior": [], "nearest": [], "soft": []}
    for i in range(n):
        others = np.array([j for j in range(n) if j != i])
        r = res[i, others]
        z = -r / np.median(r)
        soft = np.exp(z - z.max())
        for name, p in (("prior", np.ones(n - 1)), ("nearest", np.eye(n - 1)[np.argmin(r)]),
                        ("soft", soft)):
            rows[name].append(scores[i, int(np.argmax((p / p.sum()) @ scores[others]))])
    return out | {name: float(np.mean(v)) for name, v in rows.items()}


def main(argv: list[str]) -> None:
    run_dir, seeds = Path(argv[0]), [int(s) for s in argv[1].split(",")]
    horizons = [int(h) for h in argv[2].split(",")] if len(argv) > 2 else [200]
    print("simulated: seed | horizon | simulated choice | pi at the own latent | mean candidate "
          "| Spearman | choice among pi only | its Spearman")
    for seed in seeds:
        for h, rows in simulated(run_dir, seed, horizons).items():
            m = rows.mean(axis=0)
            print(f"{seed} | {h} | {m[0]:.3f} | {m[1]:.3f} | {m[2]:.3f} | {m[3]:.2f} | "
                  f"{m[4]:.3f} | {m[5]:.2f}", flush=True)
    print("residual (held out): seed | own expert least | prior | nearest | soft")
    for seed in seeds:
        r = residual(run_dir, seed)
        print(f"{seed} | {r['own expert least']:.0%} | {r['prior']:.3f} | {r['nearest']:.3f} | "
              f"{r['soft']:.3f}", flush=True)


if __name__ == "__main__":
    main(sys.argv[1:])
