"""Tests of the distilled policy pi(s, w; Y)."""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dpt_jax.envs.core import stack_trees
from dpt_jax.learn import policy as P

FAST = P.PolicyConfig(learning_rate=1e-2, num_steps=2000, batch_size=256)


def _rule(s: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Four actions: move along the axis where |s| is largest, in a direction set by sign(w)."""
    u = s * np.sign(w[:, :1])
    scores = np.stack([u[:, 0], -u[:, 0], u[:, 1], -u[:, 1]], axis=1)
    return scores.argmax(axis=1)


def _data(seed: int, n: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    s = rng.uniform(-1.0, 1.0, (n, 2))
    w = rng.uniform(-1.0, 1.0, (n, 1))
    return np.concatenate([s, w], axis=1).astype(np.float32), _rule(s, w)


@pytest.fixture(scope="module")
def fitted():
    x, y = _data(0, 8192)
    state, losses = P.train(jax.random.key(0), FAST, x, y, np.ones(len(y), bool), 4, 1000)
    return state, losses


@pytest.mark.parametrize(
    "field,value",
    [("learning_rate", 0.0), ("batch_size", 0), ("hidden", (32, 0)), ("weight_decay", -1.0),
     ("latent_noise", -0.1)],
)
def test_config_validation(field, value):
    with pytest.raises(ValueError, match=field):
        P.PolicyConfig(**{field: value})


@pytest.mark.pipeline
def test_fits_sign_flipping_rule_held_out(fitted):
    state, losses = fitted
    xt, yt = _data(1, 4096)
    acc = float(P.accuracy(state, xt, yt))
    assert acc >= 0.95, acc
    # Independent check of accuracy(): numpy argmax of the logits.
    pred = np.asarray(P.apply(state, xt)).argmax(1)
    np.testing.assert_allclose(acc, np.mean(pred == yt), atol=1e-6)
    assert float(losses[-200:].mean()) < 0.25 * float(losses[:10].mean())
    # The rule flips with the sign of w: the same state with -w gets the opposite action.
    s = np.array([[0.8, 0.1], [-0.1, 0.7]], np.float32)
    a_pos = np.asarray(P.act(state, s, np.array([0.7], np.float32)))
    a_neg = np.asarray(P.act(state, s, np.array([-0.7], np.float32)))
    np.testing.assert_array_equal(a_pos, [0, 2])
    np.testing.assert_array_equal(a_neg, [1, 3])


@pytest.mark.pipeline
def test_act_vmaps_over_obs_and_instances(fitted):
    state, _ = fitted
    rng = np.random.default_rng(2)
    obs = rng.uniform(-1, 1, (3, 5, 2)).astype(np.float32)  # 3 instances x 5 states
    ws = rng.uniform(-1, 1, (3, 1)).astype(np.float32)
    per_instance = jax.vmap(jax.vmap(P.act, in_axes=(None, 0, None)), in_axes=(None, 0, 0))
    got = np.asarray(jax.jit(per_instance)(state, obs, ws))
    want = np.array([[int(P.act(state, obs[i, j], ws[i])) for j in range(5)] for i in range(3)])
    np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(np.asarray(P.act(state, obs[1], ws[1])), want[1])  # broadcast


@pytest.mark.pipeline
def test_first_loss_is_cross_entropy_of_the_only_valid_row():
    x = np.random.default_rng(3).normal(size=(5, 3)).astype(np.float32)
    y = np.array([0, 1, 2, 1, 0])
    valid = np.array([False, False, True, False, False])
    cfg = P.PolicyConfig(batch_size=16, num_steps=3)
    state = P.init(jax.random.key(1), cfg, x, 3, valid)
    np.testing.assert_allclose(state.input_mean, x[2], atol=1e-6)  # stats from the valid row only
    z = np.asarray(P.apply(state, x[2]), np.float64)
    ce = np.log(np.exp(z).sum()) - z[2]
    _, losses = P.fit(jax.random.key(2), cfg, state, x, y, valid)
    assert losses.shape == (3,)
    np.testing.assert_allclose(float(losses[0]), ce, rtol=1e-5)


@pytest.mark.pipeline
def test_padding_rows_are_ignored():
    x, y = _data(4, 512)
    cfg = P.PolicyConfig(num_steps=50, batch_size=64)
    rng = np.random.default_rng(5)
    # Interleave 300 padding rows of garbage inputs and labels.
    n_total = 812
    pad_pos = np.sort(rng.choice(n_total, 300, replace=False))
    valid = np.ones(n_total, bool)
    valid[pad_pos] = False
    xp = np.full((n_total, 3), 1e3, np.float32)
    yp = np.full(n_total, 3)
    xp[valid], yp[valid] = x, y
    s_clean = P.init(jax.random.key(0), cfg, x, 4)
    s_pad = P.init(jax.random.key(0), cfg, xp, 4, valid)
    chex.assert_trees_all_close(s_clean.input_mean, s_pad.input_mean, rtol=1e-5, atol=1e-6)
    chex.assert_trees_all_close(s_clean.input_std, s_pad.input_std, rtol=1e-5)
    s_clean, l_clean = P.fit(jax.random.key(7), cfg, s_clean, x, y, np.ones(512, bool))
    s_pad, l_pad = P.fit(jax.random.key(7), cfg, s_pad, xp, yp, valid)
    chex.assert_trees_all_close(l_clean, l_pad, rtol=1e-4, atol=1e-6)
    chex.assert_trees_all_close(s_clean.params, s_pad.params, rtol=1e-4, atol=1e-6)


@pytest.mark.pipeline
def test_same_key_same_result_and_chunks_trace_once():
    x, y = _data(6, 256)
    valid = np.ones(256, bool)
    cfg = P.PolicyConfig(num_steps=20, batch_size=32)
    state0 = P.init(jax.random.key(0), cfg, x, 4)
    a, la = P.fit(jax.random.key(1), cfg, state0, x, y, valid)
    b, lb = P.fit(jax.random.key(1), cfg, state0, x, y, valid)
    c, lc = P.fit(jax.random.key(2), cfg, state0, x, y, valid)
    np.testing.assert_array_equal(np.asarray(la), np.asarray(lb))
    chex.assert_trees_all_equal(a.params, b.params)
    assert not np.allclose(np.asarray(la), np.asarray(lc))

    counted = jax.jit(
        chex.assert_max_traces(P._fit_impl, n=1), static_argnames=("config", "num_steps")
    )
    state, key = state0, jax.random.key(3)
    for _ in range(3):
        key, sub = jax.random.split(key)
        state, _ = counted(sub, cfg, state, x, y, valid, 10)


@pytest.mark.pipeline
def test_weight_decay_changes_the_fit():
    x, y = _data(8, 256)
    valid = np.ones(256, bool)
    plain = P.PolicyConfig(num_steps=20, batch_size=32, learning_rate=1e-2)
    decayed = P.PolicyConfig(num_steps=20, batch_size=32, learning_rate=1e-2, weight_decay=0.5)
    s = P.init(jax.random.key(0), plain, x, 4)
    a, _ = P.fit(jax.random.key(1), plain, s, x, y, valid)
    s_wd = P.init(jax.random.key(0), decayed, x, 4)
    b, _ = P.fit(jax.random.key(1), decayed, s_wd, x, y, valid)
    norm = lambda t: sum(float(jnp.sum(v**2)) for v in jax.tree_util.tree_leaves(t))  # noqa: E731
    assert norm(b.params) < norm(a.params)


@pytest.mark.pipeline
def test_distillation_data_layout():
    rng = np.random.default_rng(9)
    n, e, t, d, k = 3, 2, 4, 5, 2
    obs = rng.normal(size=(n, e, t, d)).astype(np.float32)
    actions = rng.integers(0, 4, (n, e, t))
    valid = rng.random((n, e, t)) > 0.3
    latents = rng.normal(size=(4, k)).astype(np.float32)
    instance = np.array([2, 0, 3])
    inputs, acts, val = P.distillation_data(obs, actions, valid, latents, instance)
    for i in range(n):
        for j in range(e):
            for s in range(t):
                r = (i * e + j) * t + s
                np.testing.assert_array_equal(inputs[r, :d], obs[i, j, s])
                np.testing.assert_array_equal(inputs[r, d:], latents[instance[i]])
                assert acts[r] == actions[i, j, s] and val[r] == valid[i, j, s]
    per_step = np.broadcast_to(instance[:, None, None], (n, e, t))
    same = P.distillation_data(obs, actions, valid, latents, per_step)
    chex.assert_trees_all_equal(same, (inputs, acts, val))
    mixed = per_step.copy()
    mixed[1, 1] = 1  # the second episode of group 1 uses latent row 1
    inputs_m, _, _ = P.distillation_data(obs, actions, valid, latents, mixed)
    np.testing.assert_array_equal(inputs_m[(1 * e + 1) * t : (1 * e + 2) * t, d:], latents[[1] * t])
    np.testing.assert_array_equal(inputs_m[(1 * e) * t : (1 * e + 1) * t, d:], latents[[0] * t])
    with pytest.raises(ValueError, match="instance"):
        P.distillation_data(obs, actions, valid, latents, instance[:2])
    with pytest.raises(ValueError, match="latents"):
        P.distillation_data(obs, actions, valid, latents)  # 4 latent rows for 3 groups
    with pytest.raises(ValueError, match="actions"):
        P.distillation_data(obs, actions[:, :1], valid, latents, instance)


def _two_latent_data(seed: int, n: int, w_noise: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Only two training latents, (1, 1) and (-1, -1), as in navigation's two classes."""
    rng = np.random.default_rng(seed)
    s = rng.uniform(-1.0, 1.0, (n, 2))
    w = np.where(rng.random((n, 1)) < 0.5, 1.0, -1.0) * np.ones((n, 2))
    w = w + w_noise * rng.normal(size=w.shape)
    return np.concatenate([s, w], axis=1).astype(np.float32), _rule(s, w)


@pytest.mark.slow
def test_latent_noise_makes_the_policy_robust_near_the_training_latents():
    x, y = _two_latent_data(0, 4096)
    valid = np.ones(len(y), bool)
    cfg = P.PolicyConfig(learning_rate=1e-2, num_steps=3000, latent_noise=0.3)
    state = P.init(jax.random.key(0), cfg, x, 4, latent_dim=2)
    np.testing.assert_array_equal(np.asarray(state.latent_mask), [0, 0, 1, 1])
    state, _ = P.fit(jax.random.key(1), cfg, state, x, y, valid)
    # w_b off the two points (noise 0.3 in raw units): the rule is still sign(w[0]) there
    xt, yt = _two_latent_data(1, 4096, w_noise=0.3)
    assert float(P.accuracy(state, xt, yt)) >= 0.9
    with pytest.raises(ValueError, match="latent_dim"):
        P.init(jax.random.key(0), cfg, x, 4, latent_dim=5)


@pytest.mark.pipeline
def test_latent_noise_leaves_state_columns_alone():
    x, y = _data(3, 512)
    valid = np.ones(len(y), bool)
    plain = P.PolicyConfig(num_steps=30, batch_size=32)
    noisy = P.PolicyConfig(num_steps=30, batch_size=32, latent_noise=1.0)
    a, _ = P.fit(jax.random.key(1), plain, P.init(jax.random.key(0), plain, x, 4), x, y, valid)
    b, _ = P.fit(jax.random.key(1), noisy, P.init(jax.random.key(0), noisy, x, 4), x, y, valid)
    chex.assert_trees_all_equal(a.params, b.params)  # latent_dim=0: no column is noised
    c_state = P.init(jax.random.key(0), noisy, x, 4, latent_dim=1)
    c, _ = P.fit(jax.random.key(1), noisy, c_state, x, y, valid)
    assert not np.allclose(
        np.asarray(c.params["params"]["Dense_0"]["kernel"]),
        np.asarray(a.params["params"]["Dense_0"]["kernel"]),
    )


@pytest.mark.pipeline
def test_ensemble_acts_on_the_mean_log_probabilities(fitted):
    state, _ = fitted
    # A second member that prefers action 3 everywhere by a margin set through its output bias.
    params = jax.tree_util.tree_map(jnp.zeros_like, state.params)
    bias = params["params"]["Dense_1"]["bias"].at[3].set(2.0)
    params["params"]["Dense_1"]["bias"] = bias
    biased = state.replace(params=params)
    members = stack_trees([state, biased])
    rng = np.random.default_rng(3)
    obs = rng.uniform(-1, 1, (64, 2)).astype(np.float32)
    w = np.array([0.5], np.float32)
    # Reference: numpy log-softmax of each member's logits, averaged.
    def log_softmax(z):
        z = np.asarray(z, np.float64)
        z = z - z.max(-1, keepdims=True)
        return z - np.log(np.exp(z).sum(-1, keepdims=True))

    want = 0.5 * (log_softmax(P.logits(state, obs, w)) + log_softmax(P.logits(biased, obs, w)))
    np.testing.assert_array_equal(np.asarray(P.ensemble_act(members, obs, w)), want.argmax(-1))
    # The bias pulls some, not all, of the first member's choices to action 3.
    alone = np.asarray(P.act(state, obs, w))
    mixed = np.asarray(P.ensemble_act(members, obs, w))
    assert 0 < np.sum(mixed != alone) < len(obs) and np.all(mixed[mixed != alone] == 3)
    # One member acts exactly as the network itself.
    np.testing.assert_array_equal(np.asarray(P.ensemble_act(stack_trees([state]), obs, w)), alone)
