"""Fixed-step explicit integrators written with ``lax.fori_loop`` (jittable, vmappable)."""

from __future__ import annotations

from collections.abc import Callable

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
