"""The probe (eval.probe_steps): its plans, its criterion against a plain loop and on a model
whose answer is known, and its place in the episode."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dpt_jax.envs.navigation import Navigation
from dpt_jax.learn import bnn, bnn_inference
from dpt_jax.transfer import probe, reuse
from dpt_jax.transfer.config import EvalConfig
from dpt_jax.transfer.episode import adaptive_episode


def test_plans_hold_one_action_or_switch_once_at_half():
    got = np.asarray(probe.plans(3, 5))
    assert got.shape == (9, 5)
    expected = [[a, a, b, b, b] for a in range(3) for b in range(3)]
    np.testing.assert_array_equal(got, expected)


# config, num_simulations and num_samples static, as in the test phase's jitted episodes
_values = jax.jit(probe.plan_values, static_argnums=(1, 6, 7))


def _revealing_model(latents: list[float], log_noise_var: float = np.log(0.01)) -> bnn.BNNState:
    """A 1-d BNN whose state change is ``w`` under action 1 and 0 under action 0 (hidden unit
    ``relu(w + 10 a_1 - 10)``), weights nearly deterministic: action 1 reveals the instance."""
    cfg = bnn.BNNConfig(hidden=(1,), latent_dim=1, init_rho=-30.0)
    data = bnn.TransitionData(
        obs=jnp.zeros((4, 1)), action=jnp.asarray([0, 1, 0, 1]), next_obs=jnp.ones((4, 1)),
        instance=jnp.asarray([0, 1, 2, 0]), valid=jnp.ones(4, bool),
    )
    state = bnn.init(jax.random.key(0), cfg, data, 2, len(latents))
    first = {"w": jnp.asarray([[0.0], [0.0], [10.0], [1.0]]), "b": jnp.asarray([-10.0])}
    second = {"w": jnp.asarray([[1.0]]), "b": jnp.asarray([0.0])}
    posterior = state.posterior.replace(mean=(first, second),
                                        log_noise_var=jnp.asarray([log_noise_var]))
    return cfg, state.replace(
        posterior=posterior, latents=jnp.asarray(latents)[:, None], obs_mean=jnp.zeros(1),
        obs_std=jnp.ones(1), delta_mean=jnp.zeros(1), delta_std=jnp.ones(1),
    )


@pytest.mark.pipeline
def test_simulate_follows_the_model_and_its_noise():
    cfg, state = _revealing_model([1.0, 2.0, 3.0])
    obs, nxt = probe.simulate(jax.random.key(3), cfg, state, jnp.zeros(1),
                              jnp.asarray([1, 0, 1]), state.latents[1])
    np.testing.assert_allclose(np.asarray(obs)[1:], np.asarray(nxt)[:-1])
    np.testing.assert_allclose(np.asarray(nxt - obs)[:, 0], [2.0, 0.0, 2.0], atol=0.5)
    assert not np.allclose(np.asarray(nxt - obs)[:, 0], [2.0, 0.0, 2.0], atol=1e-4)  # noise


@pytest.mark.pipeline
def test_the_plan_that_reveals_the_instance_wins_when_the_best_candidates_differ():
    cfg, state = _revealing_model([1.0, 2.0, 3.0])
    # candidate c is best on instance c; a wrong choice scores 0.2.
    scores = jnp.full((3, 3), 0.2).at[jnp.arange(3), jnp.arange(3)].set(1.0)
    candidates = probe.plans(2, 4)  # (0,0), (0,1), (1,0), (1,1)
    values = np.asarray(_values(jax.random.key(1), cfg, state, scores, jnp.zeros(1), candidates,
                                4, 8))  # fmt: skip
    np.testing.assert_allclose(values[0], 1.0 / 3 + 0.2 * 2 / 3, atol=1e-6)  # no information
    np.testing.assert_allclose(values[1:], 1.0, atol=1e-6)
    # the same best candidate everywhere: nothing to gain, every plan ties.
    same = jnp.tile(jnp.asarray([1.0, 0.5, 0.0]), (3, 1))
    tied = np.asarray(_values(jax.random.key(1), cfg, state, same, jnp.zeros(1), candidates,
                              4, 8))  # fmt: skip
    np.testing.assert_allclose(tied, 1.0, atol=1e-6)
    choose = jax.jit(probe.choose_plan, static_argnums=(1, 5, 6, 7, 8))
    chosen = choose(jax.random.key(1), cfg, state, scores, jnp.zeros(1), 2, 4, 4, 8)
    np.testing.assert_array_equal(np.asarray(chosen), [0, 0, 1, 1])  # the first of the best


@pytest.mark.pipeline
def test_plan_values_match_a_plain_loop():
    cfg, state = _revealing_model([0.5, 1.0, 2.5, 3.0], log_noise_var=np.log(0.5))
    scores = jnp.asarray(np.random.default_rng(0).uniform(size=(4, 9)), jnp.float32)
    candidates = probe.plans(2, 3)
    key = jax.random.key(7)
    got = np.asarray(_values(key, cfg, state, scores, jnp.ones(1), candidates, 3, 6))
    sim_key, lik_key = jax.random.split(key)
    sim_keys = jax.random.split(sim_key, (4, 3))

    @jax.jit
    def one(k, plan, i):  # one simulation, its likelihoods and the choice, unbatched
        obs, nxt = probe.simulate(k, cfg, state, jnp.ones(1), plan, state.latents[i])
        ll = bnn_inference.latent_log_likelihoods(
            lik_key, cfg, state, obs, plan, nxt, jnp.ones(3, bool), state.latents, 6)
        return scores[i, reuse.choose(ll, scores)]

    for p, plan in enumerate(candidates):
        total = 0.0
        for i in range(4):
            for s in range(3):
                total += float(one(sim_keys[i, s], plan, i))
        np.testing.assert_allclose(got[p], total / 12, rtol=1e-5)


@pytest.mark.pipeline
def test_the_episode_takes_the_probe_plan_first_and_records_it():
    env = Navigation()
    params = env.default_params
    plan = jnp.asarray([3, 3, 1, 2], jnp.int32)

    def act(astate, key, obs):
        return jnp.asarray(0, jnp.int32)

    def adapt(astate, key, seen):
        return astate + jnp.sum(seen.valid)

    result, total = adaptive_episode(env, jax.random.key(0), params, jnp.asarray(0), act, adapt,
                                     2, 3, probe=lambda k, obs0: plan)  # fmt: skip
    actions = np.asarray(result.action)
    np.testing.assert_array_equal(actions[:4], [3, 3, 1, 2])
    assert (actions[4:][np.asarray(result.valid)[4:]] == 0).all()
    assert int(total) == 2 + 4 + 6  # each re-fit saw every step so far


@pytest.mark.parametrize("field,value", [("probe_steps", -1), ("probe_steps", 51),
                                         ("probe_simulations", 0)])
def test_probe_settings_are_validated(field, value):
    with pytest.raises(ValueError, match=f"eval.{field}"):
        EvalConfig(**{field: value})
