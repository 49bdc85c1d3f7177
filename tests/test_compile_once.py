"""Trained weights are arguments of the test-phase episodes, not constants: one compiled episode
serves every seed's artifacts of the same shapes (the --seeds runs compile each method once)."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import pytest
from flax import struct

from dpt_jax import compile_cache
from dpt_jax.envs.core import batch_rollout, stack_trees
from dpt_jax.learn import bnn, policy
from dpt_jax.learn.bnn import BNNConfig
from dpt_jax.learn.ddqn import DDQNConfig
from dpt_jax.learn.policy import PolicyConfig
from dpt_jax.transfer import methods
from dpt_jax.transfer.config import EvalConfig
from dpt_jax.transfer.families import navigation_domain

BNN = BNNConfig(hidden=(8,), latent_dim=2, num_samples=2)
EVAL = EvalConfig(update_every=5, max_updates=2, infer_steps=2)


@struct.dataclass
class _Distill:
    policy_state: object


@struct.dataclass
class _Art:  # the fields of BatchArtifacts that DPT reads
    bnn_state: object
    distill: _Distill


def _artifacts(domain, seed: int) -> _Art:
    """Untrained artifacts (numerics, not quality) of one 'seed'."""
    env = domain.env
    key = jax.random.key(seed)
    pol_key, roll_key, bnn_key = jax.random.split(key, 3)
    rand = lambda k, obs: jax.random.randint(k, (), 0, env.num_actions)  # noqa: E731
    traj = batch_rollout(env, rand, jax.random.split(roll_key, 2), domain.train_params)
    state = bnn.init(bnn_key, BNN, bnn.TransitionData.from_trajectory(traj), env.num_actions, 2)
    inputs = jnp.zeros((4, env.obs_dim + BNN.latent_dim))
    members = stack_trees([policy.init(pol_key, PolicyConfig(hidden=(8,)), inputs,
                                        env.num_actions, latent_dim=BNN.latent_dim)])
    return _Art(bnn_state=state, distill=_Distill(policy_state=members))


@pytest.mark.pipeline
def test_one_compiled_dpt_episode_serves_every_seed():
    domain = navigation_domain()
    fn = methods.episode_fn("DPT", domain.env, EVAL, BNN, DDQNConfig(), domain.model_reward)
    # equal settings built anew give the same function (its compilations are shared)
    again = methods.episode_fn("DPT", domain.env, EvalConfig(update_every=5, max_updates=2,
                                                             infer_steps=2),
                               BNNConfig(hidden=(8,), latent_dim=2, num_samples=2),
                               DDQNConfig(), domain.model_reward)
    assert again is fn
    traces = []

    def episode(art, key, params):
        traces.append(1)
        return fn(art, key, params)

    jitted = jax.jit(episode)
    key, params = jax.random.key(1), domain.test_instance(0)
    returns = []
    for seed in range(3):
        art = _artifacts(domain, seed)
        exe, compile_s = compile_cache.executable(jitted, art, key, params)
        assert (compile_s > 0) == (seed == 0), (seed, compile_s)  # compiled for the first only
        returns.append(float(exe(art, key, params).episode_return))
        assert float(jitted(art, key, params).episode_return) == returns[-1]
        if seed == 0:
            first = len(traces)
    assert len(traces) == first  # the other seeds' weights traced nothing again
    assert len(set(returns)) > 1  # the weights really are inputs: other weights, other episodes


def test_equal_environments_built_apart_share_every_compile():
    """Environments hash by value: two built apart are one key of every compile cache, so two
    separately built equal domains compile each function once; other settings stay apart."""
    from dpt_jax.envs import hiv, navigation
    from dpt_jax.transfer.families import make_domain

    a, b = navigation.Navigation(), navigation.Navigation()
    assert a is not b and a == b and hash(a) == hash(b)
    assert hiv.HIV() == hiv.HIV() and hiv.HIV() != hiv.HIV(integrator="rk4")
    assert a != hiv.HIV()
    first = make_domain(a, a.presets(), a.presets(), model_reward=navigation_domain().model_reward)
    second = make_domain(b, b.presets(), b.presets(), model_reward=first.model_reward)
    fns = [methods.episode_fn("DPT", d.env, EVAL, BNN, DDQNConfig(), d.model_reward)
           for d in (first, second)]
    assert fns[0] is fns[1]
    traces = []

    @functools.partial(jax.jit, static_argnums=0)
    def reset(env, key, params):
        traces.append(env)
        return env.reset(key, params)[0]

    for d in (first, second):
        reset(d.env, jax.random.key(0), d.test_instance(0))
    assert len(traces) == 1  # the second domain's equal env hit the first one's compile


def test_equal_gymnax_families_are_one_environment_by_value():
    """A gymnax family is identified by its spec, for compiling and for stage keys alike."""
    from dpt_jax.artifacts import config_key
    from dpt_jax.envs.gymnax_adapter import GymnaxFamily

    a = GymnaxFamily("CartPole-v1", vary={"length": 0.1})
    b = GymnaxFamily("CartPole-v1", vary={"length": 0.1})
    c = GymnaxFamily("CartPole-v1", vary={"length": 0.2})
    assert a is not b and a == b and hash(a) == hash(b) and config_key(a) == config_key(b)
    assert a != c and config_key(a) != config_key(c)


def test_builders_share_equal_arguments_and_clear_forgets_everything():
    """One cache: a builder runs once for equal arguments built apart, and ``clear`` makes the
    next builder call, the next executable and a static-argument jit compile again (in a child
    process: ``clear`` would make this worker's later tests compile everything again)."""
    import subprocess
    import sys

    code = """
import functools
import jax, numpy as np
from dpt_jax import compile_cache
from dpt_jax.envs import navigation

built = []

@compile_cache.builder
def build(env):
    built.append(env)
    return jax.jit(lambda x: x + 1)

traced = []

@functools.partial(jax.jit, static_argnames=("n",))
def static(x, n):
    traced.append(n)
    return x * n

first = build(navigation.Navigation())
assert compile_cache.executable(f0 := jax.jit(lambda x: x * 2), np.ones(4, np.float32))[1] > 0
assert compile_cache.executable(f0, np.ones(3, np.float32))[1] > 0  # another shape: compiled
assert build(navigation.Navigation()) is first and len(built) == 1
f = jax.jit(lambda x: x - 1)
_, compile_s = compile_cache.executable(f, np.ones(5, np.float32))
assert compile_s > 0 and compile_cache.executable(f, np.ones(5, np.float32))[1] == 0.0
static(np.ones(2), n=3); static(np.ones(2), n=3)
assert traced == [3]
compile_cache.clear()
assert build(navigation.Navigation()) is not first and len(built) == 2
assert compile_cache.executable(f, np.ones(5, np.float32))[1] > 0
static(np.ones(2), n=3)
assert traced == [3, 3]  # a module-level jit with a static argument is forgotten too
print("ok")
"""
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0 and proc.stdout.strip() == "ok", proc.stderr[-2000:]
