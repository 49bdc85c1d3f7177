"""Wall-clock of DPT vs HiP-MDP vs PCA on a new instance's first episode, and DPT/PCA scaling.

    python -m benchmarks.dpt_vs_hipmdp [--quick] [--domains hiv,acrobot,navigation]
                                       [--repeats N] [--hipmdp-repeats N] [--out FILE]
                                       [--seed N] [--hipmdp-episodes N] [--scaling 1,10,100]
                                       [--artifacts-root DIR] [--train-full]

What is timed, per domain, with the trained artifacts of ``python -m experiments.<domain>``
(``ROOT/<domain>/artifacts``, same ``--seed`` and budgets, so either reuses the other's):

- ``DPT_s``, ``HiP-MDP_s``, ``PCA_s``: one jitted first episode on the domain's first test
  instance (the methods of :mod:`dpt_jax.transfer.methods`, the domain's update schedule), the
  median over ``--repeats`` keys of the run time after compilation; ``compile_s`` apart
  (``jax.jit(fn).lower(...).compile()``).
- ``breakdown``: the same pieces jitted and timed on their own, with the same artifacts, each
  round-robin with its method's whole episode (call ``i`` of every piece and of the episode
  before call ``i + 1`` of any), so that a change in the machine's load falls on the pieces and
  the whole alike.
  DPT: ``latent_inference_s`` (the schedule's ``num_updates`` calls of ``methods.refit_latent``,
  the episode's own re-fit, warm started, on the first ``num_updates x update_every``
  transitions: the episode's buffer, which is sized to what the schedule can fill),
  ``acting_s`` (``pi(s, w)`` with epsilon-greedy on each of the episode's ``max_steps``
  observations, sequentially) and ``environment_s`` (the real environment stepped through the
  same actions).
  HiP-MDP: one plan (``num_plans = num_updates + 1``: before the first action and after every
  update) is ``trainer.train_episodes`` on the BNN model for the simulated-episode count. Its
  pieces: ``bnn_rollouts`` (the same number of simulated episodes with the same epsilon-greedy
  Q-network acting but no learning: BNN predictions, model rewards and Q forward passes) and
  ``ddqn_updates`` (the plan's minibatch updates alone, ``episodes x ceil(T / train_every) x
  updates_per_block`` of them, on a buffer the plan filled; the trainer computes every block's
  updates, masked when inactive, so this count is exact). The episode's pieces are
  ``planning_s`` (one plan times ``num_plans``) and the same latent inference as DPT.
  Pieces timed alone need not add up to the whole they belong to (outside it they lose its
  fusion and run at other moments), so nothing is derived by subtraction unless it is
  non-negative: each whole records ``parts_sum_s`` (the sum of its pieces), ``parts_over_total``
  (that sum over the whole) and ``rest_s`` (the whole minus the sum: scan bookkeeping, buffer
  writes, and for HiP-MDP acting and the environment), None where the pieces took longer than
  the whole; the plan likewise (``plan_parts_sum_s``, ``plan_parts_over_total``,
  ``plan_rest_s``: buffer writes and the masking of inactive updates).
- ``scaling``: ``jax.jit(jax.vmap(episode))`` of DPT and PCA over 1, 10 and 100 new instances
  (1 and 10 with ``--quick``) drawn with ``env.sample_params`` (seeded), total and per instance.

Every figure is the median of ``--repeats`` calls of one compiled executable (``--hipmdp-repeats``
for HiP-MDP, whose default-run episode takes minutes); the first call after compiling is often
slower, so use at least 3 repeats for numbers you report. The JSON records the machine and its
load averages: on a shared machine, other processes inflate the numbers.

Without ``--quick``, the HiP-MDP baseline plans with the original's 500 simulated episodes; with
it, the quick configuration's count. Artifacts: ``--quick`` uses (training if absent) the quick
budgets; otherwise the default budgets' artifacts when all four stages exist, else the quick
budgets' (trained if absent, said so in the output; ``--train-full`` trains the default budgets
instead). Test-phase settings always come from the selected configuration (default or quick).
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import os
import platform
import statistics
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp

from dpt_jax.artifacts import StageCache, atomic_write_json
from dpt_jax.envs.core import rollout
from dpt_jax.learn import bnn, ddqn, policy
from dpt_jax.transfer import methods
from dpt_jax.transfer.config import TransferConfig
from dpt_jax.transfer.episode import SeenTransitions, schedule_blocks, seen_capacity
from dpt_jax.transfer.model_env import ModelEnv, ModelParams

PyTree = Any
DOMAINS = ("hiv", "acrobot", "navigation")
HIPMDP_ORIGINAL_EPISODES = 500
"""Simulated BNN episodes per HiP-MDP plan in the original code (HIPMDP_FACTS section 6)."""
SCALING_SEED = 20185
"""Seed of the new instances drawn for the scaling runs."""
PAPER = {"DPT": "1.1e3-1.2e3", "HiP-MDP": "1.0e4-1.9e4", "PCA": "17-181"}
"""Table 1 of the DPT paper: computation seconds of one first episode (range over its domains)."""
PAPER_NOTE = (
    "Paper: Table 1 of Yao et al. 2018, seconds per first episode, the range over its domains, on "
    "the authors' hardware (different from this machine; not a like-for-like comparison)."
)
TARGETS = {
    "hipmdp_over_dpt_min": 8.0,
    "hiv_dpt_first_episode_max_s": 2.0,
    "hiv_dpt_100_instances_max_s": 10.0,
    "compile_max_s": 30.0,
}
"""The issue's targets (2-core CPU, after compilation)."""


class BenchmarkError(Exception):
    """A user error reported as one line and exit status 2."""


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:
        raise BenchmarkError(message)


def build_parser() -> argparse.ArgumentParser:
    """The command-line interface."""
    p = _Parser(prog="python -m benchmarks.dpt_vs_hipmdp", description=__doc__.split("\n")[0])
    p.add_argument("--quick", action="store_true", help="quick budgets (a couple of minutes)")
    p.add_argument("--domains", default=",".join(DOMAINS), help="comma-separated domains")
    p.add_argument("--repeats", type=int, default=3, help="timed runs per measurement (median)")
    p.add_argument("--out", type=Path, default=Path("runs") / "benchmarks" / "dpt_vs_hipmdp.json")
    p.add_argument("--seed", type=int, default=0, help="the experiments' --seed (artifact keys)")
    p.add_argument(
        "--hipmdp-episodes",
        type=int,
        default=None,
        help=f"simulated episodes per HiP-MDP plan (default {HIPMDP_ORIGINAL_EPISODES}; "
        "the quick configuration's with --quick)",
    )
    p.add_argument(
        "--hipmdp-repeats",
        type=int,
        default=None,
        help="timed runs of the HiP-MDP episode and its pieces (default --repeats)",
    )
    p.add_argument(
        "--scaling",
        default=None,
        help="numbers of new instances, vmapped (default 1,10,100; 1,10 with --quick)",
    )
    p.add_argument(
        "--artifacts-root",
        type=Path,
        default=Path("runs"),
        help="artifacts are read from and written to ROOT/<domain>/artifacts",
    )
    p.add_argument(
        "--train-full",
        action="store_true",
        help="without --quick: train the default budgets' artifacts when absent (slow)",
    )
    return p


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    """Parse and validate the command line."""
    args = build_parser().parse_args(argv)
    domains = [d.strip() for d in args.domains.split(",") if d.strip()]
    bad = [d for d in domains if d not in DOMAINS]
    if not domains or bad:
        raise BenchmarkError(f"--domains: unknown {bad or 'empty'}; choose from {list(DOMAINS)}")
    args.domains = list(dict.fromkeys(domains))
    if args.repeats < 1:
        raise BenchmarkError(f"--repeats must be >= 1, got {args.repeats}")
    if args.hipmdp_episodes is not None and args.hipmdp_episodes < 1:
        raise BenchmarkError(f"--hipmdp-episodes must be >= 1, got {args.hipmdp_episodes}")
    if args.hipmdp_repeats is None:
        args.hipmdp_repeats = args.repeats
    if args.hipmdp_repeats < 1:
        raise BenchmarkError(f"--hipmdp-repeats must be >= 1, got {args.hipmdp_repeats}")
    if args.scaling is None:
        args.scaling = "1,10" if args.quick else "1,10,100"
    try:
        sizes = [int(s) for s in args.scaling.split(",") if s.strip()]
    except ValueError as err:
        raise BenchmarkError(f"--scaling: expected integers, got {args.scaling!r}") from err
    if not sizes or min(sizes) < 1:
        raise BenchmarkError(f"--scaling: expected integers >= 1, got {args.scaling!r}")
    args.scaling = sizes
    if args.seed < 0:
        raise BenchmarkError(f"--seed must be >= 0, got {args.seed}")
    return args


# ---------------------------------------------------------------------------------------------
# timing helpers


def compile_fn(fn: Callable, *example: Any) -> tuple[Callable, float]:
    """``jax.jit(fn)`` compiled ahead of time for ``example``: (executable, compile seconds)."""
    start = time.perf_counter()
    compiled = jax.jit(fn).lower(*example).compile()
    return compiled, time.perf_counter() - start


def time_runs(compiled: Callable, arg_sets: Sequence[tuple]) -> list[float]:
    """Seconds of each call ``compiled(*args)``, waiting for the result."""
    out = []
    for args in arg_sets:
        start = time.perf_counter()
        jax.block_until_ready(compiled(*args))
        out.append(time.perf_counter() - start)
    return out


def timed(fn: Callable, arg_sets: Sequence[tuple]) -> dict[str, Any]:
    """Compile ``fn`` for ``arg_sets[0]``, run every set: compile, median and all run seconds."""
    compiled, compile_s = compile_fn(fn, *arg_sets[0])
    runs = time_runs(compiled, arg_sets)
    return {"compile_s": compile_s, "median_s": statistics.median(runs), "runs_s": runs}


def timed_together(entries: dict[str, tuple[Callable, Sequence[tuple]]]) -> dict[str, Any]:
    """:func:`timed` for several functions whose times are compared, run round-robin.

    Each ``fn`` is compiled for its first argument set; then call ``i`` of every entry runs
    before call ``i + 1`` of any, so that a change in the machine's load falls on all alike.
    Every entry needs the same number of argument sets.
    """
    counts = {len(sets) for _, sets in entries.values()}
    if len(counts) != 1:
        raise ValueError(f"entries need equally many argument sets, got {sorted(counts)}")
    compiled = {name: compile_fn(fn, *sets[0]) for name, (fn, sets) in entries.items()}
    runs: dict[str, list[float]] = {name: [] for name in entries}
    for i in range(counts.pop()):
        for name, (_, sets) in entries.items():
            runs[name] += time_runs(compiled[name][0], [sets[i]])
    return {
        name: {
            "compile_s": compiled[name][1],
            "median_s": statistics.median(runs[name]),
            "runs_s": runs[name],
        }
        for name in entries
    }


def account(total_s: float, parts: dict[str, float], prefix: str = "") -> dict[str, Any]:
    """Pieces timed alone against the whole they belong to, never a negative remainder.

    ``{prefix}parts_sum_s`` is the pieces' sum, ``{prefix}parts_over_total`` that sum over
    ``total_s`` and ``{prefix}rest_s`` the whole minus the sum, or None where the pieces took
    longer alone than inside the whole (no remainder can be derived from them then).
    """
    total = sum(parts.values())
    rest = total_s - total
    return {
        f"{prefix}parts_sum_s": total,
        f"{prefix}parts_over_total": total / total_s if total_s > 0 else None,
        f"{prefix}rest_s": rest if rest >= 0 else None,
    }


# ---------------------------------------------------------------------------------------------
# configuration and artifacts


def load_spec(name: str):
    """The ``SPEC`` of ``experiments.<name>`` (looked up at call time)."""
    return importlib.import_module(f"experiments.{name}").SPEC


class _Missing(Exception):
    pass


class _ProbeCache(StageCache):
    """Loads checkpointed stages and raises ``_Missing`` instead of training one."""

    def run(self, name, config, compute, template):
        if not self.has(name, config):
            raise _Missing(name)
        return super().run(name, config, lambda: (_ for _ in ()).throw(_Missing(name)), template)


class _RecordingCache(StageCache):
    """A :class:`StageCache` that records which stages it loaded and which it trained."""

    def __init__(self, directory: Path, on_event: Callable[[str], None]):
        self.loaded: list[str] = []
        self.trained: list[str] = []
        super().__init__(directory, on_event=self._event)
        self._log = on_event

    def _event(self, msg: str) -> None:
        if ": loaded checkpoint" in msg:
            self.loaded.append(msg.split(":")[0])
        self._log(msg)

    def run(self, name, config, compute, template):
        def train():
            self.trained.append(name)
            return compute()

        return super().run(name, config, train, template)


def batch_key(seed: int) -> jax.Array:
    """The batch-phase key of ``python -m experiments.<domain> --seed seed``."""
    key, _, _ = jax.random.split(jax.random.key(seed), 3)
    return key


def with_test_phase(artifact_cfg: TransferConfig, test_cfg: TransferConfig) -> TransferConfig:
    """``test_cfg`` whose artifact-shaping fields (networks, latent size) match ``artifact_cfg``."""
    return test_cfg.replace(
        ddqn=artifact_cfg.ddqn,
        bnn=dataclasses.replace(
            test_cfg.bnn, hidden=artifact_cfg.bnn.hidden, latent_dim=artifact_cfg.bnn.latent_dim
        ),
        policy=artifact_cfg.policy,
        pca_components=artifact_cfg.pca_components,
        expert_rollout_episodes=artifact_cfg.expert_rollout_episodes,
        bnn_max_transitions=artifact_cfg.bnn_max_transitions,
    )


def prepare(name: str, args: argparse.Namespace, log: Callable[[str], None]):
    """Domain, artifacts, test-phase config and where the artifacts came from."""
    from dpt_jax.transfer.training import train_batch

    spec = load_spec(name)
    domain = spec.build_domain(None, None)
    directory = Path(args.artifacts_root) / name / "artifacts"
    key = batch_key(args.seed)
    full_cfg = spec.config(False)
    quick_cfg = spec.config(True)
    info: dict[str, Any] = {"directory": str(directory), "seed": args.seed}
    if args.quick:
        art_cfg, budget = quick_cfg, "quick"
    elif args.train_full:
        art_cfg, budget = full_cfg, "default"
    else:
        try:
            _ = train_batch(domain, key, full_cfg, _ProbeCache(directory))
            art_cfg, budget = full_cfg, "default"
        except _Missing as missing:
            art_cfg, budget = quick_cfg, "quick"
            info["note"] = (
                f"default-budget artifacts absent (stage {missing.args[0]!r} missing); using "
                "quick-budget artifacts (same network shapes), with the default test-phase "
                "settings; run `python -m experiments." + name + "` first for trained ones"
            )
            log(info["note"])
    cache = _RecordingCache(directory, log)
    started = time.perf_counter()
    art = train_batch(domain, key, art_cfg, cache)
    info.update(
        budget=budget,
        loaded_stages=cache.loaded,
        trained_stages=cache.trained,
        train_s=time.perf_counter() - started if cache.trained else 0.0,
    )
    if cache.trained:
        log(f"trained {cache.trained} with {budget} budgets in {info['train_s']:.1f} s")
    test_cfg = quick_cfg if args.quick else full_cfg
    cfg = with_test_phase(art_cfg, test_cfg)
    if args.hipmdp_episodes is not None:
        episodes = args.hipmdp_episodes
    else:
        episodes = test_cfg.hipmdp_ddqn.num_episodes if args.quick else HIPMDP_ORIGINAL_EPISODES
    cfg = cfg.replace(hipmdp_ddqn=dataclasses.replace(cfg.hipmdp_ddqn, num_episodes=episodes))
    return spec, domain, art, cfg, info


# ---------------------------------------------------------------------------------------------
# the measurements


def method_episodes(domain, art, cfg) -> dict[str, Callable]:
    """Whole first episodes ``(key, params) -> result`` of DPT, PCA and HiP-MDP."""
    return {
        "DPT": methods.make_dpt(domain.env, art, cfg),
        "PCA": methods.make_pca(domain.env, art, cfg),
        "HiP-MDP": methods.make_hipmdp(domain.env, art, cfg, domain.model_reward),
    }


def _seen_masks(valid: jax.Array, update_every: int, blocks: int) -> jax.Array:
    """``(blocks, rows)``: the rows ``SeenTransitions.valid`` holds at each update."""
    t = jnp.arange(valid.shape[0])
    limits = (jnp.arange(blocks) + 1) * update_every
    return (t[None, :] < limits[:, None]) & valid[None, :]


def measure(domain, art, cfg, keys, hip_keys) -> tuple[dict[str, Any], dict[str, Any]]:
    """``(whole, breakdown)``: the three methods' first episodes and DPT's and HiP-MDP's pieces,
    each method's timed round-robin with its whole episode (see the module doc)."""
    env, params = domain.env, domain.test_instance(0)
    episodes = method_episodes(domain, art, cfg)
    T = env.max_steps
    blocks, _ = schedule_blocks(T, cfg.update_every, cfg.max_updates)
    bnn_state, pol = art.bnn_state, art.distill.policy_state
    w0 = bnn.latent_mean(bnn_state)

    # Realistic transitions: one episode of pi(s, w0) in the test instance.
    act = lambda pk, o: policy.ensemble_act(pol, o, w0)  # noqa: E731
    traj = jax.jit(lambda k: rollout(env, act, k, params))(keys[0])
    # Inference sees the episode's buffer: only the rows the schedule can fill.
    rows = seen_capacity(blocks, cfg.update_every)
    ok = (traj.valid & ~traj.fault)[:rows]
    masks = _seen_masks(ok, cfg.update_every, max(blocks, 1))

    def infer_all(key, obs, action, next_obs, masks):
        def one(w, inp):
            k, m = inp
            seen = SeenTransitions(obs=obs, action=action, next_obs=next_obs, valid=m)
            return methods.refit_latent(k, cfg, bnn_state, seen, w), None

        w, _ = jax.lax.scan(one, w0, (jax.random.split(key, masks.shape[0]), masks))
        return w

    infer_sets = [
        (k, traj.obs[:rows], traj.action[:rows], traj.next_obs[:rows], masks) for k in keys
    ]

    test_act = methods.distilled_act(env, cfg, pol)

    def act_all(key, obs):
        def one(_, inp):
            k, o = inp
            return None, test_act(w0, k, o)

        return jax.lax.scan(one, None, (jax.random.split(key, obs.shape[0]), obs))[1]

    def env_all(key, actions):
        reset_key, step_key = jax.random.split(key)
        obs, state = env.reset(reset_key, params)

        def one(carry, inp):
            obs, state = carry
            k, a = inp
            obs, state, reward, *_ = env.step(k, state, a, params)
            return (obs, state), reward

        return jax.lax.scan(one, (obs, state), (jax.random.split(step_key, T), actions))[1]

    dpt_entries = {"DPT": (episodes["DPT"], [(k, params) for k in keys])}
    if blocks > 0:
        dpt_entries["latent_inference"] = (infer_all, infer_sets)
    dpt_entries["acting"] = (act_all, [(k, traj.obs) for k in keys])
    dpt_entries["environment"] = (env_all, [(k, traj.action) for k in keys])
    dpt_r = timed_together(dpt_entries)
    whole = {"DPT": dpt_r.pop("DPT"), "PCA": timed(episodes["PCA"], [(k, params) for k in keys])}
    dpt: dict[str, Any] = {"num_updates": blocks, "infer_steps": cfg.infer_steps}
    dpt["total_s"] = whole["DPT"]["median_s"]
    for name in ("latent_inference", "acting", "environment"):
        dpt[f"{name}_s"] = dpt_r[name]["median_s"] if name in dpt_r else 0.0
    dpt.update(
        account(
            dpt["total_s"],
            {n: dpt[f"{n}_s"] for n in ("latent_inference", "acting", "environment")},
        )
    )

    # HiP-MDP: one plan and its pieces.
    hcfg = cfg.hipmdp_ddqn
    model = ModelEnv(env, cfg.bnn, domain.model_reward, num_samples=cfg.hipmdp_model_samples)
    trainer = ddqn.make_train(hcfg, model)
    reward_norm = jnp.mean(art.experts.reward_norm, axis=0)
    mparams = ModelParams(bnn_state=bnn_state, w=w0)
    episodes_per_plan = hcfg.num_episodes
    q0 = jax.jit(trainer.init)(hip_keys[0], mparams)

    def plan(q_state, key, mp):
        return trainer.train_episodes(q_state, key, mp, reward_norm, episodes_per_plan)[0]

    def sim_rollouts(q_params, key, mp):
        pol_fn = lambda k, o: trainer.act(q_params, k, o, jnp.float32(hcfg.eps_min))  # noqa: E731

        def one(_, k):
            return None, rollout(model, pol_fn, k, mp).reward.sum()

        return jax.lax.scan(one, None, jax.random.split(key, episodes_per_plan))[1]

    blocks_per_episode = -(-model.max_steps // hcfg.train_every)
    num_updates = episodes_per_plan * blocks_per_episode * hcfg.updates_per_block

    def updates(q_state, key):
        def one(s, k):
            return trainer.update(s, k, reward_norm)[0], None

        return jax.lax.scan(one, q_state, jax.random.split(key, num_updates))[0]

    filled = jax.jit(plan)(q0, hip_keys[0], mparams)
    hip_r = timed_together(
        {
            "HiP-MDP": (episodes["HiP-MDP"], [(k, params) for k in hip_keys]),
            "plan": (plan, [(q0, k, mparams) for k in hip_keys]),
            "bnn_rollouts": (sim_rollouts, [(q0.online_params, k, mparams) for k in hip_keys]),
            "ddqn_updates": (updates, [(filled, k) for k in hip_keys]),
        }
    )
    whole["HiP-MDP"] = hip_r.pop("HiP-MDP")
    plan_r, roll_r, upd_r = hip_r["plan"], hip_r["bnn_rollouts"], hip_r["ddqn_updates"]
    plans = blocks + 1
    hip = {
        "num_updates": blocks,
        "num_plans": plans,
        "simulated_episodes_per_plan": episodes_per_plan,
        "ddqn_updates_per_plan": num_updates,
        "plan_s_per_plan": plan_r["median_s"],
        "bnn_rollouts_s_per_plan": roll_r["median_s"],
        "ddqn_updates_s_per_plan": upd_r["median_s"],
        "planning_s": plans * plan_r["median_s"],
        "bnn_rollouts_s": plans * roll_r["median_s"],
        "ddqn_updates_s": plans * upd_r["median_s"],
        "latent_inference_s": dpt["latent_inference_s"],
        "total_s": whole["HiP-MDP"]["median_s"],
    }
    hip.update(
        account(
            hip["total_s"],
            {"planning": hip["planning_s"], "latent_inference": hip["latent_inference_s"]},
        )
    )
    hip.update(
        account(
            hip["plan_s_per_plan"],
            {"rollouts": hip["bnn_rollouts_s_per_plan"], "ddqn": hip["ddqn_updates_s_per_plan"]},
            prefix="plan_",
        )
    )
    compile_s = {m: r["compile_s"] for m, r in whole.items()}
    compile_s.update({f"DPT.{n}": r["compile_s"] for n, r in dpt_r.items()})
    compile_s.update({f"HiP-MDP.{n}": r["compile_s"] for n, r in hip_r.items()})
    return whole, {"DPT": dpt, "HiP-MDP": hip, "compile_s": compile_s}


def scaling(domain, art, cfg, sizes: Sequence[int], repeats: int, seed: int) -> dict[str, Any]:
    """DPT and PCA adapting to ``n`` new instances at once (vmapped), for each ``n`` in sizes."""
    env = domain.env
    out: dict[str, Any] = {}
    for name, make in (("DPT", methods.make_dpt), ("PCA", methods.make_pca)):
        fn = jax.vmap(make(env, art, cfg))
        per: dict[str, Any] = {}
        for n in sizes:
            key = jax.random.fold_in(jax.random.key(SCALING_SEED), n)
            params_key, run_key = jax.random.split(key)
            params = env.sample_params(params_key, n)
            sets = [(jax.random.split(k, n), params) for k in jax.random.split(run_key, repeats)]
            r = timed(fn, sets)
            per[str(n)] = {
                "total_s": r["median_s"],
                "per_instance_s": r["median_s"] / n,
                "compile_s": r["compile_s"],
                "runs_s": r["runs_s"],
            }
        out[name] = per
    return out


def run_domain(name: str, args: argparse.Namespace, log: Callable[[str], None]) -> dict[str, Any]:
    """Every measurement of one domain."""
    spec, domain, art, cfg, info = prepare(name, args, log)
    run_key, hip_key = jax.random.split(jax.random.fold_in(jax.random.key(args.seed), 5))
    keys = list(jax.random.split(run_key, args.repeats))
    hip_keys = list(jax.random.split(hip_key, args.hipmdp_repeats))
    blocks, _ = schedule_blocks(domain.env.max_steps, cfg.update_every, cfg.max_updates)
    log(
        f"{domain.test_names[0]}: {blocks} updates every {cfg.update_every} steps, "
        f"HiP-MDP {cfg.hipmdp_ddqn.num_episodes} simulated episodes per plan"
    )
    log("timing whole first episodes (DPT, PCA, HiP-MDP) and their pieces")
    whole, parts = measure(domain, art, cfg, keys, hip_keys)
    log(", ".join(f"{m} {r['median_s']:.3g} s" for m, r in whole.items()))
    log(f"timing DPT and PCA on {args.scaling} instances at once")
    scale = scaling(domain, art, cfg, args.scaling, args.repeats, args.seed)
    compile_s = parts.pop("compile_s")
    for m, per in scale.items():
        for n, r in per.items():
            compile_s[f"scaling.{m}.{n}"] = r["compile_s"]
    dpt_s, hip_s = whole["DPT"]["median_s"], whole["HiP-MDP"]["median_s"]
    return {
        "DPT_s": dpt_s,
        "HiP-MDP_s": hip_s,
        "PCA_s": whole["PCA"]["median_s"],
        "HiP-MDP_over_DPT": hip_s / dpt_s,
        "runs_s": {m: r["runs_s"] for m, r in whole.items()},
        "compile_s": compile_s,
        "breakdown": parts,
        "scaling": scale,
        "test_instance": domain.test_names[0],
        "schedule": {
            "max_steps": domain.env.max_steps,
            "update_every": cfg.update_every,
            "num_updates": blocks,
            "infer_steps": cfg.infer_steps,
            "bnn_num_samples": cfg.bnn.num_samples,
            "hipmdp_simulated_episodes": cfg.hipmdp_ddqn.num_episodes,
            "hipmdp_model_samples": cfg.hipmdp_model_samples,
            "hipmdp_ddqn_hidden": list(cfg.hipmdp_ddqn.hidden),
        },
        "artifacts": info,
        "paper_s": PAPER,
    }


# ---------------------------------------------------------------------------------------------
# report


def machine() -> dict[str, Any]:
    """The machine the numbers come from."""
    load = os.getloadavg() if hasattr(os, "getloadavg") else None
    return {
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "jax_backend": jax.default_backend(),
        "devices": [str(d) for d in jax.devices()],
        "load_average_1_5_15": list(load) if load else None,
    }


def versions() -> dict[str, str]:
    """Versions of Python and the numerical stack (as in results.json)."""
    from experiments.runner import versions as runner_versions

    return runner_versions()


def check_targets(doc: dict[str, Any]) -> dict[str, Any]:
    """The issue's targets against the measured numbers (None where not measured)."""
    out: dict[str, Any] = {}
    for d, r in doc["domains"].items():
        out[f"{d}.HiP-MDP_over_DPT>={TARGETS['hipmdp_over_dpt_min']:g}"] = bool(
            r["HiP-MDP_over_DPT"] >= TARGETS["hipmdp_over_dpt_min"]
        )
        worst = max(r["compile_s"].values())
        out[f"{d}.max_compile_s<={TARGETS['compile_max_s']:g}"] = bool(
            worst <= TARGETS["compile_max_s"]
        )
    if "hiv" in doc["domains"]:
        r = doc["domains"]["hiv"]
        out[f"hiv.DPT_s<={TARGETS['hiv_dpt_first_episode_max_s']:g}"] = bool(
            r["DPT_s"] <= TARGETS["hiv_dpt_first_episode_max_s"]
        )
        hundred = r["scaling"]["DPT"].get("100")
        out[f"hiv.DPT_100_instances_s<={TARGETS['hiv_dpt_100_instances_max_s']:g}"] = (
            None
            if hundred is None
            else bool(hundred["total_s"] <= TARGETS["hiv_dpt_100_instances_max_s"])
        )
    return out


def _sum_text(entry: dict[str, Any], prefix: str, rest_is: str) -> str:
    """``SUM (P% of the whole), rest R (what)``; no rest where the pieces exceed the whole."""
    total, share = entry[f"{prefix}parts_sum_s"], entry[f"{prefix}parts_over_total"]
    text = f"{total:.3g}" + ("" if share is None else f" ({100 * share:.0f}% of the whole)")
    rest = entry.get(f"{prefix}rest_s")
    if rest is None:
        return text + ", more than the whole: no rest derived"
    return text + f", rest {rest:.3g} ({rest_is})"


def format_table(doc: dict[str, Any]) -> str:
    """The printed report: Table 1 beside ours, the breakdown, scaling and compile times."""
    lines = [
        "First episode on a new instance, seconds after compilation (median of "
        f"{doc['repeats']}, HiP-MDP {doc['hipmdp_repeats']}); {doc['machine']['cpu_count']} "
        "CPU(s), "
        f"backend {doc['machine']['jax_backend']}" + (", QUICK budgets" if doc["quick"] else ""),
        "",
        "| domain | DPT | HiP-MDP | PCA | HiP-MDP/DPT | HiP-MDP sim. episodes | "
        "paper DPT | paper HiP-MDP | paper PCA |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for d, r in doc["domains"].items():
        lines.append(
            f"| {d} | {r['DPT_s']:.3g} | {r['HiP-MDP_s']:.3g} | {r['PCA_s']:.3g} | "
            f"{r['HiP-MDP_over_DPT']:.1f}x | {r['schedule']['hipmdp_simulated_episodes']} | "
            f"{PAPER['DPT']} | {PAPER['HiP-MDP']} | {PAPER['PCA']} |"
        )
    lines += ["", PAPER_NOTE, "", "Where the time goes (seconds per first episode):", ""]
    for d, r in doc["domains"].items():
        b = r["breakdown"]
        dp, hp = b["DPT"], b["HiP-MDP"]
        lines.append(
            f"- {d}: DPT {dp['total_s']:.3g}; pieces timed alone: latent inference "
            f"{dp['latent_inference_s']:.3g} ({dp['num_updates']} x refit_latent) + acting "
            f"{dp['acting_s']:.3g} + environment {dp['environment_s']:.3g} = "
            + _sum_text(dp, "", "scan and buffer")
        )
        lines.append(
            f"  HiP-MDP {hp['total_s']:.3g}; pieces timed alone: {hp['num_plans']} plans x "
            f"{hp['plan_s_per_plan']:.3g} = {hp['planning_s']:.3g} + latent inference "
            f"{hp['latent_inference_s']:.3g} = " + _sum_text(hp, "", "acting, environment, buffer")
        )
        lines.append(
            f"  one plan {hp['plan_s_per_plan']:.3g}; pieces timed alone: BNN rollouts "
            f"{hp['bnn_rollouts_s_per_plan']:.3g} + {hp['ddqn_updates_per_plan']} DDQN updates "
            f"{hp['ddqn_updates_s_per_plan']:.3g} = "
            + _sum_text(hp, "plan_", "buffer writes, masking")
        )
    lines += ["", "Adapting to n new instances at once (vmapped): total s (per instance s)", ""]
    sizes = sorted({int(n) for r in doc["domains"].values() for n in r["scaling"]["DPT"]})
    lines.append("| domain | method | " + " | ".join(f"n={n}" for n in sizes) + " |")
    lines.append("|---|---|" + "---|" * len(sizes))
    for d, r in doc["domains"].items():
        for m, per in r["scaling"].items():
            cells = [
                f"{per[str(n)]['total_s']:.3g} ({per[str(n)]['per_instance_s']:.2g})"
                if str(n) in per
                else "-"
                for n in sizes
            ]
            lines.append(f"| {d} | {m} | " + " | ".join(cells) + " |")
    lines += ["", "Compile seconds (largest first):", ""]
    for d, r in doc["domains"].items():
        top = sorted(r["compile_s"].items(), key=lambda kv: -kv[1])
        lines.append(f"- {d}: " + ", ".join(f"{k} {v:.1f}" for k, v in top[:4]))
    lines += ["", "Targets: " + ", ".join(f"{k}: {v}" for k, v in doc["targets"].items())]
    for d, r in doc["domains"].items():
        if r["artifacts"].get("note"):
            lines.append(f"Note ({d}): {r['artifacts']['note']}")
        if r["artifacts"]["trained_stages"]:
            lines.append(
                f"Note ({d}): trained {r['artifacts']['trained_stages']} with "
                f"{r['artifacts']['budget']} budgets for this run"
            )
    if doc["quick"]:
        lines.append(
            "Note: --quick lowers the HiP-MDP simulated episodes per plan (original: "
            f"{HIPMDP_ORIGINAL_EPISODES}) and every other budget; the ratio is not the default one."
        )
    return "\n".join(lines)


def run(argv: Sequence[str] | None = None) -> dict[str, Any]:
    """Run the benchmark; write the JSON to ``--out`` and return it."""
    args = parse_args(argv)
    load_start = machine()["load_average_1_5_15"]
    started = time.perf_counter()
    domains = {}
    for name in args.domains:
        log = lambda msg, name=name: print(f"[{name}] {msg}", flush=True)  # noqa: E731
        domains[name] = run_domain(name, args, log)
    m = machine()
    m["load_average_at_start"] = load_start
    m["note"] = (
        "a shared machine: other processes (tests, trainings) may have run concurrently; see the "
        "load averages"
    )
    doc: dict[str, Any] = {
        "domains": domains,
        "quick": bool(args.quick),
        "repeats": args.repeats,
        "hipmdp_repeats": args.hipmdp_repeats,
        "seed": args.seed,
        "machine": m,
        "versions": versions(),
        "paper": {"table1_s": PAPER, "note": PAPER_NOTE},
        "command": "python -m benchmarks.dpt_vs_hipmdp "
        + " ".join(sys.argv[1:] if argv is None else argv),
        "total_s": time.perf_counter() - started,
    }
    doc["targets"] = check_targets(doc)
    atomic_write_json(args.out, doc)
    print(format_table(doc), flush=True)
    print(f"wrote {args.out}", flush=True)
    return doc


def main(argv: Sequence[str] | None = None) -> int:
    """CLI entry point: 0, or 2 with one line on stderr for a user error."""
    try:
        run(argv)
    except BenchmarkError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
