"""Tests of the BB-α BNN transition model (dpt_jax.learn.bnn) against numpy references."""

from __future__ import annotations

import dataclasses

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats
from scipy.special import expit, logsumexp

from dpt_jax.envs.core import Trajectory
from dpt_jax.learn import bnn, bnn_inference

_ENERGY = jax.jit(bnn.energy, static_argnums=0)


# ----------------------------------------------------------------------------------------------
# tiny network, explicit noise: numpy references of the energy and of the ELBO

OBS_DIM, NUM_ACTIONS, LATENT = 2, 2, 1
TINY = bnn.BNNConfig(hidden=(3,), num_samples=4, latent_dim=LATENT, batch_size=8)


def _tiny_problem(rho_mode: str, seed: int = 0, prior_var: float = 1.0):
    """Random posterior, inputs, targets, mask and noise for a 5-3-2 network."""
    rng = np.random.default_rng(seed)
    n = 8
    data = bnn.TransitionData(
        obs=jnp.asarray(rng.normal(size=(n, OBS_DIM)), jnp.float32),
        action=jnp.asarray(rng.integers(0, NUM_ACTIONS, n), jnp.int32),
        next_obs=jnp.asarray(rng.normal(size=(n, OBS_DIM)), jnp.float32),
        instance=jnp.zeros(n, jnp.int32),
        valid=jnp.ones(n, bool),
    )
    config = dataclasses.replace(TINY, prior_var=prior_var)
    state = bnn.init(jax.random.key(seed), config, data, NUM_ACTIONS, 1)
    leaves, treedef = jax.tree_util.tree_flatten(state.posterior.mean)
    means = [rng.normal(0.0, 0.5, x.shape) for x in leaves]
    if rho_mode == "moderate":
        rhos = [rng.normal(0.0, 1.0, x.shape) for x in leaves]
    else:  # the initial regime: tiny variances, huge m²/(2v)
        rhos = [np.full(x.shape, -10.0) for x in leaves]
    post = bnn.Posterior(
        mean=treedef.unflatten([jnp.asarray(m, jnp.float32) for m in means]),
        rho=treedef.unflatten([jnp.asarray(r, jnp.float32) for r in rhos]),
        log_noise_var=jnp.asarray(-0.5, jnp.float32),
    )
    in_dim = OBS_DIM + NUM_ACTIONS + LATENT
    x = rng.normal(size=(n, in_dim)).astype(np.float32)
    y = rng.normal(size=(n, OBS_DIM)).astype(np.float32)
    mask = np.array([1, 1, 0, 1, 1, 1, 0, 1], bool)
    d = sum(m.size for m in means)
    noise = rng.normal(size=(config.num_samples, d)).astype(np.float32)
    return config, post, treedef, means, rhos, x, y, mask, noise


def _np_networks(treedef, means, rhos, noise, prior_var):
    """Per sample k: the weight pytree (float64) and the flat m, v, W."""
    m = np.concatenate([a.ravel() for a in means]).astype(np.float64)
    v = prior_var * expit(np.concatenate([a.ravel() for a in rhos]).astype(np.float64))
    w_flat = m + np.sqrt(v) * noise.astype(np.float64)
    nets = []
    for w in w_flat:
        parts, start = [], 0
        for a in means:
            parts.append(w[start : start + a.size].reshape(a.shape))
            start += a.size
        nets.append(treedef.unflatten(parts))
    return m, v, w_flat, nets


def _np_mlp(net, x):
    h = x.astype(np.float64)
    for j, layer in enumerate(net):
        h = h @ layer["w"] + layer["b"]
        if j < len(net) - 1:
            h = np.maximum(h, 0.0)
    return h


def _np_log_lik(nets, x, y, log_noise_var):
    sd = np.sqrt(np.exp(log_noise_var))
    return np.stack([stats.norm.logpdf(y, _np_mlp(net, x), sd).sum(-1) for net in nets])  # (K, B)


def _np_energy(alpha, n_data, prior_var, treedef, means, rhos, x, y, mask, noise, lnv):
    """The facts-sheet formula, literally: natural-parameter site, log Z_q, log Z_prior."""
    m, v, w_flat, nets = _np_networks(treedef, means, rhos, noise, prior_var)
    eta1 = (m / v - 0.0) / n_data
    eta2 = (-1.0 / (2 * v) + 1.0 / (2 * prior_var)) / n_data
    log_f = w_flat @ eta1 + (w_flat**2) @ eta2  # (K,)
    ll = _np_log_lik(nets, x, y, lnv)
    k = noise.shape[0]
    rows = logsumexp(alpha * (ll - log_f[:, None]), axis=0) - np.log(k)
    nb = mask.sum()
    log_zq = np.sum(0.5 * np.log(2 * np.pi * v) + m**2 / (2 * v))
    log_zp = 0.5 * m.size * np.log(2 * np.pi * prior_var)
    data = n_data / nb / alpha * rows[mask].sum() if nb else 0.0
    return -log_zq + log_zp - data


@pytest.mark.pipeline
@pytest.mark.parametrize("rho_mode", ["moderate", "init"])
@pytest.mark.parametrize("alpha,prior_var", [(0.5, 1.0), (1.0, 2.0)])
def test_energy_matches_numpy_formula(rho_mode, alpha, prior_var):
    config, post, treedef, means, rhos, x, y, mask, noise = _tiny_problem(rho_mode, 1, prior_var)
    config = dataclasses.replace(config, alpha=alpha)
    n_data = 1000.0
    got = _ENERGY(config, post, x, y, mask, jax.random.key(0), n_data, noise=noise)
    want = _np_energy(alpha, n_data, prior_var, treedef, means, rhos, x, y, mask, noise, -0.5)
    np.testing.assert_allclose(float(got), want, rtol=2e-5, atol=1e-2)
    # Sampling from a key draws exactly sample_noise(key).
    key = jax.random.key(7)
    by_key = _ENERGY(config, post, x, y, mask, key, n_data)
    eps = np.asarray(bnn.sample_noise(key, post, config.num_samples))
    want_key = _np_energy(alpha, n_data, prior_var, treedef, means, rhos, x, y, mask, eps, -0.5)
    np.testing.assert_allclose(float(by_key), want_key, rtol=2e-5, atol=1e-2)


def test_energy_empty_batch_is_log_partition_difference():
    config, post, treedef, means, rhos, x, y, _, noise = _tiny_problem("moderate")
    mask = np.zeros(x.shape[0], bool)
    got = _ENERGY(config, post, x, y, mask, jax.random.key(0), 50.0, noise=noise)
    want = _np_energy(0.5, 50.0, 1.0, treedef, means, rhos, x, y, mask, noise, -0.5)
    np.testing.assert_allclose(float(got), want, rtol=1e-5)


def test_small_alpha_gives_negative_elbo():
    """α → 0: the energy tends to the Monte Carlo negative ELBO with the same samples."""
    config, post, treedef, means, rhos, x, y, mask, noise = _tiny_problem("moderate", 2)
    n_data = 200.0
    m, v, w_flat, nets = _np_networks(treedef, means, rhos, noise, 1.0)
    ll = _np_log_lik(nets, x, y, -0.5)
    log_q = stats.norm.logpdf(w_flat, m, np.sqrt(v)).sum(-1)
    log_prior = stats.norm.logpdf(w_flat, 0.0, 1.0).sum(-1)
    scaled_ll = n_data / mask.sum() * ll[:, mask].sum(-1)
    neg_elbo = -np.mean(scaled_ll + log_prior - log_q)

    def gap(alpha):
        cfg = dataclasses.replace(config, alpha=alpha)
        e = _ENERGY(cfg, post, x, y, mask, jax.random.key(0), n_data, noise=noise)
        return abs(float(e) - neg_elbo)

    gaps = [gap(a) for a in (1.0, 1e-2, 1e-3, 1e-4)]
    assert gaps[0] > gaps[1] > gaps[2] > gaps[3]
    assert 0.05 < gaps[2] / gaps[1] < 0.2  # the gap is O(α)
    assert gaps[3] < 1e-3 * abs(neg_elbo)


# ----------------------------------------------------------------------------------------------
# synthetic family: s' = s + 0.3 c_n (cos, sin)(2πa/3) + 0.1 tanh(s)

TRAIN_C = np.array([-1.0, -0.5, 0.0, 0.5, 1.0])
HELDOUT_C = 0.6  # nearest training instance: c = 0.5 (index 3)
FAMILY = bnn.BNNConfig(
    hidden=(16, 16),
    num_samples=8,
    learning_rate=1e-2,
    batch_size=64,
    latent_dim=2,
    latent_learning_rate=1e-2,
    posterior_steps=40,
    latent_steps=20,
)
CHUNK = 8


def _family_data(c, per_instance, seed):
    rng = np.random.default_rng(seed)
    c = np.atleast_1d(c)
    obs = rng.uniform(-1, 1, (c.size, per_instance, 2))
    act = rng.integers(0, 3, (c.size, per_instance))
    ang = 2 * np.pi * act / 3
    step = 0.3 * c[:, None, None] * np.stack([np.cos(ang), np.sin(ang)], -1)
    nxt = obs + step + 0.1 * np.tanh(obs) + 0.01 * rng.normal(size=obs.shape)
    return obs.astype(np.float32), act.astype(np.int32), nxt.astype(np.float32)


def _flat_data(obs, act, nxt):
    i, m = act.shape
    return bnn.TransitionData(
        obs=jnp.asarray(obs.reshape(-1, 2)),
        action=jnp.asarray(act.reshape(-1)),
        next_obs=jnp.asarray(nxt.reshape(-1, 2)),
        instance=jnp.repeat(jnp.arange(i, dtype=jnp.int32), m),
        valid=jnp.ones(i * m, bool),
    )


def _mse(state, data, key):
    pred = bnn_inference.predict(
        key, FAMILY, state, data.obs, data.action, state.latents[data.instance]
    )
    return float(jnp.mean((pred - data.next_obs) ** 2))


@pytest.fixture(scope="module")
def family():
    train = _flat_data(*_family_data(TRAIN_C, 160, 0))
    test = _flat_data(*_family_data(TRAIN_C, 100, 1))
    state0 = bnn.init(jax.random.key(0), FAMILY, train, 3, TRAIN_C.size)
    mse0 = _mse(state0, test, jax.random.key(5))
    state1, hist1 = bnn.fit(jax.random.split(jax.random.key(1), CHUNK), FAMILY, state0, train)
    state2, hist2 = bnn.fit(jax.random.split(jax.random.key(2), CHUNK), FAMILY, state1, train)
    return dict(
        train=train,
        test=test,
        state0=state0,
        state1=state1,
        state=state2,
        hist=(hist1, hist2),
        mse0=mse0,
    )


@pytest.mark.pipeline
def test_fit_energy_falls(family):
    hist1, hist2 = family["hist"]
    assert np.all(np.isfinite(np.asarray(hist1["energy"])))
    assert float(hist2["energy"][-1]) < float(hist1["energy"][0]) - 100.0


@pytest.mark.pipeline
def test_same_key_same_fit_and_one_alternation_at_a_time_equals_one_call(family):
    """The per-alternation loop the batch phase runs for its progress bar: the same numbers."""
    state0, train = family["state0"], family["train"]
    keys = jax.random.split(jax.random.key(1), CHUNK)
    a, ha = bnn.fit(keys, FAMILY, state0, train)
    chex.assert_trees_all_equal((a, ha), (family["state1"], family["hist"][0]))
    state = state0
    for k in keys:
        state, _ = bnn.fit(k[None], FAMILY, state, train)
    chex.assert_trees_all_close(state, a, rtol=1e-5, atol=1e-6)
    b, _ = bnn.fit(jax.random.split(jax.random.key(9), CHUNK), FAMILY, state0, train)
    assert not np.allclose(np.asarray(b.latents), np.asarray(a.latents))


@pytest.mark.pipeline
def test_heldout_prediction_error_falls(family):
    test = family["test"]
    mse1 = _mse(family["state1"], test, jax.random.key(5))
    mse2 = _mse(family["state"], test, jax.random.key(5))
    delta = np.asarray(test.next_obs - test.obs)
    baseline = float(np.mean((delta - delta.mean(0)) ** 2))  # predict the mean change
    assert mse1 < 0.1 * family["mse0"]
    assert mse2 < 1.2 * mse1  # no regression once converged
    assert mse2 < 0.02 * baseline
    assert mse2 < 3 * 0.01**2  # the noise floor is 1e-4 per dimension


@pytest.mark.pipeline
def test_latents_order_instances(family):
    w = np.asarray(family["state"].latents, np.float64)
    centred = w - w.mean(0)
    first_pc = np.linalg.svd(centred, full_matrices=False)[2][0]
    rho = stats.spearmanr(centred @ first_pc, TRAIN_C).statistic
    assert abs(rho) >= 0.9


def _padded(obs, act, nxt, n_valid, fill):
    """80 rows: the first ``n_valid`` real, the rest garbage ``fill`` marked invalid."""
    rows = 80
    obs_p = np.full((rows, 2), fill, np.float32)
    nxt_p = np.full((rows, 2), -fill, np.float32)
    act_p = np.zeros(rows, np.int32)
    obs_p[:n_valid], act_p[:n_valid], nxt_p[:n_valid] = obs[:n_valid], act[:n_valid], nxt[:n_valid]
    return obs_p, act_p, nxt_p, np.arange(rows) < n_valid


@pytest.mark.pipeline
def test_infer_latent_heldout_instance(family):
    state = family["state"]
    obs, act, nxt = _family_data(HELDOUT_C, 64, 3)
    w0 = bnn.latent_mean(state)
    key = jax.random.key(4)
    infer = bnn_inference.infer_latent
    w = infer(key, FAMILY, state, *_padded(obs[0], act[0], nxt[0], 64, 1e3), w0, 150)
    dist = np.linalg.norm(np.asarray(state.latents) - np.asarray(w), axis=1)
    assert int(np.argmin(dist)) == int(np.argmin(np.abs(TRAIN_C - HELDOUT_C)))
    assert np.linalg.norm(np.asarray(w - w0)) > 0.1
    # Padding rows (valid=False) change nothing whatever they hold; no valid row returns w0.
    w_p = infer(key, FAMILY, state, *_padded(obs[0], act[0], nxt[0], 64, -7.0), w0, 150)
    np.testing.assert_allclose(np.asarray(w_p), np.asarray(w), rtol=1e-5, atol=1e-6)
    w_none = infer(key, FAMILY, state, *_padded(obs[0], act[0], nxt[0], 0, 1.0), w0, 150)
    np.testing.assert_array_equal(np.asarray(w_none), np.asarray(w0))


@pytest.mark.pipeline
def test_infer_latent_traces_once_and_vmaps(family):
    state = family["state"]
    counted = jax.jit(
        chex.assert_max_traces(bnn_inference.infer_latent.__wrapped__, n=1),
        static_argnames=("config", "num_steps", "num_samples"),
    )
    obs, act, nxt = _family_data(np.array([0.2, -0.7, 0.9]), 32, 4)
    w0 = jnp.broadcast_to(bnn.latent_mean(state), (3, FAMILY.latent_dim))
    for j, n_valid in enumerate((32, 5, 0)):
        valid = np.arange(32) < n_valid
        counted(jax.random.key(j), FAMILY, state, obs[0], act[0], nxt[0], valid, w0[0], 20)
    valid = np.ones((3, 32), bool)
    ws = bnn_inference.infer_latents(jax.random.key(0), FAMILY, state, obs, act, nxt, valid, w0, 20)
    keys = jax.random.split(jax.random.key(0), 3)
    one = counted(keys[1], FAMILY, state, obs[1], act[1], nxt[1], valid[1], w0[1], 20)
    np.testing.assert_allclose(np.asarray(ws[1]), np.asarray(one), rtol=1e-4, atol=1e-5)


@pytest.mark.pipeline
def test_predict_shapes_and_mean(family):
    state, test = family["state"], family["test"]
    key = jax.random.key(3)
    obs, act, w = test.obs[:10], test.action[:10], state.latents[test.instance[:10]]

    @jax.jit
    def both(o, a, ww):
        return (
            bnn_inference.predict_delta_samples(key, FAMILY, state, o, a, ww),
            bnn_inference.predict(key, FAMILY, state, o, a, ww),
        )

    samples, pred = both(obs, act, w)
    np.testing.assert_allclose(
        np.asarray(pred), np.asarray(obs + samples.mean(0)), rtol=1e-5, atol=1e-6
    )
    # One transition at a time, vmapped (as in model rollouts), gives the same numbers.
    _, mapped = jax.vmap(both)(obs, act, w)
    np.testing.assert_allclose(np.asarray(mapped), np.asarray(pred), rtol=1e-5, atol=1e-5)
    # The K samples are different networks.
    assert float(jnp.std(samples, axis=0).mean()) > 0.0


# ----------------------------------------------------------------------------------------------
# data plumbing and validation


def test_from_trajectory_flattens_instance_major():
    i, e, t, d = 2, 3, 4, 2
    obs = np.arange(i * e * t * d, dtype=np.float32).reshape(i, e, t, d)
    valid = np.ones((i, e, t), bool)
    valid[1, 2, 3] = False
    fault = np.zeros((i, e, t), bool)
    fault[0, 1, 0] = True
    zeros = np.zeros((i, e, t), np.float32)
    traj = Trajectory(
        obs=obs,
        action=np.arange(i * e * t).reshape(i, e, t) % 3,
        reward=zeros,
        next_obs=obs + 1,
        terminated=zeros.astype(bool),
        truncated=zeros.astype(bool),
        valid=valid,
        fault=fault,
    )
    data = bnn.TransitionData.from_trajectory(traj, instance_ids=np.array([7, 4]))
    np.testing.assert_array_equal(np.asarray(data.obs), obs.reshape(-1, d))
    np.testing.assert_array_equal(np.asarray(data.instance), np.repeat([7, 4], e * t))
    assert not bool(data.valid[1 * e * t + 2 * t + 3]) and not bool(data.valid[1 * t])
    assert int(data.pad(30).num_valid) == int(data.num_valid) == i * e * t - 2
    with pytest.raises(ValueError, match="size"):
        data.pad(3)
    with pytest.raises(ValueError, match="instance_ids"):
        bnn.TransitionData.from_trajectory(traj, instance_ids=np.array([1, 2, 3]))


@pytest.mark.parametrize(
    "field,value",
    [
        ("alpha", 1.5),
        ("hidden", (4, 0)),
        ("num_samples", 2.5),
        ("learning_rate", 0.0),
        ("batch_size", 0),
        ("latent_dim", 0),
        ("prior_var", -1.0),
        ("latent_learning_rate", -1e-3),
        ("init_mean_std", -0.1),
        ("posterior_steps", -1),
        ("num_alternations", 0),
    ],
)
def test_config_validation(field, value):
    with pytest.raises(ValueError, match=field):
        bnn.BNNConfig(**{field: value})


@pytest.mark.pipeline
def test_init_and_fit_validation(family):
    data = _flat_data(*_family_data(TRAIN_C[:2], 4, 0))
    with pytest.raises(ValueError, match="data.action"):
        bnn.init(jax.random.key(0), FAMILY, data, 2, 2)
    with pytest.raises(ValueError, match="data.instance"):
        bnn.init(jax.random.key(0), FAMILY, data, 3, 1)
    with pytest.raises(ValueError, match="valid"):
        bnn.init(jax.random.key(0), FAMILY, data.replace(valid=jnp.zeros(8, bool)), 3, 2)
    with pytest.raises(ValueError, match="alt_keys"):
        bnn.fit(jax.random.split(jax.random.key(1), 0), FAMILY, family["state"], family["train"])


@pytest.mark.slow
def test_default_config_fit_improves():
    """Paper hyperparameters (K=50, lr 2.5e-4, 2×25) on the synthetic family."""
    config = bnn.BNNConfig(latent_dim=2)
    train = _flat_data(*_family_data(TRAIN_C, 400, 0))
    test = _flat_data(*_family_data(TRAIN_C, 100, 1))
    state = bnn.init(jax.random.key(0), config, train, 3, TRAIN_C.size)
    state, hist = bnn.fit(jax.random.split(jax.random.key(1), 30), config, state, train)
    pred = bnn_inference.predict(
        jax.random.key(2), config, state, test.obs, test.action, state.latents[test.instance]
    )
    delta = np.asarray(test.next_obs - test.obs)
    baseline = float(np.mean((delta - delta.mean(0)) ** 2))
    assert float(jnp.mean((pred - test.next_obs) ** 2)) < 0.2 * baseline
    assert float(hist["energy"][-1]) < float(hist["energy"][0])
