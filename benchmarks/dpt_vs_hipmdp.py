"""Wall-clock of a new instance's first episode: DPT against HiP-MDP (and PCA, robust), the piece
where each spends its time, and DPT's and PCA's adaptation to n instances at once (vmapped).

    python -m benchmarks.dpt_vs_hipmdp [--quick] [--domains hiv,acrobot,navigation] [--repeats 3]
        [--hipmdp-repeats N] [--scaling 1,10,100] [--seed 0] [--set PATH=VALUE]
        [--hipmdp-episodes N] [--artifacts-root runs] [--out FILE]

Design notes: docs/design_notes/benchmarks.md#benchmarksdpt_vs_hipmdppy
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp

from benchmarks import timing
from dpt_jax.artifacts import StageCache
from dpt_jax.envs.core import rollout
from dpt_jax.learn import bnn, ddqn
from dpt_jax.transfer import methods
from dpt_jax.transfer.batch import train_batch
from dpt_jax.transfer.config import TransferConfig
from dpt_jax.transfer.domain import Domain
from dpt_jax.transfer.episode import SeenTransitions, refit_latent, schedule_blocks, seen_capacity
from dpt_jax.transfer.keys import run_keys, stage_keys
from dpt_jax.transfer.model_env import ModelEnv, ModelParams
from experiments import cli, overrides, shutdown
from experiments.runner import config_for

DOMAINS = ("hiv", "acrobot", "navigation")
HIPMDP_ORIGINAL_EPISODES = 500
"""Simulated BNN episodes per HiP-MDP plan in the original code (HIPMDP_FACTS section 6)."""
PAPER = {"DPT": "1.1e3-1.2e3", "HiP-MDP": "1.0e4-1.9e4", "PCA": "17-181"}
"""Table 1 of Yao et al. 2018: seconds of one first episode, the range over its domains, on the
authors' hardware (not a like-for-like comparison)."""
SCALING_SEED = 20185
"""Seed of the new instances drawn for the scaling runs."""


def latent_inference(domain: Domain, config: TransferConfig, params: Any, key: jax.Array):
    """DPT's piece: the first episode's ``blocks`` warm-started ``refit_latent`` calls, each on
    the transitions seen by then (an episode of random actions: the cost is not the values')."""
    env, e = domain.env, config.eval
    blocks = schedule_blocks(env.max_steps, e.update_every, e.max_updates)[0]
    rows = seen_capacity(blocks, e.update_every)
    act = lambda k, o: jax.random.randint(k, (), 0, env.num_actions)  # noqa: E731
    traj = jax.jit(lambda k: rollout(env, act, k, params))(key)
    limits = (jnp.arange(blocks) + 1) * e.update_every
    masks = (jnp.arange(rows)[None] < limits[:, None]) & (traj.valid & ~traj.fault)[None, :rows]

    def fn(art, key):
        def one(w, inp):
            seen = SeenTransitions(traj.obs[:rows], traj.action[:rows], traj.next_obs[:rows],
                                   inp[1])
            return refit_latent(inp[0], e, config.batch.bnn, art.bnn_state, seen, w), None

        w0 = bnn.latent_mean(art.bnn_state)
        return jax.lax.scan(one, w0, (jax.random.split(key, blocks), masks))[0]

    return fn


def hipmdp_plan(domain: Domain, config: TransferConfig) -> Callable:
    """HiP-MDP's piece: one plan, a fresh DDQN trained on the BNN model at ``w0`` for the
    simulated-episode count (as in :func:`dpt_jax.transfer.methods.hipmdp`)."""
    e = config.eval
    model = ModelEnv(domain.env, config.batch.bnn, domain.model_reward,
                     num_samples=e.hipmdp_model_samples)
    trainer = ddqn.make_train(e.hipmdp_ddqn, model)

    def fn(art, key):
        mp = ModelParams(bnn_state=art.bnn_state, w=bnn.latent_mean(art.bnn_state))
        init_key, key = jax.random.split(key)
        norm = jnp.mean(art.experts.reward_norm, axis=0)
        q = trainer.init(init_key, mp)
        return trainer.train_units(q, key, mp, norm, e.hipmdp_ddqn.num_episodes)[0]

    return fn


def run_domain(name: str, args: Any) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """One domain's rows and its settings: the artifacts of ``python -m experiments.<name>
    [--quick] [--set ...] --seed S`` (trained through the pipeline's ``train_batch`` where absent),
    then every timing."""
    log = lambda msg: print(f"[{name}] {msg}", flush=True)  # noqa: E731
    spec = importlib.import_module(f"experiments.{name}").SPEC
    original = [overrides.Override("eval.hipmdp_ddqn.num_episodes", str(HIPMDP_ORIGINAL_EPISODES),
                                   "the original's HiP-MDP episodes")]
    config = config_for(spec, args.quick, None, ([] if args.quick else original) + args.overrides)
    domain, records = spec.build_domain(None, None), []
    directory = cli.output_dir(None, args.artifacts_root / name, args.quick) / "artifacts"
    cache = StageCache(directory, on_event=log, on_stage=records.append)
    art, _ = train_batch(domain, config.batch, stage_keys(args.seed).batch, cache)
    trained = [r.name for r in records if r.status == "computed"]
    log(f"artifacts {directory}: trained {trained or 'none'}")
    env, e, params = domain.env, config.eval, domain.test_instance(0)

    def episode(method: str) -> Callable:
        return methods.episode_fn(method, env, e, config.batch.bnn,
                                  config.oracle.ddqn(config.batch.ddqn), domain.model_reward)

    def keys(repeats: int) -> list[jax.Array]:  # the test phase's, first instance
        return list(run_keys(stage_keys(args.seed).default.test, 1, repeats)[0])

    blocks = schedule_blocks(env.max_steps, e.update_every, e.max_updates)[0]
    plans = methods.hipmdp_cost(env, e)[0]
    log(f"timing first episodes on {domain.test_names[0]} ({blocks} updates, {plans} plans)")
    whole = [(art, k, params) for k in keys(args.repeats)]
    dpt = {"DPT": (jax.jit(episode("DPT")), whole)}
    if blocks:
        piece = latent_inference(domain, config, params, jax.random.key(SCALING_SEED))
        dpt[f"DPT: {blocks} latent re-fits"] = (piece, [s[:2] for s in whole])
    hip_sets = [(art, k, params) for k in keys(args.hipmdp_repeats)]
    hip = {"HiP-MDP": (jax.jit(episode("HiP-MDP")), hip_sets),
           f"HiP-MDP: 1 of {plans} plans": (hipmdp_plan(domain, config), [s[:2] for s in hip_sets])}
    rest = {m: (jax.jit(episode(m)), whole) for m in ("PCA", "robust")}
    rows: list[dict[str, Any]] = []
    for group, count in ((dpt, 1), (hip, plans), (rest, 0)):  # count: the piece's per episode
        times = timing.timed_together(group)
        whole_s = next(iter(times.values()))["median_s"]
        for i, (t, r) in enumerate(times.items()):
            dpt_s = rows[0]["median_s"] if rows else r["median_s"]  # DPT's episode is first
            rows.append({"domain": name, "timed": t, "instances": 1, "compile_s": r["compile_s"],
                         "median_s": r["median_s"], "over_DPT": r["median_s"] / dpt_s,
                         "runs_s": r["runs_s"]})
            if i and count:  # a piece: its share of its method's episode
                rows[-1]["of_episode"] = count * r["median_s"] / whole_s
    log(f"timing DPT and PCA on {args.scaling} instances at once")
    for m in ("DPT", "PCA"):
        fn = jax.jit(jax.vmap(episode(m), in_axes=(None, 0, 0)))
        for n in args.scaling:
            params_key, run_key = jax.random.split(jax.random.fold_in(
                jax.random.key(SCALING_SEED), n))
            batch = env.sample_params(params_key, n)
            r = timing.timed(fn, [(art, jax.random.split(k, n), batch)
                                  for k in jax.random.split(run_key, args.repeats)])
            rows.append({"domain": name, "timed": f"{m}, vmapped", "instances": n,
                         "compile_s": r["compile_s"], "median_s": r["median_s"],
                         "per_instance_s": r["median_s"] / n, "runs_s": r["runs_s"]})
    settings = {
        "test_instance": domain.test_names[0], "max_steps": env.max_steps,
        "update_every": e.update_every, "num_updates": blocks, "num_plans": plans,
        "infer_steps": e.infer_steps, "hipmdp_simulated_episodes": e.hipmdp_ddqn.num_episodes,
        "hipmdp_model_samples": e.hipmdp_model_samples, "artifacts": str(directory),
        "loaded_stages": [r.name for r in records if r.status == "loaded"],
        "trained_stages": trained,
        "train_s": sum(r.seconds for r in records if r.status == "computed"),
    }
    return rows, settings


def run(args: Any) -> dict[str, Any]:
    """Every domain's rows (``runs_s`` kept in the JSON, not printed)."""
    bad = [d for d in args.domains if d not in DOMAINS]
    if bad or not args.domains:
        raise cli.CLIError(f"--domains: unknown {bad or 'empty'}; choose from {list(DOMAINS)}")
    args.hipmdp_repeats = args.hipmdp_repeats or args.repeats
    args.scaling = args.scaling or ([1, 10] if args.quick else [1, 10, 100])
    rows, domains = [], {}
    for name in dict.fromkeys(args.domains):
        more, domains[name] = run_domain(name, args)
        rows += more
    return {"repeats": args.repeats, "hipmdp_repeats": args.hipmdp_repeats, "seed": args.seed,
            "paper_table1_s": PAPER, "domains": domains,
            "rows": [{k: v for k, v in r.items() if k != "runs_s"} for r in rows],
            "runs_s": {f"{r['domain']}: {r['timed']} x{r['instances']}": r["runs_s"]
                       for r in rows}}


def main(argv: Sequence[str] | None = None) -> int:
    """The command line."""

    def flags(p) -> None:
        overrides.add_set(p, aliases=("--hipmdp-episodes",))
        p.add_argument("--domains", type=lambda s: [d for d in s.split(",") if d],
                       default=list(DOMAINS), help="comma-separated domains")
        p.add_argument("--repeats", type=cli.int_at_least(1), default=3,
                       help="timed runs per measurement (median)")
        p.add_argument("--hipmdp-repeats", type=cli.int_at_least(1), default=None,
                       help="timed runs of the HiP-MDP episode and its plan (default --repeats)")
        p.add_argument("--scaling", type=cli.int_list(1), default=None,
                       help="numbers of new instances, vmapped (default 1,10,100; 1,10 --quick)")
        p.add_argument("--seed", type=cli.int_at_least(0), default=0,
                       help="the experiments' --seed (artifact keys)")
        p.add_argument("--artifacts-root", type=Path, default=Path("runs"),
                       help="artifacts are read from and written to ROOT/<domain>/artifacts "
                       "(ROOT/<domain>-quick/artifacts with --quick), as the experiments keep them")

    return timing.main("dpt_vs_hipmdp", __doc__, argv, run, flags,
                       "the experiments' --quick budgets (HiP-MDP's plans too)")


if __name__ == "__main__":
    shutdown.run_cli(main)
