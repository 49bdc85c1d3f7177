"""Fixed-step integrators: phi functions against quadrature, exactness and stability of ETDRK4."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import quad

from dpt_jax.envs.integrate import etdrk4_compensated, phi_functions, rk4_compensated


def phi_quad(k: int, z: float) -> float:
    """``phi_k(z) = int_0^1 exp((1 - s) z) s^(k-1) ds / (k-1)!`` by quadrature (float64)."""
    value, _ = quad(
        lambda s: math.exp((1.0 - s) * z) * s ** (k - 1), 0.0, 1.0, epsabs=0, epsrel=1e-13
    )
    return value / math.factorial(k - 1)


@pytest.mark.parametrize(
    "z", [-500.0, -33.0, -3.0, -1.0001, -0.9999, -0.3, -1e-4, 0.0, 1e-5, 0.5, 2.0]
)
def test_phi_functions_match_quadrature(z):
    em1, p1, p2, p3 = (float(v) for v in phi_functions(jnp.float32(z)))
    assert em1 == pytest.approx(math.expm1(z), rel=2e-6, abs=1e-30)
    for k, got in ((1, p1), (2, p2), (3, p3)):
        assert got == pytest.approx(phi_quad(k, z), rel=1e-5), (k, z)


def test_etdrk4_is_exact_on_a_stiff_linear_component():
    # dy0/dt = -L y0 + g + y1 (stiff, exact), dy1/dt = -y1 (RK4): ETD is exact on the first
    # up to the error in y1's forcing, at any step count, where RK4 with h*L = 100 explodes.
    lam, g = 2000.0, 3.0
    f = lambda y: (-lam * y[0] + g + y[1], -y[1])  # noqa: E731
    linear = lambda y: {0: jnp.asarray(-lam, jnp.float32)}  # noqa: E731
    y0 = (jnp.float32(5.0), jnp.float32(1.0))
    got = etdrk4_compensated(f, linear, y0, 1.0, 20)
    y1 = math.exp(-1.0)
    # exact: y0(t) = e^{-Lt}(5 - c1 - c2) + c1 + c2 e^{-t}, c1 = g/L, c2 = 1/(L - 1)
    c1, c2 = g / lam, 1.0 / (lam - 1.0)
    exact0 = math.exp(-lam) * (5.0 - c1 - c2) + c1 + c2 * y1
    assert float(got[0]) == pytest.approx(exact0, rel=1e-5)
    assert float(got[1]) == pytest.approx(y1, rel=1e-6)
    plain = rk4_compensated(f, y0, 1.0, 20)
    assert not np.isfinite(float(plain[0])) or abs(float(plain[0])) > 1e6


def test_etdrk4_without_stiff_components_is_rk4():
    f = lambda y: (y[1], -jnp.sin(y[0]))  # noqa: E731 (pendulum)
    y0 = (jnp.float32(1.0), jnp.float32(0.0))
    got = etdrk4_compensated(f, lambda y: {}, y0, 3.0, 60)
    ref = rk4_compensated(f, y0, 3.0, 60)
    np.testing.assert_allclose(np.asarray(got), np.asarray(ref), rtol=1e-6, atol=1e-7)


def test_etdrk4_converges_on_a_state_dependent_stiff_rate():
    # y0 relaxes at a rate 100-180 that follows an oscillator (y1, y2), so the frozen linear
    # coefficient changes every step; its error still shrinks > 8x per halving of h (float64).
    w = 4.0

    def f(y):
        return (1.0 + y[1] - (100.0 + 80.0 * y[1] ** 2) * y[0], w * y[2], -w * y[1])

    def linear(y):
        return {0: -(100.0 + 80.0 * y[1] ** 2)}

    jax.config.update("jax_enable_x64", True)
    try:
        y0 = (jnp.float64(2.0), jnp.float64(0.0), jnp.float64(1.0))
        ref = float(etdrk4_compensated(f, linear, y0, 2.0, 8000)[0])
        errs = [
            abs(float(etdrk4_compensated(f, linear, y0, 2.0, n)[0]) - ref) for n in (20, 40, 80)
        ]
    finally:
        jax.config.update("jax_enable_x64", False)
    assert errs[0] / errs[1] > 8 and errs[1] / errs[2] > 8, errs
