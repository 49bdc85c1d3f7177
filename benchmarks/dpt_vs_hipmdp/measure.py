"""The timings of one domain: the methods' first episodes (DPT, PCA, HiP-MDP, robust),
DPT's and HiP-MDP's pieces (each method's round-robin with its whole episode) and DPT's and PCA's
vmapped scaling."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import jax

from benchmarks.dpt_vs_hipmdp.artifacts import Prepared
from benchmarks.dpt_vs_hipmdp.pieces import HipmdpPieces, dpt_pieces, pi_episode, seen_masks
from benchmarks.timing import timed, timed_together
from dpt_jax.transfer import methods
from dpt_jax.transfer.episode import schedule_blocks, seen_capacity

SCALING_SEED = 20185
"""Seed of the new instances drawn for the scaling runs."""
WHOLE = ("DPT", "PCA", "HiP-MDP", "robust")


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


def episode_fn(p: Prepared, method: str) -> Callable:
    """``method``'s ``episode(artifacts, key, params)`` (one object per settings)."""
    c, d = p.config, p.domain
    return methods.episode_fn(
        method, d.env, c.eval, c.batch.bnn, c.oracle.ddqn(c.batch.ddqn), d.model_reward
    )


def episode(p: Prepared, method: str) -> Callable:
    """The jitted :func:`episode_fn` of ``method``."""
    return methods.jitted(episode_fn(p, method))


def blocks_of(p: Prepared) -> int:
    """The schedule's number of ``w_b`` updates in the first episode."""
    return schedule_blocks(p.domain.env.max_steps, p.config.eval.update_every,
                           p.config.eval.max_updates)[0]


def _dpt(p: Prepared, keys: Sequence[jax.Array], params: Any) -> tuple[dict, dict, dict]:
    """DPT's whole episode and its pieces, round-robin; PCA's episode alone."""
    art, every, blocks = p.artifacts, p.config.eval.update_every, blocks_of(p)
    traj = pi_episode(p.domain.env, art, keys[0], params)
    rows = seen_capacity(blocks, every)  # the episode's buffer: what the schedule can fill
    masks = seen_masks((traj.valid & ~traj.fault)[:rows], every, max(blocks, 1))
    seen = (traj.obs[:rows], traj.action[:rows], traj.next_obs[:rows], masks)
    piece = dpt_pieces(p.domain.env, p.config, params)
    entries = {"DPT": (episode(p, "DPT"), [(art, k, params) for k in keys])}
    if blocks > 0:
        entries["latent_inference"] = (piece["latent_inference"], [(art, k, *seen) for k in keys])
    entries["acting"] = (piece["acting"], [(art, k, traj.obs) for k in keys])
    entries["environment"] = (piece["environment"], [(k, traj.action) for k in keys])
    r = timed_together(entries)
    whole = {"DPT": r.pop("DPT")}
    for name in ("PCA", "robust"):  # each alone: no pieces to interleave with
        whole[name] = timed(episode(p, name), [(art, k, params) for k in keys])
    out: dict[str, Any] = {"num_updates": blocks, "infer_steps": p.config.eval.infer_steps}
    out["total_s"] = whole["DPT"]["median_s"]
    names = ("latent_inference", "acting", "environment")
    for name in names:
        out[f"{name}_s"] = r[name]["median_s"] if name in r else 0.0
    out.update(account(out["total_s"], {n: out[f"{n}_s"] for n in names}))
    return whole, out, r


def _hipmdp(p: Prepared, keys: Sequence[jax.Array], params: Any, inference_s: float):
    """HiP-MDP's whole episode, one plan and the plan's pieces, round-robin."""
    art, blocks, h = p.artifacts, blocks_of(p), HipmdpPieces(p.domain, p.config)
    q0 = h.init(art, keys[0])
    filled = jax.jit(h.plan)(art, q0, keys[0])
    r = timed_together({
        "HiP-MDP": (episode(p, "HiP-MDP"), [(art, k, params) for k in keys]),
        "plan": (h.plan, [(art, q0, k) for k in keys]),
        "bnn_rollouts": (h.bnn_rollouts, [(art, q0.online_params, k) for k in keys]),
        "ddqn_updates": (h.ddqn_updates, [(art, filled, k) for k in keys]),
    })
    whole = r.pop("HiP-MDP")
    plan_s, roll_s, upd_s = (r[n]["median_s"] for n in ("plan", "bnn_rollouts", "ddqn_updates"))
    plans, _ = methods.hipmdp_cost(p.domain.env, p.config.eval)  # blocks + 1
    out = {
        "num_updates": blocks,
        "num_plans": plans,
        "simulated_episodes_per_plan": h.episodes,
        "ddqn_updates_per_plan": h.num_updates,
        "plan_s_per_plan": plan_s,
        "bnn_rollouts_s_per_plan": roll_s,
        "ddqn_updates_s_per_plan": upd_s,
        "planning_s": plans * plan_s,
        "bnn_rollouts_s": plans * roll_s,
        "ddqn_updates_s": plans * upd_s,
        "latent_inference_s": inference_s,
        "total_s": whole["median_s"],
    }
    out.update(account(out["total_s"], {"planning": out["planning_s"],
                                        "latent_inference": inference_s}))
    out.update(account(plan_s, {"rollouts": roll_s, "ddqn": upd_s}, prefix="plan_"))
    return whole, out, r


def measure(p: Prepared, keys, hip_keys) -> tuple[dict[str, Any], dict[str, Any]]:
    """``(whole, breakdown)``: the three methods' first episodes on the first test instance and
    DPT's and HiP-MDP's pieces (see the package doc)."""
    params = p.domain.test_instance(0)
    whole, dpt, dpt_r = _dpt(p, keys, params)
    whole["HiP-MDP"], hip, hip_r = _hipmdp(p, hip_keys, params, dpt["latent_inference_s"])
    compile_s = {m: whole[m]["compile_s"] for m in WHOLE}
    compile_s.update({f"DPT.{n}": r["compile_s"] for n, r in dpt_r.items()})
    compile_s.update({f"HiP-MDP.{n}": r["compile_s"] for n, r in hip_r.items()})
    return {m: whole[m] for m in WHOLE}, {"DPT": dpt, "HiP-MDP": hip, "compile_s": compile_s}


def scaling(p: Prepared, sizes: Sequence[int], repeats: int) -> dict[str, Any]:
    """DPT and PCA adapting to ``n`` new instances at once (vmapped), for each ``n`` in sizes."""
    env, out = p.domain.env, {}
    for name in ("DPT", "PCA"):
        fn = methods.vmapped(episode_fn(p, name))
        per: dict[str, Any] = {}
        for n in sizes:
            key = jax.random.fold_in(jax.random.key(SCALING_SEED), n)
            params_key, run_key = jax.random.split(key)
            params = env.sample_params(params_key, n)
            sets = [(p.artifacts, jax.random.split(k, n), params)
                    for k in jax.random.split(run_key, repeats)]
            r = timed(fn, sets)
            per[str(n)] = {
                "total_s": r["median_s"],
                "per_instance_s": r["median_s"] / n,
                "compile_s": r["compile_s"],
                "runs_s": r["runs_s"],
            }
        out[name] = per
    return out
