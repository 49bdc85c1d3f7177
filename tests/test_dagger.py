"""DAgger relabelling of the distilled policy: student rollouts and the relabelled distillation."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dpt_jax.envs import navigation
from dpt_jax.envs.core import Trajectory, index_tree
from dpt_jax.learn import ddqn, policy
from dpt_jax.transfer import distill as training
from dpt_jax.transfer.config import BatchConfig
from dpt_jax.transfer.families import navigation_domain


def _trajectory(obs: np.ndarray, action: np.ndarray) -> Trajectory:
    """A Trajectory with leaves (n, E, T, ...) where every step is valid."""
    shape = action.shape
    return Trajectory(
        obs=jnp.asarray(obs, jnp.float32),
        action=jnp.asarray(action, jnp.int32),
        reward=jnp.zeros(shape),
        next_obs=jnp.asarray(obs, jnp.float32),
        terminated=jnp.zeros(shape, bool),
        truncated=jnp.zeros(shape, bool),
        valid=jnp.ones(shape, bool),
        fault=jnp.zeros(shape, bool),
    )


def _untrained_experts():
    """Navigation's domain and freshly initialized experts: labels that are not the policy's."""
    domain = navigation_domain()
    cfg = ddqn.DDQNConfig(hidden=(16,), buffer_capacity=10)
    trainer = ddqn.make_train(cfg, domain.env)
    q_params = jax.vmap(lambda k: trainer.init(k, None).online_params)(
        jax.random.split(jax.random.key(0), domain.num_train)
    )
    return domain, cfg, trainer, q_params


@pytest.mark.slow  # moved out of the default suite to keep it under 10 minutes
def test_student_rollouts_act_with_pi_at_a_test_phase_latent_and_carry_expert_labels():
    domain, cfg, trainer, q_params = _untrained_experts()
    env = domain.env
    latents = jnp.array([[1.0, -1.0], [-1.0, 1.0]])
    inputs = jax.random.normal(jax.random.key(1), (64, env.obs_dim + 2))
    pol = policy.init(jax.random.key(2), policy.PolicyConfig(hidden=(8,)), inputs, 4, latent_dim=2)
    episodes = 6
    rollouts = training.make_student_rollouts(domain, latents, q_params, cfg, episodes, 0.0)
    traj = rollouts(jax.random.key(3), pol)
    # A new policy (the next round's) reuses the compiled rollout.
    other = pol.replace(params=jax.tree_util.tree_map(lambda x: x + 0.1, pol.params))
    assert not np.array_equal(np.asarray(rollouts(jax.random.key(3), other).obs), traj.obs)
    assert rollouts.compiled._cache_size() == 1
    assert traj.obs.shape == (domain.num_train, episodes, env.max_steps, env.obs_dim)

    starts = np.concatenate([np.mean(latents, 0, keepdims=True), latents])
    used = set()
    for n in range(domain.num_train):
        params = index_tree(domain.train_params, n)
        q = index_tree(q_params, n)
        labels = np.argmax(np.asarray(trainer.q_values(q, traj.obs[n])), axis=-1)
        np.testing.assert_array_equal(np.asarray(traj.action[n]), labels)
        for e in range(episodes):
            valid = np.asarray(traj.valid[n, e])
            obs = traj.obs[n, e][valid]
            moves = []
            for w in starts:  # which test-phase latent explains the whole episode?
                acts = policy.act(pol, obs, jnp.asarray(w))
                nxt = jax.vmap(lambda s, a, p=params: navigation.transition(p, s, a)[0])(obs, acts)
                moves.append(np.allclose(np.asarray(nxt), np.asarray(traj.next_obs[n, e][valid])))
            assert any(moves), (n, e)
            used.add(int(np.argmax(moves)))
    assert len(used) >= 2  # the latent is drawn per episode


@pytest.mark.pipeline
def test_relabelling_rounds_teach_the_states_cloning_never_saw():
    """Cloning on x > 0 labelled 0 says 0 everywhere; one round labelling x < 0 as 1 fixes it."""
    rng = np.random.default_rng(0)
    n, e, t = 2, 4, 25
    latents = jnp.array([[0.0], [1.0]])
    base_obs = rng.uniform(0.5, 2.0, (n, e, t, 1))
    base = _trajectory(base_obs, np.zeros((n, e, t)))
    new_obs = rng.uniform(-2.0, -0.5, (n, 2, t, 1))
    seen_states = []

    def rollouts(key, state):
        assert isinstance(state, policy.PolicyState)
        seen_states.append(state)
        return _trajectory(new_obs, np.ones((n, 2, t)))

    cfg = policy.PolicyConfig(hidden=(16,), num_steps=400, learning_rate=1e-2)
    probe = jnp.array([[-1.5, 0.0], [-1.0, 1.0], [1.0, 0.0], [1.5, 1.0]])

    plain, _ = training.distill(jax.random.key(0), cfg, base, latents, 2)
    np.testing.assert_array_equal(np.asarray(jnp.argmax(policy.apply(plain, probe), -1)), 0)

    before = policy._fit_jit._cache_size()
    relabel = training.Relabelling(rollouts, rounds=2, steps=40)
    state, acc = training.distill(
        jax.random.key(0), cfg, base, latents, 2, relabelling=relabel
    )
    assert len(seen_states) == 2
    np.testing.assert_array_equal(
        np.asarray(jnp.argmax(policy.apply(state, probe), -1)), [1, 1, 0, 0]
    )
    assert float(acc) > 0.99
    # Rows of later rounds are preallocated: one compile for the chunks, one for the rounds.
    assert policy._fit_jit._cache_size() - before <= 2


def test_dagger_config_validation_and_defaults():
    assert BatchConfig().dagger_rounds == 0  # the paper's plain behaviour cloning
    for field, bad in (
        ("dagger_rounds", -1), ("dagger_episodes", 0), ("dagger_steps", 0),
        ("dagger_epsilon", 1.5),
    ):
        with pytest.raises(ValueError, match=f"batch.{field}"):
            BatchConfig(**{field: bad})


@pytest.mark.pipeline
def test_ensemble_member_zero_is_the_single_distillation_and_members_differ():
    rng = np.random.default_rng(1)
    n, e, t = 2, 3, 20
    obs = rng.uniform(-1.0, 1.0, (n, e, t, 1))
    base = _trajectory(obs, (obs[..., 0] > 0).astype(np.int32))
    latents = jnp.array([[0.0], [1.0]])
    cfg = policy.PolicyConfig(hidden=(8,), num_steps=100, learning_rate=1e-2)
    key = jax.random.key(4)
    single, single_acc = training.distill(key, cfg, base, latents, 2)
    members, acc = training.distill_ensemble(key, cfg, base, latents, 2, members=3)
    first = jax.tree_util.tree_map(lambda x: x[0], members)
    leaves = jax.tree_util.tree_leaves
    for a, b in zip(leaves(first), leaves(single), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    w0 = members.params["params"]["Dense_0"]["kernel"]
    assert w0.shape[0] == 3 and not np.allclose(w0[0], w0[1]) and not np.allclose(w0[1], w0[2])
    assert 0.0 <= float(acc) <= 1.0
    with pytest.raises(ValueError, match="batch.distill_members"):
        BatchConfig(distill_members=0)
