"""2D navigation family: the rules of HIPMDP_FACTS section 3, case by case, and the protocol."""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dpt_jax.envs import navigation as nav
from dpt_jax.envs.core import index_tree, rollout

ENV = nav.Navigation()


def make(theta: int, beta: float = 0.23) -> nav.NavParams:
    """Strongly typed leaves, so every jitted call below shares one compilation."""
    return nav.NavParams(theta=jnp.int32(theta), beta=jnp.float32(beta))


P0, P1 = make(0), make(1)
TRANSITION = jax.jit(nav.transition)
STEP = jax.jit(ENV.step)


def move(params, s, action):
    """``transition`` as plain Python numbers."""
    pos, reward, done = TRANSITION(params, jnp.asarray(s, jnp.float32), jnp.int32(action))
    return np.asarray(pos, np.float64), float(reward), bool(done)


def drift(s):
    """Independent drift magnitude: 0.23 * distance from (-1.5, -1.5) * 0.3."""
    return 0.23 * np.hypot(s[0] + 1.5, s[1] + 1.5) * 0.3


def assert_blocked(params, s, action, in_goal=False):
    """An invalid move: the agent stays exactly in place and pays -5."""
    pos, reward, done = move(params, s, action)
    np.testing.assert_array_equal(pos, np.asarray(s, np.float32))
    assert reward == -5.0 and done == in_goal


def test_beta_scales_the_drift_linearly():
    s = np.array([0.5, -0.5])
    pos, _, _ = move(make(0, 0.0), s, 0)
    np.testing.assert_allclose(pos, [0.2, -0.5], atol=1e-6)
    pos, _, _ = move(make(0, 0.46), s, 0)
    np.testing.assert_allclose(pos, [0.2 - 2 * drift(s), -0.5], atol=1e-6)


def test_box_edges_are_invalid_to_cross():
    no_drift = make(0, 0.0)
    cases = [
        (no_drift, [-1.75, 0.5], 0),  # W to x = -2.05
        (no_drift, [-1.0, 1.85], 1),  # N to y = 2.15
        (no_drift, [-1.0, -1.8], 3),  # S to y = -2.1
        (P0, [-1.8, -1.5], 0),  # W to -2.1 - drift
        (P1, [1.9, -0.5], 0),  # E to 2.2
    ]
    for params, s, action in cases:
        assert_blocked(params, s, action)
    # Inside the box (reaching 1.95) is fine.
    pos, reward, _ = move(no_drift, [-1.65, 0.5], 0)
    np.testing.assert_allclose(pos, [-1.95, 0.5], atol=1e-6)
    assert reward == pytest.approx(-0.1)


def test_theta0_wall_on_bottom_of_goal():
    # Entering from below (N from x > 0): blocked by the wall, stays, -5.
    assert_blocked(P0, [0.5, -0.1], 1)
    # Entering from the left (E from x < 0, y > 0): valid, +1000, terminates.
    s = np.array([-0.1, 0.5])
    pos, reward, done = move(P0, s, 2)
    np.testing.assert_allclose(pos, [0.2 - drift(s), 0.5], atol=1e-6)
    assert pos[0] > 0 and reward == 1000.0 and done
    # Leaving through the bottom (S from inside): blocked; the agent stays in the goal.
    assert_blocked(P0, [0.5, 0.1], 3, in_goal=True)
    # Leaving through the open left edge: valid, -0.1.
    pos, reward, done = move(P0, [0.1, 0.5], 0)
    assert pos[0] < 0 and reward == pytest.approx(-0.1) and not done


def test_theta1_wall_on_left_of_goal():
    # Entering from the left (E is action 0 for theta=1): blocked.
    assert_blocked(P1, [-0.1, 0.5], 0)
    # Entering from below (N is action 3): valid, +1000, terminates.
    s = np.array([0.5, -0.1])
    pos, reward, done = move(P1, s, 3)
    np.testing.assert_allclose(pos, [0.5, 0.2 - drift(s)], atol=1e-6)
    assert pos[1] > 0 and reward == 1000.0 and done
    # Leaving through the left wall (W is action 2): blocked, stays in the goal.
    assert_blocked(P1, [0.1, 0.5], 2, in_goal=True)
    # Leaving through the open bottom edge (S is action 1): valid.
    pos, reward, done = move(P1, [0.5, 0.1], 1)
    assert pos[1] < 0 and reward == pytest.approx(-0.1) and not done


def test_wall_decided_by_the_segment_near_the_corner():
    """theta=0, S from (0.02, 0.2): the drifted segment leaves through the open left edge first."""
    s = np.array([0.02, 0.2])
    pos, reward, done = move(P0, s, 3)
    np.testing.assert_allclose(pos, [0.02 - drift(s), -0.1], atol=1e-6)
    t_cross = 0.2 / 0.3  # where the segment meets y = 0
    assert 0.02 - drift(s) * t_cross < 0  # left of the wall
    assert reward == pytest.approx(-0.1) and not done
    # Same move from further right meets y = 0 on the wall: blocked.
    assert_blocked(P0, [0.3, 0.2], 3, in_goal=True)


def test_valid_steps_outside_the_goal_follow_the_action_map_and_drift():
    compass = {"W": (-1, 0), "N": (0, 1), "E": (1, 0), "S": (0, -1)}
    maps = {0: "WNES", 1: "ESWN"}
    drift_dir = {0: (-1, 0), 1: (0, -1)}
    rng = np.random.default_rng(0)
    for s in rng.uniform(-1.6, -0.4, (50, 2)):
        for theta, params in ((0, P0), (1, P1)):
            action = int(rng.integers(4))
            expected = (
                s + 0.3 * np.array(compass[maps[theta][action]])
                + drift(s) * np.array(drift_dir[theta])
            )
            pos, reward, done = move(params, s, action)
            np.testing.assert_allclose(pos, expected, atol=1e-6)
            assert reward == pytest.approx(-0.1) and not done


def test_step_counts_time_truncates_and_flags_faults():
    state = nav.NavState(pos=jnp.array([-1.5, -1.5]), time=jnp.int32(99))
    obs, new, reward, term, trunc, info = STEP(jax.random.key(0), state, jnp.int32(1), P0)
    np.testing.assert_allclose(np.asarray(obs), [-1.5, -1.2], atol=1e-6)
    assert bool(trunc) and not bool(term) and not bool(info["fault"])
    state = nav.NavState(pos=jnp.array([jnp.nan, -1.5]), time=jnp.int32(0))
    *_, info = STEP(jax.random.key(0), state, jnp.int32(1), P0)
    assert bool(info["fault"])


def test_reset_start_region():
    keys = jax.random.split(jax.random.key(0), 500)
    obs, state = jax.jit(jax.vmap(ENV.reset, in_axes=(0, None)))(keys, P0)
    o = np.asarray(obs)
    assert o.min() >= -1.75 and o.max() <= -1.25 and o.std() > 0.12


def test_presets_and_sampler():
    presets = ENV.presets()
    np.testing.assert_array_equal(np.asarray(presets.theta), [0, 1])
    np.testing.assert_allclose(np.asarray(presets.beta), [0.23, 0.23])
    sample = ENV.sample_params(jax.random.key(1), 1000)
    theta = np.asarray(sample.theta)
    assert set(np.unique(theta)) == {0, 1} and 0.45 < theta.mean() < 0.55
    chex.assert_trees_all_equal(sample, ENV.sample_params(jax.random.key(1), 1000))


@pytest.mark.parametrize(
    "field,value",
    [("theta", 2), ("theta", -1), ("theta", 0.5), ("theta", [0, 3]),
     ("beta", -0.1), ("beta", float("nan")), ("beta", float("inf"))],
)
def test_validation_names_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        nav.NavParams(**{field: value})


def scripted_policy(assumed_theta):
    """Goal-seeking policy for class ``assumed_theta`` (a traced 0/1), acting on the position.

    Class 0: up the left side, then East past the open left edge (W, N, E, S = 0, 1, 2, 3).
    Class 1: along the bottom, then North past the open bottom edge (E, S, W, N = 0, 1, 2, 3).
    """

    def policy(key, obs):
        x, y = obs[0], obs[1]
        class0 = jnp.where(y < 0.15, jnp.where(x > -1.7, 1, 2), 2)
        class1 = jnp.where(x < 0.15, jnp.where(y > -1.7, 0, 3), 3)
        return jnp.where(assumed_theta == 0, class0, class1)

    return policy


@jax.jit
def scripted_rollouts(keys, params, assumed_theta):
    """One rollout per instance, vmapped over keys, instances and the policy's assumed class."""
    return jax.vmap(lambda k, p, a: rollout(ENV, scripted_policy(a), k, p))(
        keys, params, assumed_theta
    )


@pytest.mark.pipeline
def test_rollouts_reach_goal_and_stop():
    params = index_tree(ENV.presets(), jnp.array([0, 1, 0, 1]))
    assumed = jnp.array([0, 1, 1, 0])  # right class, right class, wrong class, wrong class
    keys = jnp.stack([jax.random.key(3)] * 4)
    trajs = scripted_rollouts(keys, params, assumed)
    for i in range(2):
        traj = index_tree(trajs, i)
        n = int(traj.valid.sum())
        assert 10 < n < 40
        assert bool(traj.terminated[n - 1]) and float(traj.reward[n - 1]) == 1000.0
        np.testing.assert_allclose(float(traj.episode_return), 1000.0 - 0.1 * (n - 1), rtol=1e-5)
        assert not bool(traj.valid[n:].any())
        assert not bool(traj.truncated[: n - 1].any())
    for i in (2, 3):  # the other class's policy never gets in (wall and action map differ)
        traj = index_tree(trajs, i)
        assert not bool(traj.terminated.any()) and bool(traj.valid.all())
        assert bool(traj.truncated[-1])
    # vmap over instances equals one rollout per instance
    single = jax.jit(lambda k: rollout(ENV, scripted_policy(1), k, P1))(jax.random.key(3))
    chex.assert_trees_all_close(index_tree(trajs, 1), single, atol=1e-6)


def test_vmap_equals_loop_and_no_retrace():
    @jax.jit
    @chex.assert_max_traces(n=1)
    def step(key, state, action, params):
        return ENV.step(key, state, action, params)

    params = ENV.sample_params(jax.random.key(0), 6)
    keys = jax.random.split(jax.random.key(1), 6)
    _, states = jax.jit(jax.vmap(ENV.reset))(keys, params)
    actions = jnp.arange(6, dtype=jnp.int32) % 4
    batched = jax.jit(jax.vmap(ENV.step))(keys, states, actions, params)
    for i in range(6):
        single = step(keys[i], index_tree(states, i), actions[i], index_tree(params, i))
        chex.assert_trees_all_close(index_tree(batched, i), single, atol=1e-6)
