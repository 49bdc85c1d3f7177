"""The 2D navigation HiP-MDP family (the toy domain of Killian et al. 2017).

The hidden class ``theta`` in {0, 1} sets the action map, the goal's wall and the drift.

Design notes: docs/design_notes/envs.md#dpt_jaxenvsnavigationpy
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from dpt_jax.envs.core import Environment
from dpt_jax.validation import as_numbers

STEP = 0.3
"""Length of a move (and the drift's scale factor)."""
BOX = 2.0
"""Half-width of the box [-2, 2]^2."""
DRIFT_CENTRE = (-1.5, -1.5)
"""The drift grows with the distance from this point (the centre of the start region)."""
START_LOW, START_HIGH = -1.75, -1.25
"""The start position is uniform in [START_LOW, START_HIGH]^2."""
GOAL_REWARD = 1000.0
STEP_REWARD = -0.1
INVALID_REWARD = -5.0
DEFAULT_BETA = 0.23

# Unit moves per action, indexed [theta, action] -> (dx, dy).
_MOVES = np.array(
    [
        [[-1.0, 0.0], [0.0, 1.0], [1.0, 0.0], [0.0, -1.0]],  # theta=0: W, N, E, S
        [[1.0, 0.0], [0.0, -1.0], [-1.0, 0.0], [0.0, 1.0]],  # theta=1: E, S, W, N
    ],
    dtype=np.float32,
)
# Drift direction per class: West for theta=0, South for theta=1.
_DRIFT_DIRS = np.array([[-1.0, 0.0], [0.0, -1.0]], dtype=np.float32)


@struct.dataclass
class NavParams:
    """One navigation instance's hidden parameters; leaves may carry a batch axis."""

    theta: Any = 0
    """Hidden class, 0 or 1 (a numeric leaf so instances can be vmapped)."""
    beta: Any = DEFAULT_BETA
    """Drift strength, finite and >= 0."""

    def __post_init__(self) -> None:
        theta = as_numbers(self.theta)
        if theta is not None and not np.all((theta == 0) | (theta == 1)):
            raise ValueError(f"theta must be 0 or 1, got {self.theta!r}")
        beta = as_numbers(self.beta)
        if beta is not None and not (np.all(np.isfinite(beta)) and np.all(beta >= 0)):
            raise ValueError(f"beta must be finite and >= 0, got {self.beta!r}")


@struct.dataclass
class NavState:
    """Environment state: the position and the step counter."""

    pos: jax.Array
    """(x, y), float32."""
    time: jax.Array
    """Decisions taken so far in the episode (int32)."""


def in_goal(p: jax.Array) -> jax.Array:
    """True when ``p`` lies in the open goal quadrant x > 0, y > 0."""
    return (p[0] > 0.0) & (p[1] > 0.0)


def _crosses_wall(p: jax.Array, q: jax.Array, theta: jax.Array) -> jax.Array:
    """True when the segment p -> q passes into or out of the goal through the class's wall."""
    changes = in_goal(p) != in_goal(q)
    # Axis of the wall's line: y (index 1) for the bottom wall, x (index 0) for the left wall.
    wall_bottom = theta == 0
    a = jnp.where(wall_bottom, 1, 0)
    b = 1 - a
    pa, qa, pb, qb = p[a], q[a], p[b], q[b]
    # One endpoint is in the goal (coordinate a > 0); the other crosses the wall's line only if
    # its coordinate a is <= 0. Where the segment meets that line, the other coordinate decides.
    outside_a = jnp.where(in_goal(p), qa, pa)
    reaches_line = outside_a <= 0.0
    denom = jnp.where(qa == pa, 1.0, qa - pa)
    b_at_line = pb + (qb - pb) * (0.0 - pa) / denom
    return changes & reaches_line & (b_at_line >= 0.0)


def transition(
    params: NavParams, s: jax.Array, action: jax.Array
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """``(next position, reward, terminated)`` for one move from position ``s``."""
    s = jnp.asarray(s, dtype=jnp.float32)
    theta = jnp.asarray(params.theta).astype(jnp.int32)
    move = jnp.asarray(_MOVES)[theta, action]
    dist = jnp.sqrt((s[0] - DRIFT_CENTRE[0]) ** 2 + (s[1] - DRIFT_CENTRE[1]) ** 2)
    drift = jnp.asarray(_DRIFT_DIRS)[theta] * (params.beta * dist * STEP)
    proposal = s + STEP * move + drift
    leaves_box = jnp.any(jnp.abs(proposal) > BOX)
    valid = ~leaves_box & ~_crosses_wall(s, proposal, theta)
    s_next = jnp.where(valid, proposal, s).astype(jnp.float32)
    goal = in_goal(s_next)
    reward = jnp.where(valid, jnp.where(goal, GOAL_REWARD, STEP_REWARD), INVALID_REWARD)
    return s_next, reward.astype(jnp.float32), goal


class Navigation(Environment):
    """The 2D navigation family (stateless; all methods are pure and jittable)."""

    name = "Navigation"
    num_actions = 4
    obs_dim = 2
    max_steps = 100
    obs_high = np.array([BOX, BOX], dtype=np.float32)
    """Upper bounds of the observation (the lower bounds are their negatives)."""

    @property
    def default_params(self) -> NavParams:
        return NavParams()

    def presets(self) -> NavParams:
        """The two classes, theta = 0 and theta = 1, at the default drift."""
        return NavParams(
            theta=jnp.asarray([0, 1], jnp.int32),
            beta=jnp.full((2,), DEFAULT_BETA, jnp.float32),
        )

    def preset_names(self) -> list[str]:
        """One label per preset, in order."""
        return ["theta0_wall_bottom_drift_west", "theta1_wall_left_drift_south"]

    def sample_params(self, key: jax.Array, n: int) -> NavParams:
        """``n`` instances with theta uniform on {0, 1} and the default drift."""
        theta = jax.random.bernoulli(key, 0.5, (n,)).astype(jnp.int32)
        return NavParams(theta=theta, beta=jnp.full((n,), DEFAULT_BETA, jnp.float32))

    def reset(self, key: jax.Array, params: NavParams) -> tuple[jax.Array, NavState]:
        pos = jax.random.uniform(key, (2,), jnp.float32, minval=START_LOW, maxval=START_HIGH)
        return pos, NavState(pos=pos, time=jnp.asarray(0, jnp.int32))

    def step(
        self, key: jax.Array, state: NavState, action: jax.Array, params: NavParams
    ) -> tuple[jax.Array, NavState, jax.Array, jax.Array, jax.Array, dict[str, jax.Array]]:
        """One decision; ``key`` is unused (the dynamics are deterministic).

        ``truncated`` is true once ``max_steps`` decisions were taken, independently of
        ``terminated`` (Gymnasium's ``TimeLimit`` convention).
        """
        del key
        pos, reward, terminated = transition(params, state.pos, action)
        time = state.time + 1
        truncated = time >= self.max_steps
        info = {"fault": ~jnp.all(jnp.isfinite(pos))}
        return pos, NavState(pos=pos, time=time), reward, terminated, truncated, info
