"""Running one test-phase method's first episodes: one at a time and timed (Table 1's time column),
or all in one batched call, each compiled once per function and argument shapes
(``dpt_jax.compile_cache``).
"""

from __future__ import annotations

import dataclasses
import threading
import time
from collections.abc import Callable
from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh

from dpt_jax import compile_cache, distributed
from dpt_jax.transfer import methods
from dpt_jax.transfer.domain import Domain

PyTree = Any


@dataclasses.dataclass(frozen=True)
class MethodResults:
    """One method's first episodes on every (test instance, run)."""

    returns: np.ndarray
    """(n, runs) raw returns (NaN-free unless an episode faulted: see ``faults``)."""
    compute_s: np.ndarray
    """(n, runs) seconds per episode (batched calls: the call's time over its episodes)."""
    rewards: np.ndarray
    """(n, runs, T) per-step rewards (0 after the episode ended)."""
    faults: np.ndarray
    """(n, runs) True where the episode hit a numerical fault."""
    compile_s: float
    """Seconds compiling the method's episode for this call (0: compiled before)."""
    paths: tuple[np.ndarray | None, ...]
    """Per instance, the first run's visited observations for 2-D observations, else None."""



def clock_text(elapsed_s: float, estimate: tuple[float, int] | None) -> str:
    """The bar's note during one batched call: its time so far, and what ``estimate``, (seconds
    per episode, episodes), predicts for the call."""
    text = f"one batched call, {elapsed_s:.0f} s so far"
    if estimate is None:
        return text
    rate, episodes = estimate
    total = rate * episodes
    when = "past" if elapsed_s > total else "of"
    return f"{text} ({when} ~{total:.0f} s at the default set's {rate:.3g} s per episode)"


def with_clock(bar: Any, estimate: tuple[float, int] | None, call: Callable[..., Any],
                *args: Any, every_s: float = 1.0, **kwargs: Any) -> Any:
    """``call(*args, **kwargs)``, while a thread refreshes ``bar``'s note (:func:`clock_text`)
    every ``every_s`` seconds: one batched call has no steps to count, so without it the bar sits
    at 0 and looks hung. A bar without ``set_postfix_str`` (or a disabled one) is left alone."""
    note = getattr(bar, "set_postfix_str", None)
    if note is None or getattr(bar, "disable", False):
        return call(*args, **kwargs)
    start, stop = time.perf_counter(), threading.Event()

    def beat() -> None:
        while not stop.wait(every_s):
            note(clock_text(time.perf_counter() - start, estimate))

    note(clock_text(0.0, estimate))
    thread = threading.Thread(target=beat, daemon=True)
    thread.start()
    try:
        return call(*args, **kwargs)
    finally:
        stop.set()
        thread.join()
        note(clock_text(time.perf_counter() - start, estimate))


def time_episodes(
    fn: methods.EpisodeFn, art: PyTree, keys: jax.Array, domain: Domain, bar: Any
) -> MethodResults:
    """Compile once, then time each (instance, run) episode on its own."""
    first = (art, keys[0, 0], domain.test_instance(0))
    exe, compile_s = compile_cache.executable(methods.jitted(fn), *first)
    n, runs = keys.shape
    T = domain.env.max_steps
    returns, seconds = np.zeros((n, runs)), np.zeros((n, runs))
    rewards, faults = np.zeros((n, runs, T)), np.zeros((n, runs), bool)
    paths = []
    for i in range(n):
        params = domain.test_instance(i)
        for r in range(runs):
            t = time.perf_counter()
            res = jax.block_until_ready(exe(art, keys[i, r], params))
            seconds[i, r] = time.perf_counter() - t
            step_rewards = np.where(np.asarray(res.valid), np.asarray(res.reward), 0.0)
            rewards[i, r], returns[i, r] = step_rewards, step_rewards.sum()
            faults[i, r] = bool(np.any(np.asarray(res.fault)))
            if r == 0:
                paths.append(_path(res))
            bar.update(1)
    return MethodResults(returns, seconds, rewards, faults, compile_s, tuple(paths))


def batched_episodes(
    fn: methods.EpisodeFn, art: PyTree, keys: jax.Array, test_params: PyTree, mesh: Mesh | None,
    *, one_at_a_time: bool = False, shared: bool = True,
) -> MethodResults:
    """All (instance, run) episodes of ``fn(art, key, params)`` in one call: vmapped, or with
    ``one_at_a_time`` (needs ``mesh``) each device mapping over its share; sharded over ``mesh``
    when given. ``shared``: ``art`` serves every episode; else it has a leading instance axis
    and is repeated over runs like the params."""
    n, runs = keys.shape
    rep = lambda tree: jax.tree_util.tree_map(  # noqa: E731
        lambda x: np.repeat(np.asarray(x), runs, axis=0), tree
    )
    per_episode = (keys.reshape(n * runs), rep(test_params))
    if not shared:
        per_episode = (rep(art), *per_episode)
    total = n * runs
    if mesh is not None:
        per_episode, total = distributed.pad_and_shard(per_episode, mesh)
    args = (art, *per_episode) if shared else per_episode
    if one_at_a_time:
        run = distributed.map_sharded(fn, mesh, num_shared=1 if shared else 0)
    else:
        run = methods.vmapped(fn, shared)
    exe, compile_s = compile_cache.executable(run, *args)
    t = time.perf_counter()
    res = jax.block_until_ready(exe(*args))
    elapsed = time.perf_counter() - t
    res = distributed.to_host(res, total) if mesh is not None else jax.device_get(res)
    T = res.reward.shape[-1]
    seconds = np.full((n, runs), elapsed / (n * runs))
    valid = np.asarray(res.valid).reshape(n, runs, T)
    step = np.where(valid, np.asarray(res.reward).reshape(n, runs, T), 0.0)  # as time_episodes:
    returns = step.sum(axis=-1)  # summed in float32, curves accumulated in float64
    rewards = step.astype(np.float64)
    faults = np.asarray(res.fault).reshape(n, runs, T).any(axis=-1)
    first = jax.tree_util.tree_map(
        lambda x: np.asarray(x).reshape((n, runs) + x.shape[1:])[:, 0], res
    )
    paths = tuple(_path(jax.tree_util.tree_map(lambda x, i=i: x[i], first)) for i in range(n))
    return MethodResults(returns, seconds, rewards, faults, compile_s, paths)


def _path(res) -> np.ndarray | None:
    """The visited observations of one episode, kept only for 2-D observations (navigation)."""
    obs = np.asarray(res.obs)
    if obs.shape[-1] > 2:
        return None
    return obs[np.asarray(res.valid)]
