"""Tests of the PCA embedding baseline, and of pi_PCA (the distilled policy on PCA latents)."""

from __future__ import annotations

import chex
import jax
import numpy as np
import pytest

from dpt_jax.learn import pca
from dpt_jax.learn import policy as P


def _reference_features(obs, action, next_obs, valid, num_actions):
    """Plain numpy float64 loop over actions."""
    d = obs.shape[-1]
    delta = (next_obs.astype(np.float64) - obs).reshape(-1, d)
    action, valid = action.reshape(-1), valid.reshape(-1)
    overall = delta[valid].mean(0) if valid.any() else np.zeros(d)
    blocks = []
    for a in range(num_actions):
        rows = valid & (action == a)
        blocks.append(delta[rows].mean(0) if rows.any() else overall)
    return np.concatenate(blocks)


def _transitions(seed, shape, d=3, num_actions=4, skip_action=None):
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=shape + (d,)).astype(np.float32)
    next_obs = (obs + rng.normal(size=obs.shape)).astype(np.float32)
    action = rng.integers(0, num_actions, shape)
    if skip_action is not None:
        action = np.where(action == skip_action, (skip_action + 1) % num_actions, action)
    valid = rng.random(shape) > 0.25
    return obs, action, next_obs, valid


def _sign_fix(v):
    pivot = np.abs(v).argmax(0)
    return v * np.where(v[pivot, np.arange(v.shape[1])] < 0, -1.0, 1.0)


def test_transition_features_match_loop_and_fill_unseen_action():
    obs, action, next_obs, valid = _transitions(0, (2, 40), skip_action=2)
    # Garbage in an invalid row that took the otherwise unseen action must not leak in.
    action[0, 0], valid[0, 0], next_obs[0, 0] = 2, False, 1e6
    psi = np.asarray(pca.transition_features(obs, action, next_obs, valid, 4))
    want = _reference_features(obs, action, next_obs, valid, 4)
    np.testing.assert_allclose(psi, want, rtol=1e-5, atol=1e-5)
    overall = (next_obs - obs)[valid].mean(0)
    np.testing.assert_allclose(psi[6:9], overall, rtol=1e-5, atol=1e-5)  # the fill for action 2
    flat = pca.transition_features(
        obs.reshape(-1, 3), action.reshape(-1), next_obs.reshape(-1, 3), valid.reshape(-1), 4
    )
    np.testing.assert_allclose(flat, psi, rtol=1e-6, atol=1e-6)
    none = pca.transition_features(obs, action, next_obs, np.zeros_like(valid), 4)
    np.testing.assert_array_equal(np.asarray(none), np.zeros(12))


def test_transition_features_vmap_equals_loop_and_jits_once():
    batches = [_transitions(s, (30,)) for s in range(5)]
    obs, action, next_obs, valid = (np.stack(x) for x in zip(*batches, strict=True))
    got = jax.vmap(pca.transition_features, in_axes=(0, 0, 0, 0, None))(
        obs, action, next_obs, valid, 4
    )
    want = np.stack([_reference_features(*b, 4) for b in batches])
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)

    counted = jax.jit(
        chex.assert_max_traces(pca.transition_features.__wrapped__, n=1),
        static_argnames=("num_actions",),
    )
    for b in batches:
        np.testing.assert_allclose(
            counted(*b, num_actions=4), _reference_features(*b, 4), rtol=1e-5, atol=1e-5
        )


@pytest.mark.parametrize("center", [True, False])
def test_fit_pca_matches_numpy_svd(center):
    rng = np.random.default_rng(1)
    # Distinct singular values so the basis is well defined.
    psi = rng.normal(size=(12, 8)) @ np.diag([5.0, 3.0, 2.0, 1.0, 0.5, 0.3, 0.2, 0.1]) + 2.0
    emb = pca.fit_pca(psi.astype(np.float32), 3, center=center)
    mean = psi.mean(0) if center else np.zeros(8)
    _, s, vt = np.linalg.svd(psi - mean, full_matrices=False)
    v = _sign_fix(vt[:3].T)
    np.testing.assert_allclose(emb.mean, mean, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(emb.singular_values, s[:3], rtol=1e-4)
    np.testing.assert_allclose(emb.components, v, atol=1e-4)
    assert np.all(np.asarray(emb.components)[np.abs(v).argmax(0), [0, 1, 2]] > 0)
    new = rng.normal(size=(4, 8)) + 2.0
    np.testing.assert_allclose(pca.project(emb, new), (new - mean) @ v, rtol=1e-4, atol=1e-4)
    # Sign convention makes the basis deterministic: -psi has the same (centred) components.
    if center:
        flipped = pca.fit_pca(-psi.astype(np.float32), 3)
        np.testing.assert_allclose(flipped.components, emb.components, atol=1e-5)


def test_fit_pca_validates_k():
    psi = np.ones((4, 6), np.float32)
    for k in (0, 5):
        with pytest.raises(ValueError, match="k must be"):
            pca.fit_pca(psi, k)
    with pytest.raises(ValueError, match="psi_matrix"):
        pca.fit_pca(psi[0], 1)


# --- pi_PCA on a synthetic family -----------------------------------------------------------

_DIRS = np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])


def _family_rollouts(rng, theta, n_steps):
    """Random-action transitions s' = s + 0.3 * theta * dir(a) in [-1, 1]^2, plus the expert's
    labels: the action that moves closest to the origin (it flips with the sign of theta)."""
    n = theta.shape[0]
    s = rng.uniform(-1, 1, (n, n_steps, 2))
    a = rng.integers(0, 4, (n, n_steps))
    s_next = s + 0.3 * theta[:, None, None] * _DIRS[a] + 0.01 * rng.normal(size=s.shape)
    cand = s[:, :, None, :] + 0.3 * theta[:, None, None, None] * _DIRS  # (n, T, 4, 2)
    expert = np.linalg.norm(cand, axis=-1).argmin(-1)
    return s.astype(np.float32), a, s_next.astype(np.float32), expert


@pytest.mark.pipeline
def test_pi_pca_distils_a_latent_dependent_policy():
    rng = np.random.default_rng(2)
    theta_train = np.concatenate([rng.uniform(-1, -0.3, 6), rng.uniform(0.3, 1, 6)])
    theta_test = np.array([-0.8, -0.5, 0.45, 0.9])
    feats = jax.vmap(pca.transition_features, in_axes=(0, 0, 0, 0, None))

    s, a, s_next, expert = _family_rollouts(rng, theta_train, 256)
    psi = feats(s, a, s_next, np.ones(a.shape, bool), 4)
    emb = pca.fit_pca(psi, 1)
    w_train = pca.project(emb, psi)  # (12, 1)
    assert abs(np.corrcoef(np.asarray(w_train[:, 0]), theta_train)[0, 1]) > 0.99

    valid = np.ones(a.shape, bool)[:, None]
    inputs, actions, mask = P.distillation_data(s[:, None], expert[:, None], valid, w_train)
    cfg = P.PolicyConfig(learning_rate=1e-2, num_steps=1500)
    state, _ = P.train(jax.random.key(0), cfg, inputs, actions, mask, 4, chunk_size=500)

    # New instances: w_PCA from their own transitions, then act with pi(s, w_PCA).
    s_b, a_b, s_next_b, expert_b = _family_rollouts(rng, theta_test, 256)
    w_b = pca.project(emb, feats(s_b, a_b, s_next_b, np.ones(a_b.shape, bool), 4))
    acts = jax.vmap(P.act, in_axes=(None, 0, 0))(state, s_b, w_b)
    acc = float(np.mean(np.asarray(acts) == expert_b))
    assert acc >= 0.9, acc
    # Without the latent the expert is not predictable: the same s with the mean w does far worse.
    acts_blind = jax.vmap(P.act, in_axes=(None, 0, None))(state, s_b, w_train.mean(0))
    assert float(np.mean(np.asarray(acts_blind) == expert_b)) < 0.75
