"""gymnax environments as HiP-MDP families (optional extra: ``pip install -e ".[gymnax]"``).

:func:`gymnax_family`: the named float fields of a gymnax env's ``EnvParams`` are hidden parameters.

Design notes: docs/design_notes/envs.md#dpt_jaxenvsgymnax_adapterpy
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from importlib import metadata
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

try:
    import gymnax
    from gymnax.environments import environment as _gymnax_environment
    from gymnax.environments import spaces as _gymnax_spaces
except ImportError as err:  # gymnax is an optional extra
    raise ImportError(
        'dpt_jax.envs.gymnax_family needs gymnax, an optional extra: pip install -e ".[gymnax]"'
        ' (or pip install "gymnax>=1.0.1")'
    ) from err

from dpt_jax.envs.core import Environment, stack_trees
from dpt_jax.envs.gymnax_params import (
    DERIVED,
    MODEL_REWARDS,
    TIME_LIMIT_FIELD,
    EnvParams,
    ModelReward,
    as_leaf,
    checked_vary,
    kind_of,
    leaf_fields,
    strong,
)
from dpt_jax.validation import check_int, perturbed_fields

if not hasattr(_gymnax_environment.Environment, "is_truncated"):  # gymnax < 1.0
    raise ImportError(
        "dpt_jax.envs.gymnax_family needs gymnax >= 1.0.1, whose step_env keeps the time limit "
        'out of termination: pip install -U "gymnax>=1.0.1"'
    )

MIN_DELTA = -0.9
"""Sampled perturbations are clipped below at this value, so values keep their nominal's sign."""
PRESET_SEED = 20185
"""Seed of the default presets: ``sample_params(jax.random.key(PRESET_SEED), num_presets)``."""
NUM_PRESETS = 10
"""Number of default presets."""
MODEL_REWARD_HELP = (
    "pass gymnax_family(..., model_reward=fn) with fn(obs, action, next_obs) -> (reward, "
    "terminated): a pure JAX function of one transition's observations returning a float32 "
    "scalar reward and a bool scalar"
)


# ---------------------------------------------------------------------------------------------
# The family


class GymnaxFamily(Environment):
    """A HiP-MDP family from the registered gymnax env ``env_id``: its varied ``EnvParams``
    fields are the hidden parameters. Stateless after construction; ``reset``, ``step`` and
    ``sample_params`` are pure and jittable.

    Args:
        env_id: a gymnax id with discrete actions and flat observations, e.g. ``"CartPole-v1"``.
        vary: ``{field: prior std}`` of the ``EnvParams`` float fields to perturb.
        presets: the reference instances: a count of seeded draws (seed ``PRESET_SEED``), a list
            of ``{field: delta}``, or ``{name: {field: delta}}``.
        nominal: overrides of gymnax's default ``EnvParams`` fields (e.g. the time limit).
        model_reward: ``(obs, action, next_obs) -> (reward, terminated)``; built in for
            CartPole-v1, Acrobot-v1 and MountainCar-v0.
        derive: ``EnvParams -> EnvParams`` recomputing fields derived from others after a
            perturbation (built in for CartPole-v1); replaces the built-in one, and the fields it
            writes should not be varied.
        name: the family's name in reports (default ``gymnax-<env_id>``).
        env_kwargs: keyword arguments for ``gymnax.make``.
        flip: varied fields whose sign is hidden too: each drawn instance negates them with
            probability 1/2 (e.g. ``("force_mag",)``: the best action depends on the instance).
    """

    def __init__(
        self,
        env_id: str,
        vary: Mapping[str, float],
        *,
        presets: int | Sequence[Mapping[str, float]] | Mapping[str, Mapping[str, float]] = (
            NUM_PRESETS
        ),
        nominal: Mapping[str, Any] | None = None,
        model_reward: ModelReward | None = None,
        derive: Callable[[EnvParams], EnvParams] | None = None,
        name: str | None = None,
        env_kwargs: Mapping[str, Any] | None = None,
        flip: Sequence[str] = (),
    ):
        if not isinstance(env_id, str):
            raise ValueError(f"env_id must be a gymnax id string, got {env_id!r}")
        if env_id not in gymnax.registered_envs:
            raise ValueError(
                f"unknown gymnax env_id {env_id!r}; registered: {sorted(gymnax.registered_envs)}"
            )
        self.env_id = env_id
        self.env_kwargs = dict(env_kwargs or {})
        self.gymnax_env, base = gymnax.make(env_id, **self.env_kwargs)
        self.name = name or f"gymnax-{env_id}" + "".join(f"-flip-{f}" for f in dict.fromkeys(flip))
        # a custom derive replaces the built-in one; the fields it writes are the caller's to keep
        # out of vary
        self._derive, derived = DERIVED.get(env_id, (None, ())) if derive is None else (derive, ())

        fields = leaf_fields(base)
        self.overrides = dict(nominal or {})
        params = base.replace(**{f: as_leaf(f, getattr(base, f)) for f in fields})
        params = params.replace(**self._checked_overrides(base, fields, params))
        if self._derive is not None:
            params = self._derive(params)
        self._nominal = params

        self._check_spaces()
        self.max_steps = self._time_limit()

        self.vary = checked_vary(env_id, vary, base, params, derived)
        self.vary_fields = tuple(self.vary)
        self._stds = jnp.asarray([self.vary[f] for f in self.vary_fields], jnp.float32)
        if isinstance(flip, str) or not all(f in self.vary for f in flip):
            raise ValueError(
                f"flip: fields must be among the varied ones {list(self.vary)}, got {flip!r}"
            )
        self.flip_fields = tuple(dict.fromkeys(flip))

        if model_reward is not None and not callable(model_reward):
            raise ValueError(f"model_reward must be callable, got {model_reward!r}")
        builtin = model_reward is None and env_id in MODEL_REWARDS
        if builtin:
            model_reward = MODEL_REWARDS[env_id](self._nominal)
        self._model_reward = model_reward
        self.model_reward_id = f"gymnax built-in {env_id}" if builtin else None
        """The built-in model reward's name in stage keys (a passed one: name it in make_domain)."""

        self._presets, self._preset_names = self._build_presets(presets)

    # -- validation --------------------------------------------------------------------------

    def _checked_overrides(
        self, base: EnvParams, fields: list[str], params: EnvParams
    ) -> dict[str, jax.Array]:
        """``nominal`` overrides as leaves of the original fields' dtypes and shapes."""
        out = {}
        for f, value in self.overrides.items():
            if f not in fields:
                raise ValueError(
                    f"nominal: unknown field {f!r} of {self.env_id}'s EnvParams; fields: {fields}"
                )
            old = getattr(params, f)
            new = jnp.asarray(value, old.dtype)
            exact = jnp.issubdtype(old.dtype, jnp.inexact) or np.array_equal(new, value)
            if new.shape != old.shape or not exact:  # no silent rounding of ints and bools
                raise ValueError(
                    f"nominal: {f!r} must be {kind_of(getattr(base, f))} like "
                    f"{getattr(base, f)!r}, got {value!r}"
                )
            out[f] = new
        return out

    def _check_spaces(self) -> None:
        """Discrete actions and flat numeric observations, or a ValueError saying why not."""
        space = self.gymnax_env.action_space(self._nominal)
        if not isinstance(space, _gymnax_spaces.Discrete):
            raise ValueError(
                f"{self.env_id} has a {type(space).__name__} action space; DPT's experts are "
                "Double DQNs and need discrete actions (a gymnax spaces.Discrete)"
            )
        self.num_actions = int(space.n)
        obs, _ = jax.eval_shape(self.gymnax_env.reset_env, jax.random.key(0), self._nominal)
        ok = isinstance(obs, jax.ShapeDtypeStruct) and len(obs.shape) == 1
        if not ok or not (
            jnp.issubdtype(obs.dtype, jnp.number) or jnp.issubdtype(obs.dtype, jnp.bool_)
        ):
            shape = getattr(obs, "shape", type(obs).__name__)
            raise ValueError(
                f"{self.env_id} observes {shape}; DPT needs flat numeric observation vectors "
                "(wrap the env to flatten its observations)"
            )
        self.obs_dim = int(obs.shape[0])

    def _time_limit(self) -> int:
        """``max_steps`` from the nominal ``max_steps_in_episode`` (a positive whole number)."""
        value = float(getattr(self._nominal, TIME_LIMIT_FIELD))
        if not (math.isfinite(value) and value >= 1 and value == int(value)):
            raise ValueError(f"{TIME_LIMIT_FIELD} must be a whole number >= 1, got {value!r}")
        return int(value)


    def _build_presets(
        self, presets: int | Sequence[Mapping[str, float]] | Mapping[str, Mapping[str, float]]
    ) -> tuple[EnvParams, list[str]]:
        """The reference instances and their names."""
        if isinstance(presets, Mapping):
            names = [str(k) for k in presets]
            rows = list(presets.values())
        elif isinstance(presets, Sequence) and not isinstance(presets, str):
            names = [f"{self.env_id}_{i:03d}" for i in range(len(presets))]
            rows = list(presets)
        else:
            check_int("presets", presets, low=1)
            batch = self.sample_params(jax.random.key(PRESET_SEED), int(presets))
            if self.flip_fields:  # even presets keep the nominal's sign, odd ones negate it
                sign = jnp.where(jnp.arange(int(presets)) % 2 == 1, -1.0, 1.0)
                batch = batch.replace(**{
                    f: jnp.abs(getattr(batch, f)) * jnp.sign(getattr(self._nominal, f)) * sign
                    for f in self.flip_fields
                })
                batch = jax.vmap(self._derive)(batch) if self._derive is not None else batch
            return batch, [f"{self.env_id}_{i:03d}" for i in range(int(presets))]
        if not rows:
            raise ValueError("presets must hold at least one instance")
        stacked = []
        for name, deltas in zip(names, rows, strict=True):
            if not isinstance(deltas, Mapping):
                raise ValueError(f"preset {name!r}: expected a mapping of field: delta")
            try:
                stacked.append(self.perturb(deltas))
            except ValueError as err:
                raise ValueError(f"preset {name!r}: {err}") from err
        return stack_trees(stacked), names

    # -- the Environment protocol ------------------------------------------------------------

    @property
    def spec(self) -> dict[str, Any]:
        """The gymnax id and version, the varied fields' prior stds and the nominal overrides."""
        return {
            "name": self.name,
            "gymnax_id": self.env_id,
            "gymnax_version": metadata.version("gymnax"),
            "vary": dict(self.vary),
            "nominal": {k: np.asarray(v).tolist() for k, v in self.overrides.items()},
            "env_kwargs": self.env_kwargs,
            "derive": getattr(self._derive, "__qualname__", None),
            **({"flip": list(self.flip_fields)} if self.flip_fields else {}),
        }

    @property
    def default_params(self) -> EnvParams:
        """gymnax's default ``EnvParams`` (with ``nominal`` overrides), leaves as JAX arrays."""
        return self._nominal

    def presets(self) -> EnvParams:
        """The reference instances (leading axis); by default ``NUM_PRESETS`` seeded draws."""
        return self._presets

    def preset_names(self) -> list[str]:
        """One label per preset, in order."""
        return list(self._preset_names)

    def perturb(self, deltas: Mapping[str, float]) -> EnvParams:
        """The nominal instance with each named varied field times ``1 + delta`` (a ``flip``
        field may take ``delta < -1``: a negated value)."""
        params = self._nominal.replace(
            **perturbed_fields(self._nominal, self.vary_fields, deltas, signed=self.flip_fields)
        )
        return self._derive(params) if self._derive is not None else params

    def sample_params(self, key: jax.Array, n: int) -> EnvParams:
        """``n`` instances: each varied field times ``1 + delta``, delta ~ N(0, std^2) >= -0.9;
        each ``flip`` field then negated with probability 1/2."""
        if self.flip_fields:  # a key of its own, so families without flips keep their draws
            key, sign_key = jax.random.split(key)
        z = jax.random.normal(key, (len(self.vary_fields), n), jnp.float32)
        deltas = jnp.maximum(self._stds[:, None] * z, MIN_DELTA)
        if self.flip_fields:
            negate = jax.random.bernoulli(sign_key, 0.5, (len(self.flip_fields), n))
            signs = jnp.ones_like(deltas).at[
                jnp.asarray([self.vary_fields.index(f) for f in self.flip_fields])
            ].set(jnp.where(negate, -1.0, 1.0))
            deltas = signs * (1.0 + deltas) - 1.0
        batch = jax.tree_util.tree_map(
            lambda x: jnp.broadcast_to(x, (n, *jnp.shape(x))), self._nominal
        )
        batch = batch.replace(
            **{f: getattr(batch, f) * (1.0 + deltas[i]) for i, f in enumerate(self.vary_fields)}
        )
        return jax.vmap(self._derive)(batch) if self._derive is not None else batch

    def reset(self, key: jax.Array, params: EnvParams) -> tuple[jax.Array, Any]:
        """gymnax's ``reset_env`` (as its ``reset``), the observation as float32."""
        obs, state = self.gymnax_env.reset_env(key, params)
        return jnp.asarray(obs, jnp.float32), strong(state)

    def step(
        self, key: jax.Array, state: Any, action: jax.Array, params: EnvParams
    ) -> tuple[jax.Array, Any, jax.Array, jax.Array, jax.Array, dict[str, jax.Array]]:
        """gymnax's ``step_env`` without its auto-reset; ``truncated`` is the time limit."""
        step_key, _ = jax.random.split(key)  # as gymnax's step, so equal keys give equal steps
        obs, next_state, reward, terminated, info = self.gymnax_env.step_env(
            step_key, state, action, params
        )
        truncated = self.gymnax_env.is_truncated(next_state, params)
        obs = jnp.asarray(obs, jnp.float32)
        next_state = strong(next_state)
        finite = [jnp.all(jnp.isfinite(obs))] + [
            jnp.all(jnp.isfinite(x))
            for x in jax.tree_util.tree_leaves(next_state)
            if jnp.issubdtype(x.dtype, jnp.inexact)
        ]
        info = {**info, "fault": ~jnp.all(jnp.stack(finite))}
        return (
            obs,
            next_state,
            jnp.asarray(reward, jnp.float32),
            jnp.asarray(terminated, jnp.bool_),
            jnp.asarray(truncated, jnp.bool_),
            info,
        )

    # -- the HiP-MDP baseline's reward -------------------------------------------------------

    @property
    def has_model_reward(self) -> bool:
        """Whether :attr:`model_reward` is available (built in or passed)."""
        return self._model_reward is not None

    @property
    def model_reward(self) -> ModelReward:
        """``(obs, action, next_obs) -> (reward, terminated)`` for simulated transitions.

        Raises ``ValueError`` for an env without a built-in one when none was passed.
        """
        if self._model_reward is None:
            raise ValueError(
                f"{self.env_id} has no built-in model reward (built in: {sorted(MODEL_REWARDS)}); "
                + MODEL_REWARD_HELP
            )
        return self._model_reward


gymnax_family = GymnaxFamily
"""The family constructor (:class:`GymnaxFamily`'s arguments)."""
