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
from dpt_jax.transfer.config import BatchConfig, EvalConfig, TransferConfig
from dpt_jax.transfer.evaluate import score
from dpt_jax.transfer.families import make_domain
from dpt_jax.transfer.pipeline import RunResult, run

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


CONFIG = TransferConfig(
    batch=BatchConfig(
        ddqn=DDQNConfig(hidden=(64, 64), num_episodes=200, eps_decay=0.98),
        bnn=BNNConfig(num_samples=10, num_alternations=20, latent_dim=2),
        policy=PolicyConfig(num_steps=3000),
        expert_rollout_episodes=20,
        dagger_rounds=3,  # relabelling rounds (DAgger) after the first fit
    ),
    eval=EvalConfig(
        update_every=5, max_updates=10, infer_steps=20, hipmdp_model_samples=5,
        hipmdp_ddqn=DDQNConfig(hidden=(64, 64), num_episodes=10, buffer_capacity=2_000),
    ),
)
"""Budgets of both phases (``CONFIG.quick()``: every budget capped, a smoke test of a minute)."""


def main(quick: bool) -> RunResult:
    """Algorithm 1 on the point-mass family; prints the scores and returns the run."""
    env = PointMass()
    domain = make_domain(env, 8, 2 if quick else 10)  # the 8 presets; prior draws to test on
    config = CONFIG.quick().replace(**{"eval.num_runs": 1}) if quick else CONFIG
    # cache=StageCache(dir) checkpoints and resumes; --quick: experts that need not learn
    out = run(domain, config, seed=0, force=quick)
    for method, res in out.default.methods.items():
        print(f"{method:8} mean first-episode return {np.mean(res.returns):8.2f}")
    scores, names = score(domain, out.default), domain.test_names
    for name, e in {**scores.methods, **scores.paired}.items():
        value = "-" if e.mean is None else f"{e.mean:.3f} [{e.lo:.3f}, {e.hi:.3f}]"
        missing = {n for n, v in zip(names, e.per_instance, strict=True) if v is None}
        if missing:
            why = missing <= set(scores.undefined)  # else: no finite return there
            why = "nothing beat random" if why else "nothing beat random or no finite return"
            value += f" ({len(missing)} of {len(names)} instances undefined: {why})"
        print(f"{name:14} score {value}")
    return out  # out.artifacts: the trained pi(s, w), BNN and experts


if __name__ == "__main__":
    main("--quick" in sys.argv)
