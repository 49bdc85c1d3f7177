"""Double-DQN throughput: minibatch updates per second, 1 and 10 vmapped instances.

Design notes: docs/design_notes/benchmarks.md#benchmarkslearners_ddqnpy
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from benchmarks.timing import compile_and_time
from dpt_jax.envs.core import Environment
from dpt_jax.learn.ddqn import DDQNConfig, make_train


@struct.dataclass
class _NoParams:
    scale: jax.Array


@struct.dataclass
class _State:
    t: jax.Array


class SyntheticEnv(Environment):
    """Random 6-d observations and rewards, 4 actions, 200 steps, truncated at the end."""

    name = "synthetic"
    num_actions = 4
    obs_dim = 6
    max_steps = 200

    @property
    def default_params(self) -> _NoParams:
        return _NoParams(scale=jnp.float32(1.0))

    def reset(self, key, params):
        return jax.random.normal(key, (self.obs_dim,)), _State(t=jnp.int32(0))

    def step(self, key, state, action, params):
        k1, k2 = jax.random.split(key)
        obs = params.scale * jax.random.normal(k1, (self.obs_dim,))
        reward = jax.random.normal(k2) + action
        t = state.t + 1
        fault = jnp.asarray(False)
        return obs, _State(t=t), reward, jnp.asarray(False), t >= self.max_steps, {"fault": fault}


def _filled_states(trainer, config: DDQNConfig, env: SyntheticEnv, n: int, key: jax.Array):
    def one(k):
        k_init, k_obs, k_act, k_rew = jax.random.split(k, 4)
        s = trainer.init(k_init, env.default_params)
        c, d = config.buffer_capacity, env.obs_dim
        buf = s.buffer.replace(
            obs=jax.random.normal(k_obs, (c, d)),
            next_obs=jax.random.normal(k_obs, (c, d))[::-1],
            action=jax.random.randint(k_act, (c,), 0, env.num_actions),
            reward=jax.random.normal(k_rew, (c,)),
            size=jnp.int32(c),
        )
        return s.replace(buffer=buf)

    return jax.jit(jax.vmap(one))(jax.random.split(key, n))


def _bench_instances(trainer, config, env, n: int, num_updates: int, episodes: int, repeats: int):
    norm = jnp.asarray([0.0, 1.0])
    states = _filled_states(trainer, config, env, n, jax.random.PRNGKey(n))
    keys = jax.random.split(jax.random.PRNGKey(100 + n), n)
    params = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (n,)), env.default_params)
    norms = jnp.tile(norm, (n, 1))

    def one(state, key):
        body = lambda s, k: trainer.update(s, k, norm)  # noqa: E731
        return jax.lax.scan(body, state, jax.random.split(key, num_updates))

    def run_episodes(states, keys):
        fn = lambda s, k, p, r: trainer.train_units(s, k, p, r, episodes)  # noqa: E731
        return jax.vmap(fn)(states, keys, params, norms)

    compile_s, run_s = compile_and_time(jax.vmap(one), states, keys, repeats=repeats)
    ep_compile_s, ep_run_s = compile_and_time(run_episodes, states, keys, repeats=repeats)
    return {
        "instances": n,
        "updates_per_run": num_updates,
        "compile_s": round(compile_s, 3),
        "run_s": round(run_s, 4),
        "updates_per_s_total": round(n * num_updates / run_s, 1),
        "updates_per_s_per_instance": round(num_updates / run_s, 1),
        "episode_compile_s": round(ep_compile_s, 3),
        "episode_s": round(ep_run_s / episodes, 4),
        "env_steps_per_s_total": round(n * episodes * env.max_steps / ep_run_s, 1),
    }


def bench_ddqn(quick: bool) -> dict:
    """Updates per second (and episode times) for 1 and 10 vmapped instances."""
    config = DDQNConfig()
    env = SyntheticEnv()
    trainer = make_train(config, env)
    num_updates, episodes, repeats = (200, 1, 3) if quick else (1000, 3, 5)
    rows = [
        _bench_instances(trainer, config, env, n, num_updates, episodes, repeats) for n in (1, 10)
    ]
    return {
        "name": "ddqn",
        "device": str(jax.devices()[0]),
        "config": {
            "hidden": list(config.hidden),
            "batch_size": config.batch_size,
            "obs_dim": env.obs_dim,
            "num_actions": env.num_actions,
            "buffer_capacity": config.buffer_capacity,
            "updates_per_episode": config.updates_per_block * env.max_steps // config.train_every,
        },
        "rows": rows,
    }


if __name__ == "__main__":
    import json
    import sys

    print(json.dumps(bench_ddqn("--quick" in sys.argv), indent=1))
