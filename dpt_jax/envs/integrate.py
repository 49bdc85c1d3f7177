"""Fixed-step explicit integrators written with ``lax.fori_loop`` (jittable, vmappable).

Design notes: docs/design_notes/envs.md#dpt_jaxenvsintegratepy
"""

from __future__ import annotations

import math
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


def _two_sum_error(a: jax.Array, b: jax.Array, s: jax.Array) -> jax.Array:
    """Knuth's TwoSum: the exact rounding error ``e = (a + b) - s`` of ``s = fl(a + b)``."""
    bb = s - a
    return (a - (s - bb)) + (b - bb)


def rk4_compensated(f: Callable[[Any], Any], y0: Any, duration: float, num_steps: int) -> Any:
    """Classical RK4 (as :func:`rk4_step`) in ``num_steps`` equal steps, for a pytree state, with
    compensated (Kahan/TwoSum) accumulation.

    ``f`` maps a pytree to a pytree of the same structure. Rounding does not accumulate with the
    step count.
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


_TAYLOR_RADIUS = 1.0
_TAYLOR_TERMS = 12


def phi_functions(z: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
    """``(expm1(z), phi1(z), phi2(z), phi3(z))`` of the exponential integrators, elementwise.

    ``phi_k(z) = sum_j z^j / (j + k)!``. Valid for any real ``z`` (large negative ``z`` included).
    """
    small = jnp.abs(z) < _TAYLOR_RADIUS
    zs = jnp.where(small, z, 0.0)
    p3 = jnp.zeros_like(z)
    for j in range(_TAYLOR_TERMS - 1, -1, -1):
        p3 = p3 * zs + 1.0 / math.factorial(j + 3)
    p2 = 0.5 + zs * p3
    p1 = 1.0 + zs * p2
    em1 = zs * p1
    zl = jnp.where(small, 1.0, z)
    em1_l = jnp.expm1(zl)
    p1_l = em1_l / zl
    p2_l = (p1_l - 1.0) / zl
    p3_l = (p2_l - 0.5) / zl
    return (
        jnp.where(small, em1, em1_l),
        jnp.where(small, p1, p1_l),
        jnp.where(small, p2, p2_l),
        jnp.where(small, p3, p3_l),
    )


def etdrk4_compensated(
    f: Callable[[tuple[jax.Array, ...]], tuple[jax.Array, ...]],
    linear: Callable[[tuple[jax.Array, ...]], dict[int, jax.Array]],
    y0: tuple[jax.Array, ...],
    duration: float,
    num_steps: int,
) -> tuple[jax.Array, ...]:
    """Exponential RK4 (Cox & Matthews 2002) on the stiff components of a tuple state.

    ``linear(y)`` returns ``{i: L_i}``: a diagonal linear coefficient for each stiff component
    ``i`` (frozen over each step, its linear part integrated exactly); the other components take
    classical RK4 stages. Increments are summed with TwoSum as in :func:`rk4_compensated`.
    """
    h = duration / num_steps
    n = len(y0)

    def body(_, carry):
        u, err = carry
        rates = linear(u)
        coef = {}
        for i, rate in rates.items():
            z = h * rate
            em1, p1, p2, p3 = phi_functions(z)
            em1_half, p1_half, _, _ = phi_functions(0.5 * z)
            coef[i] = (em1_half, 0.5 * h * p1_half, em1, p1 - 3 * p2 + 4 * p3, 2 * p2 - 4 * p3,
                       4 * p3 - p2)  # fmt: skip

        def nonlinear(y):
            fy = f(y)
            return tuple(fy[i] - rates[i] * y[i] if i in rates else fy[i] for i in range(n))

        def half_step(base, slope):
            return tuple(
                base[i] + coef[i][0] * base[i] + coef[i][1] * slope[i]
                if i in rates
                else base[i] + (0.5 * h) * slope[i]
                for i in range(n)
            )

        nu = nonlinear(u)
        a = half_step(u, nu)
        na = nonlinear(a)
        b = half_step(u, na)
        nb = nonlinear(b)
        c_exp = half_step(a, tuple(2.0 * nb[i] - nu[i] for i in range(n)))
        c = tuple(c_exp[i] if i in rates else u[i] + h * nb[i] for i in range(n))
        nc = nonlinear(c)
        new_u, new_err = [], []
        for i in range(n):
            if i in rates:
                _, _, em1, g1, g2, g3 = coef[i]
                inc = em1 * u[i] + h * (g1 * nu[i] + g2 * (na[i] + nb[i]) + g3 * nc[i])
            else:
                inc = (h / 6.0) * (nu[i] + 2.0 * na[i] + 2.0 * nb[i] + nc[i])
            inc = inc + err[i]
            s = u[i] + inc
            new_u.append(s)
            new_err.append(_two_sum_error(u[i], inc, s))
        return tuple(new_u), tuple(new_err)

    zeros = tuple(jnp.zeros_like(v) for v in y0)
    u, err = jax.lax.fori_loop(0, num_steps, body, (tuple(y0), zeros))
    return tuple(a + b for a, b in zip(u, err, strict=True))
