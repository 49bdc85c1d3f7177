"""The Acrobot HiP-MDP family: Sutton & Barto "book" dynamics with per-instance masses and lengths.

Gymnasium's ``Acrobot-v1`` at the default parameters, with links that scale physically.

Design notes: docs/design_notes/envs.md#dpt_jaxenvsacrobotpy
"""

from __future__ import annotations

import functools
from collections.abc import Mapping
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from dpt_jax.envs.core import Environment
from dpt_jax.envs.integrate import rk4_step
from dpt_jax.envs.presets import load_presets
from dpt_jax.validation import check_positive_fields, perturbed_fields

DT = 0.2
"""Seconds per decision (one RK4 step)."""
GRAVITY = 9.8
MAX_VEL_1 = 4.0 * np.pi
MAX_VEL_2 = 9.0 * np.pi
INERTIA_REF = 1.0
"""Moment of inertia of a 1 kg, 1 m link about its centre (Gymnasium's ``LINK_MOI``)."""
TORQUES = (-1.0, 0.0, 1.0)
GOAL_REWARD = 10.0
HEIGHT_PENALTY = 0.05
PRIOR_STD = 0.1
"""Standard deviation of the fractional perturbations drawn by :meth:`Acrobot.sample_params`."""
MIN_DELTA = -0.5
"""Positivity guard: sampled perturbations are clipped below at this value (a 5-sigma event)."""
PARAM_NAMES = ("link_mass_1", "link_mass_2", "link_length_1", "link_length_2")


@struct.dataclass
class AcrobotParams:
    """One Acrobot instance's hidden parameters (SI units); leaves may carry a batch axis."""

    link_mass_1: Any = 1.0
    """Mass of the upper link [kg], > 0."""
    link_mass_2: Any = 1.0
    """Mass of the lower link [kg], > 0."""
    link_length_1: Any = 1.0
    """Length of the upper link [m], > 0."""
    link_length_2: Any = 1.0
    """Length of the lower link [m], > 0."""

    def __post_init__(self) -> None:
        check_positive_fields(self, PARAM_NAMES)

    def perturb(self, deltas: Mapping[str, float]) -> AcrobotParams:
        """A copy with each named constant multiplied by ``1 + delta``."""
        return self.replace(**perturbed_fields(self, PARAM_NAMES, deltas))


@struct.dataclass
class AcrobotState:
    """Environment state: the raw 4-vector and the step counter."""

    s: jax.Array
    """[theta1, theta2, dtheta1, dtheta2] (float32)."""
    time: jax.Array
    """Decisions taken so far in the episode (int32)."""


def _derivatives(params: AcrobotParams, torque: jax.Array, s: jax.Array) -> jax.Array:
    """Time derivative of ``s`` under the book equations with physically scaled links."""
    m1, m2 = params.link_mass_1, params.link_mass_2
    l1, l2 = params.link_length_1, params.link_length_2
    lc1, lc2 = 0.5 * l1, 0.5 * l2
    i1 = INERTIA_REF * m1 * l1**2
    i2 = INERTIA_REF * m2 * l2**2
    theta1, theta2, dtheta1, dtheta2 = s[0], s[1], s[2], s[3]
    cos2, sin2 = jnp.cos(theta2), jnp.sin(theta2)
    d1 = m1 * lc1**2 + m2 * (l1**2 + lc2**2 + 2.0 * l1 * lc2 * cos2) + i1 + i2
    d2 = m2 * (lc2**2 + l1 * lc2 * cos2) + i2
    # cos(x - pi/2) = sin(x)
    phi2 = m2 * lc2 * GRAVITY * jnp.sin(theta1 + theta2)
    phi1 = (
        -m2 * l1 * lc2 * dtheta2**2 * sin2
        - 2.0 * m2 * l1 * lc2 * dtheta2 * dtheta1 * sin2
        + (m1 * lc1 + m2 * l1) * GRAVITY * jnp.sin(theta1)
        + phi2
    )
    ddtheta2 = (torque + d2 / d1 * phi1 - m2 * l1 * lc2 * dtheta1**2 * sin2 - phi2) / (
        m2 * lc2**2 + i2 - d2**2 / d1
    )
    ddtheta1 = -(d2 * ddtheta2 + phi1) / d1
    return jnp.stack([dtheta1, dtheta2, ddtheta1, ddtheta2])


def wrap_angle(x: jax.Array) -> jax.Array:
    """Map ``x`` into [-pi, pi] by whole turns, as Gymnasium's ``wrap`` (pi itself stays pi)."""
    two_pi = 2.0 * jnp.pi
    down = x - two_pi * jnp.ceil((x - jnp.pi) / two_pi)
    up = x + two_pi * jnp.ceil((-jnp.pi - x) / two_pi)
    return jnp.where(x > jnp.pi, down, jnp.where(x < -jnp.pi, up, x))


def dynamics(params: AcrobotParams, s: jax.Array, action: jax.Array) -> jax.Array:
    """The raw state ``[theta1, theta2, dtheta1, dtheta2]`` after one 0.2 s decision.

    Computed in the dtype of ``s`` (float32 normally; float64 inside ``jax.enable_x64``).
    """
    s = jnp.asarray(s)
    if not jnp.issubdtype(s.dtype, jnp.floating):
        s = s.astype(jnp.float32)
    torque = jnp.asarray(TORQUES, dtype=s.dtype)[action]
    ns = rk4_step(lambda y: _derivatives(params, torque, y), s, jnp.asarray(DT, s.dtype))
    return jnp.stack(
        [
            wrap_angle(ns[0]),
            wrap_angle(ns[1]),
            jnp.clip(ns[2], -MAX_VEL_1, MAX_VEL_1),
            jnp.clip(ns[3], -MAX_VEL_2, MAX_VEL_2),
        ]
    )


def foot_height(params: AcrobotParams, s: jax.Array) -> jax.Array:
    """Height of the free end above the pivot (positive up; -(l1 + l2) when hanging)."""
    return -params.link_length_1 * jnp.cos(s[0]) - params.link_length_2 * jnp.cos(s[0] + s[1])


def reward_and_done(params: AcrobotParams, s_next: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(reward, terminated) of a transition that ended in ``s_next``."""
    h = foot_height(params, s_next)
    done = h >= params.link_length_1
    shaped = -HEIGHT_PENALTY * (h - params.link_length_1) ** 2
    return jnp.where(done, GOAL_REWARD, shaped).astype(jnp.float32), done


def observe(s: jax.Array) -> jax.Array:
    """Gymnasium's observation: (cos t1, sin t1, cos t2, sin t2, dt1, dt2), float32."""
    return jnp.stack(
        [jnp.cos(s[0]), jnp.sin(s[0]), jnp.cos(s[1]), jnp.sin(s[1]), s[2], s[3]]
    ).astype(jnp.float32)


@functools.cache
def _preset_table() -> dict[str, np.ndarray]:
    """The presets' constants as float32 arrays (computed once)."""
    rows = [AcrobotParams().perturb(d) for d in load_presets()["acrobot_instances"]]
    return {n: np.asarray([getattr(r, n) for r in rows], np.float32) for n in PARAM_NAMES}


class Acrobot(Environment):
    """The Acrobot family (stateless; all methods are pure and jittable)."""

    name = "Acrobot"
    num_actions = 3
    obs_dim = 6
    max_steps = 400
    obs_high = np.array([1.0, 1.0, 1.0, 1.0, MAX_VEL_1, MAX_VEL_2], dtype=np.float32)
    """Upper bounds of the observation (the lower bounds are their negatives)."""

    @property
    def default_params(self) -> AcrobotParams:
        return AcrobotParams()

    def presets(self) -> AcrobotParams:
        """The 100 instances of the HiP-MDP code (its perturbations applied to the defaults)."""
        return AcrobotParams(**{n: jnp.asarray(v) for n, v in _preset_table().items()})

    def preset_names(self) -> list[str]:
        """One label per preset, in order."""
        return [f"acrobot_{i:03d}" for i in range(self.num_presets)]

    def sample_params(self, key: jax.Array, n: int) -> AcrobotParams:
        """``n`` instances with each constant times ``1 + delta``, delta ~ N(0, 0.1^2) >= -0.5."""
        deltas = PRIOR_STD * jax.random.normal(key, (len(PARAM_NAMES), n), dtype=jnp.float32)
        deltas = jnp.maximum(deltas, MIN_DELTA)
        base = AcrobotParams()
        return AcrobotParams(
            **{name: getattr(base, name) * (1.0 + deltas[i]) for i, name in enumerate(PARAM_NAMES)}
        )

    def reset(self, key: jax.Array, params: AcrobotParams) -> tuple[jax.Array, AcrobotState]:
        s = jax.random.uniform(key, (4,), jnp.float32, minval=-0.1, maxval=0.1)
        return observe(s), AcrobotState(s=s, time=jnp.asarray(0, jnp.int32))

    def step(
        self, key: jax.Array, state: AcrobotState, action: jax.Array, params: AcrobotParams
    ) -> tuple[jax.Array, AcrobotState, jax.Array, jax.Array, jax.Array, dict[str, jax.Array]]:
        """One decision; ``key`` is unused (the dynamics are deterministic).

        ``truncated`` is true once ``max_steps`` decisions were taken, independently of
        ``terminated`` (Gymnasium's ``TimeLimit`` convention).
        """
        del key
        s_next = dynamics(params, state.s, action)
        reward, terminated = reward_and_done(params, s_next)
        time = state.time + 1
        truncated = time >= self.max_steps
        info = {"fault": ~jnp.all(jnp.isfinite(s_next))}
        state = AcrobotState(s=s_next, time=time)
        return observe(s_next), state, reward, terminated, truncated, info
