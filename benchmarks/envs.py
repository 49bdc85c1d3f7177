"""Environment throughput: JAX (jit + vmap) against the original numerical peers.

    python -m benchmarks.envs [--quick] [--sizes 1,100,1000] [--out FILE]

Design notes: docs/design_notes/benchmarks.md#benchmarksenvspy
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks import timing
from dpt_jax.envs import acrobot, hiv
from dpt_jax.envs.core import Environment
from experiments import cli, shutdown


def random_decisions(env: Environment, num_steps: int) -> Callable:
    """``(keys, params) -> total reward`` per instance: ``num_steps`` random decisions each,
    a finished episode restarted in place (every decision a real transition), vmapped."""

    def one(key, params):
        reset_key, key = jax.random.split(key)

        def body(carry, k):
            state, total = carry
            action_key, step_key = jax.random.split(k)
            action = jax.random.randint(action_key, (), 0, env.num_actions)
            _, state, reward, terminated, truncated, _ = env.step(step_key, state, action, params)
            fresh = env.reset(step_key, params)[1]
            state = jax.tree_util.tree_map(
                lambda a, b: jnp.where(terminated | truncated, a, b), fresh, state)
            return (state, total + reward), None

        init = (env.reset(reset_key, params)[1], jnp.float32(0))
        return jax.lax.scan(body, init, jax.random.split(key, num_steps))[0][1]

    return jax.vmap(one)


def hiv_scipy(num_decisions: int) -> float:
    """Seconds of the original code's integrator: scipy vode BDF, one call per decision."""
    from scipy.integrate import ode

    p = {name: float(getattr(hiv.HIVParams(), name)) for name in hiv.PARAM_NAMES}

    def rhs(_t, x, eps1, eps2):
        t1, t2, t1s, t2s, v, e = x
        i = t1s + t2s
        inf1, inf2 = (1 - eps1) * p["k1"] * v * t1, (1 - p["f"] * eps1) * p["k2"] * v * t2
        return [
            p["lambda1"] - p["d1"] * t1 - inf1,
            p["lambda2"] - p["d2"] * t2 - inf2,
            inf1 - p["delta"] * t1s - p["m1"] * e * t1s,
            inf2 - p["delta"] * t2s - p["m2"] * e * t2s,
            (1 - eps2) * p["NT"] * p["delta"] * i - p["c"] * v
            - (p["rho1"] * inf1 + p["rho2"] * inf2),
            p["lambdaE"] + p["bE"] * i / (i + p["Kb"]) * e - p["dE"] * i / (i + p["Kd"]) * e
            - p["deltaE"] * e,
        ]

    solver = ode(rhs).set_integrator("vode", method="bdf", nsteps=10000)
    actions = np.random.default_rng(0).integers(4, size=num_decisions)
    start, x = time.perf_counter(), None
    for step, a in enumerate(actions):
        x = np.asarray(hiv.UNHEALTHY, np.float64) if step % 200 == 0 else x
        solver.set_initial_value(x, 0.0).set_f_params(*np.asarray(hiv.ACTIONS[a], np.float64))
        x = solver.integrate(hiv.DECISION_DAYS)
    return time.perf_counter() - start


def acrobot_gym(num_decisions: int) -> float:
    """Seconds of Gymnasium's numpy Acrobot-v1 (unwrapped), random actions, reset when done."""
    import gymnasium

    env = gymnasium.make("Acrobot-v1").unwrapped
    env.reset(seed=0)
    actions = np.random.default_rng(0).integers(0, 3, num_decisions)
    start = time.perf_counter()
    for a in actions:
        if env.step(int(a))[2]:
            env.reset()
    return time.perf_counter() - start


def run(args: Any) -> dict[str, Any]:
    """Each family's peer, then its JAX environments at every size; one row each."""
    q = args.quick
    families = {  # name: (JAX environments, decisions per instance, peer name, peer, decisions)
        "hiv": ({f"jax etdrk4 (default), {hiv.NUM_SUBSTEPS} steps": hiv.HIV(),
                 f"jax rk4, {hiv.RK4_SUBSTEPS} steps": hiv.HIV(integrator="rk4")},
                10 if q else 50, "scipy vode BDF", hiv_scipy, 40 if q else 400),
        "acrobot": ({"jax": acrobot.Acrobot()}, 100 if q else 1000,
                    "gymnasium Acrobot-v1 (numpy)", acrobot_gym, 2000 if q else 20000),
    }
    repeats, rows = 1 if q else 3, []
    for family, (envs, steps, peer_name, peer, peer_n) in families.items():
        seconds = peer(peer_n)
        peer_rate = peer_n / seconds
        rows.append({"family": family, "impl": peer_name, "instances": 1, "compile_s": None,
                     "run_s": seconds, "decisions_per_s": peer_rate, "speedup": 1.0})
        for impl, env in envs.items():
            for n in args.sizes:
                params = env.sample_params(jax.random.key(0), n)
                sets = [(jax.random.split(jax.random.key(2 + r), n), params)
                        for r in range(repeats)]
                r = timing.timed(random_decisions(env, steps), sets)
                rate = n * steps / r["median_s"]
                rows.append({"family": family, "impl": impl, "instances": n,
                             "compile_s": r["compile_s"], "run_s": r["median_s"],
                             "decisions_per_s": rate, "speedup": rate / peer_rate})
    return {"repeats": repeats, "rows": rows}


def main(argv: Sequence[str] | None = None) -> int:
    """The command line."""
    return timing.main("envs", __doc__, argv, run, lambda p: p.add_argument(
        "--sizes", type=cli.int_list(1), default=[1, 100, 1000],
        help="comma-separated numbers of vmapped instances"))


if __name__ == "__main__":
    shutdown.run_cli(main)
