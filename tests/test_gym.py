"""Gymnasium adapters: env checker, instance forwarding, make_vec, the batched JaxVectorEnv."""

from __future__ import annotations

import chex
import gymnasium
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import dpt_jax  # noqa: F401  (registers the ids)
from dpt_jax.envs import acrobot, navigation
from dpt_jax.envs.core import index_tree
from dpt_jax.envs.gym import JaxGymEnv, JaxVectorEnv, family_env, key_from_seed

ACRO = acrobot.Acrobot()
NAV = navigation.Navigation()


def hiv_module():
    """The HIV family module, or skip when it is not in this checkout."""
    return pytest.importorskip(
        "dpt_jax.envs.hiv", reason="dpt_jax/envs/hiv.py (class HIV) is not in this checkout"
    )


@pytest.mark.parametrize(
    "env_id",
    ["dpt_jax/Acrobot-v0", "dpt_jax/Navigation-v0",
     pytest.param("dpt_jax/HIV-v0", marks=pytest.mark.pipeline)],
)
def test_check_env_passes(env_id):
    if "HIV" in env_id:
        hiv_module()
    env = gymnasium.make(env_id, instance=1)
    check_env(env.unwrapped, skip_render_check=True)
    env.reset(seed=0)
    *_, info = env.step(env.action_space.sample())
    assert info["fault"] is False


def _raw(family: str, state) -> np.ndarray:
    """The pure env state's raw vector: HIV ``x``, Acrobot ``s``, navigation ``pos``."""
    return np.asarray({"HIV": lambda: state.x, "Acrobot": lambda: state.s,
                       "Navigation": lambda: state.pos}[family]())  # fmt: skip


@pytest.mark.pipeline
@pytest.mark.parametrize(
    "env_id, actions",
    [
        ("dpt_jax/HIV-v0", [3, 0, 1, 2, 3, 3]),
        ("dpt_jax/Acrobot-v0", [2, 2, 0, 1, 2, 0, 0]),
        ("dpt_jax/Navigation-v0", [1, 1, 2, 3, 0, 0]),
    ],
)
def test_info_raw_state_matches_the_pure_env(env_id, actions):
    """info["raw_state"] is the pure env's state after the same reset key and actions, and the
    observation is the documented map of it (HIV: standardized log10, Acrobot: cos/sin)."""
    if "HIV" in env_id:
        hiv_module()
    from dpt_jax.envs import hiv

    genv = gymnasium.make(env_id, instance=1)
    env, params = genv.unwrapped.jax_env, genv.unwrapped.params
    obs, info = genv.reset(seed=7)
    _, sub = jax.random.split(key_from_seed(7))  # the adapter's first key of the chain
    pure_obs, state = env.reset(sub, params)
    infos, observations, states = [info], [obs], [state]
    for a in actions:
        obs, _, terminated, truncated, info = genv.step(a)
        pure_obs, state, *_ = env.step(jax.random.key(0), state, jnp.int32(a), params)
        assert not (terminated or truncated)
        infos.append(info)
        observations.append(obs)
        states.append(state)
    for info, obs, state in zip(infos, observations, states, strict=True):
        raw = info["raw_state"]
        np.testing.assert_allclose(raw, _raw(env.name, state), rtol=1e-5, atol=1e-6)
        if env.name == "HIV":  # observation = standardized log10 of the raw state
            np.testing.assert_allclose(np.asarray(hiv.unobserve(obs)), raw, rtol=1e-4)
        elif env.name == "Acrobot":  # observation = (cos t1, sin t1, cos t2, sin t2, dt1, dt2)
            angles = np.arctan2(obs[[1, 3]], obs[[0, 2]])
            np.testing.assert_allclose(angles, raw[:2], atol=1e-5)
            np.testing.assert_allclose(obs[4:], raw[2:], atol=1e-6)
        else:  # navigation: the observation is the raw position
            np.testing.assert_array_equal(obs, raw)
    assert not np.allclose(infos[0]["raw_state"], infos[-1]["raw_state"])  # it moved
    infos[-1]["raw_state"][:] = 0.0  # a copy: writing to it leaves the env alone
    assert np.abs(_raw(env.name, genv.unwrapped.state)).max() > 0


def test_instance_forwarding_changes_the_dynamics():
    env3 = gymnasium.make("dpt_jax/Acrobot-v0", instance=3)
    env0 = gymnasium.make("dpt_jax/Acrobot-v0", instance=0)
    chex.assert_trees_all_close(env3.unwrapped.params, ACRO.preset(3))
    obs3, _ = env3.reset(seed=11)
    obs0, _ = env0.reset(seed=11)
    np.testing.assert_array_equal(obs3, obs0)  # same seed, same start
    s = np.asarray(env3.unwrapped.state.s)
    for _ in range(5):
        obs3, *_ = env3.step(2)
        obs0, *_ = env0.step(2)
        s = acrobot.dynamics(ACRO.preset(3), s, 2)
    np.testing.assert_allclose(obs3, np.asarray(acrobot.observe(s)), atol=1e-6)
    assert np.abs(obs3 - obs0).max() > 1e-3
    # Explicit params are forwarded too: theta=1 maps action 0 to East.
    nav_env = family_env("navigation", params=navigation.NavParams(theta=1, beta=0.0))
    start, _ = nav_env.reset(seed=0)
    after, reward, *_ = nav_env.step(0)
    np.testing.assert_allclose(after - start, [0.3, 0.0], atol=1e-6)
    assert reward == pytest.approx(-0.1)


@pytest.mark.parametrize(
    "make,match",
    [
        (lambda: gymnasium.make("dpt_jax/Acrobot-v0", instance=100), "instance"),
        (lambda: family_env("acrobot", instance=-1), "instance"),
        (lambda: family_env("navigation", instance=1.0), "instance"),
        (lambda: family_env("acrobot", instance=0, params=acrobot.AcrobotParams()), "instance"),
        (lambda: family_env("acrobot", render_mode="human"), "render_mode"),
        (lambda: family_env("navigation").step(0), "reset"),
        (lambda: JaxVectorEnv(ACRO, acrobot.AcrobotParams()), "leading instance axis"),
    ],
)
def test_adapter_validation(make, match):
    with pytest.raises((ValueError, RuntimeError), match=match):
        make()


def test_bad_actions_are_rejected():
    env = family_env("navigation")
    env.reset(seed=0)
    with pytest.raises(ValueError, match="action"):
        env.step(4)
    venv = JaxVectorEnv(ACRO, index_tree(ACRO.presets(), jnp.arange(4)))
    venv.reset(seed=0)
    with pytest.raises(ValueError, match="actions"):
        venv.step(np.array([0, 1, 2]))


def test_seeding_is_reproducible():
    a, b = family_env("acrobot", instance=2), family_env("acrobot", instance=2)
    np.testing.assert_array_equal(a.reset(seed=5)[0], b.reset(seed=5)[0])
    assert not np.array_equal(a.reset(seed=5)[0], a.reset(seed=6)[0])
    a.reset(seed=9)
    b.reset(seed=9)
    np.testing.assert_array_equal(a.reset()[0], b.reset()[0])  # unseeded: from np_random
    for action in (0, np.int64(1), 2, np.int32(0)):
        np.testing.assert_array_equal(a.step(action)[0], b.step(action)[0])


def test_make_vec_sync():
    envs = gymnasium.make_vec("dpt_jax/Acrobot-v0", num_envs=2, vectorization_mode="sync")
    obs, _ = envs.reset(seed=0)
    singles = [family_env("acrobot") for _ in range(2)]
    for i, env in enumerate(singles):
        np.testing.assert_array_equal(env.reset(seed=i)[0], obs[i])
    obs, reward, terminated, truncated, info = envs.step(np.array([0, 2]))
    for i, env in enumerate(singles):
        np.testing.assert_array_equal(env.step([0, 2][i])[0], obs[i])
    envs.close()


@pytest.mark.pipeline
def test_vector_env_matches_single_envs():
    params = index_tree(ACRO.presets(), jnp.arange(4))
    venv = JaxVectorEnv(ACRO, params)
    singles = [JaxGymEnv(ACRO, ACRO.preset(i)) for i in range(4)]
    obs, vinfo = venv.reset(seed=10)
    for i, env in enumerate(singles):
        o, inf = env.reset(seed=10 + i)
        np.testing.assert_allclose(obs[i], o, atol=1e-6)
        np.testing.assert_allclose(vinfo["raw_state"][i], inf["raw_state"], atol=1e-6)
    rng = np.random.default_rng(0)
    for _ in range(15):
        actions = rng.integers(0, 3, 4)
        obs, reward, terminated, truncated, info = venv.step(actions)
        for i, env in enumerate(singles):
            o, r, te, tr, inf = env.step(int(actions[i]))
            np.testing.assert_allclose(obs[i], o, atol=1e-5)
            np.testing.assert_allclose(info["raw_state"][i], inf["raw_state"], atol=1e-5)
            assert reward[i] == pytest.approx(r, abs=1e-5)
            assert (terminated[i], truncated[i], info["fault"][i]) == (te, tr, inf["fault"])
    assert len({tuple(np.round(o, 4)) for o in obs}) == 4  # the four instances differ


def test_vector_env_next_step_autoreset():
    venv = JaxVectorEnv(NAV, NAV.presets())
    obs, _ = venv.reset(seed=0)

    def to_goal_theta0(o):  # up the left side, then East past the open left edge
        return 1 if (o[1] < 0.15 and o[0] > -1.7) else 2

    t = 0
    terminated = np.zeros(2, bool)
    while t < 100 and not terminated[0]:
        t += 1
        obs, reward, terminated, truncated, _ = venv.step(np.array([to_goal_theta0(obs[0]), 0]))
    assert terminated[0] and reward[0] == 1000.0 and t < 40
    assert not terminated[1] and not truncated[1]
    final_other = obs[1].copy()
    # Next step: env 0 is reset (its action ignored), env 1 steps on.
    obs, reward, terminated, truncated, info = venv.step(np.array([3, 0]))
    assert reward[0] == 0.0 and not terminated[0] and not truncated[0] and not info["fault"][0]
    assert np.all(obs[0] >= -1.75) and np.all(obs[0] <= -1.25)
    assert int(venv.state.time[0]) == 0 and int(venv.state.time[1]) == t + 1
    assert np.isclose(reward[1], -0.1) or reward[1] == -5.0
    assert np.isclose(reward[1], -5.0) == np.array_equal(obs[1], final_other)
    # Truncation of env 1 at step 100, then its reset on the following step.
    for _ in range(100 - (t + 1)):
        obs, reward, terminated, truncated, _ = venv.step(np.array([0, 0]))
    assert truncated[1] and int(venv.state.time[1]) == 100
    obs, reward, terminated, truncated, _ = venv.step(np.array([0, 0]))
    assert reward[1] == 0.0 and not truncated[1] and int(venv.state.time[1]) == 0
