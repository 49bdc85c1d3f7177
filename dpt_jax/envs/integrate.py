"""Fixed-step explicit integrators written with ``lax.fori_loop`` (jittable, vmappable)."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp

Derivative = Callable[[jax.Array], jax.Array]


def rk4_step(f: Derivative, y: jax.Array, h: float | jax.Array) -> jax.Array:
    """One classical Runge-Kutta step of size ``h`` for the autonomous ODE ``dy/dt = f(y)``."""
    k1 = f(y)
    k2 = f(y + 0.5 * h * k1)
    k3 = f(y + 0.5 * h * k2)
    k4 = f(y + h * k3)
    return y + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def rk4(f: Derivative, y0: jax.Array, duration: float, num_steps: int) -> jax.Array:
    """Integrate ``dy/dt = f(y)`` over ``duration`` with ``num_steps`` equal RK4 steps."""
    h = jnp.asarray(duration / num_steps, dtype=jnp.result_type(y0))
    return jax.lax.fori_loop(0, num_steps, lambda _, y: rk4_step(f, y, h), y0)


def _two_sum_error(a: jax.Array, b: jax.Array, s: jax.Array) -> jax.Array:
    """Knuth's TwoSum: the exact rounding error ``e = (a + b) - s`` of ``s = fl(a + b)``."""
    bb = s - a
    return (a - (s - bb)) + (b - bb)


def rk4_compensated(f: Callable[[Any], Any], y0: Any, duration: float, num_steps: int) -> Any:
    """RK4 like :func:`rk4` for a pytree state, with compensated (Kahan/TwoSum) accumulation.

    Each step's increment is added to the state with TwoSum and the rounding error is carried
    to the next step, so rounding no longer accumulates with the step count: in float32 the
    many small steps a stiff problem needs stay as accurate as one would expect from float64
    accumulation. ``f`` maps a pytree to a pytree of the same structure.
    """
    tmap = jax.tree_util.tree_map
    h = duration / num_steps

    def axpy(y, k, s):
        return tmap(lambda yi, ki: yi + s * ki, y, k)

    def body(_, carry):
        y, err = carry
        k1 = f(y)
        k2 = f(axpy(y, k1, 0.5 * h))
        k3 = f(axpy(y, k2, 0.5 * h))
        k4 = f(axpy(y, k3, h))
        inc = tmap(
            lambda a, b, c, d, e: (h / 6.0) * (a + 2.0 * b + 2.0 * c + d) + e, k1, k2, k3, k4, err
        )
        new_y = tmap(lambda a, b: a + b, y, inc)
        err = tmap(_two_sum_error, y, inc, new_y)
        y = new_y
        return y, err

    y, err = jax.lax.fori_loop(0, num_steps, body, (y0, tmap(jnp.zeros_like, y0)))
    return tmap(lambda a, b: a + b, y, err)
