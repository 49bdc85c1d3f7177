"""Double DQN: config, target and loss against numpy, one update against a numpy forward pass, and
learned Q-values on the probe environments (all probes in one vmapped, once-compiled run)."""

from __future__ import annotations

import dataclasses
import functools

import chex
import jax
import jax.numpy as jnp
import numpy as np
import probe_envs as pe
import pytest

from dpt_jax.envs.core import rollout, stack_trees
from dpt_jax.learn.ddqn import (
    DDQNConfig,
    double_q_loss,
    double_q_target,
    make_train,
    q_values,
    td_loss,
)
from dpt_jax.learn.replay import replay_sample
from dpt_jax.learn.reward_stats import random_policy_reward_stats

GAMMA = 0.5
EPISODES = 300
CONFIG = DDQNConfig(
    hidden=(16,),
    gamma=GAMMA,
    learning_rate=1e-2,
    tau=0.1,
    batch_size=32,
    updates_per_block=2,
    train_every=2,  # max_steps = 3: the second block is padded
    learning_starts=32,
    eps_start=1.0,
    eps_decay=0.99,
    eps_min=0.6,
    num_episodes=EPISODES,
    buffer_capacity=512,
    normalize_rewards=True,
)
# (name, params, reward_norm (mu, sigma))
PROBES = [
    ("one_step_constant", pe.one_step_constant(1.0), (0.0, 1.0)),
    ("one_step_normalized", pe.one_step_constant(3.0), (1.0, 2.0)),  # learns (3 - 1)/2 = 1
    ("one_step_action_reward", pe.one_step_action_reward((-1.0, 0.5, 1.0)), (0.0, 1.0)),
    ("two_step_chain", pe.two_step_chain(-1.5), (0.0, 1.0)),
    ("action_chain", pe.action_chain(), (0.0, 1.0)),
    ("terminal_loop", pe.terminal_loop(1.0), (0.0, 1.0)),
    ("truncated_loop", pe.truncated_loop(1.0), (0.0, 1.0)),
    ("faulty", pe.faulty(), (0.0, 1.0)),
]
ENV = pe.TabularProbe()


def _np_mlp(params, x):
    p = params["params"]
    dense = lambda h, name: h @ np.asarray(p[name]["kernel"]) + np.asarray(p[name]["bias"])  # noqa: E731
    h = np.asarray(x, np.float64)
    for i in range(len([k for k in p if k.startswith("hidden_")])):
        h = np.maximum(dense(h, f"hidden_{i}"), 0.0)
    return dense(h, "q_head")


def _np_huber(td):
    a = np.abs(td)
    return np.where(a <= 1.0, 0.5 * td**2, a - 0.5)


# ---------------------------------------------------------------------------------------- config


@pytest.mark.parametrize(
    "field, value",
    [
        ("gamma", 1.5),
        ("learning_rate", 0.0),
        ("tau", 0.0),
        ("batch_size", 0),
        ("train_every", 2.5),
        ("eps_min", 1.1),
        ("hidden", ()),
        ("hidden", (16, 0)),
        ("loss", "l1"),
        ("buffer_capacity", 0),
        ("normalize_rewards", 1),
        ("learning_starts", -1),
        ("target_every", -1),
    ],
)
def test_config_validation_names_field(field, value):
    with pytest.raises(ValueError, match=field):
        DDQNConfig(**{field: value})


# ---------------------------------------------------------------------------------- target, loss


def test_double_q_target_matches_hand_computation():
    rng = np.random.default_rng(0)
    for _ in range(20):
        qo, qt = rng.normal(size=4).astype(np.float32), rng.normal(size=4).astype(np.float32)
        r, d = np.float32(rng.normal()), np.float32(rng.choice([0.0, 0.99]))
        expected = r + d * qt[np.argmax(qo)]
        got = double_q_target(jnp.asarray(r), jnp.asarray(d), jnp.asarray(qo), jnp.asarray(qt))
        np.testing.assert_allclose(float(got), expected, rtol=1e-6, atol=1e-6)
    # Online argmax differs from target argmax: Double DQN != vanilla max target.
    qo, qt = jnp.asarray([0.0, 1.0]), jnp.asarray([5.0, 2.0])
    assert float(double_q_target(jnp.float32(1.0), jnp.float32(0.5), qo, qt)) == 2.0


def test_loss_value_and_gradient_only_through_taken_action():
    q = jnp.asarray([0.3, -2.0, 1.0])
    qo, qt = jnp.asarray([0.0, 4.0, 1.0]), jnp.asarray([1.0, 3.0, 9.0])
    args = (jnp.int32(1), jnp.float32(0.5), jnp.float32(0.9), qo, qt)
    target = 0.5 + 0.9 * 3.0
    for kind in ("huber", "mse"):
        loss_fn = functools.partial(double_q_loss, kind=kind)
        loss, grads = jax.value_and_grad(loss_fn, argnums=(0, 4, 5))(q, *args)
        td = target - (-2.0)
        ref = _np_huber(np.float64(td)) if kind == "huber" else 0.5 * td**2
        np.testing.assert_allclose(float(loss), ref, rtol=1e-6)
        dq = -min(td, 1.0) if kind == "huber" else -td
        np.testing.assert_allclose(np.asarray(grads[0]), [0.0, dq, 0.0], rtol=1e-6)
        assert not np.any(np.asarray(grads[1])) and not np.any(np.asarray(grads[2]))
    td = jnp.asarray([-3.0, -0.5, 0.0, 0.5, 3.0])
    np.testing.assert_allclose(np.asarray(td_loss(td)), _np_huber(np.asarray(td)), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(td_loss(td, "mse")), 0.5 * np.asarray(td) ** 2)


@pytest.mark.pipeline
@pytest.mark.parametrize("transform", ["none", "symlog"])
def test_one_update_matches_numpy_forward_pass(transform):
    cfg = dataclasses.replace(
        CONFIG, hidden=(8, 5), batch_size=16, tau=0.25, buffer_capacity=64,
        reward_transform=transform,
    )
    trainer = make_train(cfg, ENV)
    n = 40

    @jax.jit
    def setup_and_update(key, norm):
        # Everything jax-side in one jit (eager ops compile one by one and are slow on CPU).
        k_init, k_target, k_data, k_upd = jax.random.split(key, 4)
        state = trainer.init(k_init, ENV.default_params)
        leaves, tree = jax.tree_util.tree_flatten(state.target_params)
        noise = [
            jax.random.normal(k, x.shape)
            for k, x in zip(jax.random.split(k_target, len(leaves)), leaves, strict=True)
        ]
        target = jax.tree_util.tree_unflatten(
            tree, [x + 0.3 * e for x, e in zip(leaves, noise, strict=True)]
        )
        ks = jax.random.split(k_data, 5)
        buf = state.buffer.replace(
            obs=state.buffer.obs.at[:n].set(jax.random.normal(ks[0], (n, 3))),
            action=state.buffer.action.at[:n].set(jax.random.randint(ks[1], (n,), 0, 3)),
            reward=state.buffer.reward.at[:n].set(5.0 * jax.random.normal(ks[2], (n,))),
            next_obs=state.buffer.next_obs.at[:n].set(jax.random.normal(ks[3], (n, 3))),
            terminated=state.buffer.terminated.at[:n].set(jax.random.bernoulli(ks[4], 0.3, (n,))),
            size=jnp.int32(n),
            pos=jnp.int32(n),
        )
        state = state.replace(buffer=buf, target_params=target)
        new_state, loss = trainer.update(state, k_upd, norm)
        batch = replay_sample(buf, k_upd, cfg.batch_size)
        return state, new_state, loss, batch, q_values(cfg.hidden, state.online_params, batch.obs)

    out = setup_and_update(jax.random.PRNGKey(3), jnp.asarray([1.0, 4.0]))
    state, new_state, loss, batch, q_jax = jax.tree_util.tree_map(np.asarray, out)
    target = state.target_params
    q = _np_mlp(state.online_params, batch.obs)
    qo = _np_mlp(state.online_params, batch.next_obs)
    qt = _np_mlp(target, batch.next_obs)
    idx = np.arange(cfg.batch_size)
    r = (batch.reward - 1.0) / 4.0
    if transform == "symlog":
        r = np.sign(r) * np.log1p(np.abs(r))
    y = r + GAMMA * (1.0 - batch.terminated) * qt[idx, qo.argmax(1)]
    ref = _np_huber(y - q[idx, batch.action]).mean()
    np.testing.assert_allclose(float(loss), ref, rtol=1e-4)
    np.testing.assert_allclose(q_jax, q, rtol=1e-4, atol=1e-5)
    assert int(new_state.num_updates) == 1
    # Soft target update: tau * new online + (1 - tau) * old target.
    expected = jax.tree_util.tree_map(
        lambda o, t: 0.25 * o + 0.75 * t, new_state.online_params, target
    )
    chex.assert_trees_all_close(new_state.target_params, expected, rtol=1e-5, atol=1e-6)
    changed = jax.tree_util.tree_map(
        lambda a, b: bool(np.any(a != b)), new_state.online_params, state.online_params
    )
    assert all(jax.tree_util.tree_leaves(changed))


@pytest.mark.pipeline
def test_hard_target_copies_online_after_every_kth_update():
    cfg = dataclasses.replace(CONFIG, hidden=(8,), batch_size=8, buffer_capacity=32,
                              target_every=3)  # fmt: skip
    trainer = make_train(cfg, ENV)

    @jax.jit
    def six_updates(key):
        k_init, k_data, k_upd = jax.random.split(key, 3)
        state = trainer.init(k_init, ENV.default_params)
        ks = jax.random.split(k_data, 3)
        buf = state.buffer.replace(
            obs=jax.random.normal(ks[0], state.buffer.obs.shape),
            next_obs=jax.random.normal(ks[1], state.buffer.next_obs.shape),
            reward=jax.random.normal(ks[2], state.buffer.reward.shape),
            size=jnp.int32(32), pos=jnp.int32(0),
        )
        state = state.replace(buffer=buf)

        def one(s, k):
            s, _ = trainer.update(s, k, jnp.asarray([0.0, 1.0]))
            return s, (s.online_params, s.target_params)

        return jax.lax.scan(one, state, jax.random.split(k_upd, 6))[1]

    online, target = jax.tree_util.tree_map(np.asarray, six_updates(jax.random.PRNGKey(5)))
    row = lambda tree, i: jax.tree_util.tree_map(lambda x: x[i], tree)  # noqa: E731
    init = trainer.init(jax.random.split(jax.random.PRNGKey(5), 3)[0], ENV.default_params)
    # after update i (0-based) the target is the online net of the last multiple of 3 updates
    expected = [init.online_params] * 2 + [row(online, 2)] * 3 + [row(online, 5)]
    for i, want in enumerate(expected):
        chex.assert_trees_all_equal(row(target, i), jax.tree_util.tree_map(np.asarray, want))
    assert not all(jax.tree_util.tree_leaves(jax.tree_util.tree_map(
        np.array_equal, row(online, 3), row(online, 2))))


# ------------------------------------------------------------------------------- probe training


@pytest.fixture(scope="module")
def probe_run():
    trainer = make_train(CONFIG, ENV)
    params = stack_trees([p for _, p, _ in PROBES])
    norms = jnp.asarray([n for _, _, n in PROBES], jnp.float32)
    keys = jax.random.split(jax.random.PRNGKey(0), len(PROBES))
    train = jax.jit(jax.vmap(chex.assert_max_traces(trainer.train, n=1)))
    out = train(keys, params, norms)
    return trainer, train, (keys, params, norms), out


def _row(out, name):
    i = [n for n, _, _ in PROBES].index(name)
    return jax.tree_util.tree_map(lambda x: x[i], out), i


@pytest.mark.pipeline
def test_probe_q_values_match_exact(probe_run):
    trainer, _, _, (state, _, _) = probe_run
    obs = jnp.eye(pe.NUM_STATES)
    for i, (name, params, (mu, sigma)) in enumerate(PROBES):
        if name == "faulty":
            continue
        r = (np.asarray(params.reward) - mu) / sigma
        exact = pe.exact_q(params.replace(reward=r), GAMMA)
        online = jax.tree_util.tree_map(lambda x, i=i: x[i], state.online_params)
        learned = np.asarray(trainer.q_values(online, obs))
        states = [0, 1] if name.endswith("chain") else [0]
        np.testing.assert_allclose(learned[states], exact[states], atol=0.05, err_msg=name)
    # The masking and bootstrap probes really distinguish r from r / (1 - gamma).
    assert abs(pe.exact_q(pe.truncated_loop(1.0), GAMMA)[0, 0] - 2.0) < 1e-9


@pytest.mark.pipeline
def test_probe_bookkeeping_and_raw_returns(probe_run):
    _, _, _, (state, returns, traj) = probe_run
    n, e = len(PROBES), EPISODES
    chex.assert_shape(returns, (n, e))
    steps = {"two_step_chain": 2, "action_chain": 2, "faulty": 2}
    raw = {"one_step_normalized": 3.0, "two_step_chain": -1.5, "faulty": 2.0, "terminal_loop": 1.0}
    for i, (name, _, _) in enumerate(PROBES):
        k = steps.get(name, 1)
        assert int(state.total_steps[i]) == k * e, name
        valid = np.asarray(traj.valid[i])
        assert valid[:, :k].all() and not valid[:, k:].any(), name
        # Updates after every block whose step count crossed a multiple of train_every = 2,
        # once at least learning_starts = 32 steps were taken.
        crossings = sum(1 for t in range(2, k * e + 1, 2) if t >= 32)
        if name != "faulty":  # (the faulty instance's buffer stays empty: no updates)
            assert int(state.num_updates[i]) == CONFIG.updates_per_block * crossings, name
        if name in raw:  # returns are raw env returns, whatever the normalization
            np.testing.assert_allclose(np.asarray(returns[i]), raw[name])
    np.testing.assert_allclose(
        np.asarray(traj.episode_return), np.asarray(returns), rtol=1e-6, atol=1e-6
    )
    np.testing.assert_allclose(np.asarray(state.epsilon), 0.6)
    assert state.episodes.tolist() == [e] * n


@pytest.mark.pipeline
def test_faults_are_kept_in_trajectory_and_masked_from_buffer(probe_run):
    _, _, _, (state, _, traj) = probe_run
    (st, i), (tr, _) = _row(state, "faulty"), _row(traj, "faulty")
    assert np.asarray(tr.fault[:, 0]).all() and not np.asarray(tr.fault[:, 1:]).any()
    assert np.isnan(np.asarray(tr.next_obs[:, 0])).all()
    # Both transitions touch the NaN observation; neither reaches the buffer.
    assert int(st.masked_transitions) == 2 * EPISODES and int(st.buffer.size) == 0
    assert int(st.num_updates) == 0
    assert np.isfinite(np.asarray(jax.tree_util.tree_leaves(st.online_params)[0])).all()
    others = np.delete(np.asarray(state.masked_transitions), i)
    assert not others.any()


@pytest.mark.pipeline
def test_same_seed_same_run_other_seed_differs(probe_run):
    _, train, (keys, params, norms), (state, returns, traj) = probe_run
    again = train(keys, params, norms)
    chex.assert_trees_all_equal(again[0].online_params, state.online_params)
    chex.assert_trees_all_equal(again[2], traj)
    other = train(jax.random.split(jax.random.PRNGKey(1), len(PROBES)), params, norms)
    assert np.any(np.asarray(other[2].action) != np.asarray(traj.action))


@pytest.mark.pipeline
def test_vmap_equals_separate_runs_and_single_trace(probe_run):
    trainer, _, (keys, params, norms), (state, returns, traj) = probe_run
    single = jax.jit(chex.assert_max_traces(trainer.train, n=1))
    # Instances without tied Q-values: float noise cannot flip an argmax, so actions agree exactly.
    for name in ("one_step_action_reward", "action_chain"):
        i = [n for n, _, _ in PROBES].index(name)
        row = lambda x, i=i: x[i]  # noqa: E731
        s_i, r_i, t_i = single(keys[i], jax.tree_util.tree_map(row, params), norms[i])
        np.testing.assert_array_equal(np.asarray(t_i.action), np.asarray(traj.action[i]))
        np.testing.assert_allclose(np.asarray(r_i), np.asarray(returns[i]), atol=1e-5)
        chex.assert_trees_all_close(
            s_i.online_params, jax.tree_util.tree_map(row, state.online_params), atol=1e-4
        )


@pytest.mark.pipeline
def test_greedy_policy_with_core_rollout(probe_run):
    trainer, _, _, (state, _, _) = probe_run
    (st, _), params = _row(state, "one_step_action_reward"), pe.one_step_action_reward((-1, 0.5, 1))

    @jax.jit
    def run(key):
        k_roll, k_eps = jax.random.split(key)
        traj = rollout(ENV, trainer.policy(st), k_roll, params)
        explore = jax.vmap(lambda k: trainer.policy(st, 1.0)(k, jnp.eye(3)[0]))(
            jax.random.split(k_eps, 600)
        )
        return traj, explore

    traj, explore = run(jax.random.PRNGKey(5))
    assert int(traj.action[0]) == 2 and float(traj.episode_return) == 1.0
    counts = np.bincount(np.asarray(explore), minlength=3)
    np.testing.assert_allclose(counts / 600, 1 / 3, atol=0.07)


# --------------------------------------------------------------------------------- reward stats


@pytest.mark.pipeline
def test_reward_stats_exact_chain_random_actions_and_vmap():
    params = stack_trees(
        [pe.two_step_chain(1.0), pe.two_step_chain(4.0), pe.one_step_action_reward((0.0, 2.0, 4.0))]
    )
    keys = jax.random.split(jax.random.PRNGKey(0), 3)
    stats = jax.jit(jax.vmap(lambda k, p: random_policy_reward_stats(ENV, k, p, 3000)))(
        keys, params
    )
    stats = np.asarray(stats)
    # Chain: valid steps are (0, r) every episode whatever the policy; the third (invalid) step
    # is excluded (else the mean would be r/3).
    np.testing.assert_allclose(stats[:2], [[0.5, 0.5], [2.0, 2.0]], rtol=1e-5)
    # Uniform over rewards {0, 2, 4}: mean 2, population std sqrt(8/3) (3000 draws).
    np.testing.assert_allclose(stats[2], [2.0, np.sqrt(8 / 3)], atol=0.1)
    with pytest.raises(ValueError, match="num_episodes"):
        random_policy_reward_stats(ENV, keys[0], params, num_episodes=0)


@pytest.mark.slow
def test_reward_stats_reproduce_hiv_preset_rows():
    hiv = pytest.importorskip("dpt_jax.envs.hiv")
    from dpt_jax.envs.presets import load_presets

    env = hiv.HIV()
    rows = np.asarray(load_presets()["hiv_reward_standardization"]["rows"])
    keys = jax.random.split(jax.random.PRNGKey(0), env.num_presets)
    stats = jax.jit(jax.vmap(lambda k, p: random_policy_reward_stats(env, k, p, 20)))(
        keys, env.presets()
    )
    stats = np.asarray(stats)
    # Random-policy estimates: agree with the shipped rows to a fraction of the reward spread.
    np.testing.assert_allclose(stats[:, 0], rows[:, 0], atol=0.1 * rows[:, 1].min())
    np.testing.assert_allclose(stats[:, 1], rows[:, 1], rtol=0.05)
