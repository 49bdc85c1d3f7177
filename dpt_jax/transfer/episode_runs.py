"""The one test-phase path: every (instance, run) first episode of a method, timed beside it, as
:class:`MethodResults`; compiled once per function and argument shapes (``dpt_jax.compile_cache``).
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh

from dpt_jax import compile_cache, distributed
from dpt_jax.transfer import methods

PyTree = Any


@dataclasses.dataclass(frozen=True)
class MethodResults:
    """One method's first episodes on every (test instance, run)."""

    returns: np.ndarray
    """(n, runs) float32 raw returns (NaN-free unless an episode faulted: see ``faults``)."""
    compute_s: np.ndarray
    """(n, runs) seconds per episode (one call for all: its time over its episodes)."""
    rewards: np.ndarray
    """(n, runs, T) float64 per-step rewards (0 after the episode ended)."""
    faults: np.ndarray
    """(n, runs) True where the episode hit a numerical fault."""
    compile_s: float
    """Seconds compiling the method's episode for this call (0: compiled before)."""
    paths: tuple[np.ndarray | None, ...]
    """Per instance, the first run's visited observations for 2-D observations, else None."""


def play(
    fn: methods.EpisodeFn, art: PyTree, keys: jax.Array, params: PyTree, *,
    mesh: Mesh | None = None, shared: bool = True, each: bool = True, bar: Any = None,
) -> MethodResults:
    """Every (instance, run) episode of ``fn(art, key, params)``, ``keys`` ``(n, runs)``.

    ``each``: episode after episode, each timed on its own (Table 1's time column; with
    ``mesh``, one sharded call whose devices loop over their episodes, bit for bit the same);
    else one vmapped call (sharded over ``mesh`` when given), its time shared by its episodes.
    ``shared``: ``art`` serves every episode; else it has a leading instance axis, repeated over
    runs like ``params``. ``bar`` (a progress bar) advances by episode.
    """
    n, runs = keys.shape
    rep = lambda tree: jax.tree_util.tree_map(  # noqa: E731
        lambda x: np.repeat(np.asarray(x), runs, axis=0), tree
    )
    per_episode = (keys.reshape(n * runs), rep(params))
    if not shared:
        per_episode = (rep(art), *per_episode)
    one_by_one = each and mesh is None
    if mesh is not None:
        per_episode, _ = distributed.pad_and_shard(per_episode, mesh)
    if one_by_one:  # compiled for one episode, called for each
        args = jax.tree_util.tree_map(lambda x: x[0], per_episode)
    else:
        args = per_episode
    args = (art, *args) if shared else tuple(args)
    exe, compile_s = compile_cache.executable(_call(fn, mesh, shared, each), *args)
    if one_by_one:
        outs, seconds = [], np.zeros(n * runs)
        for e in range(n * runs):
            item = jax.tree_util.tree_map(lambda x, e=e: x[e], per_episode)
            start = time.perf_counter()
            outs.append(jax.device_get(jax.block_until_ready(
                exe(*((art, *item) if shared else item))
            )))
            seconds[e] = time.perf_counter() - start
            if bar is not None:
                bar.update(1)
        res = jax.tree_util.tree_map(lambda *xs: np.stack(xs), *outs)
    else:
        start = time.perf_counter()
        res = jax.block_until_ready(exe(*args))
        seconds = np.full(n * runs, (time.perf_counter() - start) / (n * runs))
        res = distributed.to_host(res, n * runs)
        if bar is not None:
            bar.update(n * runs)
    T = res.reward.shape[-1]
    valid = np.asarray(res.valid).reshape(n, runs, T)
    step = np.where(valid, np.asarray(res.reward).reshape(n, runs, T), 0.0)
    first = jax.tree_util.tree_map(lambda x: x.reshape((n, runs) + x.shape[1:])[:, 0], res)
    return MethodResults(
        returns=step.sum(axis=-1).astype(np.float32),  # each episode's float32 sum
        compute_s=seconds.reshape(n, runs),
        rewards=step.astype(np.float64),
        faults=np.asarray(res.fault).reshape(n, runs, T).any(axis=-1),
        compile_s=compile_s,
        paths=tuple(_path(first.obs[i], first.valid[i]) for i in range(n)),
    )


@compile_cache.builder
def _call(fn: methods.EpisodeFn, mesh: Mesh | None, shared: bool, each: bool) -> Any:
    """The jitted call :func:`play` makes, built once per (function, mesh, kind)."""
    if each and mesh is None:
        return jax.jit(fn)
    if each:
        return distributed.map_sharded(fn, mesh, num_shared=1 if shared else 0)
    return jax.jit(jax.vmap(fn, in_axes=(None if shared else 0, 0, 0)))


def _path(obs: np.ndarray, valid: np.ndarray) -> np.ndarray | None:
    """The visited observations of one episode, kept only for 2-D observations (navigation)."""
    return None if obs.shape[-1] > 2 else np.asarray(obs)[np.asarray(valid)]
