"""The batch D reduced chunk by chunk on the device: psi's running sums against psi of the whole
batch, and the BNN's rows a uniform sample without replacement of each instance's valid rows."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dpt_jax.envs.core import Trajectory
from dpt_jax.learn import pca
from dpt_jax.transfer import batch_data

N, E, T, D, A = 2, 3, 10, 2, 3


def _chunk(seed: int, valid_rate: float = 0.7) -> Trajectory:
    r = np.random.default_rng(seed)
    shape = (N, E, T)
    return Trajectory(
        obs=jnp.asarray(r.normal(size=(*shape, D)), jnp.float32),
        action=jnp.asarray(r.integers(0, A, shape), jnp.int32),
        reward=jnp.zeros(shape),
        next_obs=jnp.asarray(r.normal(size=(*shape, D)), jnp.float32),
        terminated=jnp.zeros(shape, bool),
        truncated=jnp.zeros(shape, bool),
        valid=jnp.asarray(r.random(shape) < valid_rate),
        fault=jnp.asarray(r.random(shape) < 0.05),
    )


def _chunked(key, chunks, per):
    s = batch_data.empty_summary(N, per, D, A)
    for i, c in enumerate(chunks):
        s = batch_data.add_chunk(s, jax.random.fold_in(key, i), c, jnp.int32(i * E * T), A)
    return batch_data.finish_summary(s)


@pytest.mark.pipeline
def test_running_sums_give_the_whole_batch_psi_and_rows_are_valid_distinct_and_ordered():
    chunks = [_chunk(s) for s in range(3)]
    whole = jax.tree_util.tree_map(lambda *xs: jnp.concatenate(xs, axis=1), *chunks)
    per = 12
    psi, rows = _chunked(jax.random.key(0), chunks, per)
    ok = np.asarray(whole.valid & ~whole.fault)
    for i in range(N):
        ref = pca.transition_features(whole.obs[i], whole.action[i], whole.next_obs[i],
                                      ok[i], A)
        np.testing.assert_allclose(psi[i], ref, rtol=1e-5, atol=1e-6)
        sl = slice(i * per, (i + 1) * per)
        valid = np.asarray(rows.valid[sl])
        assert valid.sum() == min(per, ok[i].sum())
        assert np.all(np.asarray(rows.instance[sl]) == i)
        flat_obs = np.asarray(whole.obs[i]).reshape(-1, D)
        picked = [int(np.flatnonzero((flat_obs == o).all(1))[0])
                  for o in np.asarray(rows.obs[sl])[valid]]
        assert len(set(picked)) == len(picked)  # without replacement
        assert all(ok[i].reshape(-1)[p] for p in picked)  # only valid, fault-free rows
        assert picked == sorted(picked)  # in the order of D
        np.testing.assert_array_equal(  # each row's next_obs and action are its own
            np.asarray(rows.next_obs[sl])[valid],
            np.asarray(whole.next_obs[i]).reshape(-1, D)[picked],
        )
    # A cap above the valid rows keeps all of them.
    _, everything = _chunked(jax.random.key(1), chunks, 200)
    assert int(np.asarray(everything.valid).sum()) == int(ok.sum())


@pytest.mark.pipeline
def test_sample_is_uniform_over_chunks():
    """Every valid transition of every chunk is kept with probability per / valid count."""
    chunks = [_chunk(10 + s, valid_rate=1.0) for s in range(2)]
    chunks = [c.replace(fault=jnp.zeros_like(c.fault)) for c in chunks]
    per, trials = 6, 400
    positions = np.zeros((N, 2 * E * T))
    flat = np.concatenate([np.asarray(c.obs).reshape(N, -1, D) for c in chunks], axis=1)
    for t in range(trials):
        _, rows = _chunked(jax.random.key(100 + t), chunks, per)
        for i in range(N):
            for o in np.asarray(rows.obs[i * per:(i + 1) * per]):
                positions[i, np.flatnonzero((flat[i] == o).all(1))[0]] += 1
    expected = trials * per / (2 * E * T)  # 40 per transition
    # Binomial(400, 0.1): sd 6; the first and the second chunk's rows alike.
    assert np.abs(positions - expected).max() < 5 * np.sqrt(expected * 0.9)
    first, second = positions[:, : E * T].mean(), positions[:, E * T:].mean()
    assert abs(first - second) < 3.0
