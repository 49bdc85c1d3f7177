"""Ring-buffer semantics of the functional replay buffer, against a plain Python reference."""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dpt_jax.learn.replay import replay_add, replay_init, replay_sample


def _add(buf, i, valid=True):
    obs = jnp.full((2,), i, jnp.float32)
    return replay_add(buf, obs, i, 10.0 * i, obs + 0.5, i % 2 == 0, valid)


def test_init_validation():
    with pytest.raises(ValueError, match="capacity"):
        replay_init(0, 2)
    with pytest.raises(ValueError, match="obs_dim"):
        replay_init(3, 0)


def test_ring_buffer_overwrites_oldest_like_python_reference():
    capacity = 3
    buf = replay_init(capacity, 2)
    ref = [None] * capacity
    pos = size = 0
    add = jax.jit(_add, static_argnums=2)
    for i in range(7):
        buf = add(buf, i, True)
        ref[pos] = i
        pos, size = (pos + 1) % capacity, min(size + 1, capacity)
        assert int(buf.pos) == pos and int(buf.size) == size
    np.testing.assert_array_equal(np.asarray(buf.action), np.asarray(ref))
    np.testing.assert_allclose(np.asarray(buf.reward), 10.0 * np.asarray(ref))
    np.testing.assert_allclose(np.asarray(buf.obs[:, 0]), np.asarray(ref, np.float32))
    np.testing.assert_allclose(np.asarray(buf.next_obs[:, 1]), np.asarray(ref) + 0.5)
    np.testing.assert_array_equal(np.asarray(buf.terminated), np.asarray(ref) % 2 == 0)


@pytest.mark.pipeline
def test_invalid_write_is_noop_and_vmaps():
    buf = _add(replay_init(3, 2), 1)
    chex.assert_trees_all_equal(_add(buf, 5, valid=False), buf)
    both = jax.tree_util.tree_map(lambda x: jnp.stack([x, x]), buf)
    out = jax.vmap(_add, in_axes=(0, None, 0))(both, 5, jnp.asarray([True, False]))
    assert out.size.tolist() == [2, 1] and out.pos.tolist() == [2, 1]
    assert out.action[:, 1].tolist() == [5, 0]
    chex.assert_trees_all_equal(jax.tree_util.tree_map(lambda x: x[1], out), buf)


@pytest.mark.pipeline
def test_sample_uniform_over_filled_part_only():
    buf = replay_init(10, 2)
    for i in (1, 2, 3):
        buf = _add(buf, i)
    batch = jax.jit(replay_sample, static_argnums=2)(buf, jax.random.PRNGKey(0), 3000)
    counts = np.bincount(np.asarray(batch.action), minlength=10)
    assert counts[0] == 0 and counts[4:].sum() == 0  # empty slots (action 0) never drawn
    np.testing.assert_allclose(counts[1:4] / 3000, 1 / 3, atol=0.04)
    # Fields of one sample stay aligned.
    np.testing.assert_allclose(np.asarray(batch.reward), 10.0 * np.asarray(batch.action))
    np.testing.assert_allclose(np.asarray(batch.next_obs[:, 0]), np.asarray(batch.action) + 0.5)
    again = replay_sample(buf, jax.random.PRNGKey(0), 3000)
    chex.assert_trees_all_equal(again, batch)
