"""gymnax adapter: parity with gymnax's own transitions, the prior, validation, model rewards."""

from __future__ import annotations

import functools
import os
import subprocess
import sys
from pathlib import Path

import pytest

gymnax = pytest.importorskip(
    "gymnax", reason='gymnax is an optional extra (pip install -e ".[gymnax]")'
)

import chex  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from dpt_jax.envs import gymnax_family  # noqa: E402
from dpt_jax.envs.core import batch_rollout, index_tree, rollout  # noqa: E402
from dpt_jax.envs.gymnax_adapter import MIN_DELTA, PRESET_SEED, GymnaxFamily  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]

CARTPOLE = gymnax_family("CartPole-v1", {"masspole": 0.2, "length": 0.2, "force_mag": 0.2})
ACROBOT = gymnax_family(
    "Acrobot-v1",
    {"link_mass_2": 0.2, "link_length_1": 0.2},
    nominal={"torque_noise_max": 0.2},  # a stochastic step, so the key handling is tested too
)
MOUNTAIN_CAR = gymnax_family("MountainCar-v0", {"gravity": 0.1, "force": 0.1})
FAMILIES = {"CartPole-v1": CARTPOLE, "Acrobot-v1": ACROBOT, "MountainCar-v0": MOUNTAIN_CAR}


@functools.cache
def jitted(env: GymnaxFamily):
    """Jitted reset/step of the family and of gymnax itself (public and raw step)."""
    g = env.gymnax_env
    return (
        jax.jit(env.reset),
        jax.jit(env.step),
        jax.jit(g.reset),
        jax.jit(g.step),
        jax.jit(g.step_env),
    )


def pumping_action(env_id: str, obs: np.ndarray) -> int:
    """An action that tends to end the episode (so termination is exercised)."""
    if env_id == "MountainCar-v0":
        return 2 if obs[1] >= 0 else 0  # push along the velocity
    if env_id == "Acrobot-v1":
        return 2 if obs[5] >= 0 else 0  # torque along the joint's velocity
    return 1  # CartPole: push right until the pole falls


def compare_with_gymnax(env: GymnaxFamily, params, key: jax.Array, actions) -> dict:
    """Step the family and gymnax's auto-resetting ``step`` side by side until the episode ends;
    every transition must be identical. Returns the steps taken and the last flags."""
    reset, step, g_reset, g_step, _ = jitted(env)
    reset_key, key = jax.random.split(key)
    obs, state = reset(reset_key, params)
    g_obs, g_state = g_reset(reset_key, params)
    np.testing.assert_array_equal(obs, g_obs)
    observations = [np.asarray(obs)]
    for t, action in enumerate(actions):
        if action is None:
            action = pumping_action(env.env_id, np.asarray(obs))
        key, k = jax.random.split(key)
        a = jnp.asarray(action, jnp.int32)
        obs, state, reward, term, trunc, info = step(k, state, a, params)
        g_obs, g_state, g_reward, g_term, g_trunc, g_info = g_step(k, g_state, a, params)
        np.testing.assert_array_equal(obs, g_info["final_observation"])
        assert float(reward) == float(g_reward)
        assert bool(term) == bool(g_term) and bool(trunc) == bool(g_trunc)
        assert not bool(info["fault"])
        observations.append(np.asarray(obs))
        if term or trunc:
            return {"steps": t + 1, "terminated": bool(term), "truncated": bool(trunc),
                    "obs": np.stack(observations)}
        np.testing.assert_array_equal(obs, g_obs)  # gymnax resets only when the episode ended
    return {"steps": len(actions), "terminated": False, "truncated": False,
            "obs": np.stack(observations)}


# ---------------------------------------------------------------------------------------------
# Import and construction


@pytest.mark.pipeline
def test_importing_dpt_jax_does_not_import_gymnax_and_a_missing_gymnax_says_how_to_install():
    code = (
        "import sys\n"
        "import dpt_jax, dpt_jax.envs, dpt_jax.transfer.families\n"
        "assert 'gymnax' not in sys.modules, 'gymnax imported eagerly'\n"
        "sys.modules['gymnax'] = None  # as if it were not installed\n"
        "try:\n"
        "    from dpt_jax.envs import gymnax_family\n"
        "except ImportError as err:\n"
        "    print('ERR', err)\n"
    )
    env = {**os.environ, "PYTHONPATH": str(ROOT), "JAX_PLATFORMS": "cpu"}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env,
                         timeout=120)
    assert out.returncode == 0, out.stderr
    assert 'ERR' in out.stdout and 'pip install -e ".[gymnax]"' in out.stdout


def test_nominal_params_are_gymnaxs_defaults():
    _, base = gymnax.make("CartPole-v1")
    nominal = CARTPOLE.default_params
    for field in ("gravity", "masscart", "masspole", "total_mass", "length", "polemass_length",
                  "force_mag", "tau", "theta_threshold_radians", "x_threshold"):
        assert float(getattr(nominal, field)) == np.float32(getattr(base, field))


# ---------------------------------------------------------------------------------------------
# Parity with gymnax


@pytest.mark.pipeline
@pytest.mark.parametrize("env_id", sorted(FAMILIES))
def test_transitions_equal_gymnax_at_nominal_and_perturbed_params(env_id):
    env = FAMILIES[env_id]
    rng = np.random.default_rng(0)
    random_actions = [int(a) for a in rng.integers(0, env.num_actions, 60)]
    perturbed = index_tree(env.sample_params(jax.random.key(3), 4), 2)
    for field in env.vary_fields:  # a real perturbation of every varied field
        assert float(getattr(perturbed, field)) != float(getattr(env.default_params, field))
    key = jax.random.key(11)
    runs = {}
    for label, params in (("nominal", env.default_params), ("perturbed", perturbed)):
        runs[label] = compare_with_gymnax(env, params, key, random_actions)
        pumped = compare_with_gymnax(env, params, key, [None] * env.max_steps)
        assert pumped["terminated"] and pumped["steps"] < env.max_steps
    # same key, same actions: only the hidden parameters differ, and they change the states
    n = min(len(runs["nominal"]["obs"]), len(runs["perturbed"]["obs"]))
    assert np.max(np.abs(runs["nominal"]["obs"][:n] - runs["perturbed"]["obs"][:n])) > 1e-4
    if env_id == "CartPole-v1":  # 60 random pushes always drop the pole
        assert runs["nominal"]["terminated"] and 5 < runs["nominal"]["steps"] < 60


def test_step_does_not_auto_reset_and_follows_step_env_after_the_end():
    env = CARTPOLE
    reset, step, _, _, g_step_env = jitted(env)
    obs, state = reset(jax.random.key(0), env.default_params)
    g_state = state
    done_at = None
    for t in range(40):
        k = jax.random.key(100 + t)
        obs, state, reward, term, trunc, _ = step(k, state, jnp.asarray(1), env.default_params)
        g_obs, g_state, g_reward, g_term, _ = g_step_env(
            jax.random.split(k)[0], g_state, jnp.asarray(1), env.default_params
        )
        np.testing.assert_array_equal(obs, g_obs)
        assert float(reward) == float(g_reward) and bool(term) == bool(g_term)
        if term and done_at is None:
            done_at = t
    assert done_at is not None and done_at < 39
    assert abs(float(obs[2])) > float(env.default_params.theta_threshold_radians)  # never reset


@pytest.mark.pipeline
def test_time_limit_is_truncation_not_termination():
    env = gymnax_family("MountainCar-v0", {"force": 0.1}, nominal={"max_steps_in_episode": 15})
    assert env.max_steps == 15
    run = compare_with_gymnax(env, env.default_params, jax.random.key(0), [1] * 30)
    assert run == {**run, "steps": 15, "terminated": False, "truncated": True}
    traj = jax.jit(lambda k: rollout(env, lambda k, o: jnp.asarray(1), k, env.default_params, 20))(
        jax.random.key(0)
    )
    np.testing.assert_array_equal(traj.valid, np.arange(20) < 15)
    np.testing.assert_array_equal(traj.truncated[:15], np.arange(15) == 14)
    assert not np.any(traj.terminated[:15])
    assert float(traj.episode_return) == -15.0


# ---------------------------------------------------------------------------------------------
# The prior and batches


@pytest.mark.pipeline
def test_vmap_over_sampled_params_equals_stepping_each_instance():
    env = ACROBOT
    n = 6
    params = env.sample_params(jax.random.key(1), n)
    for leaf in jax.tree_util.tree_leaves(params):
        assert leaf.shape[0] == n
    keys = jax.random.split(jax.random.key(2), n)
    obs, states = jax.vmap(env.reset)(keys, params)
    actions = jnp.arange(n) % env.num_actions
    out = jax.jit(jax.vmap(env.step))(keys, states, actions, params)
    _, step, _, _, _ = jitted(env)
    for i in range(n):
        one = step(keys[i], index_tree(states, i), actions[i], index_tree(params, i))
        chex.assert_trees_all_close(index_tree(out, i), one, rtol=1e-6, atol=1e-6)
    assert np.unique(np.asarray(out[0][:, 4])).size == n  # the instances really differ


def test_sample_params_is_deterministic_per_key_with_the_given_std():
    env = gymnax_family("CartPole-v1", {"masspole": 0.1, "length": 0.05})
    a = env.sample_params(jax.random.key(7), 4000)
    b = env.sample_params(jax.random.key(7), 4000)
    c = env.sample_params(jax.random.key(8), 4000)
    chex.assert_trees_all_equal(a, b)
    assert not np.allclose(a.masspole, c.masspole)
    nominal = env.default_params
    for field, std in (("masspole", 0.1), ("length", 0.05)):
        delta = np.asarray(getattr(a, field)) / float(getattr(nominal, field)) - 1.0
        assert abs(delta.std() / std - 1.0) < 0.06  # sampling error of the std is ~1.1%
        assert abs(delta.mean()) < 4 * std / np.sqrt(delta.size)
    for field in ("gravity", "masscart", "force_mag", "x_threshold", "max_steps_in_episode"):
        assert np.all(np.asarray(getattr(a, field)) == np.asarray(getattr(nominal, field)))
    # CartPole's stored products follow the perturbed masses and length
    np.testing.assert_allclose(a.total_mass, a.masscart + a.masspole, rtol=1e-6)
    np.testing.assert_allclose(a.polemass_length, a.masspole * a.length, rtol=1e-6)


def test_large_prior_std_is_clipped_so_values_keep_their_sign():
    env = gymnax_family("MountainCar-v0", {"min_position": 2.0, "gravity": 2.0})
    p = env.sample_params(jax.random.key(0), 2000)
    for field, nominal in (("min_position", -1.2), ("gravity", 0.0025)):
        ratio = np.asarray(getattr(p, field)) / np.float32(nominal)
        assert ratio.min() >= (1 + MIN_DELTA) * (1 - 1e-6)
        assert 0.2 < np.mean(np.isclose(ratio, 1 + MIN_DELTA)) < 0.4  # P(2 z < -0.9) = 0.326


def test_presets_are_seeded_draws_or_given_deltas():
    env = CARTPOLE
    chex.assert_trees_all_equal(env.presets(), env.sample_params(jax.random.key(PRESET_SEED), 10))
    given = gymnax_family("CartPole-v1", {"masspole": 0.1},
                          presets={"light": {"masspole": -0.5}, "heavy": {"masspole": 1.0}})
    np.testing.assert_allclose(given.presets().masspole, [0.05, 0.2], rtol=1e-6)
    np.testing.assert_allclose(given.preset(1).total_mass, 1.2, rtol=1e-6)
    with pytest.raises(ValueError, match="preset 'bad'.*'length'"):
        gymnax_family("CartPole-v1", {"masspole": 0.1}, presets={"bad": {"length": 0.1}})


# ---------------------------------------------------------------------------------------------
# Validation


@pytest.mark.parametrize(
    ("env_id", "vary", "nominal", "match"),
    [
        ("CartPole-v1", {"mass_pole": 0.1}, {}, r"'mass_pole'.*unknown.*'masspole'"),
        ("CartPole-v1", {"max_steps_in_episode": 0.1}, {}, r"'max_steps_in_episode'.*time limit"),
        ("CartPole-v1", {"total_mass": 0.1}, {}, r"'total_mass'.*derived"),
        ("CartPole-v1", {"masspole": -0.1}, {}, r"'masspole'.*std.*> 0"),
        ("CartPole-v1", {"masspole": float("nan")}, {}, r"'masspole'.*std"),
        ("CartPole-v1", {"masspole": "0.1"}, {}, r"'masspole'.*std.*number"),
        ("CartPole-v1", {}, {}, r"at least one.*'gravity'"),
        ("Acrobot-v1", {"available_torque": 0.1}, {}, r"'available_torque'.*array"),
        ("UmbrellaChain-bsuite", {"chain_length": 0.1}, {}, r"'chain_length'.*an int"),
        ("MountainCar-v0", {"goal_velocity": 0.1}, {}, r"'goal_velocity'.*nominal value is 0"),
        ("CartPole-v1", {"masspole": 0.1}, {"max_steps": 100}, r"'max_steps'"),
        ("CartPole-v1", {"masspole": 0.1}, {"max_steps_in_episode": 10.5}, r"'max_steps_in_e"),
        ("CartPole-v0", {"masspole": 0.1}, {}, r"unknown gymnax env_id 'CartPole-v0'"),
        ("Pendulum-v1", {"m": 0.1}, {}, r"Box action space.*discrete"),
        ("MountainCarContinuous-v0", {"power": 0.1}, {}, r"discrete actions"),
        ("Catch-bsuite", {}, {}, r"Catch-bsuite observes \(10, 5\).*flat"),
    ],
)
def test_bad_family_is_a_one_line_error_naming_the_field(env_id, vary, nominal, match):
    with pytest.raises(ValueError, match=match) as err:
        gymnax_family(env_id, vary, nominal=nominal)
    assert "\n" not in str(err.value)


# ---------------------------------------------------------------------------------------------
# Model rewards


@pytest.mark.pipeline
@pytest.mark.parametrize("env_id", sorted(FAMILIES))
def test_model_reward_equals_the_true_reward_on_real_transitions(env_id):
    env = FAMILIES[env_id]
    n = 32
    params = jax.tree_util.tree_map(
        lambda x: jnp.broadcast_to(x, (n, *x.shape)), env.default_params
    )

    def policy(key, obs):
        pump = {"CartPole-v1": 1, "Acrobot-v1": jnp.where(obs[5] >= 0, 2, 0),
                "MountainCar-v0": jnp.where(obs[1] >= 0, 2, 0)}[env_id]
        explore = jax.random.uniform(key) < 0.3
        return jnp.where(explore, jax.random.randint(key, (), 0, env.num_actions), pump)

    traj = jax.jit(lambda k: batch_rollout(env, policy, k, params))(
        jax.random.split(jax.random.key(0), n)
    )
    reward, terminated = jax.jit(jax.vmap(jax.vmap(env.model_reward)))(
        traj.obs, traj.action, traj.next_obs
    )
    valid = np.asarray(traj.valid)
    np.testing.assert_array_equal(np.asarray(reward)[valid], np.asarray(traj.reward)[valid])
    np.testing.assert_array_equal(
        np.asarray(terminated)[valid], np.asarray(traj.terminated)[valid]
    )
    assert reward.dtype == jnp.float32 and terminated.dtype == jnp.bool_
    ended = np.asarray(traj.terminated & traj.valid).any(axis=1)
    assert ended.sum() >= n // 4  # real terminations were compared, not only running steps


def test_envs_without_a_builtin_model_reward_ask_for_one():
    env = gymnax_family("FourRooms-misc", {"fail_prob": 0.1})
    assert env.obs_dim == 4 and not env.has_model_reward
    with pytest.raises(ValueError, match=r"FourRooms-misc.*model_reward=fn.*\(obs, action, next"):
        _ = env.model_reward

    def mine(obs, action, next_obs):
        return jnp.asarray(0.0, jnp.float32), jnp.asarray(False)

    given = gymnax_family("FourRooms-misc", {"fail_prob": 0.1}, model_reward=mine)
    assert given.has_model_reward
    with pytest.raises(ValueError, match="model_reward must be callable"):
        gymnax_family("FourRooms-misc", {"fail_prob": 0.1}, model_reward=1.0)


# ---------------------------------------------------------------------------------------------
# Rollouts under jit


@pytest.mark.pipeline
def test_jitted_rollout_does_not_recompile_across_params():
    env = CARTPOLE

    @jax.jit
    @chex.assert_max_traces(n=1)
    def episode_return(key, params):
        traj = rollout(env, lambda k, o: jax.random.randint(k, (), 0, 2), key, params)
        return traj.episode_return, traj.valid.sum(), traj.any_fault

    chex.clear_trace_counter()
    sampled = index_tree(env.sample_params(jax.random.key(4), 3), 1)
    instances = [env.default_params, env.preset(0), env.preset(9), sampled,
                 env.perturb({"length": 0.5})]
    results = [episode_return(jax.random.key(1), p) for p in instances]
    for ret, steps, fault in results:
        assert float(ret) == float(steps) and 5 <= float(ret) < 100 and not bool(fault)
    # the instances differ, so the same key gives different episodes
    assert len({float(r[0]) for r in results}) > 1


def test_a_custom_derive_replaces_the_builtin_one():
    own = gymnax_family("CartPole-v1", {"masspole": 0.5}, derive=lambda p: p, presets=2)
    p = own.sample_params(jax.random.key(0), 50)
    assert np.all(np.asarray(p.total_mass) == np.float32(1.1))  # not recomputed any more
    assert np.asarray(p.masspole).std() > 0.01


# ---------------------------------------------------------------------------------------------
# A hidden sign (flip): the best action depends on the instance


FLIPPED = gymnax_family("CartPole-v1", {"force_mag": 0.3, "length": 0.3}, flip=("force_mag",))


def test_flip_negates_half_the_draws_and_keeps_the_other_fields_law():
    p = FLIPPED.sample_params(jax.random.key(3), 4000)
    force = np.asarray(p.force_mag)
    assert abs(np.mean(force < 0) - 0.5) < 0.03  # P(negated) = 1/2; 4000 draws: sd 0.008
    ratio = np.abs(force) / 10.0 - 1.0
    assert abs(ratio.std() / 0.3 - 1.0) < 0.06 and ratio.min() >= MIN_DELTA - 1e-6
    assert abs(np.asarray(p.length).std() / 0.5 / 0.3 - 1.0) < 0.06


def test_flip_presets_alternate_the_sign_and_perturb_takes_negated_deltas():
    force = np.asarray(FLIPPED.presets().force_mag)
    np.testing.assert_array_equal(np.sign(force), [1, -1] * 5)
    assert float(FLIPPED.perturb({"force_mag": -2.5}).force_mag) == pytest.approx(-15.0)
    with pytest.raises(ValueError, match="force_mag.*!= -1"):
        FLIPPED.perturb({"force_mag": -1.0})
    with pytest.raises(ValueError, match="length.*> -1"):
        FLIPPED.perturb({"length": -1.5})  # a field without flip keeps its sign
    with pytest.raises(ValueError, match="flip"):
        gymnax_family("CartPole-v1", {"length": 0.3}, flip=("force_mag",))


def test_a_negated_force_swaps_cartpoles_actions_exactly():
    """CartPole pushes with +force_mag on action 1 and -force_mag on action 0, so negating the
    force is the same instance with its two actions swapped: the best action flips."""
    pos = FLIPPED.perturb({"force_mag": 0.2, "length": 0.1})
    neg = FLIPPED.perturb({"force_mag": -2.2, "length": 0.1})
    reset, step, *_ = jitted(FLIPPED)
    obs, state = reset(jax.random.key(0), pos)
    s_pos = s_neg = state
    for t, a in enumerate([0, 1, 1, 0, 1, 0, 0, 0]):
        k = jax.random.key(t)
        o_pos, s_pos, *_ = step(k, s_pos, jnp.int32(a), pos)
        o_neg, s_neg, *_ = step(k, s_neg, jnp.int32(1 - a), neg)
        np.testing.assert_array_equal(o_pos, o_neg)
