"""Environment throughput: JAX (jit + vmap) against the original numerical peers.

    python -m benchmarks.envs [--quick] [--out FILE]

Design notes: docs/design_notes/benchmarks.md#benchmarksenvspy
"""

from __future__ import annotations

import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks import timing
from dpt_jax.envs import acrobot, hiv
from dpt_jax.envs.core import Environment
from experiments import cli
from experiments.machine import versions

DEFAULT_OUT = Path("runs/benchmarks/envs.json")


def _jax_chunk(env: Environment, num_steps: int):
    """``(keys, params) -> total reward``: ``num_steps`` random decisions per instance."""

    def one(key, params):
        reset_key, key = jax.random.split(key)
        _, state0 = env.reset(reset_key, params)

        def body(carry, k):
            state, total = carry
            action_key, step_key = jax.random.split(k)
            action = jax.random.randint(action_key, (), 0, env.num_actions)
            _, state, reward, terminated, truncated, _ = env.step(step_key, state, action, params)
            # restart finished episodes in place so every decision is a real transition
            _, fresh = env.reset(step_key, params)
            done = terminated | truncated
            state = jax.tree_util.tree_map(lambda a, b: jnp.where(done, a, b), fresh, state)
            return (state, total + reward), None

        (_, total), _ = jax.lax.scan(
            body, (state0, jnp.float32(0)), jax.random.split(key, num_steps)
        )
        return total

    return jax.vmap(one)


def _batch_params(env: Environment, n: int) -> Any:
    return env.sample_params(jax.random.key(0), n)


def bench_jax(env: Environment, n: int, num_steps: int, repeats: int) -> dict[str, float]:
    """Decisions/s of ``n`` vmapped instances, and compile seconds."""
    params = _batch_params(env, n)
    sets = [(jax.random.split(jax.random.key(2 + r), n), params) for r in range(repeats)]
    r = timing.timed(_jax_chunk(env, num_steps), sets)
    return {
        "instances": n,
        "decisions_per_call": n * num_steps,
        "run_s": r["median_s"],
        "compile_s": r["compile_s"],
        "decisions_per_s": n * num_steps / r["median_s"],
    }


def bench_hiv_scipy(num_decisions: int) -> dict[str, float]:
    """The original code's integrator: scipy vode BDF, one ``integrate`` call per decision."""
    from scipy.integrate import ode

    p = {name: float(getattr(hiv.HIVParams(), name)) for name in hiv.PARAM_NAMES}
    actions = np.asarray(hiv.ACTIONS, np.float64)

    def rhs(_t, x, eps1, eps2):
        t1, t2, t1s, t2s, v, e = x
        i = t1s + t2s
        inf1 = (1 - eps1) * p["k1"] * v * t1
        inf2 = (1 - p["f"] * eps1) * p["k2"] * v * t2
        return [
            p["lambda1"] - p["d1"] * t1 - inf1,
            p["lambda2"] - p["d2"] * t2 - inf2,
            inf1 - p["delta"] * t1s - p["m1"] * e * t1s,
            inf2 - p["delta"] * t2s - p["m2"] * e * t2s,
            (1 - eps2) * p["NT"] * p["delta"] * i
            - p["c"] * v
            - (p["rho1"] * inf1 + p["rho2"] * inf2),
            p["lambdaE"]
            + p["bE"] * i / (i + p["Kb"]) * e
            - p["dE"] * i / (i + p["Kd"]) * e
            - p["deltaE"] * e,
        ]

    solver = ode(rhs).set_integrator("vode", method="bdf", nsteps=10000)
    rng = np.random.default_rng(0)
    x = np.asarray(hiv.UNHEALTHY, np.float64)
    t0 = time.perf_counter()
    for step in range(num_decisions):
        if step % 200 == 0:
            x = np.asarray(hiv.UNHEALTHY, np.float64)
        eps1, eps2 = actions[rng.integers(4)]
        solver.set_initial_value(x, 0.0).set_f_params(eps1, eps2)
        x = solver.integrate(hiv.DECISION_DAYS)
    elapsed = time.perf_counter() - t0
    return {
        "decisions": num_decisions,
        "run_s": elapsed,
        "decisions_per_s": num_decisions / elapsed,
    }


def bench_acrobot_gym(num_decisions: int) -> dict[str, float]:
    """Gymnasium's numpy Acrobot-v1 (unwrapped), random actions, reset on termination."""
    import gymnasium

    env = gymnasium.make("Acrobot-v1").unwrapped
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    actions = rng.integers(0, 3, num_decisions)
    t0 = time.perf_counter()
    for a in actions:
        _, _, terminated, _, _ = env.step(int(a))
        if terminated:
            env.reset()
    elapsed = time.perf_counter() - t0
    return {
        "decisions": num_decisions,
        "run_s": elapsed,
        "decisions_per_s": num_decisions / elapsed,
    }


def run(quick: bool, sizes: tuple[int, ...] = (1, 100, 1000)) -> dict[str, Any]:
    """All measurements as a JSON-ready dict (``sizes``: numbers of vmapped instances)."""
    hiv_steps = 10 if quick else 50
    acro_steps = 100 if quick else 1000
    repeats = 1 if quick else 3
    families = {
        "hiv": {
            "envs": {
                f"jax etdrk4 (default), {hiv.NUM_SUBSTEPS} steps": hiv.HIV(),
                f"jax rk4, {hiv.RK4_SUBSTEPS} steps": hiv.HIV(integrator="rk4"),
            },
            "steps": hiv_steps,
            "peer_name": "scipy.integrate.ode vode BDF (one call per 5-day decision)",
            "peer": lambda: bench_hiv_scipy(40 if quick else 400),
        },
        "acrobot": {
            "envs": {"jax": acrobot.Acrobot()},
            "steps": acro_steps,
            "peer_name": "gymnasium Acrobot-v1 (numpy, unwrapped)",
            "peer": lambda: bench_acrobot_gym(2000 if quick else 20000),
        },
    }
    results: dict[str, Any] = {}
    for name, fam in families.items():
        peer = fam["peer"]()
        rows = []
        for impl, env in fam["envs"].items():
            for n in sizes:
                row = {"impl": impl, **bench_jax(env, n, fam["steps"], repeats)}
                row["speedup_vs_peer"] = row["decisions_per_s"] / peer["decisions_per_s"]
                rows.append(row)
        results[name] = {"peer": {"name": fam["peer_name"], **peer}, "jax": rows}
    return {
        "benchmark": "envs",
        "quick": quick,
        "results": results,
        "machine": timing.machine_info(),
        "versions": versions(extra=("scipy",)),
        "settings": {
            "sizes": list(sizes),
            "hiv_substeps_per_decision": {"etdrk4": hiv.NUM_SUBSTEPS, "rk4": hiv.RK4_SUBSTEPS},
            "hiv_decisions_per_instance": hiv_steps,
            "acrobot_decisions_per_instance": acro_steps,
            "repeats": repeats,
        },
    }


def format_table(doc: dict[str, Any]) -> str:
    lines = [
        f"{'family':<8} {'impl':<44} {'inst':>5} {'decisions/s':>12} {'compile s':>9} "
        f"{'speedup':>8}"
    ]
    for name, res in doc["results"].items():
        peer = res["peer"]
        lines.append(f"{name:<8} {peer['name'][:44]:<44} {1:>5} {peer['decisions_per_s']:>12.4g}")
        for row in res["jax"]:
            lines.append(
                f"{name:<8} {row['impl'][:44]:<44} {row['instances']:>5} "
                f"{row['decisions_per_s']:>12.4g} {row['compile_s']:>9.2f} "
                f"{row['speedup_vs_peer']:>7.1f}x"
            )
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    """CLI entry point: 0, or 2 with one line on stderr for a user error."""
    p = timing.parser("python -m benchmarks.envs", __doc__.splitlines()[0], DEFAULT_OUT,
                      "seconds-long smoke run")
    p.add_argument("--sizes", type=cli.int_list(1), default=[1, 100, 1000],
                   help="comma-separated numbers of vmapped instances")
    return timing.command(p, argv, lambda a: run(a.quick, tuple(a.sizes)), format_table)


if __name__ == "__main__":
    sys.exit(main())
