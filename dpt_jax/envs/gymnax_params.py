"""gymnax ``EnvParams`` handling for ``gymnax_adapter``: leaf fields and their types, the checks of
``vary``, and the built-in derived fields and model rewards (no gymnax import here).

Design notes: docs/design_notes/envs.md#dpt_jaxenvsgymnax_paramspy
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

EnvParams = Any
"""A gymnax ``EnvParams`` dataclass (each env defines its own)."""
ModelReward = Callable[[jax.Array, jax.Array, jax.Array], tuple[jax.Array, jax.Array]]
"""``(obs, action, next_obs) -> (reward, terminated)``, as ``dpt_jax.transfer.model_env``'s."""
TIME_LIMIT_FIELD = "max_steps_in_episode"
"""gymnax's time limit: sets ``max_steps``; never a hidden parameter."""


# ---------------------------------------------------------------------------------------------
# Built-in derived fields and model rewards


def _cartpole_derive(p: EnvParams) -> EnvParams:
    """gymnax's CartPole stores these products as fields instead of computing them."""
    return p.replace(total_mass=p.masscart + p.masspole, polemass_length=p.masspole * p.length)


DERIVED: dict[str, tuple[Callable[[EnvParams], EnvParams], tuple[str, ...]]] = {
    "CartPole-v1": (_cartpole_derive, ("total_mass", "polemass_length")),
}
"""Per env id: the function recomputing derived fields, and the fields it writes."""


def _cartpole_model_reward(nominal: EnvParams) -> ModelReward:
    x_limit, theta_limit = nominal.x_threshold, nominal.theta_threshold_radians

    def failed(o: jax.Array) -> jax.Array:
        return (jnp.abs(o[0]) > x_limit) | (jnp.abs(o[2]) > theta_limit)

    def model_reward(obs: jax.Array, action: jax.Array, next_obs: jax.Array):
        """CartPole-v1: 1 unless ``obs`` already failed; terminated when ``next_obs`` fails."""
        del action
        # gymnax pays 1 - (previous state terminal), so a terminating step still pays 1
        return (1.0 - failed(obs)).astype(jnp.float32), failed(next_obs)

    return model_reward


def _acrobot_model_reward(nominal: EnvParams) -> ModelReward:
    del nominal  # gymnax's target height (1) ignores the link lengths

    def model_reward(obs: jax.Array, action: jax.Array, next_obs: jax.Array):
        """Acrobot-v1: -1 a step, 0 and terminated once -cos t1 - cos(t1 + t2) > 1."""
        del obs, action
        c1, s1, c2, s2 = next_obs[0], next_obs[1], next_obs[2], next_obs[3]
        done = -c1 - (c1 * c2 - s1 * s2) > 1.0
        return jnp.where(done, 0.0, -1.0).astype(jnp.float32), done

    return model_reward


def _mountain_car_model_reward(nominal: EnvParams) -> ModelReward:
    goal_position, goal_velocity = nominal.goal_position, nominal.goal_velocity

    def model_reward(obs: jax.Array, action: jax.Array, next_obs: jax.Array):
        """MountainCar-v0: -1 a step; terminated at the goal position and velocity."""
        del obs, action
        done = (next_obs[0] >= goal_position) & (next_obs[1] >= goal_velocity)
        return jnp.asarray(-1.0, jnp.float32), done

    return model_reward


MODEL_REWARDS: dict[str, Callable[[EnvParams], ModelReward]] = {
    "CartPole-v1": _cartpole_model_reward,
    "Acrobot-v1": _acrobot_model_reward,
    "MountainCar-v0": _mountain_car_model_reward,
}
"""Per env id: a factory building the model reward from the nominal parameters."""


# ---------------------------------------------------------------------------------------------
# Parameter handling


def leaf_fields(params: EnvParams) -> list[str]:
    """Names of the fields of ``params`` that are pytree leaves (not static metadata)."""
    return [f.name for f in dataclasses.fields(params) if f.metadata.get("pytree_node", True)]


def is_float(value: Any) -> bool:
    """A scalar float (Python, NumPy or a 0-d floating array); bools and ints are not."""
    if isinstance(value, (bool, np.bool_, int, np.integer)):
        return False
    if isinstance(value, (float, np.floating)):
        return True
    return bool(
        hasattr(value, "dtype") and np.ndim(value) == 0 and np.issubdtype(value.dtype, np.floating)
    )


def as_leaf(name: str, value: Any) -> jax.Array:
    """``value`` as a strongly typed JAX array (float32, int32 or bool for Python scalars)."""
    if isinstance(value, (bool, np.bool_)):
        return jnp.asarray(value, jnp.bool_)
    if isinstance(value, (int, np.integer)):
        return jnp.asarray(value, jnp.int32)
    if isinstance(value, (float, np.floating)):
        return jnp.asarray(value, jnp.float32)
    try:
        arr = jnp.asarray(value)
    except TypeError as err:
        raise ValueError(f"EnvParams field {name!r} is not numeric: {value!r}") from err
    return jnp.asarray(arr, arr.dtype)  # an explicit dtype drops weak typing


def strong(tree: Any) -> Any:
    """Every leaf strongly typed, so scan carries and jit signatures never change type."""
    return jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.asarray(x).dtype), tree)


def kind_of(value: Any) -> str:
    """A short description of a non-float field's value for error messages."""
    if isinstance(value, (bool, np.bool_)):
        return "a bool"
    if isinstance(value, (int, np.integer)):
        return "an int"
    if hasattr(value, "shape") and np.ndim(value) > 0:
        return f"an array of shape {tuple(np.shape(value))}"
    return f"a {type(value).__name__}"


def checked_vary(
    env_id: str, vary: Mapping[str, float], base: EnvParams, nominal: EnvParams, derived: tuple
) -> dict[str, float]:
    """``vary`` as ``{field: std}``, or a one-line ValueError naming the bad field. The fields that
    may be varied: ``base``'s scalar floats but the time limit and ``derived``, nonzero at
    ``nominal``."""
    fields = leaf_fields(base)
    allowed = [
        f for f in fields
        if f != TIME_LIMIT_FIELD and f not in derived and is_float(getattr(base, f))
        and float(getattr(nominal, f)) != 0.0
    ]
    if not isinstance(vary, Mapping) or not vary:
        raise ValueError(
            f"vary must map at least one {env_id} EnvParams field to its prior std; "
            f"float fields: {allowed}"
        )
    out = {}
    for f, std in vary.items():
        where = f"vary[{f!r}]"
        if f not in fields:
            raise ValueError(
                f"{where}: unknown field of {env_id}'s EnvParams; float fields: {allowed}"
            )
        if f == TIME_LIMIT_FIELD:
            raise ValueError(f"{where}: the time limit is not a hidden parameter")
        if f in derived:
            raise ValueError(
                f"{where}: derived from other fields (recomputed after a perturbation); "
                f"vary those instead: {allowed}"
            )
        if not is_float(getattr(base, f)):
            raise ValueError(
                f"{where}: {kind_of(getattr(base, f))} field, not a float; float fields: "
                f"{allowed}"
            )
        if f not in allowed:
            raise ValueError(
                f"{where}: nominal value is 0, which a multiplicative perturbation cannot move"
            )
        if isinstance(std, bool) or not isinstance(std, (int, float, np.integer, np.floating)):
            raise ValueError(f"{where}: prior std must be a number > 0, got {std!r}")
        if not (math.isfinite(float(std)) and float(std) > 0):
            raise ValueError(f"{where}: prior std must be finite and > 0, got {std!r}")
        out[f] = float(std)
    return out
