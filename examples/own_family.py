"""A HiP-MDP family of your own, end to end: a 1-D point mass whose mass and friction vary.

    python examples/own_family.py [--quick]
"""

import sys

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from dpt_jax.envs.core import Environment
from dpt_jax.learn.bnn import BNNConfig
from dpt_jax.learn.ddqn import DDQNConfig
from dpt_jax.learn.policy import PolicyConfig
from dpt_jax.transfer.config import TransferConfig
from dpt_jax.transfer.families import make_domain
from dpt_jax.transfer.pipeline import run

GOAL, DT = 1.0, 0.1  # the goal position; seconds per decision


@struct.dataclass
class PointMassParams:
    """One instance's hidden parameters; every field is a leaf, so a leading axis batches them."""

    mass: jax.Array
    friction: jax.Array


class PointMass(Environment):
    """Push a mass along a line (force -1, 0 or +1) to x = 1 and keep it there, for 50 steps."""

    name, num_actions, obs_dim, max_steps = "pointmass", 3, 2, 50

    @property
    def default_params(self) -> PointMassParams:
        return PointMassParams(mass=jnp.float32(1.0), friction=jnp.float32(0.5))

    def sample_params(self, key: jax.Array, n: int) -> PointMassParams:
        """The prior: mass and friction each nominal * exp(N(0, 0.5^2))."""
        scale = jnp.exp(0.5 * jax.random.normal(key, (2, n)))
        return PointMassParams(mass=1.0 * scale[0], friction=0.5 * scale[1])

    def presets(self) -> PointMassParams:
        return self.sample_params(jax.random.key(0), 8)

    @property
    def spec(self) -> dict:  # what defines the dynamics besides params; enters checkpoint keys
        return {"name": self.name, "dt": DT, "goal": GOAL}

    def reset(self, key: jax.Array, params: PointMassParams):
        x = jax.random.uniform(key, (), minval=-0.1, maxval=0.1)
        state = jnp.stack([x, 0.0])  # position and velocity, observed as they are
        return state, state

    def step(self, key: jax.Array, state: jax.Array, action: jax.Array, params: PointMassParams):
        force = action.astype(jnp.float32) - 1.0
        v = state[1] + DT * (force - params.friction * state[1]) / params.mass
        nxt = jnp.stack([state[0] + DT * v, v])
        reward, terminated = self.model_reward(state, action, nxt)
        info = {"fault": ~jnp.all(jnp.isfinite(nxt))}
        return nxt, nxt, reward, terminated, jnp.asarray(False), info

    def model_reward(self, obs: jax.Array, action: jax.Array, next_obs: jax.Array):
        """Reward and termination from observations (HiP-MDP scores its simulations with it)."""
        return -jnp.abs(next_obs[0] - GOAL), jnp.asarray(False)


def config(quick: bool) -> TransferConfig:
    """Budgets of both phases; ``quick``: a smoke test (a minute or two, mostly compiling)."""
    n = 1 if quick else 10  # scales every budget
    return TransferConfig(
        ddqn=DDQNConfig(hidden=(64, 64), num_episodes=20 * n, eps_decay=0.98),
        bnn=BNNConfig(num_samples=10, num_alternations=2 * n, latent_dim=2),
        policy=PolicyConfig(num_steps=300 * n),
        expert_rollout_episodes=2 * n,
        dagger_rounds=0 if quick else 3,  # relabelling rounds (DAgger) after the first fit
        update_every=5,
        max_updates=10,
        infer_steps=20,
        hipmdp_ddqn=DDQNConfig(hidden=(64, 64), num_episodes=n, buffer_capacity=2_000),
        hipmdp_model_samples=5,
        num_runs=1 if quick else 5,
    )


def main(quick: bool) -> dict:
    """Algorithm 1 on the point-mass family; prints and returns the results document."""
    env = PointMass()
    domain = make_domain(env, 8, 2 if quick else 10)  # the 8 presets; prior draws to test on
    doc = run(domain, config(quick), seed=0)  # cache=StageCache(dir) checkpoints and resumes
    for method, entry in doc["methods"].items():
        print(f"{method:8} mean first-episode return {np.mean(entry['returns']):8.2f}")
    names = [t["name"] for t in doc["test_instances"]]
    for name, e in {**doc["scores"]["methods"], **doc["scores"]["paired"]}.items():
        score = "-" if e["mean"] is None else f"{e['mean']:.3f} [{e['lo']:.3f}, {e['hi']:.3f}]"
        missing = {n for n, v in zip(names, e["per_instance"], strict=True) if v is None}
        if missing:
            why = missing <= set(doc["scores"]["undefined"])  # else: no finite return there
            why = "nothing beat random" if why else "nothing beat random or no finite return"
            score += f" ({len(missing)} of {len(names)} instances undefined: {why})"
        print(f"{name:14} score {score}")
    return doc


if __name__ == "__main__":
    main("--quick" in sys.argv)
