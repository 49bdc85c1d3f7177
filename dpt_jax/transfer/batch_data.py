"""What the later batch stages need of the experts' transitions D, gathered chunk by chunk on the
device: the PCA baseline's features ``psi_n`` (running sums) and the BNN's training rows (a
capped uniform sample per instance, kept as the chunks arrive)."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from flax import struct

from dpt_jax.envs.core import Trajectory
from dpt_jax.learn import bnn, pca


def summarize(key: jax.Array, traj: Trajectory, cap: int, num_actions: int):
    """``(psi, rows)`` of a whole trajectory (leaves ``(n, E, T, ...)``): :class:`BatchSummary`
    in one chunk (the experts' stage adds its chunks one by one)."""
    n = traj.valid.shape[0]
    obs_dim = traj.obs.shape[-1]
    empty = empty_summary(n, max(1, cap // n), obs_dim, num_actions)
    return finish_summary(add_chunk(empty, key, traj, jnp.int32(0), num_actions))


@struct.dataclass
class BatchSummary:
    """What the later stages need of D, accumulated chunk by chunk on the device: psi's running
    sums and, per instance, a uniform sample without replacement of at most ``per`` valid
    transitions (each transition gets a uniform priority; the ``per`` highest are kept, which
    is a uniform sample of the transitions seen so far)."""

    sums: pca.TransitionSums
    """(n, ...) running sums of state changes per action."""
    rows: bnn.TransitionData
    """(n, per, ...) the kept transitions (``instance`` is each row's position in D)."""
    priority: jax.Array
    """(n, per) their priorities (-1: an invalid transition, -2: an empty row)."""


def empty_summary(n: int, per: int, obs_dim: int, num_actions: int) -> BatchSummary:
    """Nothing seen yet, room for ``per`` transitions per instance."""
    zeros = lambda *shape, dtype=jnp.float32: jnp.zeros((n, *shape), dtype)  # noqa: E731
    return BatchSummary(
        sums=pca.TransitionSums(
            counts=zeros(num_actions), sums=zeros(num_actions, obs_dim), total=zeros(),
            overall=zeros(obs_dim),
        ),
        rows=bnn.TransitionData(
            obs=zeros(per, obs_dim), action=zeros(per, dtype=jnp.int32),
            next_obs=zeros(per, obs_dim), instance=zeros(per, dtype=jnp.int32),
            valid=zeros(per, dtype=jnp.bool_),
        ),
        priority=jnp.full((n, per), -2.0, jnp.float32),
    )


@functools.partial(jax.jit, static_argnames=("num_actions",))
def add_chunk(
    summary: BatchSummary, key: jax.Array, traj: Trajectory, offset: jax.Array, num_actions: int
) -> BatchSummary:
    """``summary`` with one chunk of trajectories (leaves ``(n, E, T, ...)``) added; ``offset``
    the position in D of the chunk's first transition, ``key`` the chunk's own."""
    n, per = summary.priority.shape
    keys = jax.random.split(key, n)

    def one(s_sums, s_rows, s_prio, k, obs, action, next_obs, valid):
        d = obs.shape[-1]
        obs, next_obs = obs.reshape(-1, d), next_obs.reshape(-1, d)
        action, valid = action.reshape(-1), valid.reshape(-1)
        sums = s_sums + pca.transition_sums(obs, action, next_obs, valid, num_actions)
        prio = jnp.where(valid, jax.random.uniform(k, valid.shape), -1.0)
        position = offset + jnp.arange(valid.shape[0], dtype=jnp.int32)
        all_prio = jnp.concatenate([s_prio, prio])
        top, pick = jax.lax.top_k(all_prio, per)
        take = lambda old, new: jnp.concatenate([old, new])[pick]  # noqa: E731
        rows = bnn.TransitionData(
            obs=take(s_rows.obs, obs), action=take(s_rows.action, action.astype(jnp.int32)),
            next_obs=take(s_rows.next_obs, next_obs),
            instance=take(s_rows.instance, position), valid=top >= 0.0,
        )
        return sums, rows, top

    ok = traj.valid & ~traj.fault
    sums, rows, prio = jax.vmap(one)(
        summary.sums, summary.rows, summary.priority, keys, traj.obs, traj.action,
        traj.next_obs, ok,
    )
    return BatchSummary(sums=sums, rows=rows, priority=prio)


@jax.jit
def finish_summary(summary: BatchSummary) -> tuple[jax.Array, bnn.TransitionData]:
    """``(psi, rows)``: psi_n of every instance and the BNN's flat rows (each instance's kept
    transitions in the order of D, invalid rows last)."""
    n, per = summary.priority.shape
    psi = jax.vmap(pca.features_from_sums)(summary.sums)
    r = summary.rows
    order = jnp.argsort(jnp.where(r.valid, r.instance, jnp.iinfo(jnp.int32).max), axis=1)
    sort = lambda x: jnp.take_along_axis(  # noqa: E731
        x, order.reshape(order.shape + (1,) * (x.ndim - 2)), axis=1
    )
    flat = lambda x: x.reshape((n * per,) + x.shape[2:])  # noqa: E731
    rows = bnn.TransitionData(
        obs=flat(sort(r.obs)), action=flat(sort(r.action)), next_obs=flat(sort(r.next_obs)),
        instance=jnp.repeat(jnp.arange(n, dtype=jnp.int32), per),
        valid=flat(sort(r.valid)),
    )
    return psi, rows
