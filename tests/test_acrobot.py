"""Acrobot family: parity with Gymnasium's Acrobot-v1, physical parameters, reward, protocol."""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from gymnasium.envs.classic_control.acrobot import AcrobotEnv

from dpt_jax.envs import acrobot
from dpt_jax.envs.core import index_tree, rollout
from dpt_jax.envs.presets import load_presets

ENV = acrobot.Acrobot()
CLIP = np.array([4 * np.pi, 9 * np.pi])
batched_dynamics = jax.jit(jax.vmap(acrobot.dynamics, in_axes=(None, 0, 0)))
DYN = jax.jit(acrobot.dynamics)
REWARD = jax.jit(acrobot.reward_and_done)
STEP = jax.jit(ENV.step)


def f32(params: acrobot.AcrobotParams) -> acrobot.AcrobotParams:
    """Strongly typed float32 leaves, so every jitted call below shares one compilation."""
    return jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.float32), params)


def dynamics64(params: acrobot.AcrobotParams, states: np.ndarray, actions: np.ndarray):
    """The JAX step evaluated in float64 (x64 enabled only inside this call)."""
    with jax.enable_x64(True):
        p64 = jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.float64), params)
        out = batched_dynamics(p64, jnp.asarray(states, jnp.float64), jnp.asarray(actions))
        assert out.dtype == jnp.float64
        return np.asarray(out)


def random_states(rng: np.random.Generator, n: int, near_clip: bool = False) -> np.ndarray:
    """Float32-representable states; ``near_clip`` puts both velocities at 90-100% of the clip."""
    angles = rng.uniform(-np.pi, np.pi, (n, 2))
    if near_clip:
        frac = rng.choice([-1.0, 1.0], (n, 2)) * rng.uniform(0.9, 1.0, (n, 2))
    else:
        frac = rng.uniform(-1.0, 1.0, (n, 2))
    return np.concatenate([angles, frac * CLIP], axis=1).astype(np.float32)


def gym_step(states: np.ndarray, actions: np.ndarray, gym_env: AcrobotEnv | None = None):
    """Gymnasium's numpy Acrobot step from each state (float64)."""
    env = gym_env if gym_env is not None else AcrobotEnv()
    env.reset(seed=0)
    out = []
    for s, a in zip(states, actions, strict=True):
        env.state = np.asarray(s, dtype=np.float64).copy()
        env.step(int(a))
        out.append(np.asarray(env.state, dtype=np.float64))
    return np.stack(out)


def state_error(ours: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """Per-state max abs error; angles compared modulo 2 pi."""
    d = np.asarray(ours, np.float64) - ref
    d[:, :2] = (d[:, :2] + np.pi) % (2 * np.pi) - np.pi
    return np.abs(d).max(axis=1)


def test_float64_path_equals_gymnasium_everywhere():
    """Same equations: in (scoped) float64 the step equals Gymnasium's, near the clips included."""
    rng = np.random.default_rng(0)
    states = np.concatenate([random_states(rng, 300), random_states(rng, 300, near_clip=True)])
    actions = rng.integers(0, 3, len(states))
    ref = gym_step(states, actions)
    err = state_error(dynamics64(acrobot.AcrobotParams(), states, actions), ref)
    assert err.max() < 1e-8
    # The clip is active for many of these states.
    assert np.mean(np.abs(ref[:, 3]) >= 9 * np.pi - 1e-9) > 0.05


def test_float32_path_matches_gymnasium():
    """float32 agrees to 1e-4 except where the 0.2 s RK4 map amplifies float32 rounding."""
    rng = np.random.default_rng(1)
    params = acrobot.AcrobotParams()
    full = random_states(rng, 2000)
    near = random_states(rng, 1000, near_clip=True)
    slow = random_states(rng, 500)
    slow[:, 2:] *= 3.0 / CLIP
    states = np.concatenate([slow, full, near])
    actions = rng.integers(0, 3, len(states))
    err_all = state_error(np.asarray(batched_dynamics(f32(params), states, actions)),
                          gym_step(states, actions))
    err_slow, err_full, err_near = np.split(err_all, [len(slow), len(slow) + len(full)])
    for err, p99_tol, p50_tol, max_tol in (
        (err_slow, 1e-4, 1e-6, 1e-4),
        (err_full, 1e-4, 1e-5, 1e-2),
        (err_near, 5e-4, 1e-5, 5e-2),
    ):
        assert np.percentile(err, 50) < p50_tol
        assert np.percentile(err, 99) < p99_tol
        assert np.percentile(err, 95) < 1e-4
        assert err.max() < max_tol


def test_one_step_parity_along_a_trajectory():
    """Along a random-action episode from reset, every one-step error is below 1e-4."""
    params = jax.tree_util.tree_map(jnp.float32, ENV.default_params)
    step = STEP
    _, state = ENV.reset(jax.random.key(0), params)
    rng = np.random.default_rng(2)
    gym_env = AcrobotEnv()
    states, actions, nexts = [], [], []
    for _ in range(200):
        a = int(rng.integers(3))
        states.append(np.asarray(state.s))
        actions.append(a)
        _, state, *_ = step(jax.random.key(1), state, jnp.int32(a), params)
        nexts.append(np.asarray(state.s))
    err = state_error(np.stack(nexts), gym_step(np.stack(states), np.array(actions), gym_env))
    assert err.max() < 1e-4


def test_perturbed_dynamics_equal_gymnasium_with_matching_constants():
    """lc_i = l_i/2 and I_1 = I_2 = m_i l_i^2: equals Gymnasium given those constants."""
    params = acrobot.AcrobotParams(
        link_mass_1=2.0, link_mass_2=0.5, link_length_1=0.8, link_length_2=1.6
    )  # I_1 = 2 * 0.64 = 1.28 = 0.5 * 2.56 = I_2
    gym_env = AcrobotEnv()
    gym_env.LINK_MASS_1, gym_env.LINK_MASS_2 = 2.0, 0.5
    gym_env.LINK_LENGTH_1, gym_env.LINK_LENGTH_2 = 0.8, 1.6
    gym_env.LINK_COM_POS_1, gym_env.LINK_COM_POS_2 = 0.4, 0.8
    gym_env.LINK_MOI = 1.28
    rng = np.random.default_rng(3)
    states = np.concatenate([random_states(rng, 300), random_states(rng, 300, near_clip=True)])
    actions = rng.integers(0, 3, 600)
    ref = gym_step(states, actions, gym_env)
    err = state_error(dynamics64(params, states, actions), ref)
    assert err.max() < 1e-8


@pytest.mark.parametrize("name", acrobot.PARAM_NAMES)
def test_each_parameter_changes_the_dynamics(name):
    base = acrobot.AcrobotParams()
    pert = f32(base.perturb({name: 0.2}))
    s = jnp.array([0.4, -0.7, 1.0, -2.0], jnp.float32)
    for action in (0, 2):
        action = jnp.int32(action)
        diff = DYN(pert, s, action) - DYN(f32(base), s, action)
        assert float(jnp.abs(diff[2:]).max()) > 1e-2


def test_reward_and_termination_by_hand():
    params = acrobot.AcrobotParams()
    s = jnp.array([0.3, 0.2, 0.0, 0.0], jnp.float32)
    h = -np.cos(0.3) - np.cos(0.5)
    r, done = REWARD(f32(params), s)
    np.testing.assert_allclose(float(r), -0.05 * (h - 1.0) ** 2, rtol=1e-6)
    assert not bool(done)
    # Hanging at rest: foot height -(l1 + l2), reward -0.05 (l1 + l2 + l1)^2.
    p2 = acrobot.AcrobotParams(link_length_1=1.2, link_length_2=0.7)
    r, done = REWARD(f32(p2), jnp.zeros(4))
    np.testing.assert_allclose(float(r), -0.05 * (1.9 + 1.2) ** 2, rtol=1e-6)
    # Threshold: theta1 = pi puts the elbow at height l1, so h - l1 = l2 cos(theta2).
    for eps, expect in ((1e-3, True), (-1e-3, False)):
        p = acrobot.AcrobotParams(link_length_1=1.1, link_length_2=0.8)
        t2 = np.arccos(eps / 0.8)
        r, done = REWARD(f32(p), jnp.array([np.pi, t2, 0.0, 0.0], jnp.float32))
        assert bool(done) == expect
        if expect:
            assert float(r) == 10.0
        else:
            np.testing.assert_allclose(float(r), -0.05 * eps**2, atol=1e-7)
    # Horizontal upper link, lower link straight up: h = l2, so l2 decides termination.
    pose = jnp.array([np.pi / 2, np.pi / 2, 0.0, 0.0], jnp.float32)
    assert bool(REWARD(f32(acrobot.AcrobotParams(link_length_2=1.1)), pose)[1])
    assert not bool(REWARD(f32(acrobot.AcrobotParams(link_length_2=0.9)), pose)[1])


def test_step_from_inverted_pose_terminates_with_goal_reward():
    params = ENV.default_params
    s = jnp.array([np.pi, 0.0, 0.0, 0.0], jnp.float32)
    state = acrobot.AcrobotState(s=s, time=jnp.int32(5))
    key, action = jax.random.key(0), jnp.int32(1)
    obs, new, reward, terminated, truncated, info = STEP(key, state, action, f32(params))
    assert bool(terminated) and float(reward) == 10.0 and not bool(truncated)
    assert int(new.time) == 6 and not bool(info["fault"])


def test_truncation_and_fault():
    params = ENV.default_params
    params = f32(params)
    state = acrobot.AcrobotState(s=jnp.zeros(4, jnp.float32), time=jnp.int32(399))
    *_, terminated, truncated, info = STEP(jax.random.key(0), state, jnp.int32(0), params)
    assert bool(truncated) and not bool(terminated) and not bool(info["fault"])
    state = acrobot.AcrobotState(s=jnp.array([np.nan, 0, 0, 0], jnp.float32), time=jnp.int32(0))
    *_, info = STEP(jax.random.key(0), state, jnp.int32(0), params)
    assert bool(info["fault"])


def test_reset_distribution_and_determinism():
    params = ENV.default_params
    keys = jax.random.split(jax.random.key(7), 256)
    obs, state = jax.jit(jax.vmap(ENV.reset, in_axes=(0, None)))(keys, params)
    s = np.asarray(state.s)
    assert s.min() >= -0.1 and s.max() <= 0.1 and s.std() > 0.04
    chex.assert_trees_all_equal(ENV.reset(keys[3], params), index_tree((obs, state), 3))


def test_presets_and_sampler():
    presets = ENV.presets()
    deltas = load_presets()["acrobot_instances"]
    for name in acrobot.PARAM_NAMES:
        want = [1.0 + row[name] for row in deltas]
        np.testing.assert_allclose(np.asarray(getattr(presets, name)), want, rtol=1e-6)
    sample = ENV.sample_params(jax.random.key(0), 4000)
    again = ENV.sample_params(jax.random.key(0), 4000)
    chex.assert_trees_all_equal(sample, again)
    for name in acrobot.PARAM_NAMES:
        d = np.asarray(getattr(sample, name)) - 1.0
        assert abs(d.mean()) < 0.01 and abs(d.std() - 0.1) < 0.01 and d.min() >= -0.5
    # Fields are drawn independently.
    corr = np.corrcoef(np.asarray(sample.link_mass_1), np.asarray(sample.link_length_2))[0, 1]
    assert abs(corr) < 0.1


@pytest.mark.parametrize(
    "make,field",
    [
        (lambda: acrobot.AcrobotParams(link_mass_2=0.0), "link_mass_2"),
        (lambda: acrobot.AcrobotParams(link_length_1=float("nan")), "link_length_1"),
        (lambda: acrobot.AcrobotParams(link_length_2=jnp.array([1.0, -1.0])), "link_length_2"),
        (lambda: acrobot.AcrobotParams().perturb({"link_mass": 0.1}), "link_mass"),
        (lambda: acrobot.AcrobotParams().perturb({"link_mass_1": -1.0}), "link_mass_1"),
        (lambda: acrobot.AcrobotParams().perturb({"link_length_2": float("inf")}), "link_length_2"),
    ],
)
def test_validation_names_the_field(make, field):
    with pytest.raises(ValueError, match=field):
        make()


@pytest.mark.pipeline
def test_vmap_over_instances_equals_loop_and_no_retrace():
    params = index_tree(ENV.presets(), jnp.arange(8))
    keys = jax.random.split(jax.random.key(0), 8)
    _, states = jax.jit(jax.vmap(ENV.reset))(keys, params)
    actions = jnp.array([0, 1, 2, 0, 1, 2, 0, 1])

    @jax.jit
    @chex.assert_max_traces(n=1)
    def vstep(k, s, a, p):
        return jax.vmap(ENV.step)(k, s, a, p)

    batched = vstep(keys, states, actions, params)
    for i in range(8):  # not under jit
        single = ENV.step(keys[i], index_tree(states, i), actions[i], index_tree(params, i))
        chex.assert_trees_all_close(index_tree(batched, i), single, atol=1e-5, rtol=1e-5)
    # new states, actions and instances reuse the compiled step
    vstep(keys, batched[1], (actions + 1) % 3, index_tree(ENV.presets(), jnp.arange(8, 16)))


def random_policy(key, obs):
    return jax.random.randint(key, (), 0, 3)


@pytest.mark.pipeline
def test_rollout_matches_python_loop_and_is_reproducible():
    params = ENV.preset(1)
    run = jax.jit(lambda k: rollout(ENV, random_policy, k, params, num_steps=40))
    traj = run(jax.random.key(5))
    chex.assert_trees_all_equal(traj, run(jax.random.key(5)))
    assert not np.array_equal(np.asarray(traj.obs), np.asarray(run(jax.random.key(6)).obs))
    # Replay the logged actions through a plain Python loop of single steps.
    reset_key, _ = jax.random.split(jax.random.key(5))
    _, state = ENV.reset(reset_key, params)
    total = 0.0
    for t in range(40):
        _, state, r, *_ = STEP(jax.random.key(0), state, traj.action[t], params)
        total += float(r)
    np.testing.assert_allclose(float(traj.episode_return), total, rtol=1e-4)
