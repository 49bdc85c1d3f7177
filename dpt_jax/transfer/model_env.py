"""A learned-model environment: the BNN transition model as an :class:`Environment`.

Design notes: docs/design_notes/transfer.md#dpt_jaxtransfermodel_envpy
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from dpt_jax.envs.core import Environment
from dpt_jax.learn import bnn, bnn_inference

ModelReward = Callable[[jax.Array, jax.Array, jax.Array], tuple[jax.Array, jax.Array]]
"""``(obs, action, next_obs) -> (reward, terminated)`` computed from observations alone."""


@struct.dataclass
class ModelParams:
    """One simulated instance: the BNN and the latent embedding it is conditioned on."""

    bnn_state: bnn.BNNState
    w: jax.Array


@struct.dataclass
class ModelState:
    """The predicted observation and the step counter."""

    obs: jax.Array
    time: jax.Array


class ModelEnv(Environment):
    """Episodes simulated by a BNN, started from ``real_env``'s nominal start distribution."""

    def __init__(
        self,
        real_env: Environment,
        bnn_config: bnn.BNNConfig,
        model_reward: ModelReward,
        num_samples: int | None = None,
    ):
        self.real_env = real_env
        self.bnn_config = bnn_config
        self.model_reward = model_reward
        self.num_samples = num_samples
        self.name = f"Model[{real_env.name}]"
        self.num_actions = real_env.num_actions
        self.obs_dim = real_env.obs_dim
        self.max_steps = real_env.max_steps

    @property
    def spec(self) -> dict[str, Any]:
        """The real family, the BNN's settings, the reward function and the sample count."""
        return {"name": self.name, "real_env": self.real_env.spec, "bnn": self.bnn_config,
                "model_reward": self.model_reward, "num_samples": self.num_samples}

    def reset(self, key: jax.Array, params: ModelParams) -> tuple[jax.Array, ModelState]:
        """Start where the real environment starts (its nominal instance's start distribution)."""
        obs, _ = self.real_env.reset(key, self.real_env.default_params)
        return obs, ModelState(obs=obs, time=jnp.asarray(0, jnp.int32))

    def step(
        self, key: jax.Array, state: ModelState, action: jax.Array, params: ModelParams
    ) -> tuple[jax.Array, ModelState, jax.Array, jax.Array, jax.Array, dict[str, Any]]:
        """Predict the next observation (mean over sampled networks) and score it."""
        next_obs = bnn_inference.predict(
            key,
            self.bnn_config,
            params.bnn_state,
            state.obs,
            action,
            params.w,
            num_samples=self.num_samples,
        )
        reward, terminated = self.model_reward(state.obs, action, next_obs)
        time = state.time + 1
        truncated = (time >= self.max_steps) & ~terminated
        fault = ~jnp.all(jnp.isfinite(next_obs))
        return (
            next_obs,
            ModelState(obs=next_obs, time=time),
            reward,
            terminated,
            truncated,
            {"fault": fault},
        )
