"""Gymnasium adapters for the JAX HiP-MDP families, forwarding one instance's hidden parameters.

:class:`JaxGymEnv` wraps one instance; :class:`JaxVectorEnv` steps N of them in one jitted vmap.

Design notes: docs/design_notes/envs.md#dpt_jaxenvsgympy
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from dpt_jax import compile_cache
from dpt_jax.envs.core import Environment, PyTree
from dpt_jax.validation import check_int


def key_from_seed(seed: int) -> jax.Array:
    """A JAX key from a non-negative integer seed of any size (low 32 bits, then the rest)."""
    seed = int(seed)
    if seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed}")
    key = jax.random.key(seed & 0xFFFFFFFF)
    high = seed >> 32
    while high:
        key = jax.random.fold_in(key, high & 0xFFFFFFFF)
        high >>= 32
    return key


@compile_cache.builder
def _compiled(env: Environment) -> tuple[Any, Any, Any, Any]:
    """Jitted ``(reset, step)`` of one instance and of a batch (vmapped), for ``env``: ``step``
    resets instead where its ``needs_reset`` is true (next-step autoreset)."""

    def reset(key, params):
        key, sub = jax.random.split(key)
        obs, state = env.reset(sub, params)
        return key, obs, state

    def step(key, state, action, params, needs_reset):
        def do_reset(_):
            k, obs, st = reset(key, params)
            zero = jnp.zeros((), jnp.bool_)
            return k, obs, st, jnp.zeros((), jnp.float32), zero, zero, zero

        def do_step(_):
            k, sub = jax.random.split(key)
            obs, st, reward, term, trunc, info = env.step(sub, state, action, params)
            return (
                k, obs, st, jnp.asarray(reward, jnp.float32), jnp.asarray(term, jnp.bool_),
                jnp.asarray(trunc, jnp.bool_), jnp.asarray(info["fault"], jnp.bool_),
            )

        return jax.lax.cond(needs_reset, do_reset, do_step, None)

    return jax.jit(reset), jax.jit(step), jax.jit(jax.vmap(reset)), jax.jit(jax.vmap(step))


RawStateFn = Callable[[PyTree], jax.Array]
"""``env_state -> raw state vector``: the state's quantities before the observation map."""


def default_raw_state(env: Environment) -> RawStateFn | None:
    """The raw-state accessor of a packaged family (HIV ``x``, Acrobot ``s``, navigation ``pos``).

    None for other environments (their adapters then put no ``"raw_state"`` in ``info``).
    """
    from dpt_jax.envs import acrobot, hiv, navigation

    if isinstance(env, hiv.HIV):
        return lambda state: state.x
    if isinstance(env, acrobot.Acrobot):
        return lambda state: state.s
    if isinstance(env, navigation.Navigation):
        return lambda state: state.pos
    return None


def _raw_info(raw_state: RawStateFn | None, state: PyTree) -> dict[str, np.ndarray]:
    """``{"raw_state": float32 numpy copy}``, or ``{}`` without an accessor."""
    if raw_state is None:
        return {}
    return {"raw_state": np.array(raw_state(state), dtype=np.float32)}


def _observation_space(env: Environment) -> spaces.Box:
    """Box of shape ``(obs_dim,)``; bounds from ``env.obs_high`` when the family defines them."""
    high = getattr(env, "obs_high", None)
    if high is None:
        high = np.full((env.obs_dim,), np.inf, dtype=np.float32)
    high = np.asarray(high, dtype=np.float32)
    return spaces.Box(low=-high, high=high, shape=(env.obs_dim,), dtype=np.float32)


def _attach(
    adapter: Any, env: Environment, params: PyTree, render_mode: str | None,
    raw_state: RawStateFn | None, batched: bool,
) -> None:
    """What both adapters hold: ``env``, ``params`` as JAX arrays, the raw-state accessor and the
    compiled ``(reset, step)`` (vmapped when ``batched``)."""
    if render_mode is not None:
        raise ValueError(f"render_mode must be None (no rendering), got {render_mode!r}")
    adapter.render_mode = render_mode
    adapter.jax_env = env
    adapter.params = jax.tree_util.tree_map(lambda x: jnp.asarray(np.asarray(x)), params)
    adapter._raw_state = raw_state if raw_state is not None else default_raw_state(env)
    adapter._reset_fn, adapter._step_fn = _compiled(env)[2:] if batched else _compiled(env)[:2]
    adapter._state = None


class JaxGymEnv(gymnasium.Env):
    """One instance of a JAX HiP-MDP family as a ``gymnasium.Env``: ``params``, preset
    ``instance``, or the family's ``default_params``.

    The observation is ``env``'s own (the family's observation map of its state). ``info`` carries
    ``"raw_state"`` (from ``raw_state(env_state)``; by default :func:`default_raw_state`, omitted
    when that is None) on reset and step, and ``"fault"`` (a non-finite state was produced) on step.
    """

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(
        self,
        env: Environment,
        params: PyTree | None = None,
        *,
        instance: int | None = None,
        render_mode: str | None = None,
        raw_state: RawStateFn | None = None,
    ):
        if instance is not None:
            if params is not None:
                raise ValueError("give either instance or params, not both")
            check_int("instance", instance, 0, env.num_presets - 1)
            params = env.preset(int(instance))
        params = env.default_params if params is None else params
        _attach(self, env, params, render_mode, raw_state, batched=False)
        self.observation_space = _observation_space(env)
        self.action_space = spaces.Discrete(env.num_actions)
        self._key: jax.Array | None = None

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        if seed is None:
            seed = int(self.np_random.integers(0, 2**32))
        self._key, obs, self._state = self._reset_fn(key_from_seed(seed), self.params)
        return np.asarray(obs, dtype=np.float32), _raw_info(self._raw_state, self._state)

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        if self._state is None:
            raise RuntimeError("call reset() before step()")
        if not self.action_space.contains(action):
            raise ValueError(f"action must be an integer in [0, {self.action_space.n - 1}]")
        action = jnp.asarray(action, dtype=jnp.int32)
        self._key, obs, self._state, reward, term, trunc, fault = self._step_fn(
            self._key, self._state, action, self.params, False
        )
        info = {"fault": bool(fault), **_raw_info(self._raw_state, self._state)}
        return np.asarray(obs, dtype=np.float32), float(reward), bool(term), bool(trunc), info

    @property
    def state(self) -> PyTree:
        """The JAX environment state of the current episode."""
        return self._state


def family_env(
    family: str, instance: int | None = None, params: PyTree | None = None,
    render_mode: str | None = None, **env_kwargs: Any,
) -> JaxGymEnv:
    """The entry point of ``dpt_jax/<Family>-v0``: ``family`` ("hiv", "acrobot", "navigation")
    built with ``env_kwargs`` (e.g. HIV's ``integrator``), as a :class:`JaxGymEnv`."""
    from dpt_jax.envs import acrobot, hiv, navigation

    kind = {"hiv": hiv.HIV, "acrobot": acrobot.Acrobot, "navigation": navigation.Navigation}
    return JaxGymEnv(kind[family](**env_kwargs), params, instance=instance, render_mode=render_mode)


class JaxVectorEnv(VectorEnv):
    """N instances (``params_batch``, leading axis N) of one family, stepped in one jitted vmap.

    Autoreset is Gymnasium 1.x's *next-step* mode; ``reset(seed=s)`` seeds sub-environment ``i``
    with ``s + i``. ``info`` holds ``"fault"`` and ``"raw_state"`` ``(N, d)``, each with its ``"_"``
    mask.
    """

    metadata: dict[str, Any] = {"render_modes": [], "autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(
        self,
        env: Environment,
        params_batch: PyTree,
        render_mode: str | None = None,
        raw_state: RawStateFn | None = None,
    ):
        leaves = jax.tree_util.tree_leaves(params_batch)
        sizes = {int(np.shape(leaf)[0]) if np.ndim(leaf) else -1 for leaf in leaves}
        if len(sizes) != 1 or -1 in sizes or 0 in sizes:
            raise ValueError(
                "params_batch must have one leading instance axis of equal size on every leaf"
            )
        _attach(self, env, params_batch, render_mode, raw_state, batched=True)
        self.num_envs = sizes.pop()
        self.single_observation_space = _observation_space(env)
        self.single_action_space = spaces.Discrete(env.num_actions)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self._keys: jax.Array | None = None
        self._autoreset = np.zeros((self.num_envs,), dtype=np.bool_)

    def reset(
        self,
        *,
        seed: int | Sequence[int | None] | None = None,
        options: dict[str, Any] | None = None,
    ) -> tuple[np.ndarray, dict[str, Any]]:
        if seed is None:
            seeds: list[int | None] = [None] * self.num_envs
        elif isinstance(seed, (int, np.integer)):
            super().reset(seed=int(seed))
            seeds = [int(seed) + i for i in range(self.num_envs)]
        else:
            seeds = list(seed)
            if len(seeds) != self.num_envs:
                raise ValueError(f"seed list must have length num_envs={self.num_envs}")
        seeds = [
            int(self.np_random.integers(0, 2**32)) if s is None else int(s) for s in seeds
        ]
        keys = jnp.stack([key_from_seed(s) for s in seeds])
        self._keys, obs, self._state = self._reset_fn(keys, self.params)
        self._autoreset = np.zeros((self.num_envs,), dtype=np.bool_)
        return np.asarray(obs, dtype=np.float32), self._raw_infos()

    def step(
        self, actions: Any
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        if self._state is None:
            raise RuntimeError("call reset() before step()")
        actions = np.asarray(actions)
        if actions.shape != (self.num_envs,) or not self.action_space.contains(
            actions.astype(self.action_space.dtype)
        ):
            raise ValueError(
                f"actions must be {self.num_envs} integers in [0, {self.single_action_space.n - 1}]"
            )
        self._keys, obs, self._state, reward, term, trunc, fault = self._step_fn(
            self._keys, self._state, jnp.asarray(actions, jnp.int32), self.params,
            jnp.asarray(self._autoreset),
        )
        term, trunc = np.asarray(term), np.asarray(trunc)
        self._autoreset = term | trunc
        info = {
            "fault": np.asarray(fault),
            "_fault": np.ones((self.num_envs,), dtype=np.bool_),
            **self._raw_infos(),
        }
        return (
            np.asarray(obs, dtype=np.float32),
            np.asarray(reward, dtype=np.float64),
            term,
            trunc,
            info,
        )

    def _raw_infos(self) -> dict[str, np.ndarray]:
        """``raw_state`` of every sub-environment with its all-true mask (``{}`` without one)."""
        info = _raw_info(self._raw_state, self._state)
        if info:
            info["_raw_state"] = np.ones((self.num_envs,), dtype=np.bool_)
        return info

    @property
    def state(self) -> PyTree:
        """The batched JAX environment state."""
        return self._state
